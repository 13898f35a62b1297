"""Checkpoints: kill + resume bit for bit, interrupted saves, keep-last-k, config checks,
params-only loading, restoring onto another mesh."""

import glob
import json
import logging
import os
import pathlib
import signal
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from falcon_jax import train as T
from falcon_jax.train import testing as toy

REPO = pathlib.Path(__file__).resolve().parents[1]
N = 3  # steps before the kill


def _config(num_steps, *, lr=1e-2, save_every=N):
    return {
        "seed": 0,
        "mesh": {"data": 2, "fsdp": 2},
        "sharding": {"rules": [[r"blocks/.*", ["layers", "..."]]], "fsdp_min_bytes": 0},
        "stage": toy.toy_stage_all(lr=lr, weight_decay=0.01).to_dict(),
        "train": {"num_steps": num_steps, "log_every": 1, "progress_bar": False},
        "checkpoint": {"save_every": save_every, "max_to_keep": 2},
        "resume_ignore": ["train/num_steps"],
        "model": {"width": toy.WIDTH},  # a caller's section, stored and compared like the rest
    }


def run_toy(config, workdir, *, batch_size: int = 8, **kw):
    """``run_training`` of the toy model (``falcon_jax.train.testing``) on ``ToyIterator`` batches
    of ``batch_size`` rows; ``kw``: run_training's options (param_sources, ...)."""
    return T.run_training(
        config,
        init_params=toy.toy_init_params,
        loss_fn=toy.toy_loss_fn,
        make_train_iterator=lambda **it: toy.ToyIterator(batch_size, **it),
        workdir=str(workdir),
        **kw,
    )


def _subprocess(code, *args, timeout=240):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=str(REPO),
    )


KILLED_RUN = """
    import json, sys
    from falcon_jax import train as T
    from falcon_jax.train import testing as toy
    config, workdir = json.loads(sys.argv[1]), sys.argv[2]
    result = T.run_training(config, init_params=toy.toy_init_params, loss_fn=toy.toy_loss_fn,
                            make_train_iterator=lambda **it: toy.ToyIterator(8, **it), workdir=workdir)
    print("SAVED", int(result.state.step), flush=True)
    # Unsaved work in progress when the process is killed.
    T.train_loop(result.program, result.state, toy.ToyIterator(8, seed=0),
                 T.LoopConfig(num_steps=10**9, log_every=10**9, progress_bar=False))
"""


@pytest.mark.slow
def test_kill_and_resume_equals_an_uninterrupted_run_bit_for_bit(tmp_path):
    proc = _subprocess(KILLED_RUN, json.dumps(_config(N)), tmp_path / "killed")
    line = proc.stdout.readline()
    while line and not line.startswith("SAVED"):
        line = proc.stdout.readline()
    assert line.strip() == f"SAVED {N}", proc.stdout.read()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL

    resumed = run_toy(_config(2 * N), tmp_path / "killed")
    assert resumed.resumed_from == N
    reference = run_toy(_config(2 * N), tmp_path / "reference")
    assert reference.resumed_from is None
    assert int(resumed.state.step) == int(reference.state.step) == 2 * N
    toy.assert_trees_bitwise_equal(resumed.state.params, reference.state.params, "params")
    toy.assert_trees_bitwise_equal(resumed.state.opt_state, reference.state.opt_state, "opt_state")
    toy.assert_trees_bitwise_equal(resumed.state.rng, reference.state.rng, "rng")
    # The data stream continued where the checkpoint left it: both runs end at the same position.
    for workdir in ("killed", "reference"):
        ckpt = T.Checkpointer(tmp_path / workdir / "checkpoints", read_only=True)
        assert ckpt.all_steps() == [N, 2 * N]
        restored = ckpt.restore(resumed.program.abstract_state)
        assert restored.data_state == {"index": 2 * N, "seed": 0}
        assert restored.assets["config"]["train"]["num_steps"] == 2 * N
        toy.assert_trees_bitwise_equal(
            restored.state.params, reference.state.params, f"{workdir} checkpoint"
        )


