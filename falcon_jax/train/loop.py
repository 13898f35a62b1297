"""The host-side training loop: data -> step -> non-finite check -> logs -> checkpoints."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import jax
import numpy as np

from falcon_jax.train import metrics as metrics_lib
from falcon_jax.train.checkpoints import Checkpointer
from falcon_jax.train.program import TrainProgram
from falcon_jax.train.step import TrainState
from falcon_jax.tree import FromDict

log = logging.getLogger("falcon_jax.train")

NEGATIVE_LOSS_NOTE = (
    "note: a negative total loss is expected where the loss has a confidence-weighted term (the "
    "ESM's VGGT depth / point losses, gamma * err * conf - alpha * log(conf), "
    "falcon_jax/models/esm_losses.py); it falls below 0 once the predicted confidence exceeds 1"
)


class NonFiniteError(FloatingPointError):
    """NaN/inf loss or gradients: training halted without applying the update.

    Attributes:
      step: ``state.step`` of the failed update (the number of updates applied before it).
      metrics: the step's metrics on the host (loss, grad_norm, ...).
      state: the train state, unchanged by the failed update.
      last_checkpoint: the newest finalised checkpoint step (untouched), or ``None``.
    """

    def __init__(
        self, step: int, metrics: Mapping[str, Any], state: TrainState, last_checkpoint: int | None
    ):
        self.step, self.metrics, self.state, self.last_checkpoint = (
            step,
            dict(metrics),
            state,
            last_checkpoint,
        )
        loss, gnorm = metrics.get("loss"), metrics.get("grad_norm")
        super().__init__(
            f"non-finite loss or gradients at step {step} (loss={loss}, grad_norm={gnorm}): the update was not "
            f"applied and training halted; the state stays at step {step} and the last checkpoint "
            f"({'none' if last_checkpoint is None else f'step {last_checkpoint}'}) is untouched"
        )


@dataclasses.dataclass(frozen=True)
class LoopConfig(FromDict):
    """Attributes:
    num_steps: train until ``state.step == num_steps`` (resumed runs continue from their step).
    log_every: log metrics (TensorBoard + progress bar) every this many steps.
    progress_bar: tqdm bar on process 0.
    transfer_guard: run the step under ``jax.transfer_guard("disallow")``, so an accidental
      host<->device transfer inside it is an error rather than a silent slowdown.
    peak_flops_per_device: override of the device table (:data:`metrics.PEAK_BF16_FLOPS`) for MFU.
    model_flops_per_step: analytic FLOPs of one step on the whole global batch (default: XLA's
      cost analysis of the compiled step).
    """

    num_steps: int
    log_every: int = 50
    progress_bar: bool = True
    transfer_guard: bool = True
    peak_flops_per_device: float | None = None
    model_flops_per_step: float | None = None

    def __post_init__(self):
        if self.num_steps < 0 or self.log_every < 1:
            raise ValueError(
                f"LoopConfig: expected num_steps >= 0 and log_every >= 1, got {self.num_steps}, {self.log_every}"
            )


def _to_host_scalars(metrics: Mapping[str, Any]) -> dict[str, float]:
    return {k: float(np.asarray(v)) for k, v in jax.device_get(dict(metrics)).items()}


def train_loop(
    program: TrainProgram,
    state: TrainState,
    data_iter: Iterator[Mapping[str, np.ndarray]],
    config: LoopConfig,
    *,
    checkpointer: Checkpointer | None = None,
    assets: Mapping[str, Any] | None = None,
    writer: metrics_lib.MetricWriter | None = None,
    on_log: Callable[[int, dict], None] | None = None,
) -> TrainState:
    """Trains ``state`` up to ``config.num_steps`` updates.

    Args:
      program: from :func:`~falcon_jax.train.program.build_program`.
      state: the state to continue from (fresh or restored).
      data_iter: yields this process's numpy batches; with a checkpointer it must also have
        ``get_state()`` (stored with every checkpoint, so a resume continues the data stream).
      checkpointer: saves every ``save_every`` steps and at the end (none if ``None``).
      assets: JSON documents stored with every checkpoint (config, normalisation stats, ...).
      writer: TensorBoard writer (none if ``None``).
      on_log: called with ``(step, metrics)`` at every log step (tests, custom sinks).

    Returns:
      The final state (the same object donated through every step).

    Raises:
      NonFiniteError: NaN/inf loss or gradients; the bad update is not applied and nothing more
        is saved.
    """
    start = int(jax.device_get(state.step))
    if start >= config.num_steps:
        return state
    has_state = hasattr(data_iter, "get_state")
    if checkpointer is not None and not has_state:
        raise ValueError(
            "train_loop: the data iterator has no get_state(); checkpoints could not resume its stream"
        )

    def pull():
        data_state = data_iter.get_state() if has_state else None
        return data_state, program.global_batch(next(data_iter))

    _, batch = pull()
    global_batch_size = next(iter(jax.tree.leaves(batch))).shape[0]
    # Compiling ahead of time gives the step's FLOPs and pins its input shardings/shapes: a batch of
    # another shape is an error here, never a silent recompilation.
    stage_name = program.optimizer.stage.name
    log.info("compiling %s step (first call; XLA, once per stage) ...", stage_name)
    t_compile = time.perf_counter()
    compiled = program.step.lower(state, batch).compile()
    log.info("compiled %s step in %.1f s", stage_name, time.perf_counter() - t_compile)
    n_devices = program.mesh.size
    if config.model_flops_per_step:
        flops = config.model_flops_per_step / n_devices
    else:
        flops = metrics_lib.compiled_flops_per_device(compiled)
    peak = metrics_lib.peak_flops_per_device(override=config.peak_flops_per_device)
    last_checkpoint = checkpointer.latest_step() if checkpointer is not None else None

    from tqdm.auto import tqdm

    pbar = tqdm(
        total=config.num_steps,
        initial=start,
        disable=not (config.progress_bar and jax.process_index() == 0),
        desc=f"train[{stage_name}]",
        unit="step",
        dynamic_ncols=True,
    )
    guard = (
        (lambda: jax.transfer_guard("disallow"))
        if config.transfer_guard
        else contextlib.nullcontext
    )
    step = start
    negative_loss_noted = False
    window_start, window_steps = time.perf_counter(), 0
    try:
        while step < config.num_steps:
            with guard():
                state, step_metrics = compiled(state, batch)
            # Prepare the next batch while the device computes this step.
            if step + 1 < config.num_steps:
                next_data_state, next_batch = pull()
            else:
                next_data_state, next_batch = (data_iter.get_state() if has_state else None), None
            if not bool(jax.device_get(step_metrics["finite"])):
                raise NonFiniteError(step, _to_host_scalars(step_metrics), state, last_checkpoint)
            step += 1
            window_steps += 1
            pbar.update(1)
            if step % config.log_every == 0 or step == config.num_steps:
                now = time.perf_counter()
                step_time = (now - window_start) / window_steps
                host = _to_host_scalars(step_metrics)
                host.pop("finite")
                host["step_time_s"] = step_time
                host["samples_per_s"] = global_batch_size / step_time
                utilisation = metrics_lib.mfu(flops, step_time, peak)
                if utilisation is not None:
                    host["mfu"] = utilisation
                if writer is not None:
                    writer.scalars(step, host)
                pbar.set_postfix(
                    loss=f"{host['loss']:.4g}", gnorm=f"{host['grad_norm']:.3g}", refresh=False
                )
                # Through the logging handler, which writes with tqdm.write (the bar is redrawn
                # below the line, never overwritten by it).
                log.info(
                    "%s step %d: %s",
                    stage_name,
                    step,
                    ", ".join(f"{k}={v:.4g}" for k, v in host.items()),
                )
                if host["loss"] < 0 and not negative_loss_noted:
                    negative_loss_noted = True
                    log.info(NEGATIVE_LOSS_NOTE)
                if on_log is not None:
                    on_log(step, host)
                window_start, window_steps = time.perf_counter(), 0
            if checkpointer is not None and (
                checkpointer.should_save(step) or step == config.num_steps
            ):
                checkpointer.save(step, state, data_state=next_data_state, assets=assets)
                last_checkpoint = step
            batch = next_batch
    finally:
        pbar.close()
        if writer is not None:
            writer.flush()
        if checkpointer is not None:
            checkpointer.wait_until_finished()
    return state
