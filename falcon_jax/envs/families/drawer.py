"""open_drawer / close_drawer: pull the drawer out by its knob / push it shut."""

from falcon_jax.envs import chains as C
from falcon_jax.envs.programs import Program
from falcon_jax.envs.registry import ChainRule, Placement, TaskDef

ORDER = 40
OPEN_TARGET = 0.145  # m out (success needs > 10 cm)
CLOSE_TARGET = -0.004  # slightly past closed, so the drawer ends fully in


def opened(v):
    return (v.drawer_opening > 0.10) & (v.drawer_opening - v.start_drawer > 0.05)


def closed(v):
    return (v.drawer_opening < 0.025) & (v.start_drawer - v.drawer_opening > 0.05)


TASKS = (
    TaskDef(
        name="open_drawer",
        templates=(
            "open the drawer",
            "pull the drawer open",
            "slide the drawer out",
            "pull out the drawer",
            "unlock the drawer",
            "get the drawer open",
        ),
        time_limit=70,
        a_kinds=(),
        success=opened,
        expert=lambda c: c.drawer(Program(), OPEN_TARGET),
        chain=ChainRule(
            args=C.no_args, feasible=lambda v: ~v.drawer_open, drawer_after=True, order=0
        ),
    ),
    TaskDef(
        name="close_drawer",
        templates=(
            "close the drawer",
            "push the drawer shut",
            "slide the drawer in",
            "push in the drawer",
            "shut the drawer",
            "put the drawer back in",
        ),
        time_limit=70,
        a_kinds=(),
        placement=Placement(drawer_opening=(0.12, 0.15)),
        success=closed,
        expert=lambda c: c.drawer(Program(), CLOSE_TARGET),
        chain=ChainRule(
            args=C.no_args, feasible=lambda v: v.drawer_open, drawer_after=False, order=0
        ),
    ),
)