INTERRUPTED_SAVE = """
    import os, signal, sys
    import jax
    from orbax.checkpoint.path import atomicity  # public re-export of the commit classes
    from falcon_jax import train as T
    from falcon_jax.train import testing as toy
    prog = T.build_program(toy.toy_init_params, toy.toy_loss_fn, toy.toy_stage_all(),
                           T.make_mesh({"fsdp": 4}), toy.toy_sharding())
    state = prog.init(jax.random.PRNGKey(0))
    ckpt = T.Checkpointer(sys.argv[1], T.CheckpointConfig(save_every=1))
    ckpt.save(1, state, data_state={"index": 1}, assets={"config": {"step": 1}})
    ckpt.wait_until_finished()
    print("GOOD SAVE DONE", flush=True)
    state, _ = prog.step(state, prog.global_batch(next(toy.ToyIterator(8))))
    # Crash at the worst moment: every file of step 2 written, the atomic commit not yet done.
    async def crash(self):
        os.kill(os.getpid(), signal.SIGKILL)
    atomicity.AtomicRenameTemporaryPath.finalize = crash
    atomicity.CommitFileTemporaryPath.finalize = crash
    ckpt.save(2, state, data_state={"index": 2}, assets={"config": {"step": 2}})
    ckpt.wait_until_finished()
    print("NOT REACHED", flush=True)
"""


@pytest.mark.slow
def test_a_save_interrupted_by_a_crash_leaves_the_last_good_checkpoint(tmp_path):
    directory = tmp_path / "ckpt"
    proc = _subprocess(INTERRUPTED_SAVE, directory)
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == -signal.SIGKILL, out
    assert "GOOD SAVE DONE" in out and "NOT REACHED" not in out
    leftovers = glob.glob(str(directory / "2.orbax-checkpoint-tmp*"))
    assert len(leftovers) == 1 and any(pathlib.Path(leftovers[0]).rglob("*")), os.listdir(directory)
    assert not (directory / "2").exists()

    prog = T.build_program(
        toy.toy_init_params,
        toy.toy_loss_fn,
        toy.toy_stage_all(),
        T.make_mesh({"fsdp": 4}),
        toy.toy_sharding(),
    )
    expected = prog.init(jax.random.PRNGKey(0))
    ckpt = T.Checkpointer(directory, T.CheckpointConfig(save_every=1))
    assert ckpt.latest_step() == 1 and ckpt.all_steps() == [1]
    restored = ckpt.restore(prog.abstract_state)
    toy.assert_trees_bitwise_equal(restored.state.params, expected.params)
    toy.assert_trees_bitwise_equal(restored.state.opt_state, expected.opt_state)
    assert restored.data_state == {"index": 1} and restored.assets == {"config": {"step": 1}}
    # The next save still works (the crashed attempt's temporary directory is cleaned away).
    state, _ = prog.step(restored.state, prog.global_batch(next(toy.ToyIterator(8))))
    ckpt.save(2, state, data_state={"index": 2})
    ckpt.wait_until_finished()
    assert ckpt.all_steps() == [1, 2] and not glob.glob(str(directory / "2.orbax-checkpoint-tmp*"))
    again = T.Checkpointer(directory, read_only=True).restore(prog.abstract_state)
    assert again.step == 2 and int(again.state.step) == 1 and again.data_state == {"index": 2}
    toy.assert_trees_bitwise_equal(again.state.params, state.params)


def test_keep_last_k_and_keep_period(tmp_path):
    prog = T.build_program(
        toy.toy_init_params,
        toy.toy_loss_fn,
        toy.toy_stage_all(),
        T.make_mesh({}, jax.devices()[:1]),
    )
    state = prog.init(jax.random.PRNGKey(0))
    with T.Checkpointer(tmp_path / "a", T.CheckpointConfig(max_to_keep=2)) as ckpt:
        for step in range(1, 6):
            ckpt.save(step, state)
        ckpt.wait_until_finished()
        assert ckpt.all_steps() == [4, 5]
    with T.Checkpointer(tmp_path / "b", T.CheckpointConfig(max_to_keep=2, keep_period=2)) as ckpt:
        for step in range(1, 6):
            ckpt.save(step, state)
        ckpt.wait_until_finished()
        assert ckpt.all_steps() == [2, 4, 5]
    assert {"params", "train_state"} <= set(os.listdir(tmp_path / "a" / "5"))
    assert T.Checkpointer(tmp_path / "a", T.CheckpointConfig(save_every=10)).should_save(20)


