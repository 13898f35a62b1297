"""Model-agnostic sharded training: optimiser stages, sharding, train step, loop, checkpoints.

A model plugs in with two functions, ``init_params(rng) -> params`` and
``loss_fn(params, batch, rng) -> (loss, metrics)``, plus a data iterator of numpy batches with
``get_state()`` / ``set_state()``. See docs/training_infra.md.
"""

from falcon_jax.train.checkpoints import (
    CheckpointConfig,
    Checkpointer,
    CheckpointMismatchError,
    ConfigMismatchError,
    LoadReport,
    ParamLoadError,
    ParamSource,
    Restored,
    check_resume_config,
    config_diff,
    load_params,
)
from falcon_jax.train.loop import LoopConfig, NonFiniteError, train_loop
from falcon_jax.train.metrics import PEAK_BF16_FLOPS, MetricWriter, peak_flops_per_device
from falcon_jax.train.optim import (
    FROZEN,
    GroupConfig,
    StageConfig,
    StageOptimizer,
    StageRulesError,
    assert_frozen_have_no_state,
    frozen_state_paths,
    label_params,
    make_optimizer,
    merge,
    partition,
    trainable_mask,
)
from falcon_jax.train.program import TrainProgram, build_program, state_shardings
from falcon_jax.train.run import RunResult, plain_config, run_training
from falcon_jax.train.sharding import (
    MeshConfig,
    ShardingConfig,
    batch_sharding,
    describe_shardings,
    make_global_batch,
    make_mesh,
    maybe_initialize_distributed,
    param_partition_specs,
    param_shardings,
)
from falcon_jax.train.step import LossFn, TrainState, init_state, make_train_step

__all__ = [
    "CheckpointConfig",
    "CheckpointMismatchError",
    "Checkpointer",
    "ConfigMismatchError",
    "FROZEN",
    "GroupConfig",
    "LoadReport",
    "LoopConfig",
    "LossFn",
    "MeshConfig",
    "MetricWriter",
    "NonFiniteError",
    "PEAK_BF16_FLOPS",
    "ParamLoadError",
    "ParamSource",
    "Restored",
    "RunResult",
    "ShardingConfig",
    "StageConfig",
    "StageOptimizer",
    "StageRulesError",
    "TrainProgram",
    "TrainState",
    "assert_frozen_have_no_state",
    "batch_sharding",
    "build_program",
    "check_resume_config",
    "config_diff",
    "describe_shardings",
    "frozen_state_paths",
    "init_state",
    "label_params",
    "load_params",
    "make_global_batch",
    "make_mesh",
    "make_optimizer",
    "make_train_step",
    "maybe_initialize_distributed",
    "merge",
    "param_partition_specs",
    "param_shardings",
    "partition",
    "peak_flops_per_device",
    "plain_config",
    "run_training",
    "state_shardings",
    "train_loop",
    "trainable_mask",
]
