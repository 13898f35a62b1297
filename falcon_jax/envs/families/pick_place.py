"""pick_place: put A (a block or can) on the cloth of the named colour (a second cloth is present)."""

import jax.numpy as jnp

from falcon_jax.envs import chains as C
from falcon_jax.envs import scene as S
from falcon_jax.envs.descriptors import KIND_BLOCK, KIND_CAN
from falcon_jax.envs.programs import Program
from falcon_jax.envs.registry import ChainRule, TaskDef

ORDER = 20


def success(v):
    on_plate = jnp.all(jnp.abs(v.pa[:2] - v.plate_xy) < S.PLATE_HALF[0] - 0.008) & (
        v.bottom_a < 0.03
    )
    return on_plate & v.released


def expert(c):
    return c.pick_place(Program(), c.plate_xy, 2 * S.PLATE_HALF[2])


TASKS = (
    TaskDef(
        name="pick_place",
        templates=(
            "put the {a} on the {b} cloth",
            "place the {a} onto the {b} cloth",
            "move the {a} to the {b} cloth",
            "set the {a} down on the {b} cloth",
            "transfer the {a} onto the {b} cloth",
            "the {a} belongs on the {b} cloth",
        ),
        time_limit=110,
        a_kinds=(KIND_BLOCK, KIND_CAN),
        b_arg="cloth",
        success=success,
        expert=expert,
        chain=ChainRule(
            args=C.object_on_cloth,
            feasible=lambda v: v.fa & v.cloth_free,
            consumes_a=True,
            consumes_cloth=True,
            moves_a=lambda m: m.plate_xy,
            order=1,
        ),
    ),
)
