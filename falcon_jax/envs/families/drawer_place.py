"""drawer_place: open the drawer, then put block A inside it (sub-goal ``drawer_opened``)."""

import jax.numpy as jnp

from falcon_jax.envs import chains as C
from falcon_jax.envs import scene as S
from falcon_jax.envs.descriptors import KIND_BLOCK
from falcon_jax.envs.families.drawer import OPEN_TARGET
from falcon_jax.envs.programs import Program
from falcon_jax.envs.registry import ChainRule, TaskDef

ORDER = 50


def success(v):
    ix, iy = S.DRAWER_INNER_HALF
    inner_cx = S.DRAWER_FRONT_X + 0.005 + ix - v.drawer_opening
    in_drawer = (
        (jnp.abs(v.pa[0] - inner_cx) < ix)
        & (jnp.abs(v.pa[1] - S.CABINET_CENTER[1]) < iy)
        & (v.bottom_a < S.DRAWER_BOTTOM_Z + 0.02)
    )
    return in_drawer & v.released


def expert(c):
    drawer_xy = jnp.array(
        [S.DRAWER_FRONT_X + 0.005 - c.drawer_opening + 0.065, S.CABINET_CENTER[1]]
    )
    return c.pick_place(c.drawer(Program(), OPEN_TARGET), drawer_xy, S.DRAWER_BOTTOM_Z)


TASKS = (
    TaskDef(
        name="drawer_place",
        templates=(
            "open the drawer and put the {a} inside",
            "open the drawer and place the {a} in it",
            "pull the drawer out and put the {a} in the drawer",
            "open the drawer, then drop the {a} into it",
            "unlock the drawer and put the {a} inside",
            "store the {a} in the drawer after opening it",
        ),
        time_limit=170,
        a_kinds=(KIND_BLOCK,),
        success=success,
        expert=expert,
        chain=ChainRule(
            args=C.each_block,
            feasible=lambda v: v.fa & ~v.drawer_open,
            drawer_after=True,
            consumes_a=True,
            order=4,
        ),
    ),
)
