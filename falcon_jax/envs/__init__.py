"""MJX tabletop manipulation suite: vectorised envs, RGB-D rendering, scripted experts, RLDS export.

See docs/envs.md. Heavy imports (TensorFlow) happen only inside the collector's writer.
"""

from falcon_jax.envs.env import (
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
from falcon_jax.envs.tasks import TASK_NAMES, VARIATION_NAMES, VARIATIONS, Variation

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
    "TASK_NAMES",
    "VARIATION_NAMES",
    "VARIATIONS",
    "Variation",
]
