"""The ``--dry_run`` summary of a stage: parameters, train state and activations per device.

Everything is abstract (``jax.eval_shape``), so it runs for the full model on a laptop. The
activation estimate is the size of what the backward pass keeps from the forward pass — the
residuals of ``jax.vjp`` of the stage's loss with respect to its trainable parameters, at the
per-device batch — traced, never compiled. It follows the model's remat policy (a rematerialised
block saves only its inputs) and the stage's frozen groups (no residuals for a branch no gradient
flows through). XLA's working memory on top of it (one block's recomputed activations, fusion
buffers) is not included, nor are the transient fp32 gradients, reported on their own line.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from falcon_jax.train import sharding as sharding_lib


def _itemsize(dtype) -> int:
    try:
        return np.dtype(dtype).itemsize
    except TypeError:  # an extended dtype, e.g. a typed PRNG key saved for dropout's backward
        return int(getattr(dtype, "itemsize", 0))


def _bytes(tree: Any) -> int:
    return sum(math.prod(x.shape) * _itemsize(x.dtype) for x in jax.tree.leaves(tree))


def _device_bytes(tree: Any, shardings: Any) -> int:
    return sum(
        math.prod(s.shard_shape(tuple(x.shape))) * _itemsize(x.dtype)
        for x, s in zip(jax.tree.leaves(tree), jax.tree.leaves(shardings))
    )


def _residual_bytes(loss_fn, optimizer, abstract_params, abstract_batch) -> int:
    trainable, frozen = optimizer.partition(abstract_params)

    def residuals(tr, fr, batch, rng):
        def loss(t):
            return loss_fn(optimizer.merge(t, fr), batch, rng)[0]

        # The vjp function is a pytree (jax.tree_util.Partial) whose leaves are what the backward
        # pass reads: the saved residuals (and the weights it multiplies by).
        return jax.vjp(loss, tr)[1]

    rng = jax.eval_shape(lambda: jax.random.key(0))
    return _bytes(jax.eval_shape(residuals, trainable, frozen, dict(abstract_batch), rng))


def saved_activation_bytes(
    loss_fn: Callable, optimizer, abstract_params: Any, batch_fn: Callable[[int], Mapping], b: int
) -> int:
    """Bytes of the activations the backward pass of ``loss_fn`` (w.r.t. the trainable
    parameters) keeps for a batch of ``b`` samples.

    The residuals are traced (``jax.eval_shape``) at ``b`` and ``2b`` samples: activations grow
    with the batch, weights (and their casts) do not, so the difference is the activations of
    ``b`` samples. Nothing is allocated or compiled.

    Args:
      batch_fn: batch size -> ``{key: ShapeDtypeStruct}`` of a training batch.
    """
    one = _residual_bytes(loss_fn, optimizer, abstract_params, batch_fn(b))
    two = _residual_bytes(loss_fn, optimizer, abstract_params, batch_fn(2 * b))
    return max(two - one, 0)


@dataclasses.dataclass(frozen=True)
class StagePlan:
    """Per-device memory of one stage (bytes) on ``mesh``.

    Attributes:
      params_trained / params_frozen: parameter counts.
      params, opt_state, ema: state bytes per device (as sharded).
      state_global: the whole train state, unsharded.
      gradients: transient fp32 gradients of the trainable parameters per device (sharded like
        them).
      activations: :func:`saved_activation_bytes` at the per-device batch, or ``None`` when the
        stage's batch could not be described.
      batch_per_device: samples per device in one micro-batch (global batch / batch shards /
        gradient-accumulation steps).
    """

    stage: str
    mesh: dict
    devices: str
    params_trained: int
    params_frozen: int
    params: int
    opt_state: int
    ema: int
    state_global: int
    gradients: int
    activations: int | None
    batch_per_device: int
    global_batch: int

    @property
    def total(self) -> int:
        return self.params + self.opt_state + self.ema + self.gradients + (self.activations or 0)

    def summary(self) -> str:
        fmt = sharding_lib._fmt_bytes
        act = (
            "n/a (no batch description for this stage)"
            if self.activations is None
            else f"{fmt(self.activations)}  (saved for the backward pass, batch "
            f"{self.batch_per_device} per device; XLA working memory comes on top)"
        )
        lines = [
            f"stage {self.stage!r}: mesh {self.mesh} over {self.devices}, global batch "
            f"{self.global_batch}",
            f"  parameters   {self.params_trained + self.params_frozen:,} "
            f"({self.params_trained:,} trained, {self.params_frozen:,} frozen)",
            f"  per device:  params {fmt(self.params)}, optimizer state {fmt(self.opt_state)}"
            + (f", EMA {fmt(self.ema)}" if self.ema else "")
            + f" (whole state {fmt(self.state_global)} unsharded)",
            f"               gradients {fmt(self.gradients)} (transient, fp32)",
            f"               activations {act}",
            f"               total ≈ {fmt(self.total)} per device",
        ]
        return "\n".join(lines)


def stage_plan(
    program,
    *,
    global_batch: int,
    loss_fn: Callable | None = None,
    batch_fn: Callable[[int], Mapping] | None = None,
) -> StagePlan:
    """The :class:`StagePlan` of a built ``program`` (``falcon_jax.train.program``).

    Args:
      global_batch: the stage's global batch size.
      loss_fn, batch_fn: the stage's loss and batch size -> ``{key: ShapeDtypeStruct}`` of a
        batch, for the activation estimate (skipped when either is ``None``).
    """
    st, sh = program.abstract_state, program.state_shardings
    optimizer = program.optimizer
    sizes = optimizer.group_sizes(st.params)
    trained = sum(n for g, n in sizes.items() if optimizer.stage.groups[g] is not None)
    trainable, _ = optimizer.partition(st.params)
    trainable_sh, _ = optimizer.partition(sh.params)
    grads = sum(
        math.prod(s.shard_shape(tuple(x.shape))) * 4
        for x, s in zip(jax.tree.leaves(trainable), jax.tree.leaves(trainable_sh))
    )
    shards = sharding_lib.batch_shard_count(program.mesh)
    per_device = max(1, math.ceil(global_batch / shards))
    # Gradient accumulation runs the batch in micro-batches: one micro-batch's activations live.
    micro = max(1, per_device // int(optimizer.stage.grad_accum_steps))
    activations = None
    if loss_fn is not None and batch_fn is not None:
        activations = saved_activation_bytes(loss_fn, optimizer, st.params, batch_fn, micro)
    kinds = sorted({getattr(d, "device_kind", d.platform) for d in program.mesh.devices.flat})
    return StagePlan(
        stage=optimizer.stage.name,
        mesh=dict(program.mesh.shape),
        devices=f"{program.mesh.size} × {'/'.join(kinds)}",
        params_trained=trained,
        params_frozen=sum(sizes.values()) - trained,
        params=_device_bytes(st.params, sh.params),
        opt_state=_device_bytes(st.opt_state, sh.opt_state),
        ema=_device_bytes(st.ema, sh.ema) if st.ema is not None else 0,
        state_global=_bytes(st),
        gradients=grads,
        activations=activations,
        batch_per_device=micro,
        global_batch=global_batch,
    )
