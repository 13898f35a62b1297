"""A stage compiled for a mesh: sharded state creation and the jitted, donated train step.

Order of operations (big_vision / openpi): ``jax.eval_shape`` of the state -> shardings from rules
-> ``jax.jit(init, out_shardings=...)`` so every array is born on its devices (no host copy of a
full model ever exists) -> ``jax.jit(step, in_shardings, out_shardings, donate_argnums=0)``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding

from falcon_jax.train import optim
from falcon_jax.train import sharding as sharding_lib
from falcon_jax.train.optim import StageConfig, StageOptimizer
from falcon_jax.train.step import LossFn, TrainState, init_state, make_train_step

InitParamsFn = Callable[[jax.Array], Any]
# XLA options of the init programs on the CPU backend (build_program says why).
INIT_CPU_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


def _params_and_state_keys(rng: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The parameter and train-state keys of ``rng`` (raw uint32 key data or a typed key): every
    init program derives them this way, so a completed tree matches ``init(rng)``."""
    key = jax.random.wrap_key_data(rng) if rng.dtype == jnp.uint32 else rng
    params_key, state_key = jax.random.split(key)
    return params_key, state_key


def _with_sharding(abstract: Any, shardings: Any) -> Any:
    return jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings
    )


def state_shardings(
    abstract_state: TrainState, mesh: Mesh, config: sharding_lib.ShardingConfig
) -> TrainState:
    """Shardings of every leaf of a train state (params by rules, the rest mirrors the params)."""
    params = sharding_lib.param_shardings(abstract_state.params, mesh, config)
    repl = sharding_lib.replicated(mesh)
    return TrainState(
        step=repl,
        params=params,
        opt_state=sharding_lib.shardings_like(
            abstract_state.opt_state, abstract_state.params, params, mesh
        ),
        ema=(
            None
            if abstract_state.ema is None
            else sharding_lib.shardings_like(
                abstract_state.ema, abstract_state.params, params, mesh
            )
        ),
        rng=repl,
    )


@dataclasses.dataclass(frozen=True)
class TrainProgram:
    """Everything compiled for one stage on one mesh.

    Attributes:
      mesh: the device mesh.
      optimizer: the stage's :class:`~falcon_jax.train.optim.StageOptimizer`.
      abstract_state: ``ShapeDtypeStruct`` tree of the train state, each leaf carrying its target
        sharding (what checkpoints restore into).
      state_shardings: the shardings alone (a ``TrainState`` of ``NamedSharding``).
      batch_sharding: the sharding of every batch leaf (leading axis over ``("data", "fsdp")``).
      init: ``rng -> TrainState``, jitted, born sharded (fresh parameters from ``init_params``).
      init_from_params: ``(params, rng) -> TrainState``, jitted; the params (e.g. loaded from
        another stage) are donated and cast to the stage's dtypes; fresh optimizer state. A
        ``jax.ShapeDtypeStruct`` leaf (a parameter no source held) gets the value ``init(rng)``
        gives it; the random init of the given leaves is never computed (one program per set of
        missing leaves).
      step: ``(state, global_batch) -> (state, metrics)``, jitted, state donated.
    """

    mesh: Mesh
    optimizer: StageOptimizer
    abstract_state: TrainState
    state_shardings: TrainState
    batch_sharding: NamedSharding
    init: Callable[[jax.Array], TrainState]
    init_from_params: Callable[[Any, jax.Array], TrainState]
    step: Callable[[TrainState, Mapping[str, jax.Array]], tuple[TrainState, dict]]

    def global_batch(self, local_batch: Mapping[str, Any]) -> dict:
        """This process's numpy batch -> global arrays with :attr:`batch_sharding`."""
        return sharding_lib.make_global_batch(local_batch, self.mesh)

    def describe(self, print_fn=print) -> str:
        """Dry-run table of the whole train state (params, optimizer state, EMA); allocates nothing."""
        return sharding_lib.describe_shardings(
            self.abstract_state,
            self.state_shardings,
            title=f"train state of stage {self.optimizer.stage.name!r} on mesh {dict(self.mesh.shape)}",
            print_fn=print_fn,
        )


