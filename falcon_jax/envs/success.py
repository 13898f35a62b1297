"""What a success predicate sees: :class:`SceneView`, the quantities every task family's test needs.

``TabletopEnv.predicates`` builds one view of a world and evaluates every registered family's
``TaskDef.success`` on it (registry order); ``TabletopEnv._evaluate`` picks the active subtask's
entry with the traced task id.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax


@dataclasses.dataclass(frozen=True)
class SubtaskObjects:
    """What both a success predicate and an expert program read of one world (no batch axis).

    pos (N_OBJ, 3): object positions. pa / ha, pb / hb (3,): A's and B's position and collision
    half extents (slot 0's where the task has no A / B). start_a (3,): A's position at the
    subtask's start. bottom_a (): height of A's bottom. drawer_opening (): metres out. plate_xy
    (2,): the target cloth's centre. tcp (3,): tool centre point. state: the full ``env.State``
    (for anything else). ``TabletopEnv.subtask_objects`` builds it.
    """

    pos: jax.Array
    pa: jax.Array
    ha: jax.Array
    pb: jax.Array
    hb: jax.Array
    start_a: jax.Array
    bottom_a: jax.Array
    drawer_opening: jax.Array
    plate_xy: jax.Array
    tcp: jax.Array
    state: Any


@dataclasses.dataclass(frozen=True)
class SceneView(SubtaskObjects):
    """One world's state as the success predicates read it: the :class:`SubtaskObjects` and

    held_a / released (): A is (not) held in the closed fingers. start_drawer (): the drawer's
    opening at the subtask's start. light / start_light (): lamp on now / at the start.
    """

    held_a: jax.Array
    released: jax.Array
    start_drawer: jax.Array
    light: jax.Array
    start_light: jax.Array
