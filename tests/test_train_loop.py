"""The train loop: non-finite guard, logging (TensorBoard, throughput, MFU), no host transfers."""

import glob
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax import train as T
from falcon_jax.train import metrics as M
from falcon_jax.train import testing as toy


@pytest.fixture(scope="module")
def program():
    return T.build_program(
        toy.toy_init_params,
        toy.toy_loss_fn,
        toy.toy_stage_all(),
        T.make_mesh({"fsdp": 4}),
        toy.toy_sharding(),
    )


def _reference_params(program, steps):
    state = program.init(jax.random.PRNGKey(0))
    data = toy.ToyIterator(8)
    for _ in range(steps):
        state, _ = program.step(state, program.global_batch(next(data)))
    return jax.device_get(state)


def test_nan_in_a_batch_halts_without_applying_the_update_or_touching_the_checkpoint(
    program, tmp_path
):
    ckpt = T.Checkpointer(tmp_path, T.CheckpointConfig(save_every=2))
    state = program.init(jax.random.PRNGKey(0))
    config = T.LoopConfig(num_steps=10, log_every=1, progress_bar=False)
    with pytest.raises(T.NonFiniteError) as err:
        T.train_loop(program, state, toy.ToyIterator(8, nan_at=3), config, checkpointer=ckpt)
    e = err.value
    assert str(e).startswith(
        "non-finite loss or gradients at step 3 (loss=nan, grad_norm=nan): the update was not applied"
    )
    assert str(e).endswith(
        "the state stays at step 3 and the last checkpoint (step 2) is untouched"
    )
    assert e.step == 3 and e.last_checkpoint == 2 and math.isnan(e.metrics["loss"])
    assert int(e.state.step) == 3
    toy.assert_trees_bitwise_equal(e.state, _reference_params(program, 3), "state after the NaN")
    assert ckpt.all_steps() == [2]
    restored = ckpt.restore(program.abstract_state)
    toy.assert_trees_bitwise_equal(
        restored.state, _reference_params(program, 2), "last good checkpoint"
    )
    assert restored.data_state == {"index": 2, "seed": 0}


def test_a_nonfinite_step_returns_the_state_unchanged(program):
    state = program.init(jax.random.PRNGKey(0))
    before = jax.device_get(state)
    batch = next(toy.ToyIterator(8))
    batch["y"][3, 1] = np.inf  # finite loss inputs, infinite gradients
    state, metrics = program.step(state, program.global_batch(batch))
    assert not bool(metrics["finite"]) and not math.isfinite(float(metrics["loss"]))
    toy.assert_trees_bitwise_equal(state, before, "state after an inf batch")

    def loss_inf_but_finite_grads(params, b, rng):
        loss, m = toy.toy_loss_fn(params, b, rng)
        return loss + jnp.inf, m

    prog = T.build_program(
        toy.toy_init_params,
        loss_inf_but_finite_grads,
        toy.toy_stage_all(),
        T.make_mesh({}, jax.devices()[:1]),
    )
    state = prog.init(jax.random.PRNGKey(0))
    before = jax.device_get(state)
    state, metrics = prog.step(state, prog.global_batch(next(toy.ToyIterator(8))))
    assert not bool(metrics["finite"]) and math.isfinite(float(metrics["grad_norm"]))
    toy.assert_trees_bitwise_equal(state, before)


def test_the_step_makes_no_host_transfers(program):
    state = program.init(jax.random.PRNGKey(0))
    batches = [program.global_batch(b) for b, _ in zip(toy.ToyIterator(8), range(2))]
    with jax.transfer_guard("disallow"):
        for b in batches:
            state, metrics = program.step(state, b)
        # Negative control: a host batch fed straight into the step is an implicit transfer.
        with pytest.raises(Exception, match="[Dd]isallowed host-to-device transfer"):
            program.step(state, next(toy.ToyIterator(8)))
    assert int(state.step) == 2


def test_loop_logs_loss_metrics_throughput_and_mfu_to_tensorboard(program, tmp_path):
    logs = []
    writer = T.MetricWriter(str(tmp_path / "tb"))
    state = program.init(jax.random.PRNGKey(0))
    peak = 1e9
    config = T.LoopConfig(num_steps=4, log_every=2, progress_bar=False, peak_flops_per_device=peak)
    state = T.train_loop(
        program,
        state,
        toy.ToyIterator(8),
        config,
        writer=writer,
        on_log=lambda s, m: logs.append((s, m)),
    )
    writer.close()
    assert [s for s, _ in logs] == [2, 4] and int(state.step) == 4
    step, m = logs[-1]
    assert set(m) == {"loss", "grad_norm", "lr/all", "mae", "step_time_s", "samples_per_s", "mfu"}
    assert m["samples_per_s"] == pytest.approx(8 / m["step_time_s"])
    compiled = program.step.lower(state, program.global_batch(next(toy.ToyIterator(8)))).compile()
    flops = M.compiled_flops_per_device(compiled)
    assert flops > 0
    assert m["mfu"] == pytest.approx(flops / m["step_time_s"] / peak)
    np.testing.assert_allclose(m["lr/all"], 1e-2, rtol=1e-6)
    events = glob.glob(str(tmp_path / "tb" / "events.out.tfevents.*"))
    assert len(events) == 1
    content = open(events[0], "rb").read()
    for tag in (
        "train/loss",
        "train/grad_norm",
        "train/lr/all",
        "train/mae",
        "train/samples_per_s",
        "train/mfu",
    ):
        assert tag.encode() in content, tag

    # Analytic FLOPs override the compiled count; without a known peak (CPU) no MFU is logged.
    logs.clear()
    T.train_loop(
        program,
        state,
        toy.ToyIterator(8),
        T.LoopConfig(
            num_steps=5,
            log_every=1,
            progress_bar=False,
            peak_flops_per_device=peak,
            model_flops_per_step=4e6,
        ),
        on_log=lambda s, m: logs.append(m),
    )
    assert logs[0]["mfu"] == pytest.approx(1e6 / logs[0]["step_time_s"] / peak)


def test_peak_flops_table():
    class Device:
        def __init__(self, kind):
            self.device_kind = kind

    assert T.peak_flops_per_device(Device("NVIDIA H100 80GB HBM3")) == 989e12
    assert T.peak_flops_per_device(Device("NVIDIA H100 PCIe")) == 756e12
    assert T.peak_flops_per_device(Device("NVIDIA H200")) == 989e12
    assert T.peak_flops_per_device(Device("NVIDIA A100-SXM4-80GB")) == 312e12
    assert T.peak_flops_per_device(Device("TPU v5 lite")) == 197e12
    assert T.peak_flops_per_device(Device("TPU v4")) == 275e12
    assert T.peak_flops_per_device(Device("cpu")) is None
    assert T.peak_flops_per_device(Device("cpu"), override=5e9) == 5e9
    assert M.mfu(None, 1.0, 1e12) is None and M.mfu(1e12, 2.0, 1e12) == 0.5
