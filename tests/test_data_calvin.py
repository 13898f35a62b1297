"""CALVIN directory → store → batches (ABC→D layout: training / validation)."""

from __future__ import annotations

import numpy as np
import pytest
from test_data_helpers import WordTokenizer

from falcon_jax.data import DataConfig, DataValidationError, make_dataset, make_eval_dataset
from falcon_jax.data.store import EpisodeStore, decode_field

SEGMENTS = {
    "training": [
        (0, 5, "open the drawer"),
        (3, 9, "push the blue block left"),
        (20, 25, "turn on the led"),
    ],
    "validation": [(100, 107, "lift the red block")],
}


def _write_calvin(task_dir, rng):
    raw = {}
    for split, segs in SEGMENTS.items():
        d = task_dir / split
        (d / "lang_annotations").mkdir(parents=True)
        frames = sorted({i for s, e, _ in segs for i in range(s, e + 1)})
        for i in frames:
            rel = rng.uniform(-1, 1, 7).astype(np.float32)
            rel[6] = rng.choice([-1.0, 1.0])
            depth = rng.uniform(0.5, 4.0, (200, 200)).astype(np.float32)
            depth[0, :5] = np.nan
            rec = dict(
                rel_actions=rel,
                actions=np.zeros(7, np.float32),
                robot_obs=rng.normal(size=15).astype(np.float32),
                scene_obs=np.zeros(24, np.float32),
                rgb_static=rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
                rgb_gripper=rng.integers(0, 256, (84, 84, 3), dtype=np.uint8),
                depth_static=depth,
                depth_gripper=np.zeros((84, 84), np.float32),
            )
            np.savez(d / f"episode_{i:07d}.npz", **rec)
            raw[split, i] = rec
        ann = {
            "language": {
                "ann": [t for _, _, t in segs],
                "task": ["t"] * len(segs),
                "emb": np.zeros((len(segs), 1, 384), np.float32),
            },
            "info": {"episodes": [], "indx": [(s, e) for s, e, _ in segs]},
        }
        np.save(d / "lang_annotations" / "auto_lang_ann.npy", ann, allow_pickle=True)
    return raw


@pytest.fixture(scope="module")
def calvin(tmp_path_factory):
    from falcon_jax.data.ingest import main

    root = tmp_path_factory.mktemp("calvin")
    raw = _write_calvin(root / "task_ABC_D", np.random.default_rng(0))
    rc = main(
        [
            "calvin",
            "--task_dir",
            str(root / "task_ABC_D"),
            "--name",
            "calvin_abc_d",
            "--out",
            str(root / "store"),
            "--image_encoding",
            "png",
        ]
    )
    assert rc == 0
    return root, raw


def test_segments_become_episodes_without_duplicating_frames(calvin):
    root, raw = calvin
    st = EpisodeStore(root / "store" / "calvin_abc_d" / "train")
    assert st.num_episodes == 3
    assert st.num_frames == 10 + 6  # union of [0, 9] and [20, 25]
    assert st.language == [t for _, _, t in SEGMENTS["training"]]
    assert st.meta["views"] == ["primary", "wrist"]
    assert st.meta["image_shapes"] == {"primary": [200, 200, 3], "wrist": [84, 84, 3]}
    for (s, e, _), (row, n) in zip(SEGMENTS["training"], st.episodes):
        assert n == e - s + 1
        for k in range(n):
            want = raw["training", s + k]["rel_actions"].copy()
            want[6] = (want[6] + 1) / 2  # −1 close / +1 open → {0, 1}
            np.testing.assert_array_equal(st.actions[row + k], want)
    # the overlap: frame 3 is shared by the first two segments
    assert st.episodes[0, 0] + 3 == st.episodes[1, 0]
    rec = st.read_frames([st.episodes[1, 0] + 1])[0]
    np.testing.assert_array_equal(
        decode_field(*rec["image/primary"]), raw["training", 4]["rgb_static"]
    )
    depth = decode_field(*rec["depth/primary"])
    mask = decode_field(*rec["depth_mask/primary"])
    assert not mask[0, :5].any() and mask[1:].all()
    np.testing.assert_array_equal(depth[0, :5], 0.0)
    np.testing.assert_array_equal(depth[1:], raw["training", 4]["depth_static"][1:])


def test_calvin_batches_official_windowing(calvin):
    root, raw = calvin
    cfg = DataConfig.tiny(
        data_dir=str(root / "store"),
        datasets=["calvin_abc_d"],
        views=("primary", "wrist"),
        window=4,
        chunk=3,
        pad_history=False,
        normalization="fixed",
        load_depth=True,
        image_size=(42, 42),
        batch_size=2,
    )
    it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    r = info.report[0]
    assert r["split"] == "train" and r["samples"] == (6 - 3) + (7 - 3) + (6 - 3)
    b = next(it)
    assert b["image_primary"].shape == (2, 4, 42, 42, 3)
    assert b["image_wrist"].shape == (2, 4, 42, 42, 3)
    assert b["depth_primary"].shape == (2, 4, 42, 42)
    assert b["frame_mask"].all()  # no left padding
    assert set(np.unique(b["action"][..., 6])) <= {0.0, 1.0}
    assert np.all(np.abs(b["action"][..., :6]) <= 1.0)
    ev, einfo = make_eval_dataset(cfg, WordTokenizer(), statistics=info.statistics)
    assert einfo.report[0]["split"] == "val"  # environment D
    assert len(list(ev)) == (8 - 3) // 2


def test_calvin_missing_annotations_named(tmp_path):
    from falcon_jax.data.ingest import convert_calvin

    (tmp_path / "task" / "training").mkdir(parents=True)
    with pytest.raises(
        DataValidationError,
        match=r"dataset 'calvin' key 'lang_annotations/auto_lang_ann.npy': "
        r"missing file",
    ):
        convert_calvin(
            str(tmp_path / "task"), str(tmp_path / "out"), splits=["train"], progress=False
        )
    with pytest.raises(DataValidationError, match=r"split 'val': directory .* does not exist"):
        convert_calvin(
            str(tmp_path / "task"), str(tmp_path / "out"), splits=["val"], progress=False
        )
