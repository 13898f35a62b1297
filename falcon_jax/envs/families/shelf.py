"""shelf_top / shelf_bottom: place A (a block or can) on the stepped shelf's high / low tier."""

import jax.numpy as jnp

from falcon_jax.envs import chains as C
from falcon_jax.envs import scene as S
from falcon_jax.envs.descriptors import KIND_BLOCK, KIND_CAN
from falcon_jax.envs.programs import Program
from falcon_jax.envs.registry import ChainRule, TaskDef

ORDER = 60


def on_tier(tier):
    """Success: A resting on ``tier`` (scene.SHELF_HIGH / SHELF_LOW) and released."""

    def success(v):
        x0, x1 = tier["x"]
        on = (
            (v.pa[0] > x0 + 0.005)
            & (v.pa[0] < x1 - 0.005)
            & (jnp.abs(v.pa[1] - S.SHELF_Y) < S.SHELF_HALF_Y - 0.005)
            & (jnp.abs(v.bottom_a - tier["top"]) < 0.015)
        )
        return on & v.released

    return success


def place_on(tier):
    """Expert: carry A to the middle of ``tier`` and set it down."""

    def expert(c):
        target = jnp.array([(tier["x"][0] + tier["x"][1]) / 2, S.SHELF_Y])
        return c.pick_place(Program(), target, tier["top"])

    return expert


def _shelf_task(name, tier, templates):
    """A (a block or can) set down on ``tier``; any object may be next in a chain."""
    return TaskDef(
        name=name,
        templates=templates,
        time_limit=120,
        a_kinds=(KIND_BLOCK, KIND_CAN),
        success=on_tier(tier),
        expert=place_on(tier),
        chain=ChainRule(args=C.each_object, feasible=lambda v: v.fa, consumes_a=True, order=3),
    )


TASKS = (
    _shelf_task(
        "shelf_top",
        S.SHELF_HIGH,
        (
            "place the {a} on the top shelf",
            "put the {a} on the top shelf",
            "move the {a} onto the top shelf",
            "set the {a} on the high shelf",
            "position the {a} on the upper shelf",
            "lift the {a} up onto the highest level of the shelf",
        ),
    ),
    _shelf_task(
        "shelf_bottom",
        S.SHELF_LOW,
        (
            "place the {a} on the bottom shelf",
            "put the {a} on the bottom shelf",
            "move the {a} onto the bottom shelf",
            "set the {a} on the low shelf",
            "put the {a} on the lower shelf",
            "position the {a} on the lowest level of the shelf",
        ),
    ),
)
