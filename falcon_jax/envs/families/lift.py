"""lift: grasp A (a block or can) and hold it ≥ 5 cm above its start. Not part of chains."""

from falcon_jax.envs.descriptors import KIND_BLOCK, KIND_CAN
from falcon_jax.envs.programs import Program
from falcon_jax.envs.registry import TaskDef

ORDER = 10


def success(v):
    return (v.pa[2] - v.start_a[2] > 0.05) & v.held_a


def expert(c):
    return c.pick_place(Program(), c.pa[:2], 0.0, lift_only=True)


TASKS = (
    TaskDef(
        name="lift",
        templates=(
            "lift the {a}",
            "pick up the {a}",
            "grasp the {a} and lift it",
            "raise the {a} off the table",
            "hold the {a} up in the air",
            "take the {a} and hold it up",
        ),
        time_limit=60,
        a_kinds=(KIND_BLOCK, KIND_CAN),
        success=success,
        expert=expert,
    ),
)
