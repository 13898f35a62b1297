"""Mesh, parameter-sharding rules, batch sharding, dry-run tables, 1-vs-4-device parity."""

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P
from jax_env import xla_flags_with_devices

from falcon_jax import train as T
from falcon_jax.train import sharding as S
from falcon_jax.train import testing as toy


def test_mesh_axes_and_minus_one():
    mesh = T.make_mesh({"data": -1, "fsdp": 2})
    assert mesh.axis_names == ("data", "fsdp", "tensor") and dict(mesh.shape) == {
        "data": 2,
        "fsdp": 2,
        "tensor": 1,
    }
    assert all(t == jax.sharding.AxisType.Auto for t in mesh.axis_types)
    assert dict(T.make_mesh({"fsdp": -1}, jax.devices()[:1]).shape) == {
        "data": 1,
        "fsdp": 1,
        "tensor": 1,
    }
    with pytest.raises(ValueError, match="at most one axis may be -1"):
        T.make_mesh({"data": -1, "fsdp": -1})
    with pytest.raises(
        ValueError, match="4 devices are not divisible by the fixed axes' product 3"
    ):
        T.make_mesh({"data": -1, "fsdp": 3})
    with pytest.raises(ValueError, match="multiply to 2 but 4 devices are available"):
        T.make_mesh({"data": 1, "fsdp": 2})
    with pytest.raises(ValueError, match="unknown mesh axes \\['model'\\]"):
        T.make_mesh({"model": 4})


def _spec(path, shape, config, mesh_shape=None, dtype=jnp.float32):
    mesh_shape = mesh_shape or {"data": 1, "fsdp": 4, "tensor": 1}
    return S.partition_spec(path, shape, dtype, mesh_shape, config)


def test_auto_fsdp_largest_divisible_dimension_above_threshold():
    cfg = T.ShardingConfig(fsdp_min_bytes=1024)
    assert _spec("a/kernel", (6, 64), cfg) == P(None, "fsdp")
    assert _spec("a/kernel", (64, 6), cfg) == P("fsdp", None)
    assert _spec("a/kernel", (66, 36), cfg) == P(
        None, "fsdp"
    )  # 66 is larger but not divisible by 4
    assert _spec("a/kernel", (7, 5, 9), cfg) == P(None, None, None)  # nothing divisible: replicated
    assert _spec("a/bias", (64,), cfg) == P(None)  # 256 bytes < threshold
    assert _spec("a/bias", (64,), cfg, dtype=jnp.float64) == P(None)
    assert _spec("a/kernel", (64, 64), cfg, {"data": 4, "fsdp": 1, "tensor": 1}) == P(None, None)


def test_rules_first_match_logical_axes_and_scan_layer_axis():
    cfg = T.ShardingConfig(
        rules=(
            (r"blocks/.*/kernel", ("layers", "embed", "mlp")),
            (r"blocks/.*", ("layers", "...")),
            (r"head/.*", "replicate"),
        ),
        fsdp_min_bytes=0,
    )
    mesh = {"data": 1, "fsdp": 2, "tensor": 2}
    # The stacked layer axis (size 8, the largest) is never picked by automatic FSDP.
    assert _spec("blocks/dense/bias", (8, 4), cfg, mesh) == P(None, "fsdp")
    assert _spec("blocks/dense/kernel", (8, 4, 6), cfg, mesh) == P(None, "fsdp", "tensor")
    assert _spec("head/kernel", (64, 64), cfg, mesh) == P(None, None)
    assert _spec("other/kernel", (8, 64), cfg, mesh) == P(None, "fsdp")
    # Declared scanned subtrees keep their layer axis unsharded under the automatic rule, even
    # when it is the largest dimension.
    scanned = T.ShardingConfig(scanned=(r"enc/layers/.*",), fsdp_min_bytes=0)
    assert _spec("enc/layers/w", (8, 4), scanned) == P(None, "fsdp")
    assert _spec("enc/other/w", (8, 4), scanned) == P("fsdp", None)
    assert _spec("enc/layers/w", (8, 3), scanned) == P(None, None)
    # Unmatched default and the error cases.
    with pytest.raises(
        ValueError,
        match="dimension 2 \\('mlp', size 5\\) is not divisible by mesh axes \\('tensor',\\) of size 2",
    ):
        _spec("blocks/dense/kernel", (8, 4, 5), cfg, mesh)
    with pytest.raises(
        ValueError,
        match="spec \\('layers', 'embed', 'mlp'\\) has 3 entries but the parameter has shape \\(8, 4\\)",
    ):
        _spec("blocks/dense/kernel", (8, 4), cfg, mesh)
    bad = T.ShardingConfig(rules=((r".*", ("heads_typo", None)),))
    with pytest.raises(
        ValueError, match="logical axis 'heads_typo' has no entry in logical_axis_rules"
    ):
        _spec("x", (4, 4), bad, mesh)
    with pytest.raises(ValueError, match="spec must be 'fsdp', 'replicate' or a tuple"):
        T.ShardingConfig(rules=((r".*", "shard"),))


