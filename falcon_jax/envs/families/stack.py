"""stack: set block A centred on top of block B and let go."""

import jax.numpy as jnp

from falcon_jax.envs import chains as C
from falcon_jax.envs.descriptors import KIND_BLOCK
from falcon_jax.envs.programs import Program
from falcon_jax.envs.registry import ChainRule, TaskDef

ORDER = 30


def success(v):
    stack_xy = jnp.all(jnp.abs(v.pa[:2] - v.pb[:2]) < 0.8 * jnp.minimum(v.hb[0], v.hb[1]) + 0.004)
    stacked = stack_xy & (jnp.abs(v.bottom_a - (v.pb[2] + v.hb[2])) < 0.015)
    return stacked & v.released


def expert(c):
    return c.pick_place(Program(), c.pb[:2], c.pb[2] + c.hb[2])


TASKS = (
    TaskDef(
        name="stack",
        templates=(
            "stack the {a} on the {b}",
            "put the {a} on top of the {b}",
            "place the {a} onto the {b}",
            "stack the {a} on top of the {b}",
            "build a tower with the {a} above the {b}",
            "set the {a} on the {b} to make a stack",
        ),
        time_limit=110,
        a_kinds=(KIND_BLOCK,),
        b_arg="block",
        success=success,
        expert=expert,
        chain=ChainRule(
            args=C.block_pairs,
            feasible=lambda v: v.fa & v.fb,
            consumes_a=True,
            consumes_b=True,
            order=2,
        ),
    ),
)
