"""The train state and the pure train step (gradient accumulation, EMA, non-finite guard).

The user supplies ``loss_fn(params, batch, rng) -> (loss, metrics)``: ``params`` the full parameter
tree, ``batch`` a dict of (micro-)batch arrays with a leading batch axis, ``rng`` a typed PRNG key,
``loss`` a scalar mean over the batch, ``metrics`` a dict of scalars (averaged over micro-batches
and logged). A masked mean (loss summed over valid elements / their count) should also return
``metrics["loss_weight"] = count`` so that gradient accumulation stays exact (see ``LOSS_WEIGHT``). Mixed precision is the model's business (bf16 matmuls inside ``apply``); the step
keeps float32 master weights for every trainable parameter.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from falcon_jax.train.optim import StageOptimizer
from falcon_jax.train.sharding import BATCH_AXES

LossFn = Callable[
    [Any, Mapping[str, jax.Array], jax.Array], tuple[jax.Array, Mapping[str, jax.Array]]
]
RESERVED_METRICS = ("loss", "grad_norm", "finite")
# Optional entry of the loss_fn metrics: the weight of a micro-batch's mean loss (e.g. its number of
# valid, unmasked elements). Micro-batches are then averaged with these weights, which makes
# accumulation exact for *masked* means too; it is consumed by the step, not logged.
LOSS_WEIGHT = "loss_weight"


@flax.struct.dataclass
class TrainState:
    """Everything a run needs to continue bit for bit (besides the data iterator state).

    Attributes:
      step: int32 scalar, number of optimizer updates applied.
      params: the full parameter tree (trainable leaves float32; frozen leaves in the stage's
        ``frozen_dtype``).
      opt_state: optax state of the trainable parameters only.
      ema: EMA of the trainable parameters (frozen positions ``None``), or ``None`` when off.
      rng: raw uint32 key data (``jax.random.key_data``); the key of update ``n`` is
        ``fold_in(wrap_key_data(rng), n)``, so randomness depends on the step, not on history.
    """

    step: jax.Array
    params: Any
    opt_state: Any
    ema: Any
    rng: jax.Array

    def step_key(self) -> jax.Array:
        return jax.random.fold_in(jax.random.wrap_key_data(self.rng), self.step)

    def ema_params(self) -> Any:
        """The full inference tree with EMA weights in place of the trainable ones."""
        if self.ema is None:
            raise ValueError(
                "TrainState.ema_params: this run keeps no EMA (StageConfig.ema_decay is None)"
            )
        return jax.tree.map(
            lambda e, p: p if e is None else e, self.ema, self.params, is_leaf=lambda x: x is None
        )


def init_state(params: Any, optimizer: StageOptimizer, rng: jax.Array) -> TrainState:
    """A step-0 state around ``params`` (cast to the stage's dtypes), with fresh optimizer state."""
    params = optimizer.cast_frozen(params)
    trainable, _ = optimizer.partition(params)
    ema = None
    if optimizer.stage.ema_decay is not None:
        ema = jax.tree.map(lambda p: p.astype(jnp.float32), trainable)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=optimizer.tx.init(trainable),
        ema=ema,
        rng=_key_data(rng),
    )


def _key_data(rng: jax.Array) -> jax.Array:
    if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(rng)
    return jnp.asarray(rng, jnp.uint32)