def test_config_mismatch_is_reported_as_a_readable_diff():
    stored = {
        "stage": {"groups": {"all": {"lr": 0.01}}},
        "train": {"num_steps": 3},
        "seed": 0,
        "old": 1,
    }
    current = {
        "stage": {"groups": {"all": {"lr": 0.02}}},
        "train": {"num_steps": 6},
        "seed": 0,
        "new": [1, 2],
    }
    with pytest.raises(T.ConfigMismatchError) as err:
        T.check_resume_config(stored, current, ignore=[r"train/num_steps"], where="ckpt/3")
    assert str(err.value).splitlines()[:4] == [
        "--config differs from the config stored in ckpt/3:",
        "  new: absent from checkpoint, --config [1, 2]",
        "  old: checkpoint 1, absent from --config",
        "  stage/groups/all/lr: checkpoint 0.01 != --config 0.02",
    ]
    assert "allow_config_mismatch=True" in str(err.value)
    assert len(T.check_resume_config(stored, current, allow_mismatch=True)) == 4
    assert T.check_resume_config(stored, dict(stored)) == []
    assert T.check_resume_config(None, current) == []


def test_run_training_resume_checks_the_stored_config(tmp_path):
    first = run_toy(_config(2, save_every=1), tmp_path)
    assert int(first.state.step) == 2
    with pytest.raises(
        T.ConfigMismatchError, match="stage/groups/all/lr: checkpoint 0.01 != --config 0.02"
    ):
        run_toy(_config(3, lr=2e-2, save_every=1), tmp_path)
    # A longer run is allowed by the config's resume_ignore; a changed lr only when forced.
    forced = run_toy(_config(3, lr=2e-2, save_every=1), tmp_path, allow_config_mismatch=True)
    assert forced.resumed_from == 2 and int(forced.state.step) == 3
    # Restoring into another stage's state is refused with the differing trees listed.
    other = T.build_program(
        toy.toy_init_params,
        toy.toy_loss_fn,
        toy.toy_stage_head_only(),
        forced.program.mesh,
        toy.toy_sharding(),
    )
    with pytest.raises(T.CheckpointMismatchError) as err:
        T.Checkpointer(tmp_path / "checkpoints", read_only=True).restore(other.abstract_state)
    msg = str(err.value)
    assert "train_state does not match" in msg and "load_params" in msg
    assert "opt_state/0/inner_states/head/inner_state/0/mu/head/kernel (16, 4)" in msg


