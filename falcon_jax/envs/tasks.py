"""Task families, language, colours and variation axes of the tabletop suite (static tables only).

The task families themselves are declared in ``falcon_jax/envs/families/`` and collected by
``registry.default_registry()``; this module exposes the default registry's names and tables
(``TASKS``, ``TASK_NAMES``, ``TASK_ID``, ``N_TASKS``, ``instruction_tables``, ``task_id``), the
descriptor vocabulary (``descriptors``) and the variation axes. Everything here is plain Python /
numpy computed once; the environment turns the tables into device arrays so one jitted ``reset``
serves a batch that mixes tasks, variations and instructions through traced integer ids.

Instruction ids: ``instructions()[i]`` is a string; ``instruction_index[t, p, a, b]`` maps task
``t``, paraphrase ``p`` (0–3 training templates, 4–5 held-out templates), object descriptor ``a``
and second argument ``b`` to an id (``-1`` where the combination does not exist). Descriptors are
``colour * len(OBJECT_KINDS) + kind``; for ``pick_place`` the second argument is a cloth colour.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from falcon_jax.envs.descriptors import (  # noqa: F401 (re-exported: the suite's vocabulary)
    COLOR_RGB,
    COLORS,
    KIND_BLOCK,
    KIND_BOTTLE,
    KIND_BRICK,
    KIND_CAN,
    N_DESC,
    N_KINDS,
    N_PARAPHRASES,
    N_SEEN_COLORS,
    N_TRAIN_PARAPHRASES,
    UNSEEN_SHAPE,
    describe,
)
from falcon_jax.envs.registry import TaskDef, default_registry  # noqa: F401 (re-exported)

# --- task families (the default registry, in id order) --------------------------------------------
_REGISTRY = default_registry()
TASKS: tuple[TaskDef, ...] = _REGISTRY.tasks
TASK_NAMES = _REGISTRY.names
TASK_ID = _REGISTRY.ids
N_TASKS = _REGISTRY.n
MAX_TIME_LIMIT = _REGISTRY.max_time_limit


def instruction_tables() -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Returns (instructions, index (N_TASKS, N_PARAPHRASES, N_DESC, N_DESC) int32, held_out (N,) bool)
    of the default registry. Identical strings produced by different tasks share one id.
    """
    return _REGISTRY.instruction_tables


def task_id(task) -> int:
    """Task name or id → id in the default registry, with a clear error for anything unknown."""
    return _REGISTRY.task_id(task)


# --- variation axes ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variation:
    """Values of every variation axis for one episode.

    scale: multiplier of the task objects' size (A and B). support: height (m) of the pedestal
    under A (0 = none). unseen_colors: A and B take the unseen colours (pink, cyan, white).
    unseen_shape: A is a brick instead of a block / a bottle instead of a can. table: table-top
    texture (0 wood = training; 1 blue cloth, 2 green felt, 3 marble = unseen backgrounds).
    distractors: number of extra objects (0–3). held_out_paraphrase: instruction from the held-out
    templates. camera: perturb the side camera pose (±2 cm, ±2°).
    """

    scale: float = 1.0
    support: float = 0.0
    unseen_colors: bool = False
    unseen_shape: bool = False
    table: int = 0
    distractors: int = 1
    held_out_paraphrase: bool = False
    camera: bool = False

    def __post_init__(self):
        if not 0.5 <= self.scale <= 1.5:
            raise ValueError(f"Variation.scale must be in [0.5, 1.5], got {self.scale}")
        if not 0.0 <= self.support <= 0.08:
            raise ValueError(f"Variation.support must be in [0, 0.08] m, got {self.support}")
        if self.table not in range(4):
            raise ValueError(f"Variation.table must be 0..3, got {self.table}")
        if self.distractors not in range(4):
            raise ValueError(f"Variation.distractors must be 0..3, got {self.distractors}")

    def as_array(self) -> np.ndarray:
        return np.array(
            [
                self.scale,
                self.support,
                self.unseen_colors,
                self.unseen_shape,
                self.table,
                self.distractors,
                self.held_out_paraphrase,
                self.camera,
            ],
            np.float32,
        )


VARIATIONS: dict[str, Variation] = {
    "default": Variation(),
    "scale_small": Variation(scale=0.75),  # 3 cm blocks (the paper's "smaller block")
    "scale_large": Variation(scale=1.25),  # 5 cm blocks
    "height_3cm": Variation(support=0.03),
    "height_6cm": Variation(support=0.06),  # the paper's "two 3 cm blocks below the cup"
    "unseen_color": Variation(unseen_colors=True),
    "unseen_shape": Variation(unseen_shape=True),
    "unseen_object": Variation(unseen_colors=True, unseen_shape=True),
    "background_1": Variation(table=1),
    "background_2": Variation(table=2),
    "background_3": Variation(table=3),
    "no_distractors": Variation(distractors=0),
    "clutter": Variation(distractors=3),
    "paraphrase": Variation(held_out_paraphrase=True),
    "camera": Variation(camera=True),
}
VARIATION_NAMES = tuple(VARIATIONS)
VARIATION_ID = {n: i for i, n in enumerate(VARIATION_NAMES)}
VARIATION_TABLE = np.stack([v.as_array() for v in VARIATIONS.values()])  # (N_VARIATIONS, 8)
(AX_SCALE, AX_SUPPORT, AX_COLORS, AX_SHAPE, AX_TABLE, AX_DISTRACTORS, AX_PARAPHRASE, AX_CAMERA) = (
    range(8)
)


def variation_id(variation) -> int:
    if isinstance(variation, str):
        if variation not in VARIATION_ID:
            raise ValueError(
                f"unknown variation {variation!r}; expected one of {', '.join(VARIATION_NAMES)}"
            )
        return VARIATION_ID[variation]
    v = int(variation)
    if not 0 <= v < len(VARIATION_NAMES):
        raise ValueError(f"variation id must be in [0, {len(VARIATION_NAMES)}), got {v}")
    return v
