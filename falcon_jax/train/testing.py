"""A toy model, loss and deterministic data iterator: the smallest complete plug-in of the trainer.

Used by the ``tests/test_train_*`` suites (also from subprocesses, hence a package module) and as
the worked example of docs/training_infra.md. Nothing here is FALCON-specific.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.train.optim import StageConfig

IN_DIM, WIDTH, OUT_DIM, DEPTH = 6, 16, 4, 2


class _Block(nn.Module):
    width: int

    @nn.compact
    def __call__(self, h, _):
        return h + jnp.tanh(nn.Dense(self.width, name="dense")(h)), None


class ToyModel(nn.Module):
    """``(B, IN_DIM) -> (B, OUT_DIM)``: encoder Dense, ``nn.scan``-stacked residual blocks, head.

    Parameter paths: ``encoder/{kernel,bias}``, ``blocks/dense/{kernel,bias}`` (leading layer axis
    of size ``depth``), ``head/{kernel,bias}``.
    """

    width: int = WIDTH
    depth: int = DEPTH
    out_dim: int = OUT_DIM

    @nn.compact
    def __call__(self, x):
        h = jnp.tanh(nn.Dense(self.width, name="encoder")(x))
        blocks = nn.scan(
            _Block, variable_axes={"params": 0}, split_rngs={"params": True}, length=self.depth
        )(self.width, name="blocks")
        h, _ = blocks(h, None)
        return nn.Dense(self.out_dim, name="head")(h)


def toy_init_params(rng: jax.Array, *, width: int = WIDTH, depth: int = DEPTH) -> Any:
    return ToyModel(width=width, depth=depth).init(rng, jnp.zeros((1, IN_DIM), jnp.float32))[
        "params"
    ]


def toy_loss_fn(
    params: Any, batch: dict, rng: jax.Array, *, width: int = WIDTH, depth: int = DEPTH
):
    """Mean squared error (a mean over the batch, so gradient accumulation is exact)."""
    del rng
    pred = ToyModel(width=width, depth=depth).apply({"params": params}, batch["x"])
    err = pred - batch["y"]
    loss = jnp.mean(jnp.square(err))
    return loss, {"mae": jnp.mean(jnp.abs(err))}


class ToyIterator:
    """Deterministic infinite batches ``{"x": (B, IN_DIM), "y": (B, OUT_DIM)}`` (float32).

    Batch ``i`` of the *global* stream is drawn from ``np.random.default_rng([seed, i])``; process
    ``p`` of ``n`` yields rows ``[p B / n, (p + 1) B / n)`` of it, so the global data is the same for
    any number of processes. ``get_state()`` / ``set_state()`` make it resumable (a JSON dict).

    Args:
      global_batch_size: rows of one global batch.
      nan_at: inject a NaN into ``x`` of this global batch index (tests of the non-finite guard).
    """

    def __init__(
        self,
        global_batch_size: int,
        *,
        seed: int = 0,
        process_index: int = 0,
        process_count: int = 1,
        nan_at: int | None = None,
    ):
        if global_batch_size % process_count:
            raise ValueError(
                f"ToyIterator: global_batch_size {global_batch_size} not divisible by process_count {process_count}"
            )
        self.global_batch_size = global_batch_size
        self.seed = seed
        self.process_index = process_index
        self.process_count = process_count
        self.nan_at = nan_at
        self._index = 0

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        rng = np.random.default_rng([self.seed, self._index])
        x = rng.normal(size=(self.global_batch_size, IN_DIM)).astype(np.float32)
        y = np.sin(x[:, :OUT_DIM] * 2.0).astype(np.float32)
        if self.nan_at == self._index:
            x[0, 0] = np.nan
        self._index += 1
        rows = self.global_batch_size // self.process_count
        sl = slice(self.process_index * rows, (self.process_index + 1) * rows)
        return {"x": x[sl], "y": y[sl]}

    def get_state(self) -> dict:
        return {"index": self._index, "seed": self.seed}

    def set_state(self, state: dict) -> None:
        if state.get("seed") != self.seed:
            raise ValueError(
                f"ToyIterator.set_state: state has seed {state.get('seed')}, iterator has {self.seed}"
            )
        self._index = int(state["index"])


def toy_stage_all(lr: float = 1e-2, **kw) -> StageConfig:
    """Everything trains in one group."""
    return StageConfig(name="all", rules=((".*", "all"),), groups={"all": {"lr": lr, **kw}})


def toy_stage_head_only(lr: float = 1e-2) -> StageConfig:
    """Encoder and blocks frozen (like FALCON's stage 1, which trains only the adapter)."""
    return StageConfig(
        name="head_only",
        rules=((r"encoder/.*", "backbone"), (r"blocks/.*", "backbone"), (r"head/.*", "head")),
        groups={"backbone": None, "head": {"lr": lr, "weight_decay": 0.01}},
    )


def toy_sharding(**kw):
    """FSDP for every toy parameter (threshold 0, the toy is tiny); the scan axis stays unsharded."""
    from falcon_jax.train.sharding import ShardingConfig

    return ShardingConfig(scanned=(r"blocks/.*",), fsdp_min_bytes=0, **kw)


def assert_trees_bitwise_equal(a: Any, b: Any, what: str = "tree") -> None:
    """Same structure, shapes, dtypes and bytes (NaN-safe, -0.0 != +0.0)."""
    sa, sb = jax.tree.structure(a), jax.tree.structure(b)
    if sa != sb:
        raise AssertionError(f"{what}: structures differ:\n{sa}\n{sb}")
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        x, y = np.asarray(jax.device_get(x)), np.asarray(jax.device_get(y))
        if x.shape != y.shape or x.dtype != y.dtype or x.tobytes() != y.tobytes():
            raise AssertionError(
                f"{what}{jax.tree_util.keystr(path)} differs: {x.dtype}{x.shape} vs {y.dtype}{y.shape}, "
                f"max |diff| {np.max(np.abs(x.astype(np.float64) - y.astype(np.float64))) if x.shape == y.shape else 'n/a'}"
            )
