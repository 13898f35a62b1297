"""MJX tabletop manipulation suite: vectorised envs, RGB-D rendering, scripted experts, RLDS export.

See docs/envs.md. Heavy imports (TensorFlow) happen only inside the collector's writer.
"""

from falcon_jax import versions as _versions

# Before MJX is imported: a mujoco release newer than its mujoco-mjx fails much later, deep in
# `mjx.put_model`, with an AttributeError that names neither package.
_versions.require(_versions.SIMULATOR, "falcon_jax.envs (the MJX tabletop suite)")

from falcon_jax.envs.env import (  # noqa: E402 (after the version check)
    CHAIN_LEN,
    ERR_BAD_TASK,
    ERR_BAD_VARIATION,
    ERR_NAN_ACTION,
    ERR_NAN_STATE,
    EnvConfig,
    Episode,
    State,
    TabletopEnv,
    make_env,
)
from falcon_jax.envs.registry import (  # noqa: E402
    ChainRule,
    Placement,
    Registry,
    TaskDef,
    default_registry,
)
from falcon_jax.envs.tasks import TASK_NAMES, VARIATION_NAMES, VARIATIONS, Variation  # noqa: E402

__all__ = [
    "CHAIN_LEN",
    "ERR_BAD_TASK",
    "ERR_BAD_VARIATION",
    "ERR_NAN_ACTION",
    "ERR_NAN_STATE",
    "EnvConfig",
    "Episode",
    "State",
    "TabletopEnv",
    "make_env",
    "ChainRule",
    "Placement",
    "Registry",
    "TaskDef",
    "default_registry",
    "TASK_NAMES",
    "VARIATION_NAMES",
    "VARIATIONS",
    "Variation",
]
