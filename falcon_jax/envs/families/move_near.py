"""move_near: put A (a block or can) within 10 cm of B (any object); they start > 17 cm apart."""

import jax.numpy as jnp

from falcon_jax.envs import chains as C
from falcon_jax.envs import scene as S
from falcon_jax.envs.descriptors import KIND_BLOCK, KIND_CAN
from falcon_jax.envs.programs import Program
from falcon_jax.envs.registry import ChainRule, Placement, TaskDef

ORDER = 90
NEAR_GAP = 0.075  # the expert sets A down this far (m, centre to centre) from B, on A's side


def success(v):
    near = (jnp.linalg.norm(v.pa[:2] - v.pb[:2]) < 0.10) & (v.bottom_a < 0.03)
    return near & v.released


def expert(c):
    away = c.start_a[:2] - c.pb[:2]
    near_xy = c.pb[:2] + NEAR_GAP * away / (jnp.linalg.norm(away) + 1e-6)
    near_xy = jnp.clip(
        near_xy,
        jnp.array([S.WORK_X[0], S.WORK_Y[0]]) - 0.03,
        jnp.array([S.WORK_X[1], S.WORK_Y[1]]) + 0.03,
    )
    return c.pick_place(Program(), near_xy, 0.0)


def _moved_next_to_b(m):
    return m.xy_b + NEAR_GAP * (m.xy_a - m.xy_b) / (jnp.linalg.norm(m.xy_a - m.xy_b) + 1e-6)


TASKS = (
    TaskDef(
        name="move_near",
        templates=(
            "move the {a} near the {b}",
            "put the {a} next to the {b}",
            "place the {a} close to the {b}",
            "bring the {a} near the {b}",
            "position the {a} beside the {b}",
            "the {a} should end up next to the {b}",
        ),
        time_limit=110,
        a_kinds=(KIND_BLOCK, KIND_CAN),
        b_arg="object",
        placement=Placement(b_min_distance=0.17),
        success=success,
        expert=expert,
        chain=ChainRule(
            args=C.object_pairs,
            feasible=lambda v: v.fa & v.fb & v.far_ab,
            moves_a=_moved_next_to_b,
            order=6,
        ),
    ),
)
