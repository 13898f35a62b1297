"""RLDS → store conversion on TFDS datasets in real OXE schemas (bridge, fractal, taco_play) and
the project's simulated schema, checked against values computed here from the raw arrays."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from test_data_helpers import WordTokenizer, build_tfds, make_raw_episode

from falcon_jax.data import DataConfig, falcon_prompt, make_dataset
from falcon_jax.data.store import EpisodeStore, decode_field

INSTR = {
    "bridge_dataset": ["put the carrot on the plate", "open the drawer", "wipe table"],
    "fractal20220817_data": ["pick coke can", "move near the apple"],
    "taco_play": ["turn on the blue light", "open drawer"],
}
FRACTAL_GRIPPER = np.array([0, 0, 1, 0, 0, -1, 0, 0], np.float32)  # relative ±1 commands


@pytest.fixture(scope="module")
def oxe(tmp_path_factory):
    """TFDS datasets → converted store (one conversion through the CLI)."""
    from falcon_jax.data import ingest

    root = tmp_path_factory.mktemp("oxe")
    rng = np.random.default_rng(0)
    raws = {}
    for kind, n in (("bridge_dataset", 6), ("fractal20220817_data", 8), ("taco_play", 5)):
        eps, raw = [], []
        for j, text in enumerate(INSTR[kind]):
            over = {}
            if kind == "bridge_dataset" and j == 0:
                over["gripper"] = np.array([0.0, 1.0, 0.5, 0.5, 0.0, 1.0])
            if kind == "fractal20220817_data" and j == 0:
                over["gripper"] = FRACTAL_GRIPPER
            e, r = make_raw_episode(kind, rng, n + j, text, **over)
            eps.append(e)
            raw.append(r)
        build_tfds(root / "tfds", kind, eps)
        raws[kind] = raw
    store = root / "store"
    ingest.convert_rlds(str(root / "tfds"), "bridge_dataset", str(store), progress=False)
    ingest.convert_rlds(str(root / "tfds"), "fractal20220817_data", str(store), progress=False)
    rc = ingest.main(
        ["rlds", "--data_dir", str(root / "tfds"), "--name", "taco_play", "--out", str(store)]
    )
    assert rc == 0
    return root, raws


def _by_language(store: EpisodeStore):
    return {t: i for i, t in enumerate(store.language)}


def _episode_actions(store: EpisodeStore, e: int) -> np.ndarray:
    s, n = store.episodes[e]
    return np.asarray(store.actions[s : s + n])


def _binarize_reference(g):
    out, carry = [], g[-1]
    for v in g[::-1]:
        carry = 1.0 if v > 0.95 else 0.0 if v < 0.05 else carry
        out.append(carry)
    return np.array(out[::-1], np.float32)


def test_bridge_standardisation(oxe):
    root, raws = oxe
    store = EpisodeStore(root / "store" / "bridge_dataset" / "train")
    assert store.meta["views"] == ["primary", "secondary"]
    rows = _by_language(store)
    for text, raw in zip(INSTR["bridge_dataset"], raws["bridge_dataset"]):
        a, s = raw["action"], raw["state"]
        n = len(a)
        # drop the all-zero first step, binarise the gripper, relabel the arm from state deltas
        arm = s[2:, :6] - s[1:-1, :6]
        grip = _binarize_reference(a[1:, 6])[:-1]
        want = np.concatenate([arm, grip[:, None]], 1)
        got = _episode_actions(store, rows[text])
        assert got.shape == (n - 2, 7)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
        prop = np.asarray(store.proprio[store.episodes[rows[text], 0] :][: n - 2])
        np.testing.assert_array_equal(prop[:, :6], s[1:-1, :6])
        np.testing.assert_array_equal(prop[:, 6], 0.0)
        np.testing.assert_array_equal(prop[:, 7], s[1:-1, 6])
    # in-between values take the next settled state: [1, .5, .5, 0, 1] → [1, 0, 0, 0, 1]
    got = _episode_actions(store, rows[INSTR["bridge_dataset"][0]])[:, 6]
    np.testing.assert_array_equal(got, [1.0, 0.0, 0.0, 0.0])


def test_bridge_images_keep_source_jpeg(oxe):
    root, _ = oxe
    store = EpisodeStore(root / "store" / "bridge_dataset" / "train")
    assert store.meta["image_formats"] == {"primary": "jpeg", "secondary": "jpeg"}
    assert store.meta["image_shapes"]["primary"] == [256, 256, 3]
    rec = store.read_frames([0])[0]
    fmt, payload, shape = rec["image/primary"]
    assert fmt == "jpeg" and bytes(payload[:3]) == b"\xff\xd8\xff"  # bytes copied, not re-encoded
    img = decode_field(fmt, payload, shape)
    ref = np.asarray(Image.open(io.BytesIO(bytes(payload))).convert("RGB"))
    np.testing.assert_array_equal(img, ref)
    # the synthetic frame is a smooth gradient: red ramps along x, green along y
    assert abs(int(img[128, 255, 0]) - 255) <= 4 and abs(int(img[255, 128, 1]) - 255) <= 4


def test_fractal_standardisation(oxe):
    root, raws = oxe
    store = EpisodeStore(root / "store" / "fractal20220817_data" / "train")
    rows = _by_language(store)
    for text, raw in zip(INSTR["fractal20220817_data"], raws["fractal20220817_data"]):
        got = _episode_actions(store, rows[text])
        np.testing.assert_array_equal(got[:, :3], raw["world_vector"])
        np.testing.assert_array_equal(got[:, 3:6], raw["rotation_delta"])
        s = store.episodes[rows[text], 0]
        np.testing.assert_array_equal(
            store.proprio[s : s + len(got)], np.concatenate([raw["pose"], raw["closed"]], 1)
        )
    # relative close (+1) / open (−1) commands → absolute state, 1 = open, open before the close
    got = _episode_actions(store, rows[INSTR["fractal20220817_data"][0]])[:, 6]
    np.testing.assert_array_equal(got, [1, 1, 0, 0, 0, 1, 1, 1])


def test_taco_play_standardisation_and_depth(oxe):
    root, raws = oxe
    store = EpisodeStore(root / "store" / "taco_play" / "train")
    assert store.meta["views"] == ["primary", "wrist"]
    assert store.meta["depth_views"] == ["primary", "wrist"]
    assert store.meta["image_shapes"] == {"primary": [150, 200, 3], "wrist": [84, 84, 3]}
    rows = _by_language(store)
    for text, raw in zip(INSTR["taco_play"], raws["taco_play"]):
        e = rows[text]
        got = _episode_actions(store, e)
        np.testing.assert_array_equal(got[:, :6], raw["rel"][:, :6])
        np.testing.assert_array_equal(got[:, 6], np.clip(raw["rel"][:, 6], 0, 1))
        s = store.episodes[e, 0]
        prop = np.asarray(store.proprio[s : s + len(got)])
        np.testing.assert_array_equal(prop[:, :6], raw["robot_obs"][:, :6])
        np.testing.assert_array_equal(prop[:, 7], raw["robot_obs"][:, 6])
        depth = decode_field(*store.read_frames([s + 2])[0]["depth/primary"])
        np.testing.assert_array_equal(depth, raw["depth"][2])


def test_mixture_batches_from_three_schemas(oxe):
    root, raws = oxe
    cfg = DataConfig.tiny(
        data_dir=str(root / "store"),
        window=1,
        chunk=2,
        val_fraction=0.0,
        datasets=[("bridge_dataset", 1.0), ("fractal20220817_data", 1.0), ("taco_play", 1.0)],
        normalization="none",
        binarize_gripper=False,
        image_size=(56, 56),
    )
    it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    assert info.names == ["bridge_dataset", "fractal20220817_data", "taco_play"]
    seen = set()
    tok = WordTokenizer()
    for _ in range(6):
        b = next(it)
        assert (
            b["image_primary"].shape == (2, 1, 56, 56, 3) and b["image_primary"].dtype == np.uint8
        )
        for i in range(2):
            name = info.names[int(b["dataset_id"][i])]
            seen.add(name)
            # the tokens are those of one of the dataset's FALCON prompts
            cands = tok.batch([falcon_prompt(t) for t in INSTR[name]], 16)[0]
            assert any(np.array_equal(b["text_ids"][i], c) for c in cands)
    assert seen == set(info.names)
    for r in info.report:
        assert r["action_dim"] == 7


def test_training_path_never_imports_tensorflow(oxe):
    root, _ = oxe
    code = f"""