def build_program(
    init_params: InitParamsFn,
    loss_fn: LossFn,
    stage: StageConfig,
    mesh: Mesh,
    sharding: sharding_lib.ShardingConfig | None = None,
) -> TrainProgram:
    """Compiles a stage for ``mesh``.

    Args:
      init_params: ``rng -> params`` (e.g. ``lambda k: model.init(k, example)["params"]``); only
        ever traced (``eval_shape``) or run under ``jit`` with sharded outputs.
      loss_fn: ``(params, batch, rng) -> (scalar loss, dict of scalar metrics)``.
      stage: which parameters train and how.
      mesh: from :func:`falcon_jax.train.sharding.make_mesh`.
      sharding: parameter sharding rules (default: automatic FSDP for everything).
    """
    sharding = sharding or sharding_lib.ShardingConfig()
    # Raw key data of the default PRNG implementation ((2,) for threefry, (4,) for rbg).
    rng_shape = jax.eval_shape(lambda: jax.random.key_data(jax.random.key(0)))
    abstract_params = jax.eval_shape(
        lambda rng: init_params(jax.random.wrap_key_data(rng)), rng_shape
    )
    optimizer = optim.make_optimizer(stage, abstract_params)

    def init_fn(rng):
        params_key, state_key = _params_and_state_keys(rng)
        return init_state(init_params(params_key), optimizer, state_key)

    abstract = jax.eval_shape(init_fn, rng_shape)
    shardings = state_shardings(abstract, mesh, sharding)
    repl = sharding_lib.replicated(mesh)
    batch_sharding = sharding_lib.batch_sharding(mesh)
    param_shardings, params_def = jax.tree.flatten(shardings.params)
    # The init programs run once. On the CPU backend LLVM's default -O2 spends most of their
    # compile on the unrolled threefry rounds of every draw (a micro FALCON: 24 s at -O2, 10 s at
    # -O1, the parameters bitwise the same); accelerator backends keep their defaults.
    init_options = INIT_CPU_COMPILER_OPTIONS if mesh.devices.flat[0].platform == "cpu" else None

    @functools.cache
    def completing_init(missing: frozenset[int]):
        """The jitted ``(given leaves, rng) -> TrainState`` for the leaf indices ``missing``."""

        def fn(given, rng):
            params_key, state_key = _params_and_state_keys(rng)
            # Only the missing leaves' draws survive: XLA removes the unused rest.
            fresh = params_def.flatten_up_to(init_params(params_key)) if missing else None
            given = iter(given)
            leaves = [
                fresh[i] if i in missing else next(given) for i in range(params_def.num_leaves)
            ]
            return init_state(params_def.unflatten(leaves), optimizer, state_key)

        given_shardings = [s for i, s in enumerate(param_shardings) if i not in missing]
        return jax.jit(
            fn,
            in_shardings=(given_shardings, repl),
            out_shardings=shardings,
            donate_argnums=0,
            compiler_options=init_options,
        )

    def init_from_params(params, rng):
        try:
            leaves = params_def.flatten_up_to(params)
        except (ValueError, TypeError) as e:
            raise ValueError(
                f"init_from_params: the params do not have the stage's parameter tree: {e}"
            ) from None
        missing = frozenset(i for i, x in enumerate(leaves) if isinstance(x, jax.ShapeDtypeStruct))
        given = [x for i, x in enumerate(leaves) if i not in missing]
        return completing_init(missing)(given, rng)

    return TrainProgram(
        mesh=mesh,
        optimizer=optimizer,
        abstract_state=_with_sharding(abstract, shardings),
        state_shardings=shardings,
        batch_sharding=batch_sharding,
        init=jax.jit(
            init_fn, in_shardings=repl, out_shardings=shardings, compiler_options=init_options
        ),
        init_from_params=init_from_params,
        step=jax.jit(
            make_train_step(loss_fn, optimizer, mesh=mesh),
            in_shardings=(shardings, batch_sharding),
            out_shardings=(shardings, repl),
            donate_argnums=0,
        ),
    )
