"""push_left / push_right: push block A ≥ 8 cm along ±y without lifting it."""

import jax.numpy as jnp

from falcon_jax.envs import chains as C
from falcon_jax.envs.descriptors import KIND_BLOCK
from falcon_jax.envs.programs import CLOSE, OPEN, Program
from falcon_jax.envs.registry import ChainRule, Placement, TaskDef

ORDER = 70
PUSH_DISTANCE = 0.115  # how far the expert moves the block (success needs 8 cm)
PUSH_STEP = 0.012  # push pace: TCP target this far ahead per control step (m)
CHAIN_PUSH = 0.12  # the chain sampler's estimate of how far a push moves A (m)


def pushed(sign):
    """Success: A moved > 8 cm along sign·y, < 8 cm in x, never lifted 2 cm, and released."""

    def success(v):
        dy = v.pa[1] - v.start_a[1]
        moved = (dy > 0.08) if sign > 0 else (dy < -0.08)
        straight = (jnp.abs(v.pa[0] - v.start_a[0]) < 0.08) & (v.pa[2] < v.start_a[2] + 0.02)
        return moved & straight & v.released

    return success


def push_program(sign):
    """Expert: approach behind the block with closed fingers, then push at a steady pace while
    steering the pad onto the block's *current* centre line (a push off-centre turns and deflects
    the block), until the block has moved PUSH_DISTANCE; then back off upwards."""

    def expert(c):
        pa, ha, start_a, tcp, off = c.pa, c.ha, c.start_a, c.tcp, c.ex.grasp_offset
        w = jnp.maximum(ha[0], ha[1]) * 1.42  # half extent of a block turned by up to 45°
        push_z = start_a[2] - ha[2] + 0.03
        y0 = start_a[1] - sign * (w + 0.025)
        x0 = start_a[0] + off[0]
        moved = sign * (pa[1] - start_a[1]) >= PUSH_DISTANCE
        push_to = jnp.stack([pa[0] + off[0], tcp[1] + sign * PUSH_STEP, push_z])
        push_to = jnp.where(moved, tcp, push_to)
        prog = Program()
        prog.add(jnp.array([x0, y0, push_z + 0.08]), 0.0, CLOSE, tol=0.01, max_steps=30)
        prog.add(jnp.array([x0, y0, push_z]), 0.0, CLOSE, tol=0.006, max_steps=15)
        prog.add(push_to, 0.0, CLOSE, tol=0.004, max_steps=40)
        prog.add(
            jnp.stack([pa[0], pa[1] - sign * (w + 0.04), push_z + 0.1]),
            0.0,
            OPEN,
            tol=0.02,
            max_steps=12,
        )
        return prog

    return expert


def _rule(sign):
    return ChainRule(
        args=C.each_block,
        feasible=lambda v: v.fa & v.corridor_clear(sign),
        moves_a=lambda m: m.xy_a + sign * jnp.array([0.0, CHAIN_PUSH]),
        order=5,
    )


TASKS = (
    TaskDef(
        name="push_left",
        templates=(
            "push the {a} to the left",
            "slide the {a} left",
            "push the {a} left",
            "nudge the {a} towards the left",
            "shove the {a} leftwards",
            "move the {a} left without lifting it",
        ),
        time_limit=70,
        a_kinds=(KIND_BLOCK,),
        placement=Placement(push_dir=1.0),
        success=pushed(1.0),
        expert=push_program(1.0),
        chain=_rule(1.0),
    ),
    TaskDef(
        name="push_right",
        templates=(
            "push the {a} to the right",
            "slide the {a} right",
            "push the {a} right",
            "nudge the {a} towards the right",
            "shove the {a} rightwards",
            "move the {a} right without lifting it",
        ),
        time_limit=70,
        a_kinds=(KIND_BLOCK,),
        placement=Placement(push_dir=-1.0),
        success=pushed(-1.0),
        expert=push_program(-1.0),
        chain=_rule(-1.0),
    ),
)