def split_micro_batches(batch: Mapping[str, jax.Array], k: int, mesh=None) -> dict:
    """``(B, ...) -> (k, B / k, ...)`` with micro-batch ``i`` = rows ``i, i + k, i + 2k, ...``.

    Strided rows (not contiguous blocks) keep every micro-batch spread over all batch shards: each
    device owns a contiguous block of ``B / n`` rows, so every micro-batch takes ``B / (n k)`` rows
    from every device and no data moves between devices.
    """

    def split(path, x):
        b = x.shape[0]
        if b % k:
            raise ValueError(
                f"batch[{jax.tree_util.keystr(path)}]: batch size {b} is not divisible by grad_accum_steps={k}"
            )
        x = jnp.swapaxes(x.reshape((b // k, k) + x.shape[1:]), 0, 1)
        if mesh is not None:
            x = jax.lax.with_sharding_constraint(x, NamedSharding(mesh, P(None, BATCH_AXES)))
        return x

    return jax.tree_util.tree_map_with_path(split, dict(batch))


def make_train_step(loss_fn: LossFn, optimizer: StageOptimizer, *, mesh=None) -> Callable:
    """``train_step(state, batch) -> (state, metrics)``, pure and jittable.

    - Gradients only w.r.t. the trainable leaves; frozen leaves pass through untouched.
    - ``stage.grad_accum_steps = k > 1``: the batch is split into k micro-batches
      (:func:`split_micro_batches`) scanned in sequence; the mean of their gradients is exactly the
      gradient of the mean loss over the whole batch (micro-batches have equal sizes; for masked
      means, micro-batches are weighted by ``metrics["loss_weight"]``). Peak activation memory is
      that of one micro-batch.
    - Non-finite loss or gradients: the returned state is the input state, unchanged (step counter
      included), and ``metrics["finite"]`` is False for the host to act on.
    - ``metrics``: ``loss``, ``grad_norm`` (global norm of the trainable gradients, before
      clipping), ``finite``, ``lr/<group>`` and the loss function's own metrics.
    """
    stage = optimizer.stage
    k = stage.grad_accum_steps

    def train_step(state: TrainState, batch: Mapping[str, jax.Array]):
        key = state.step_key()
        trainable, frozen = optimizer.partition(state.params)

        def loss_of(tr, micro_batch, micro_key):
            loss, metrics = loss_fn(optimizer.merge(tr, frozen), micro_batch, micro_key)
            clash = sorted(set(metrics) & set(RESERVED_METRICS))
            if clash:
                raise ValueError(f"loss_fn metrics use reserved names {clash}")
            return loss, dict(metrics)

        grad_fn = jax.value_and_grad(loss_of, has_aux=True)
        if k == 1:
            (loss, metrics), grads = grad_fn(trainable, batch, key)
            metrics.pop(LOSS_WEIGHT, None)
        else:
            micro = split_micro_batches(batch, k, mesh)
            first = jax.tree.map(lambda x: x[0], micro)
            (loss_shape, metrics_shape), _ = jax.eval_shape(grad_fn, trainable, first, key)
            metrics_shape.pop(LOSS_WEIGHT, None)
            f32 = lambda x: jnp.asarray(x, jnp.float32)

            def body(carry, xs):
                i, micro_batch = xs
                (loss, m), g = grad_fn(trainable, micro_batch, jax.random.fold_in(key, i))
                w = f32(m.pop(LOSS_WEIGHT, 1.0))
                g_sum, l_sum, m_sum, w_sum = carry
                acc = lambda total, x: total + w * f32(x)
                return (
                    jax.tree.map(acc, g_sum, g),
                    acc(l_sum, loss),
                    jax.tree.map(acc, m_sum, m),
                    w_sum + w,
                ), None

            init = (
                jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), trainable),
                jnp.zeros(loss_shape.shape, jnp.float32),
                jax.tree.map(lambda s: jnp.zeros(s.shape, jnp.float32), metrics_shape),
                jnp.zeros((), jnp.float32),
            )
            (g_sum, l_sum, m_sum, w_sum), _ = jax.lax.scan(body, init, (jnp.arange(k), micro))
            grads = jax.tree.map(lambda g, p: (g / w_sum).astype(p.dtype), g_sum, trainable)
            loss = l_sum / w_sum
            metrics = jax.tree.map(lambda m: m / w_sum, m_sum)

        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        updates, new_opt_state = optimizer.tx.update(grads, state.opt_state, trainable)
        new_trainable = optax.apply_updates(trainable, updates)
        new_ema = state.ema
        if stage.ema_decay is not None:
            d = stage.ema_decay
            new_ema = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, state.ema, new_trainable)

        keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)
        new_state = state.replace(
            step=jnp.where(finite, state.step + 1, state.step),
            params=optimizer.merge(keep(new_trainable, trainable), frozen),
            opt_state=keep(new_opt_state, state.opt_state),
            ema=None if new_ema is None else keep(new_ema, state.ema),
        )
        out = {"loss": loss, "grad_norm": grad_norm, "finite": finite}
        out.update({f"lr/{g}": lr for g, lr in optimizer.learning_rates(state.step).items()})
        out.update(metrics)
        return new_state, out

    return train_step