def test_params_only_loading_from_another_stage_and_from_memory(tmp_path, caplog):
    source_run = run_toy(_config(2, save_every=2), tmp_path / "stage1")
    source = jax.device_get(source_run.state.params)
    mesh = T.make_mesh({"fsdp": 4})
    prog = T.build_program(
        toy.toy_init_params, toy.toy_loss_fn, toy.toy_stage_head_only(), mesh, toy.toy_sharding()
    )
    fresh = prog.init(jax.random.PRNGKey(7))
    fresh_head = jax.device_get(fresh.params["head"])
    ckpt_dir = str(tmp_path / "stage1" / "checkpoints")
    stage1_source = T.ParamSource(
        checkpoint=ckpt_dir, subtrees={"encoder": "encoder", "blocks": "blocks"}, name="stage1"
    )
    with caplog.at_level(logging.WARNING):
        params, report = T.load_params(fresh.params, [stage1_source])
    # a clean read warns about nothing (orbax by default warns on a read-only manager and on an
    # item directory read without its step's metadata file)
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    toy.assert_trees_bitwise_equal(params["encoder"], source["encoder"])
    toy.assert_trees_bitwise_equal(params["blocks"], source["blocks"])
    toy.assert_trees_bitwise_equal(params["head"], fresh_head)
    assert report.fresh == ["head/bias", "head/kernel"]
    assert report.loaded["blocks/dense/kernel"] == "stage1:blocks/dense/kernel"
    assert report.summary() == "params: 4 from stage1; 2 freshly initialised"
    assert (
        params["blocks"]["dense"]["kernel"].sharding
        == fresh.params["blocks"]["dense"]["kernel"].sharding
    )
    assert params["blocks"]["dense"]["kernel"].sharding.spec == P(None, "fsdp", None)
    state = prog.init_from_params(params, jax.random.PRNGKey(7))
    assert int(state.step) == 0
    toy.assert_trees_bitwise_equal(state.params["encoder"], source["encoder"])

    # Into the abstract tree (what train.py does): the head no source holds gets the values
    # init(rng) draws for it, the loaded leaves are kept, the optimizer state is the same.
    holes, _ = T.load_params(prog.abstract_state.params, [stage1_source])
    assert isinstance(holes["head"]["kernel"], jax.ShapeDtypeStruct)
    completed = prog.init_from_params(holes, jax.random.PRNGKey(7))
    toy.assert_trees_bitwise_equal(completed.params["head"], fresh_head)
    toy.assert_trees_bitwise_equal(completed.params["blocks"], source["blocks"])
    toy.assert_trees_bitwise_equal(completed.opt_state, state.opt_state)
    assert completed.params["head"]["kernel"].sharding == fresh.params["head"]["kernel"].sharding
    with pytest.raises(ValueError, match="the stage's parameter tree"):
        prog.init_from_params({"head": completed.params["head"]}, jax.random.PRNGKey(7))

    # The same through a config: stage 2 starts from stage 1, trains its head, keeps the rest.
    config = _config(2, save_every=2)
    config["stage"] = toy.toy_stage_head_only().to_dict()
    config["init"] = [
        {
            "checkpoint": ckpt_dir,
            "subtrees": {"encoder": "encoder", "blocks": "blocks"},
            "name": "stage1",
        }
    ]
    stage2 = run_toy(config, tmp_path / "stage2")
    assert stage2.resumed_from is None and stage2.load_report.summary() == report.summary()
    toy.assert_trees_bitwise_equal(stage2.state.params["encoder"], source["encoder"])
    toy.assert_trees_bitwise_equal(stage2.state.params["blocks"], source["blocks"])
    assert int(stage2.state.step) == 2

    # An in-memory tree (e.g. converted official weights) under other names, plus a step directory.
    converted = {"backbone": {"enc": source["encoder"]}}
    params, report = T.load_params(
        prog.init(jax.random.PRNGKey(8)).params,
        [
            T.ParamSource(params=converted, subtrees={"encoder": "backbone/enc"}, name="official"),
            T.ParamSource(
                checkpoint=ckpt_dir + "/2", subtrees={"head": "head", "blocks": "blocks"}, name="s1"
            ),
        ],
    )
    toy.assert_trees_bitwise_equal(params["encoder"], source["encoder"])
    toy.assert_trees_bitwise_equal(params["head"], source["head"])
    assert report.fresh == [] and report.loaded["encoder/kernel"] == "official:backbone/enc/kernel"


