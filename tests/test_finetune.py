"""configs/finetune.py: the README's "Your own robot" commands at micro size.

A micro official-layout checkpoint (every key of the official VLA, random values) is converted with
``python -m falcon_jax.convert vla``; a LeRobot v2.1 dataset written with pyarrow + PyAV (the
writers of tests/test_data_lerobot.py: 3 episodes of known actions) is converted with
``convert lerobot``; ``train.py --config configs/finetune.py:<checkpoint>`` fine-tunes it, and
its held-out evaluation, its statistics and the served policy are checked against values
computed here from the written data.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax_env import xla_flags_with_devices
from model_helpers import micro_config, train_sentencepiece, write_official_checkpoint
from test_data_lerobot import LENGTHS, TASKS, episode_of, write_v21
from test_train_checkpoints import run_toy

from falcon_jax.policy.holdout import ARM_DIMS, GRIPPER, ErrorSums
from falcon_jax.recipe.configs_lib import (
    ConfigError,
    config_from_argv,
    model_config_from,
    to_jsonable,
)
from falcon_jax.recipe.stages import stage_data_config
from falcon_jax.train.checkpoints import checkpoint_assets

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATASET = "my_arm"
HELD_OUT = len(LENGTHS) - 1  # 3 episodes, val_fraction 0.1: the last one is held out
WORDS = "pick up the red block open drawer push blue cube an image of a robot".split()


@pytest.fixture(scope="module")
def official(fixtures_dir, tmp_path_factory):
    """The converted micro official checkpoint (statistics of another dataset, bridge_orig)."""
    from falcon_jax.convert.__main__ import main as convert_main

    root = tmp_path_factory.mktemp("official")
    args = write_official_checkpoint(root, fixtures_dir, train_sentencepiece(root, WORDS))
    stats = {"action": {"q01": [-0.1] * 6 + [0.0], "q99": [0.1] * 6 + [1.0]}}
    (root / "stats.json").write_text(json.dumps(stats))
    args += ["--statistics", str(root / "stats.json"), "--dataset", "bridge_orig"]
    assert convert_main([*args, "--out", str(root / "converted")]) == 0
    return root / "converted"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """README command 1: the LeRobot folder → the store (default mapping)."""
    from falcon_jax.data.ingest import main as data_convert

    root = tmp_path_factory.mktemp("lerobot")
    values = write_v21(root / "raw")
    rc = data_convert(
        ["lerobot", "--root", str(root / "raw"), "--name", DATASET, "--out", str(root / "store")]
        + ["--no_progress"]
    )
    assert rc == 0
    return root / "store", values


def _argv(checkpoint, store_dir, workdir, *extra):
    """README command 2 (``train.py`` arguments), then ``extra`` overrides."""
    return [
        "train.py",
        "--config",
        f"configs/finetune.py:{checkpoint}",
        "--workdir",
        str(workdir),
        f"--config.data.data_dir={store_dir}",
        f"--config.data.datasets={DATASET}",
        *extra,
    ]


# ----------------------------------------------------------------------------- the config


def test_config_is_the_checkpoints_model_with_the_papers_post_training_recipe(
    official, store, tmp_path, monkeypatch
):
    from falcon_jax.recipe.stages import _resolve_source

    monkeypatch.chdir(REPO)
    c, rest = config_from_argv(_argv(official, store[0], tmp_path), "configs/demo.py")
    assert rest == ["train.py", "--workdir", str(tmp_path)]
    _, assets = checkpoint_assets(str(official))
    # the model is the checkpoint's, but for the training precision and an RGB-only ESM
    model = to_jsonable(c.model)
    assert (model["vlm"]["dtype"], model["vlm"]["remat"], model["esm"]["dtype"]) == (
        "bfloat16",
        True,
        "bfloat16",
    )
    assert assets["model_config"]["esm_depth"] and not model["esm_depth"]
    for family, fields in {"vlm": ("dtype", "remat"), "esm": ("dtype", "head_dtype")}.items():
        for f in fields:
            model[family][f] = assets["model_config"][family][f]
    model["head"]["dtype"] = assets["model_config"]["head"]["dtype"]
    model["esm_depth"] = assets["model_config"]["esm_depth"]
    assert model == assets["model_config"]
    assert to_jsonable(c.tokenizer) == {"kind": "checkpoint", "path": str(official)}
    # the conventions it learnt with (the official ones of the converted checkpoint)
    inputs = assets["inputs"]
    assert (
        c.data.prompt_template
        == inputs["prompt_template"]
        == ("<grounding>An image of a robot {instruction}")
    )
    assert (c.data.text_length, c.data.pad_history) == (inputs["text_length"], False)
    assert c.data.esm_preprocess == inputs["esm_preprocess"]
    stage1 = stage_data_config(c, "stage1", model_config_from(c))
    assert stage1["views"] == list(inputs["views"]) == ["primary"]  # from the model (no wrist)
    assert c.data.datasets == (DATASET,) and c.data.mix == ""
    assert (c.data.normalization, c.data.val_fraction) == ("bounds_q99", 0.1)
    # paper App. B, Real-World Tasks / Tab. 7: lr 1e-4 then 2e-5, batch 512, constant, no warm-up
    for name, lr in (("stage1", 1e-4), ("stage2", 2e-5)):
        stage = c.stages[name]
        assert (stage.kind, stage.lr, stage.batch_size) == (name, lr, 512)
        assert (stage.schedule, stage.warmup_steps) == ("constant", 0)
    assert c.stages.stage1.steps == c.stages.stage2.steps
    assert sorted(c.stages) == ["stage1", "stage2"] and tuple(c.run_stages) == ("stage1", "stage2")
    assert "vla_init" not in c and "esm_checkpoint" not in c
    # stage 1 and stage 2 from the whole checkpoint; stage 2 from stage 1 when the run has one
    assert [dict(e) for e in c.stages.stage1.init_from] == [
        {"source": str(official), "paths": [""]}
    ]
    stage2_source = c.stages.stage2.init_from[0]["source"]
    assert _resolve_source(stage2_source, c) == "stage:stage1"
    alone, _ = config_from_argv(
        _argv(official, store[0], tmp_path, "--config.run_stages=stage2"), "configs/demo.py"
    )
    assert _resolve_source(stage2_source, alone) == str(official)


def test_config_errors_name_the_checkpoint_and_what_it_lacks(official, tmp_path, monkeypatch):
    from falcon_jax.convert.__main__ import write_checkpoint

    monkeypatch.chdir(REPO)
    with pytest.raises(ConfigError, match=r"needs the checkpoint to start from: --config confi"):
        config_from_argv(["train.py", "--config", "configs/finetune.py"], "configs/demo.py")
    with pytest.raises(ConfigError, match=r"checkpoint directory '/nope' does not exist"):
        config_from_argv(["train.py", "--config=configs/finetune.py:/nope"], "configs/demo.py")
    mc = to_jsonable(micro_config(esm=False))
    partial = write_checkpoint(str(tmp_path / "p"), {"x": np.zeros(2)}, {"model_config": mc})
    with pytest.raises(ConfigError, match=r"step 0 has no \['tokenizer', 'inputs'\] asset"):
        config_from_argv(["train.py", f"--config=configs/finetune.py:{partial}"], "x.py")
    _, assets = checkpoint_assets(str(official))
    two_d = write_checkpoint(
        str(tmp_path / "2d"), {"x": np.zeros(2)}, dict(assets, model_config=mc)
    )
    with pytest.raises(ConfigError, match=r"a Kosmos-VLA-2D checkpoint \(no ESM\)"):
        config_from_argv(["train.py", f"--config=configs/finetune.py:{two_d}"], "x.py")


def test_a_config_argument_after_the_file_name_reaches_get_config(monkeypatch):
    monkeypatch.chdir(REPO)
    c, _ = config_from_argv(["train.py", "--config", "configs/simpler.py:bridge"], "x.py")
    assert c.name == "falcon_simpler_bridge" and c.data.mix == "bridge"
    with pytest.raises(ConfigError, match=r"^config file not found: configs/nope\.py "):
        config_from_argv(["train.py", "--config=configs/nope.py:bridge"], "x.py")


def test_init_from_alternatives():
    from ml_collections import ConfigDict

    from falcon_jax.recipe.stages import _resolve_source

    c = ConfigDict({"run_stages": ("stage1", "stage2"), "ckpt": "", "other": "/o"})
    assert _resolve_source("stage:stage1|/ckpt", c) == "stage:stage1"
    c.run_stages = ("stage2",)
    assert _resolve_source("stage:stage1|/ckpt", c) == "/ckpt"  # not a stage of this run
    assert _resolve_source("stage:stage1", c) == "stage:stage1"  # the last one is required
    assert _resolve_source("$ckpt|$other", c) == "/o"
    with pytest.raises(ValueError, match=r"set --config\.ckpt \("):
        _resolve_source("stage:stage1|$ckpt", c)


# ----------------------------------------------------------------------------- the metrics


def test_error_sums_per_dimension_by_hand():
    # bounds [lo, hi] = [0, 2] on every arm dim: dataset units = (normalised + 1)
    stats = {"action": {"normalization": "bounds", "min": [0.0] * 7, "max": [2.0] * 7}}
    stats["action"]["mask"] = [True] * 6 + [False]
    arm = np.zeros((2, 2, 6))
    arm[0, 0, 0], arm[1, 0, 5] = 0.5, -1.0
    target = np.zeros((2, 2, 7))
    target[:, :, 6] = [[1, 0], [1, 1]]
    logits = np.array([[2.0, 3.0], [-1.0, 9.0]])  # votes: open, open | closed, open
    mask = np.array([[True, True], [True, False]])
    sums = ErrorSums()
    sums.add(arm, logits, target, mask, stats)
    m = sums.metrics()
    assert list(m) == [*ARM_DIMS, GRIPPER] and (sums.steps, sums.samples) == (3, 2)
    # x: (0.5 − 0)² over the 3 masked steps, normalised; in units (1.5 − 1)²
    assert m["x"]["mse_normalized"] == pytest.approx(0.25 / 3)
    assert m["x"]["mse"] == pytest.approx(0.25 / 3)
    assert m["yaw"]["mse"] == pytest.approx(1 / 3) and m["y"]["mse"] == 0.0
    assert m[GRIPPER]["accuracy"] == pytest.approx(1 / 3)  # only step (0, 0) agrees
    with pytest.raises(ValueError, match=r"expected arm \(N, C, 6\)"):
        sums.add(arm[..., :5], logits, target, mask, stats)
    with pytest.raises(ValueError, match="no action step was compared"):
        ErrorSums().metrics()


# ----------------------------------------------------------------------------- the run


def _policy_reference(policy, store_dir, stats, chunk):
    """Per-dimension MSE (dataset units) and gripper accuracy of the served policy on the
    held-out episode, each step's chunk against the demonstrated actions clipped to the
    statistics' q01 / q99 bounds (the bounds_q99 normalisation training applied)."""
    from falcon_jax.data.store import EpisodeStore

    actions, _, views = episode_of(EpisodeStore(store_dir / DATASET / "train"), HELD_OUT)
    lo, hi = np.asarray(stats["q01"]), np.asarray(stats["q99"])
    squared, hits, steps = np.zeros(6), 0, 0
    for t in range(len(actions)):
        policy.reset_all()
        chunk_out = policy({"image": views["primary"][t][None]}, [TASKS[HELD_OUT % 2]])[0]
        for c in range(min(chunk, len(actions) - t)):
            want = actions[t + c]
            squared += (chunk_out[c, :6] - np.clip(want[:6], lo[:6], hi[:6])) ** 2
            hits += int((chunk_out[c, 6] > 0) == (want[6] > 0.5))
            steps += 1
    return squared / steps, hits / steps, steps


