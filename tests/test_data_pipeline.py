"""The grain pipeline: windows / chunks / masks, normalisation, mixture weights, sharding,
augmentation consistency, determinism and bit-exact resume."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_data_helpers import WordTokenizer, toy_episode

from falcon_jax.data import DataConfig, make_dataset, make_eval_dataset
from falcon_jax.data.ingest import write_episodes

LENGTHS = {"alpha": [5, 3, 7], "beta": [4, 6], "gamma": [2, 9, 3, 4]}


@pytest.fixture(scope="module")
def toy_store(tmp_path_factory):
    """Three datasets; every frame's action[:, 0] is its step, action[:, 1] a unique frame id."""
    root = tmp_path_factory.mktemp("toy")
    rng = np.random.default_rng(0)
    raw = {}
    fid = 0
    for name, lengths in LENGTHS.items():
        for split in ("train", "val"):
            eps = []
            for j, n in enumerate(lengths):
                ep = toy_episode(rng, n, f"{name} task {j}", hw=(28, 28))
                ep.action[:, 1] = fid + np.arange(n)
                ep.action[:, 5] = 0.25  # a degenerate dimension
                fid += n
                eps.append(ep)
            write_episodes(eps, str(root), name, split)
            raw[name, split] = eps
    return root, raw


def _cfg(root, **kw):
    base = dict(
        data_dir=str(root),
        datasets=[(n, 1.0) for n in LENGTHS],
        window=3,
        chunk=4,
        normalization="none",
        binarize_gripper=False,
        image_size=(28, 28),
    )
    base.update(kw)
    return DataConfig.tiny(**base)


def _frame_cfg(root, datasets, **kw):
    """_cfg of single-frame samples (window 1, chunk 1) of ``datasets``, every episode trained."""
    return _cfg(root, datasets=datasets, window=1, chunk=1, val_fraction=0.0, **kw)


def test_windows_chunks_and_masks_match_reference(toy_store):
    root, raw = toy_store
    T, C = 3, 4
    cfg = _cfg(root, batch_size=1, datasets=[("gamma", 1.0)], window=T, chunk=C)
    it, info = make_eval_dataset(cfg, WordTokenizer())
    batches = list(it)
    eps = raw["gamma", "val"]
    assert len(batches) == sum(len(e) for e in eps)
    k = 0
    for ep in eps:
        L = len(ep)
        for t in range(L):
            b = batches[k]
            k += 1
            for j in range(T):
                h = t - T + 1 + j
                assert b["frame_mask"][0, j] == (h >= 0)
                hc = max(h, 0)
                np.testing.assert_array_equal(b["image_primary"][0, j], ep.images["primary"][hc])
                np.testing.assert_array_equal(b["proprio"][0, j], ep.proprio[hc])
                for c in range(C):
                    s = hc + c
                    assert b["action_mask"][0, j, c] == (h >= 0 and s < L)
                    np.testing.assert_array_equal(b["action"][0, j, c], ep.action[min(s, L - 1)])


def test_no_history_padding_keeps_only_full_windows(toy_store):
    root, raw = toy_store
    cfg = _cfg(root, batch_size=1, datasets=[("gamma", 1.0)], window=3, pad_history=False)
    batches = list(make_eval_dataset(cfg, WordTokenizer())[0])
    assert len(batches) == sum(max(len(e) - 2, 0) for e in raw["gamma", "val"])
    assert all(b["frame_mask"].all() for b in batches)