def test_optimizer_state_and_ema_mirror_the_parameter_shardings():
    mesh = T.make_mesh({"data": 1, "fsdp": 4})
    stage = toy.toy_stage_head_only()
    stage = T.StageConfig(name=stage.name, rules=stage.rules, groups=stage.groups, ema_decay=0.99)
    prog = T.build_program(toy.toy_init_params, toy.toy_loss_fn, stage, mesh, toy.toy_sharding())
    sh = prog.state_shardings
    head_kernel = sh.params["head"]["kernel"]
    assert head_kernel.spec == P("fsdp", None)
    adam = sh.opt_state[0].inner_states["head"].inner_state[0]
    assert (
        adam.mu["head"]["kernel"] == head_kernel
        and adam.nu["head"]["bias"] == sh.params["head"]["bias"]
    )
    assert adam.count.spec == P()
    assert sh.ema["head"]["kernel"] == head_kernel and sh.ema["encoder"]["kernel"] is None
    state = prog.init(jax.random.PRNGKey(0))  # born sharded
    assert state.params["blocks"]["dense"]["kernel"].sharding.spec == P(None, "fsdp", None)
    assert (
        state.opt_state[0].inner_states["head"].inner_state[0].mu["head"]["kernel"].sharding
        == head_kernel
    )


def test_describe_shardings_on_an_eval_shape_tree_allocates_nothing():
    # 2**33 float32 scalars (32 GiB of parameters): only abstract shapes can exist on this machine.
    width = 2**16
    abstract = jax.eval_shape(lambda k: toy.toy_init_params(k, width=width), jax.random.PRNGKey(0))
    mesh = T.make_mesh({"data": 1, "fsdp": 4})
    shardings = T.param_shardings(abstract, mesh, toy.toy_sharding())
    lines = []
    text = T.describe_shardings(abstract, shardings, title="toy", print_fn=lines.append)
    assert lines == [text]
    rows = {line.split()[0]: line for line in text.splitlines()[3:-1]}
    assert rows["blocks/dense/kernel"].split()[1:] == [
        "(2,",
        "65536,",
        "65536)",
        "float32",
        "(None,",
        "'fsdp',",
        "None)",
        "8.00",
        "GiB",
    ]
    assert "(6, 65536)" in rows["encoder/kernel"] and "384.00 KiB" in rows["encoder/kernel"]
    assert text.splitlines()[0] == "toy"
    assert text.splitlines()[-1] == "total: 6 arrays, 32.00 GiB global, 8.00 GiB per device"
    # The full dry run of a run (train state, optimizer included) through run_training.
    result = T.run_training(
        {
            "mesh": {"fsdp": 4},
            "sharding": {"scanned": [r"blocks/.*"]},
            "stage": toy.toy_stage_all().to_dict(),
            "train": {"num_steps": 1},
        },
        init_params=lambda k: toy.toy_init_params(k, width=width),
        loss_fn=toy.toy_loss_fn,
        make_train_iterator=None,
        workdir="/nonexistent",
        dry_run=True,
    )
    assert result.state is None and not os.path.exists("/nonexistent")
    assert (
        result.dry_run_report.splitlines()[-1]
        == "total: 22 arrays, 96.01 GiB global, 24.01 GiB per device"
    )


def test_global_batch_sharding_and_errors():
    mesh = T.make_mesh({"data": 2, "fsdp": 2})
    batch = next(toy.ToyIterator(8))
    g = T.make_global_batch(batch, mesh)
    assert g["x"].shape == (8, 6) and g["x"].sharding.spec == P(("data", "fsdp"))
    assert [s.data.shape for s in g["x"].addressable_shards] == [(2, 6)] * 4
    np.testing.assert_array_equal(np.asarray(g["y"]), batch["y"])
    with pytest.raises(
        ValueError, match="per-process batch size 6 is not divisible by the 4 batch shards"
    ):
        T.make_global_batch(next(toy.ToyIterator(6)), mesh)
    with pytest.raises(ValueError, match="leaves disagree on the batch size"):
        T.make_global_batch({"x": np.zeros((4, 2)), "y": np.zeros((2,))}, mesh)
    tensor_mesh = T.make_mesh({"data": 2, "tensor": 2})  # rows replicated along tensor
    assert S.local_batch_shard_count(tensor_mesh) == 2
    g = T.make_global_batch(next(toy.ToyIterator(2)), tensor_mesh)
    assert [s.data.shape for s in g["x"].addressable_shards] == [(1, 6)] * 4