@pytest.mark.slow
def test_finetune_statistics_held_out_evaluation_and_serving(
    official, store, tmp_path, monkeypatch
):
    from falcon_jax.policy import ExecutionConfig, FalconPolicy

    monkeypatch.chdir(REPO)

    store_dir, values = store
    workdir = tmp_path / "run"
    tiny = [  # the README command at micro size: stage 2 alone, a few steps, no worker processes
        "--config.run_stages=stage2",
        "--config.stages.stage2.steps=2",
        "--config.stages.stage2.batch_size=4",
        "--config.data.num_workers=0",
        "--config.progress_bar=false",
    ]
    env = dict(os.environ, XLA_FLAGS=xla_flags_with_devices(1))
    proc = subprocess.run(
        [sys.executable, *_argv(official, store_dir, workdir, *tiny)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    checkpoint = workdir / "stage2" / "checkpoints"
    # the end of the run: the command that serves the fine-tuned policy (README command 3)
    assert (
        f"serve the policy: python -m falcon_jax.serve --checkpoint {checkpoint}\n" in proc.stdout
    )

    # new statistics: the user's training episodes only (the held-out one excluded)
    step, assets = checkpoint_assets(str(checkpoint))
    assert step == 2 and sorted(assets["statistics"]) == [DATASET]
    stats = assets["statistics"][DATASET]["action"]
    train = np.concatenate([values[e]["action"] for e in range(HELD_OUT)]).astype(np.float64)
    assert stats["normalization"] == "bounds_q99"
    for key, want in (
        ("mean", train.mean(0)),
        ("min", train.min(0)),
        ("max", train.max(0)),
        ("q01", np.quantile(train, 0.01, axis=0)),
        ("q99", np.quantile(train, 0.99, axis=0)),
    ):
        np.testing.assert_allclose(stats[key], want, rtol=1e-6, atol=1e-7, err_msg=key)
    assert assets["inputs"]["statistics"] == assets["statistics"]

    # the held-out evaluation: its table (JSON + Markdown) and plot, one entry per dimension
    out = workdir / "holdout"
    result = json.loads((out / "holdout.json").read_text())
    r = result["datasets"][DATASET]
    n = LENGTHS[HELD_OUT]  # window 1 without history padding: every step is a sample
    chunk = assets["inputs"]["chunk"]
    assert (r["episodes"], r["samples"], r["chunk"]) == (1, n, chunk)
    assert r["action_steps"] == sum(min(chunk, n - t) for t in range(n))
    assert r["held_out"] == "the last 10 % of split 'train'" and result["step"] == 2
    assert list(r["dimensions"]) == [*ARM_DIMS, GRIPPER]
    assert all(set(r["dimensions"][d]) == {"mse", "mse_normalized"} for d in ARM_DIMS)
    assert set(r["dimensions"][GRIPPER]) == {"accuracy"}
    table = (out / "holdout.md").read_text()
    for d in (*ARM_DIMS, GRIPPER):
        assert f"\n| {d} | " in table
    assert table in proc.stdout
    png = (out / "holdout.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000

    # the checkpoint serves; its chunks on the held-out frames give the evaluation's numbers
    policy = FalconPolicy.from_checkpoint(str(checkpoint), execution=ExecutionConfig(mode="chunk"))
    assert policy.inputs.statistics == assets["statistics"]
    mse, accuracy, steps = _policy_reference(policy, store_dir, stats, chunk)
    assert steps == r["action_steps"]
    got = np.array([r["dimensions"][d]["mse"] for d in ARM_DIMS])
    # the policy runs the same forward one sample at a time (bfloat16 compute)
    np.testing.assert_allclose(got, mse, rtol=2e-2, atol=1e-6)
    assert r["dimensions"][GRIPPER]["accuracy"] == pytest.approx(accuracy)

    # a falcon_jax stage checkpoint is a starting point too: its model, tokenizer and conventions
    again, _ = config_from_argv(_argv(checkpoint, store_dir, tmp_path / "again"), "x.py")
    assert to_jsonable(again.model) == assets["model_config"]
    assert again.data.prompt_template == assets["inputs"]["prompt_template"]
    assert again.stages.stage1.init_from[0]["source"] == str(checkpoint)


# ----------------------------------------------------------------------------- the trainer


def test_init_from_sources_covering_every_parameter_skips_the_random_init(tmp_path, monkeypatch):
    from falcon_jax.train import run as run_lib
    from falcon_jax.train import testing as toy
    from falcon_jax.train.checkpoints import ParamSource

    inits = []
    build = run_lib.build_program

    def counting_build(*args, **kwargs):
        program = build(*args, **kwargs)

        def init(rng):
            inits.append(1)
            return program.init(rng)

        return dataclasses.replace(program, init=init)

    monkeypatch.setattr(run_lib, "build_program", counting_build)
    config = {
        "seed": 0,
        "mesh": {"fsdp": 1},
        "stage": toy.toy_stage_all().to_dict(),
        "train": {"num_steps": 0, "log_every": 1, "progress_bar": False},
        "checkpoint": {"save_every": 1, "max_to_keep": 1, "async_save": False},
    }

    def run(workdir, sources=None):
        return run_toy(config, workdir, batch_size=4, param_sources=sources)

    fresh = run(tmp_path / "fresh").state.params  # no sources: the random init
    assert len(inits) == 1
    source = jax.tree.map(lambda x: np.asarray(x) + 1.0, jax.device_get(fresh))
    whole = run(tmp_path / "whole", [ParamSource({"": ""}, params=source)])
    assert len(inits) == 1 and whole.load_report.fresh == []
    toy.assert_trees_bitwise_equal(jax.device_get(whole.state.params), source)
    part = run(tmp_path / "part", [ParamSource({"head": "head"}, params=source)])
    # a partial source: the missing leaves get init(rng)'s values, drawn by init_from_params
    # without the whole init program
    assert len(inits) == 1 and part.load_report.fresh[0].startswith("blocks/")
    got = jax.device_get(part.state.params)
    toy.assert_trees_bitwise_equal(got["head"], source["head"])
    toy.assert_trees_bitwise_equal(got["encoder"], jax.device_get(fresh["encoder"]))
