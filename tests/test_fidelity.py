"""Fidelity to the official training recipes: the CALVIN shift augmentation and the ESM
pad-to-square input in the data pipeline, ``DataConfig.esm_preprocess`` validation, and the
SimplerEnv post-training configs (configs/simpler.py:bridge / :fractal)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
from PIL import Image
from test_data_helpers import WordTokenizer, toy_episode

from falcon_jax.data import DataConfig, make_dataset, make_eval_dataset, resolve_mix
from falcon_jax.data import images as I
from falcon_jax.data.errors import DataValidationError
from falcon_jax.data.ingest import write_episodes
from falcon_jax.recipe.configs_lib import model_config_from

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load_config(path_and_arg: str):
    """A config file as train.py loads it (ml_collections config_flags, ``file.py:arg``)."""
    from absl import flags
    from ml_collections import config_flags

    values = flags.FlagValues()
    config_flags.DEFINE_config_file("config", None, flag_values=values)
    values(["test", f"--config={os.path.join(REPO, path_and_arg)}"])
    return values.config


# --------------------------------------------------------------------------- data pipeline
@pytest.fixture(scope="module")
def wide_store(tmp_path_factory):
    """One 4-step episode of 20×28 (H×W, non-square) frames, with depth and camera."""
    root = tmp_path_factory.mktemp("wide")
    ep = toy_episode(
        np.random.default_rng(3), 4, "push the block", hw=(20, 28), depth=True, camera=True
    )
    for split in ("train", "val"):
        write_episodes([ep], str(root), "wide", split)
    return root, ep


def _wide_config(root, **fields) -> DataConfig:
    """A tiny DataConfig over ``wide_store``: 28² frames, 1-step chunks, every episode in train."""
    return DataConfig.tiny(
        data_dir=str(root),
        datasets=["wide"],
        chunk=1,
        val_fraction=0.0,
        image_size=(28, 28),
        **fields,
    )


def test_pad_square_gives_the_esm_its_own_image(wide_store):
    root, ep = wide_store
    base = dict(window=2, batch_size=4)
    it, info = make_eval_dataset(
        _wide_config(root, **base, esm_preprocess="pad_square"), WordTokenizer()
    )
    assert info.element_spec["esm_image_primary"] == ((4, 2, 28, 28, 3), "uint8")
    batch = next(it)
    assert batch["esm_image_primary"].shape == (4, 2, 28, 28, 3)
    frames = ep.images["primary"]
    stretched = [I.resize_frame(Image.fromarray(f), (28, 28)) for f in frames]
    for i in range(4):
        for t in range(2):
            step = next(
                s for s in range(4) if np.array_equal(batch["image_primary"][i, t], stretched[s])
            )
            # the VLM keeps the stretched image; the ESM gets the frame at rows 4..23 of a
            # black 28×28 square (top = (28 − 20) // 2 = 4), no resize
            esm = batch["esm_image_primary"][i, t]
            np.testing.assert_array_equal(esm[4:24], frames[step])
            assert (esm[:4] == 0).all() and (esm[24:] == 0).all()
    # "stretch" (the default) yields no separate ESM image
    it, info = make_eval_dataset(_wide_config(root, **base), WordTokenizer())
    assert "esm_image_primary" not in next(it) and "esm_image_primary" not in info.element_spec


def test_esm_preprocess_validation():
    with pytest.raises(
        DataValidationError,
        match=r"config.data.esm_preprocess 'letterbox': expected one of \('stretch', 'pad_square'\)",
    ):
        DataConfig(esm_preprocess="letterbox")
    with pytest.raises(
        DataValidationError, match="needs the 'primary' view and a square image_size"
    ):
        DataConfig(esm_preprocess="pad_square", image_size=(224, 280))
    with pytest.raises(DataValidationError, match="does not support load_depth / load_camera"):
        DataConfig(esm_preprocess="pad_square", load_depth=True)
    cfg = DataConfig.full(esm_preprocess="pad_square")
    assert DataConfig.from_dict(cfg.to_dict()) == cfg


def test_calvin_shifts_per_frame_move_image_depth_and_principal_point(wide_store):
    root, ep = wide_store
    pad = 2
    aug = dataclasses.replace(I.AugmentConfig.calvin(), shift_pad=pad)  # 2 px for 28² frames
    cfg = _wide_config(
        root,
        window=3,
        batch_size=8,
        augment=aug,
        load_depth=True,
        load_camera=True,
        pad_history=False,
    )
    batch = next(make_dataset(cfg, WordTokenizer(), seed=0)[0])
    resized = [I.resize_frame(Image.fromarray(f), (28, 28)) for f in ep.images["primary"]]
    depth = [I.resize_depth(d, (28, 28)) for d in ep.depth["primary"]]
    offsets = []
    for i in range(8):
        for t in range(3):
            img = batch["image_primary"][i, t]
            step, dy, dx = next(
                (s, dy, dx)
                for s in range(4)
                for dy in range(2 * pad + 1)
                for dx in range(2 * pad + 1)
                if np.array_equal(img, I.shift_frames(resized[s], pad, (dy, dx)))
            )
            offsets.append((dy, dx))
            want = I.shift_frames(depth[step][..., None], pad, (dy, dx))[..., 0]
            np.testing.assert_array_equal(batch["depth_primary"][i, t], want)
            k = I.adjust_intrinsics(ep.intrinsics["primary"][step], (20, 28), (28, 28))
            got = batch["intrinsics_primary"][i, t]
            np.testing.assert_allclose(got[0, 2], k[0, 2] - (dx - pad), atol=1e-5)
            np.testing.assert_allclose(got[1, 2], k[1, 2] - (dy - pad), atol=1e-5)
    offsets = np.asarray(offsets).reshape(8, 3, 2)
    assert offsets.min() >= 1  # RoboVLMs forward_traj: randint(1, 2·pad + 1)
    assert (offsets != offsets[:, :1]).any()  # a fresh offset per frame, not one per sample


# --------------------------------------------------------------------------- configs
def test_calvin_config_uses_the_shift_recipe():
    from falcon_jax.recipe.stages import stage_data_config

    c = _load_config("configs/calvin.py")
    cfg = DataConfig.from_dict(stage_data_config(c, "stage2", model_config_from(c)))
    assert cfg.augment == I.AugmentConfig.calvin()
    assert (cfg.augment.pad_for("primary"), cfg.augment.pad_for("wrist")) == (10, 4)
    assert not cfg.augment.crop and not cfg.augment.jitter
    # the official CALVIN layout: both views, 16-frame window, 10-step chunks, from the model
    assert (cfg.views, cfg.window, cfg.chunk) == (("primary", "wrist"), 16, 10)
    # the OXE recipe stays on the OXE config
    assert (
        DataConfig.from_dict(_load_config("configs/oxe.py").data).augment == I.AugmentConfig.oxe()
    )


@pytest.mark.parametrize(
    "dataset,mix,members",
    [("bridge", "bridge", ["bridge_orig"]), ("fractal", "rt_1", ["fractal20220817_data"])],
)
def test_simpler_post_training_configs(dataset, mix, members):
    from falcon_jax.recipe.stages import _resolve_source, stage_data_config, trainer_config

    c = _load_config(f"configs/simpler.py:{dataset}")
    assert c.name == f"falcon_simpler_{dataset}"
    assert c.data.mix == mix
    assert [name for name, _ in resolve_mix(c.data.mix)] == members
    assert tuple(c.run_stages) == ("stage1", "stage2") and sorted(c.stages) == ["stage1", "stage2"]
    # paper App. B / Tab. 7 (SimplerEnv): stage 1 lr 1e-4, stage 2 lr 2e-5, batch 128, 150 k
    # iterations each, constant schedule, no warm-up
    declared = {"stage1": 1e-4, "stage2": 2e-5}
    for name, lr in declared.items():
        stage = c.stages[name]
        assert (stage.kind, stage.lr, stage.batch_size, stage.steps) == (name, lr, 128, 150_000)
        assert (stage.schedule, stage.warmup_steps) == ("constant", 0)
    model = model_config_from(c)
    assert (model.window, model.head.chunk, model.use_wrist) == (1, 5, False)
    for name in c.run_stages:
        tc = trainer_config(c, name, c.stages[name])
        assert {g["lr"] for g in tc["stage"]["groups"].values() if g} == {declared[name]}
        data = DataConfig.from_dict(stage_data_config(c, name, model))
        assert (data.mix, data.batch_size, data.window, data.chunk) == (mix, 128, 1, 5)
        assert data.augment == I.AugmentConfig.oxe()
    # stage 1 starts from the OXE-pretrained Kosmos-VLA-2D and the ESM; stage 2 from stage 1
    sources = [e["source"] for e in c.stages.stage1.init_from]
    assert sources == ["$vla_init", "$esm_checkpoint"]
    with pytest.raises(ValueError, match=r"set --config.vla_init"):
        _resolve_source(sources[0], c)
    c.vla_init = "/ckpt/falcon_oxe/vla_2d/checkpoints"
    assert _resolve_source(sources[0], c) == "/ckpt/falcon_oxe/vla_2d/checkpoints"
    assert [e["source"] for e in c.stages.stage2.init_from] == ["stage:stage1"]


def test_simpler_config_needs_a_dataset():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "simpler", os.path.join(REPO, "configs", "simpler.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with pytest.raises(ValueError, match=r"expected one of \['bridge', 'fractal'\].*got 'droid'"):
        module.get_config("droid")