def test_params_only_loading_is_strict(tmp_path):
    run_toy(_config(1, save_every=1), tmp_path / "s1")
    ckpt_dir = str(tmp_path / "s1" / "checkpoints")
    wide = jax.eval_shape(lambda k: toy.toy_init_params(k, width=32), jax.random.PRNGKey(0))
    mesh = T.make_mesh({}, jax.devices()[:1])
    target = jax.tree.map(
        lambda a: jax.numpy.zeros(
            a.shape, a.dtype, device=jax.sharding.SingleDeviceSharding(mesh.devices.flat[0])
        ),
        wide,
    )
    with pytest.raises(T.ParamLoadError) as err:
        T.load_params(
            target,
            [
                T.ParamSource(
                    checkpoint=ckpt_dir,
                    subtrees={"encoder": "encoder", "vlm": "vlm", "head": "blocks"},
                    name="s1",
                ),
                T.ParamSource(
                    params={"e": {"kernel": np.zeros((6, 32)), "bias": np.zeros((32,))}},
                    subtrees={"encoder": "e"},
                    name="mem",
                ),
            ],
        )
    lines = str(err.value).splitlines()
    assert lines[0] == "params-only load failed:"
    assert (
        "  s1: 'encoder' -> target 'encoder': shape of encoder/kernel (6, 16) != target encoder/kernel (6, 32)"
        in lines
    )
    assert "  s1: 'vlm' -> target 'vlm': target prefix matches no parameter" in lines
    assert (
        "  s1: 'blocks' -> target 'head': target head/kernel has no source blocks/kernel" in lines
    )
    assert (
        "  s1: 'blocks' -> target 'head': source blocks/dense/kernel has no target head/dense/kernel"
        in lines
    )
    assert any("shape of encoder/bias (16,) != target encoder/bias (32,)" in line for line in lines)
    with pytest.raises(T.ParamLoadError, match="already loaded from mem:e/kernel"):
        T.load_params(
            target,
            [
                T.ParamSource(
                    params={"e": {"kernel": np.zeros((6, 32))}},
                    subtrees={"encoder/kernel": "e/kernel"},
                    name="mem",
                ),
                T.ParamSource(
                    params={"k": np.ones((6, 32))}, subtrees={"encoder/kernel": "k"}, name="mem2"
                ),
            ],
        )
    with pytest.raises(ValueError, match="exactly one of checkpoint= or params="):
        T.ParamSource(subtrees={"a": "a"})


def test_checkpoint_written_on_four_devices_restores_on_one_and_back(tmp_path):
    stage = T.StageConfig(
        name="ema", rules=((".*", "all"),), groups={"all": {"lr": 1e-2}}, ema_decay=0.9
    )
    four = T.build_program(
        toy.toy_init_params, toy.toy_loss_fn, stage, T.make_mesh({"fsdp": 4}), toy.toy_sharding()
    )
    one = T.build_program(
        toy.toy_init_params,
        toy.toy_loss_fn,
        stage,
        T.make_mesh({}, jax.devices()[:1]),
        toy.toy_sharding(),
    )
    data = toy.ToyIterator(8)
    state4 = four.init(jax.random.PRNGKey(0))
    for _ in range(2):
        state4, _ = four.step(state4, four.global_batch(next(data)))
    assert state4.params["head"]["kernel"].sharding.spec == P("fsdp", None)
    with T.Checkpointer(tmp_path / "four") as ckpt:
        ckpt.save(2, state4)
    on_one = T.Checkpointer(tmp_path / "four", read_only=True).restore(one.abstract_state).state
    assert on_one.params["head"]["kernel"].sharding.device_set == {jax.devices()[0]}
    toy.assert_trees_bitwise_equal(on_one, state4, "4 -> 1")

    batch = next(data)
    state4, m4 = four.step(state4, four.global_batch(batch))
    on_one, m1 = one.step(on_one, one.global_batch(batch))
    np.testing.assert_allclose(float(m1["loss"]), float(m4["loss"]), rtol=1e-5)
    with T.Checkpointer(tmp_path / "one") as ckpt:
        ckpt.save(3, on_one)
    back = T.Checkpointer(tmp_path / "one", read_only=True).restore(four.abstract_state).state
    assert back.opt_state[0].inner_states["all"].inner_state[0].mu["head"][
        "kernel"
    ].sharding.spec == P("fsdp", None)
    assert back.ema["head"]["kernel"].sharding.spec == P("fsdp", None)
    assert len(back.params["head"]["kernel"].sharding.device_set) == 4
    toy.assert_trees_bitwise_equal(back, on_one, "1 -> 4")