def test_maybe_initialize_distributed_only_when_asked(monkeypatch):
    for var in (
        "JAX_COORDINATOR_ADDRESS",
        "SLURM_NTASKS",
        "OMPI_COMM_WORLD_SIZE",
        "TPU_WORKER_HOSTNAMES",
    ):
        monkeypatch.delenv(var, raising=False)
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    assert T.maybe_initialize_distributed(None) is False
    assert T.maybe_initialize_distributed({"enabled": False, "coordinator_address": "h:1"}) is False
    monkeypatch.setenv("SLURM_NTASKS", "1")
    assert T.maybe_initialize_distributed({}) is False
    monkeypatch.setenv("SLURM_NTASKS", "8")
    assert T.maybe_initialize_distributed({}) is True and calls == [{}]
    assert T.maybe_initialize_distributed(
        {"coordinator_address": "h:1", "num_processes": 2, "process_id": 1}
    )
    assert calls[-1] == {"coordinator_address": "h:1", "num_processes": 2, "process_id": 1}
    with pytest.raises(
        ValueError,
        match=r"distributed config: unknown keys \['coordinator'\] \(closest: 'coordinator' -> "
        r"'coordinator_address'\?\)",
    ):
        T.maybe_initialize_distributed({"coordinator": "h:1"})


def _three_steps(mesh):
    prog = T.build_program(
        toy.toy_init_params, toy.toy_loss_fn, toy.toy_stage_all(), mesh, toy.toy_sharding()
    )
    state = prog.init(jax.random.PRNGKey(0))
    data, losses = toy.ToyIterator(8), []
    for _ in range(3):
        state, m = prog.step(state, prog.global_batch(next(data)))
        losses.append(float(m["loss"]))
    return losses, jax.device_get(state.params)


@functools.cache
def _one_device_run():
    with jax.default_matmul_precision("highest"):
        return _three_steps(T.make_mesh({}, jax.devices()[:1]))


@pytest.mark.parametrize(
    "mesh_config", [{"data": 4, "fsdp": 1}, {"data": 1, "fsdp": 4}], ids=["data4", "fsdp4"]
)
def test_loss_on_one_device_equals_four_devices(mesh_config, highest_precision):
    one, one_params = _one_device_run()
    four, four_params = _three_steps(T.make_mesh(mesh_config))
    assert len(T.make_mesh(mesh_config).devices.flat) == 4
    np.testing.assert_allclose(four, one, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(four_params), jax.tree.leaves(one_params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


MULTIHOST_WORKER = """
    import json, sys
    from falcon_jax import train as T
    from falcon_jax.train import testing as toy
    process_id, port, workdir, config = int(sys.argv[1]), sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
    config["distributed"] = {"coordinator_address": "127.0.0.1:" + port, "num_processes": 2, "process_id": process_id}
    result = T.run_training(config, init_params=toy.toy_init_params, loss_fn=toy.toy_loss_fn,
                            make_train_iterator=lambda **it: toy.ToyIterator(8, **it), workdir=workdir)
    import jax
    print("DONE", jax.process_index(), jax.process_count(), jax.device_count(), int(result.state.step), flush=True)
"""


@pytest.mark.slow
def test_two_processes_train_like_one(tmp_path):
    """Two CPU processes x 2 devices, jax.distributed over loopback, per-process data shards."""
    import json
    import pathlib
    import socket
    import subprocess
    import sys
    import textwrap

    repo = pathlib.Path(__file__).resolve().parents[1]
    config = {
        "mesh": {"data": 2, "fsdp": 2},
        "sharding": {"rules": [[r"blocks/.*", ["layers", "..."]]], "fsdp_min_bytes": 0},
        "stage": toy.toy_stage_all().to_dict(),
        "train": {"num_steps": 3, "log_every": 1, "progress_bar": False},
        "checkpoint": {"save_every": 3},
    }
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, XLA_FLAGS=xla_flags_with_devices(2), PYTHONPATH=str(repo))
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-c",
                textwrap.dedent(MULTIHOST_WORKER),
                str(i),
                str(port),
                str(tmp_path / "multi"),
                json.dumps(config),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            cwd=str(repo),
        )
        for i in range(2)
    ]
    # A guard against a hung rendezvous, not a timing: two compiling processes beside another
    # test worker on a 2-core machine take minutes.
    outs = [p.communicate(timeout=900)[0] for p in procs]
    for i, (p, out) in enumerate(zip(procs, outs)):
        assert p.returncode == 0, out
        assert f"DONE {i} 2 4 3" in out, out
    data_dir = tmp_path / "multi" / "checkpoints" / "3" / "data_state"
    for i in range(2):
        doc = json.loads((data_dir / f"process_{i}-of-2.json").read_text())
        assert doc == {"format": "json", "state": {"index": 3, "seed": 0}}

    single = T.run_training(
        config,
        init_params=toy.toy_init_params,
        loss_fn=toy.toy_loss_fn,
        make_train_iterator=lambda **it: toy.ToyIterator(8, **it),
        workdir=str(tmp_path / "single"),
    )
    restored = T.Checkpointer(tmp_path / "multi" / "checkpoints", read_only=True).restore(
        single.program.abstract_state, with_data_state=False
    )
    assert restored.step == 3 and int(restored.state.step) == 3
    for a, b in zip(jax.tree.leaves(restored.state.params), jax.tree.leaves(single.state.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