import sys
sys.path.insert(0, {str(root.parent)!r})
from test_data_helpers import WordTokenizer
from falcon_jax.data import DataConfig, make_dataset
cfg = DataConfig.tiny(data_dir={str(root / "store")!r}, datasets=['taco_play'], val_fraction=0.0)
it, info = make_dataset(cfg, WordTokenizer(), seed=0)
next(it)
assert 'tensorflow' not in sys.modules, 'tensorflow was imported'
print('ok')
"""
    import pathlib

    helpers = pathlib.Path(__file__).parent
    code = code.replace(repr(str(root.parent)), repr(str(helpers)))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from falcon_jax.data import ingest

    root = tmp_path_factory.mktemp("sim")
    rng = np.random.default_rng(1)
    eps, raws = [], []
    for j, text in enumerate(["pick up the red cube", "push the block left"]):
        e, r = make_raw_episode("falcon_sim", rng, 4 + j, text)
        eps.append(e)
        raws.append(r)
    build_tfds(root / "tfds", "falcon_sim", eps, name="falcon_tabletop_pick")
    ingest.convert_rlds(
        str(root / "tfds"),
        "falcon_tabletop_pick",
        str(root / "store"),
        spec="falcon_sim",
        progress=False,
    )
    return root, raws


def test_simulated_dataset_loads_with_depth_and_cameras(sim):
    root, raws = sim
    store = EpisodeStore(root / "store" / "falcon_tabletop_pick" / "train")
    rows = _by_language(store)
    raw = raws[0]
    got = _episode_actions(store, rows["pick up the red cube"])
    np.testing.assert_array_equal(got[:, :6], raw["action"][:, :6])
    np.testing.assert_array_equal(got[:, 6], (raw["action"][:, 6] + 1) / 2)
    cfg = DataConfig.tiny(
        data_dir=str(root / "store"),
        datasets=["falcon_tabletop_pick"],
        views=("primary", "wrist"),
        load_depth=True,
        load_camera=True,
        val_fraction=0.0,
        image_size=(28, 28),
    )
    it, info = make_dataset(cfg, WordTokenizer(), seed=0)
    b = next(it)
    for key, (shape, dtype) in info.element_spec.items():
        assert b[key].shape == shape and b[key].dtype == np.dtype(dtype), key
    assert set(b) == set(info.element_spec)
    np.testing.assert_allclose(b["depth_primary"], 1.5)
    assert b["depth_mask_primary"].all()
    k = b["intrinsics_primary"][0, 0]
    np.testing.assert_allclose(k[0, 0], 60.0 * 28 / 64, rtol=1e-6)
    np.testing.assert_allclose(k[1, 1], 60.0 * 28 / 48, rtol=1e-6)
    np.testing.assert_allclose(k[0, 2], (31.5 + 0.5) * 28 / 64 - 0.5, rtol=1e-6)
    np.testing.assert_allclose(k[1, 2], (23.5 + 0.5) * 28 / 48 - 0.5, rtol=1e-6)
    np.testing.assert_array_equal(b["extrinsics_primary"][0, 0], np.eye(3, 4))
    json.dumps(info.statistics)  # checkpointable


def test_custom_rlds_dataset_declared_in_a_config(tmp_path):
    """A user's own RLDS dataset: key mapping in config.data, converted by the CLI, no code."""
    from falcon_jax.data.ingest import main

    rng = np.random.default_rng(2)
    eps, raws = zip(*[make_raw_episode("taco_play", rng, 4, t) for t in ("stack cups", "wipe")])
    build_tfds(tmp_path / "raw", "taco_play", list(eps), name="my_franka")
    (tmp_path / "my_config.py").write_text(f"""
import ml_collections

def get_config():
    return ml_collections.ConfigDict({{"data": {{
        "data_dir": {str(tmp_path / "store")!r},
        "datasets": [{{"name": "my_franka", "weight": 1.0, "spec": {{
            "images": {{"primary": "rgb_gripper"}},
            "arm": ["action/rel_actions_world[:6]"],
            "gripper": "action/rel_actions_world[6]", "gripper_rule": "pm1_to_01",
            "proprio": ["observation/robot_obs[:7]"],
            "language": "observation/structured_language_instruction"}}}}],
        "window": 1, "chunk": 2, "batch_size": 2, "val_fraction": 0.0,
        "image_size": [28, 28], "verbose": False}}}})
""")
    rc = main(
        ["config", "--config", str(tmp_path / "my_config.py"), "--data_dir", str(tmp_path / "raw")]
        + ["--out", str(tmp_path / "store"), "--no_progress"]
    )
    assert rc == 0
    store = EpisodeStore(tmp_path / "store" / "my_franka" / "train")
    assert store.meta["views"] == ["primary"] and store.meta["proprio_dim"] == 7
    assert store.meta["image_shapes"]["primary"] == [84, 84, 3]
    rows = _by_language(store)
    for text, raw in zip(("stack cups", "wipe"), raws):
        got = _episode_actions(store, rows[text])
        np.testing.assert_array_equal(got[:, 6], (raw["rel"][:, 6] + 1) / 2)
    import importlib.util

    spec = importlib.util.spec_from_file_location("cfg", tmp_path / "my_config.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    it, info = make_dataset(mod.get_config(), WordTokenizer(), seed=0)
    assert next(it)["image_primary"].shape == (2, 1, 28, 28, 3)
