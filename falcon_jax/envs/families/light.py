"""light_on / light_off: press the button that toggles the lamp (starting from off / on)."""

import jax.numpy as jnp

from falcon_jax.envs import chains as C
from falcon_jax.envs import scene as S
from falcon_jax.envs.programs import CLOSE, Program
from falcon_jax.envs.registry import ChainRule, Placement, TaskDef

ORDER = 80


def press_button(c):
    """Expert: closed fingers above the button, press its cap down, back off."""
    bx, by = S.BUTTON_XY
    cap_top = 2 * S.BUTTON_BASE_HALF[2] + 2 * S.BUTTON_CAP_HALF[2]
    press_z = cap_top - 0.0115 + 0.026
    prog = Program()
    prog.add(jnp.array([bx, by, press_z + 0.06]), 0.0, CLOSE, tol=0.008, max_steps=30)
    prog.add(jnp.array([bx, by, press_z]), 0.0, CLOSE, tol=0.003, hold=1, max_steps=10)
    prog.add(jnp.array([bx, by, press_z + 0.08]), 0.0, CLOSE, tol=0.02, max_steps=12)
    return prog


def _switch_task(name, templates, *, turns_on: bool):
    """Press the button once to bring the lamp from the other state into ``turns_on``'s."""

    def wanted(light):  # the lamp as this task leaves it: on for light_on, off for light_off
        return light if turns_on else ~light

    return TaskDef(
        name=name,
        templates=templates,
        time_limit=50,
        a_kinds=(),
        placement=Placement(light=not turns_on),
        success=lambda v: wanted(v.light) & ~wanted(v.start_light),
        expert=press_button,
        chain=ChainRule(
            args=C.no_args, feasible=lambda v: ~wanted(v.light), light_after=turns_on, order=0
        ),
    )


TASKS = (
    _switch_task(
        "light_on",
        (
            "turn on the light",
            "switch the light on",
            "press the button to turn on the light",
            "turn the lamp on",
            "make the lamp glow",
            "light up the lamp",
        ),
        turns_on=True,
    ),
    _switch_task(
        "light_off",
        (
            "turn off the light",
            "switch the light off",
            "press the button to turn off the light",
            "turn the lamp off",
            "make the lamp go dark",
            "switch off the lamp",
        ),
        turns_on=False,
    ),
)