def test_normalisation_bounds_q99_with_gripper_and_degenerate_dims(toy_store):
    root, raw = toy_store
    cfg = _frame_cfg(
        root, [("beta", 1.0)], normalization="bounds_q99", binarize_gripper=True, batch_size=4
    )
    it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    acts = np.concatenate([e.action for e in raw["beta", "train"]])
    st = info.statistics["beta"]["action"]
    np.testing.assert_allclose(st["q01"], np.quantile(acts, 0.01, axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(st["q99"], np.quantile(acts, 0.99, axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(st["mean"], acts.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["std"], acts.std(0), rtol=1e-5, atol=1e-6)
    assert st["count"] == len(acts) and st["mask"] == [True] * 6 + [False]
    lo, hi = np.quantile(acts, 0.01, 0), np.quantile(acts, 0.99, 0)
    by_id = {int(a[1]): a for a in acts}
    for _ in range(5):
        b = next(it)
        for i in range(4):
            got = b["action"][i, 0, 0]
            assert np.all(np.isfinite(got))
            a = by_id[int(round((got[1] + 1) / 2 * (hi[1] - lo[1]) + lo[1]))]
            want = np.clip(2 * (a - lo) / np.where(hi - lo > 0, hi - lo, 1) - 1, -1, 1)
            want[5] = 0.0  # q01 == q99
            want[6] = float(a[6] > 0.5)
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert info.statistics["beta"]["action"]["normalization"] == "bounds_q99"
    json.dumps(info.statistics)


def test_fixed_bounds_normalisation(toy_store):
    root, raw = toy_store
    cfg = _frame_cfg(root, [("beta", 1.0)], normalization="fixed", fixed_bounds=(-0.65, 0.65))
    it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    st = info.statistics["beta"]["action"]
    assert st["q01"][:6] == [-0.65] * 6 and st["q99"][:6] == [0.65] * 6
    assert "action_data" in info.statistics["beta"]  # the measured statistics are kept too
    b = next(it)
    a = b["action"][:, 0, 0]
    assert np.all(np.abs(a[:, :6]) <= 1.0)


@pytest.mark.parametrize("balance", [True, False])
def test_mixture_empirical_weights_match_config(toy_store, balance):
    root, _ = toy_store
    weights = {"alpha": 1.0, "beta": 3.0, "gamma": 0.5}
    cfg = _frame_cfg(
        root, list(weights.items()), balance_weights=balance, batch_size=8, image_size=(14, 14)
    )
    it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    n = {k: sum(v) for k, v in LENGTHS.items()}
    want = np.array([weights[k] * (n[k] if balance else 1) for k in info.names])
    want /= want.sum()
    np.testing.assert_allclose(info.weights, want, rtol=1e-9)
    ids = np.concatenate([next(it)["dataset_id"] for _ in range(100)])
    freq = np.bincount(ids, minlength=3) / ids.size
    np.testing.assert_allclose(freq, want, atol=0.02)


def test_global_shuffle_epochs_and_process_sharding(toy_store):
    root, raw = toy_store
    n = sum(LENGTHS["alpha"])
    ids = {}
    for p in range(2):
        cfg = _frame_cfg(root, [("alpha", 1.0)], batch_size=1, image_size=(14, 14))
        it, _ = make_dataset(cfg, WordTokenizer(), seed=5, process_index=p, process_count=2)
        ids[p] = [int(next(it)["action"][0, 0, 0, 1]) for _ in range(2 * ((n + 1 - p) // 2))]
    all_ids = {int(i) for e in raw["alpha", "train"] for i in e.action[:, 1]}
    per_epoch = {p: len(v) // 2 for p, v in ids.items()}
    first = {p: set(v[: per_epoch[p]]) for p, v in ids.items()}
    assert first[0].isdisjoint(first[1])  # disjoint shards
    assert first[0] | first[1] == all_ids  # covering every sample once per epoch
    for p in (0, 1):  # each epoch is a permutation of the shard, reshuffled between epochs
        assert set(ids[p][per_epoch[p] :]) == first[p]
    assert ids[0][: per_epoch[0]] != ids[0][per_epoch[0] :]


def test_same_seed_same_batches_different_seed_differs(toy_store):
    root, _ = toy_store
    cfg = _cfg(root, augment={"enabled": True}, val_fraction=0.0)
    a = [next(it) for it in [make_dataset(cfg, WordTokenizer(), seed=1)[0]] for _ in range(4)]
    b = [next(it) for it in [make_dataset(cfg, WordTokenizer(), seed=1)[0]] for _ in range(4)]
    c = [next(it) for it in [make_dataset(cfg, WordTokenizer(), seed=2)[0]] for _ in range(4)]
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert any(not np.array_equal(x["image_primary"], z["image_primary"]) for x, z in zip(a, c))


def _resume_check(cfg, n=6):
    full_it, _ = make_dataset(cfg, WordTokenizer(), seed=7)
    full = [next(full_it) for _ in range(n)]
    it, _ = make_dataset(cfg, WordTokenizer(), seed=7)
    first = [next(it) for _ in range(n // 2)]
    state = json.loads(json.dumps(it.get_state()))
    del it
    it2, _ = make_dataset(cfg, WordTokenizer(), seed=7)
    it2.set_state(state)
    rest = [next(it2) for _ in range(n - n // 2)]
    for x, y in zip(full, first + rest):
        assert set(x) == set(y)
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_resume_is_bit_exact(toy_store):
    root, _ = toy_store
    _resume_check(_cfg(root, augment={"enabled": True}, val_fraction=0.0))


@pytest.mark.slow
def test_resume_is_bit_exact_with_worker_processes(toy_store):
    root, _ = toy_store
    _resume_check(
        _cfg(root, augment={"enabled": True}, val_fraction=0.0, num_workers=2, read_threads=1)
    )


def test_augmentation_is_consistent_across_the_window(tmp_path):
    views = ("primary", "wrist")
    ep = toy_episode(np.random.default_rng(3), 6, "stack blocks", hw=(40, 40), views=views)
    for v in views:
        ep.images[v][:] = ep.images[v][0]  # a static scene: every frame identical
    write_episodes([ep], str(tmp_path), "static", "train")
    cfg = _cfg(
        tmp_path,
        datasets=["static"],
        window=3,
        chunk=1,
        val_fraction=0.0,
        views=views,
        batch_size=4,
    )
    plain = next(make_dataset(cfg, WordTokenizer(), seed=0)[0])
    augment = {"enabled": True, "crop_scale": (0.5, 0.7), "wrist_crop": True}
    b = next(make_dataset(dataclasses.replace(cfg, augment=augment), WordTokenizer(), seed=0)[0])
    for key in ("image_primary", "image_wrist"):
        x = b[key]
        for i in range(4):
            for j in range(1, 3):  # same crop + jitter on every frame of a sample
                np.testing.assert_array_equal(x[i, j], x[i, 0])
        assert not np.array_equal(x, plain[key])
        assert len({x[i, 0].tobytes() for i in range(4)}) > 1  # differs between samples


def test_eval_iterator_is_finite_and_deterministic(toy_store):
    root, raw = toy_store
    cfg = _cfg(root, batch_size=3, window=2, chunk=2)
    train_it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    it1, einfo = make_eval_dataset(cfg, WordTokenizer(), statistics=info.statistics)
    b1 = list(it1)
    b2 = list(make_eval_dataset(cfg, WordTokenizer(), statistics=info.statistics)[0])
    total = sum(len(e) for n in LENGTHS for e in raw[n, "val"])
    assert len(b1) == total // 3 == len(b2)
    for x, y in zip(b1, b2):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert einfo.statistics == info.statistics
    limited = dataclasses.replace(cfg, eval_num_batches=2)
    assert len(list(make_eval_dataset(limited, WordTokenizer())[0])) == 2


def test_config_from_ml_collections_and_unknown_keys(toy_store):
    import ml_collections

    from falcon_jax.data import DataValidationError

    root, _ = toy_store
    cd = ml_collections.ConfigDict(
        {
            "data": {
                "data_dir": str(root),
                "mix": "",
                "datasets": [{"name": "alpha", "weight": 2.0}],
                "batch_size": 2,
                "window": 1,
                "chunk": 2,
                "image_size": [14, 14],
                "verbose": False,
            }
        }
    )
    it, info = make_dataset(cd, WordTokenizer(), seed=0)
    assert next(it)["action"].shape == (2, 1, 2, 7)
    with pytest.raises(DataValidationError, match=r"config.data: unknown keys \['windw'\]"):
        DataConfig.from_dict({"windw": 2})


def test_random_shift_moves_image_depth_and_principal_point_together(tmp_path):
    from falcon_jax.data.images import shift_frames

    rng = np.random.default_rng(4)
    ep = toy_episode(rng, 3, "slide the puck", hw=(28, 28), depth=True, camera=True)
    write_episodes([ep], str(tmp_path), "cam", "train")
    aug = {
        "enabled": True,
        "crop_scale": (1.0, 1.0),
        "brightness": 0.0,
        "contrast": (1, 1),
        "saturation": (1, 1),
        "hue": 0.0,
        "shift_pad": 2,
    }
    cfg = _frame_cfg(
        tmp_path, ["cam"], load_depth=True, load_camera=True, augment=aug, batch_size=8
    )
    b = next(make_dataset(cfg, WordTokenizer(), seed=0)[0])
    shifts_seen = set()
    for i in range(8):
        img = b["image_primary"][i, 0]
        t = next(
            t
            for t in range(3)
            if any(
                np.array_equal(img, shift_frames(ep.images["primary"][t], 2, (dy, dx)))
                for dy in range(5)
                for dx in range(5)
            )
        )
        dy, dx = next(
            (dy, dx)
            for dy in range(5)
            for dx in range(5)
            if np.array_equal(img, shift_frames(ep.images["primary"][t], 2, (dy, dx)))
        )
        shifts_seen.add((dy, dx))
        want_d = shift_frames(ep.depth["primary"][t][..., None], 2, (dy, dx))[..., 0]
        np.testing.assert_array_equal(b["depth_primary"][i, 0], want_d)
        k = ep.intrinsics["primary"][t]
        np.testing.assert_allclose(b["intrinsics_primary"][i, 0, 0, 2], k[0, 2] - (dx - 2))
        np.testing.assert_allclose(b["intrinsics_primary"][i, 0, 1, 2], k[1, 2] - (dy - 2))
    assert len(shifts_seen) > 1


def test_config_round_trips_through_ml_collections():
    import ml_collections

    cfg = DataConfig.full(
        data_dir="/x",
        mix="bridge",
        datasets=[("alpha", 2.0)],
        augment={"enabled": True, "shift_pad": 10},
        views=("primary", "wrist"),
    )
    back = DataConfig.from_dict(ml_collections.ConfigDict(cfg.to_dict()))
    assert back == cfg
    assert DataConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_idle_anchor_filter_matches_reference(tmp_path):
    from falcon_jax.data.windows import SampleIndex, active_anchors

    rng = np.random.default_rng(6)
    eps = []
    for n in (9, 5, 12):
        ep = toy_episode(rng, n, "wipe the table", hw=(14, 14))
        ep.action[:, :6] = rng.normal(size=(n, 6))
        ep.action[rng.random(n) < 0.6, :6] = 0.0  # idle steps (gripper may still be set)
        eps.append(ep)
    eps[1].action[:, :6] = 0.0  # a fully idle episode
    write_episodes(eps, str(tmp_path), "idle", "train")
    C = 3
    want = []
    for e, ep in enumerate(eps):
        moving = np.abs(ep.action[:, :6]).max(1) > 1e-5
        want += [(e, t) for t in range(len(ep)) if moving[t : t + C].any()]
    cfg = DataConfig.tiny(
        data_dir=str(tmp_path),
        datasets=["idle"],
        skip_idle=("idle",),
        window=1,
        chunk=C,
        val_fraction=0.0,
        image_size=(14, 14),
        normalization="none",
        batch_size=8,
    )
    it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    assert info.report[0]["samples"] == len(want)
    assert info.report[0]["skipped_idle_anchors"] == sum(len(e) for e in eps) - len(want)
    # the rank/select index enumerates exactly the kept anchors, across bitmap blocks too
    lengths = np.array([len(e) for e in eps])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    acts = np.concatenate([e.action for e in eps])
    keep = active_anchors(acts, np.stack([starts, lengths], 1), first_anchor=0, chunk=C)
    idx = SampleIndex(lengths, np.arange(3), history=1, keep=keep)
    assert [idx.locate(k) for k in range(len(idx))] == want
    big = np.random.default_rng(0).random(10_000) < 0.3
    bidx = SampleIndex(np.array([10_000]), np.array([0]), history=1, keep=big)
    picks = [bidx.locate(k)[1] for k in (0, 1, 1500, len(bidx) - 1)]
    assert picks == list(np.flatnonzero(big)[[0, 1, 1500, -1]])
    for _ in range(3):
        b = next(it)
        chunk_moves = np.abs(b["action"][:, 0, :, :6]).max(-1) * b["action_mask"][:, 0]
        assert chunk_moves.max(-1).min() > 0  # no sampled chunk is all idle
