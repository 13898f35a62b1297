"""The task registry: one :class:`TaskDef` per task family, and every per-task table derived from it.

A task family is declared once, in its own module under ``falcon_jax/envs/families/`` (see
docs/envs.md, "Adding a task family"): its language templates, time limit and object kinds, how
reset places its scene (:class:`Placement`), its success predicate, its expert program and its
chain rule (:class:`ChainRule`). :func:`default_registry` collects those modules in ``ORDER``;
a task's id is its position in the registry. The environment, the expert, the chain sampler and
the instruction table read everything task-specific from a :class:`Registry`, as per-task arrays
indexed by the (possibly traced) task id, so one compiled ``reset`` / ``step`` serves a batch that
mixes tasks.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from falcon_jax.envs import descriptors as D
from falcon_jax.envs import scene as S

if TYPE_CHECKING:  # the callables' argument types (no import cycle at run time)
    import jax

    from falcon_jax.envs.chains import ChainMove, ChainObjects, ChainView
    from falcon_jax.envs.programs import ExpertContext, Program
    from falcon_jax.envs.success import SceneView

B_ARGS = (None, "block", "object", "cloth")  # index = the code in Registry.b_arg
PUSH_START_Y_MAX = 0.06  # a block to be pushed by 12 cm starts at most this far along the push (m)


@dataclasses.dataclass(frozen=True)
class Placement:
    """How ``reset`` lays out a task's scene beyond what every task gets (A, B, distractors).

    push_dir: +1 / -1: A is pushed along +y / -y, so it starts with room on that side (its y at
    most ``PUSH_START_Y_MAX`` along the push), the push corridor is kept free of other items and
    the support-height pedestal becomes a slab along the push; 0: none.
    b_min_distance: B starts at least this far (m, xy) from A (0: only the usual clearance).
    drawer_opening: (min, max) initial drawer opening (m), drawn uniformly; None: closed.
    light: initial lamp state; None: random.
    """

    push_dir: float = 0.0
    b_min_distance: float = 0.0
    drawer_opening: tuple[float, float] | None = None
    light: bool | None = None

    def __post_init__(self):
        if self.push_dir not in (-1.0, 0.0, 1.0):
            raise ValueError(f"Placement.push_dir must be -1, 0 or +1, got {self.push_dir}")
        if self.b_min_distance < 0:
            raise ValueError(f"Placement.b_min_distance must be >= 0 m, got {self.b_min_distance}")
        if self.drawer_opening is not None:
            lo, hi = self.drawer_opening
            if not 0.0 <= lo <= hi <= S.DRAWER_TRAVEL:
                raise ValueError(
                    f"Placement.drawer_opening must satisfy 0 <= min <= max <= {S.DRAWER_TRAVEL} m"
                    f" (the drawer's travel), got {self.drawer_opening}"
                )

    @property
    def a_y_range(self) -> tuple[float, float]:
        """(min, max) y of A's start position."""
        if self.push_dir > 0:
            return (S.WORK_Y[0], PUSH_START_Y_MAX)
        if self.push_dir < 0:
            return (-PUSH_START_Y_MAX, S.WORK_Y[1])
        return (S.WORK_Y[0], S.WORK_Y[1])


@dataclasses.dataclass(frozen=True, kw_only=True)
class ChainRule:
    """How a family takes part in long-horizon chains (``TabletopEnv.reset_chain``).

    The chain sampler rolls an abstract scene forward (drawer open, light on, which objects and
    cloths are still free, approximate object xy; see ``chains.ChainView``).

    args: the chain scene's objects → the (obj_a, obj_b, plate) argument rows this family offers
      (``chains`` has the usual generators: ``no_args``, ``each_object``, ``block_pairs``, ...).
    feasible: ChainView → (K,) or () bool: which candidate rows may run now.
    drawer_after / light_after: the drawer / lamp state after the subtask (None: unchanged).
    consumes_a / consumes_b / consumes_cloth: A / B / the cloth are no longer free afterwards.
    moves_a: ChainMove → (2,) A's approximate xy afterwards (None: where it was).
    order: where this family's rows sit in the candidate table (ties: registry order). The
      sampler draws one categorical over that table, so this only fixes which seed gives which
      chain; new families keep the default (after every existing one).
    """

    args: Callable[[ChainObjects], Sequence[tuple[int, int, int]]]
    feasible: Callable[[ChainView], jax.Array]
    drawer_after: bool | None = None
    light_after: bool | None = None
    consumes_a: bool = False
    consumes_b: bool = False
    consumes_cloth: bool = False
    moves_a: Callable[[ChainMove], jax.Array] | None = None
    order: int = 1000


@dataclasses.dataclass(frozen=True, kw_only=True)
class TaskDef:
    """One task family.

    name: the task's name (``env.task_names``). templates: N_PARAPHRASES instruction templates
    ({a} the manipulated object, {b} the reference); the last two are held out. time_limit: 10 Hz
    control steps. a_kinds: seen kinds A may take (``()`` = no object argument). b_arg: what B
    is: None, "block" (a block or brick), "object" (any object) or "cloth" (a cloth colour; the two
    cloths are then placed and cloth 0 is the target). placement: see :class:`Placement`.
    success: SceneView → () bool, judged against the subtask's start references.
    expert: ExpertContext → Program, the scripted expert's waypoint program.
    chain: see :class:`ChainRule`; None: never part of a chain.
    """

    name: str
    templates: tuple[str, ...]
    time_limit: int
    a_kinds: tuple[int, ...]
    b_arg: str | None = None
    placement: Placement = Placement()
    success: Callable[[SceneView], jax.Array]
    expert: Callable[[ExpertContext], Program]
    chain: ChainRule | None = None

    def __post_init__(self):
        where = f"TaskDef {self.name!r}"
        if not self.name.isidentifier():
            raise ValueError(f"{where}: name must be a Python identifier")
        if len(self.templates) != D.N_PARAPHRASES:
            raise ValueError(
                f"{where}: expected {D.N_PARAPHRASES} templates (the last "
                f"{D.N_PARAPHRASES - D.N_TRAIN_PARAPHRASES} held out), got {len(self.templates)}"
            )
        if self.time_limit <= 0:
            raise ValueError(
                f"{where}: time_limit must be > 0 control steps, got {self.time_limit}"
            )
        if not set(self.a_kinds) <= set(D.UNSEEN_SHAPE) or len(set(self.a_kinds)) != len(
            self.a_kinds
        ):
            raise ValueError(
                f"{where}: a_kinds must be distinct seen kinds {sorted(D.UNSEEN_SHAPE)}, "
                f"got {self.a_kinds}"
            )
        if self.b_arg not in B_ARGS:
            raise ValueError(f"{where}: b_arg must be one of {B_ARGS}, got {self.b_arg!r}")
        if self.b_arg in ("block", "object") and not self.a_kinds:
            raise ValueError(f"{where}: a reference object B needs an object A (a_kinds)")
        for t in self.templates:
            if ("{a}" in t) != bool(self.a_kinds) or ("{b}" in t) != (self.b_arg is not None):
                raise ValueError(
                    f"{where}: template {t!r} must name {{a}} iff a_kinds and {{b}} iff b_arg"
                )
        if not callable(self.success) or not callable(self.expert):
            raise ValueError(f"{where}: success and expert must be callables")

    @property
    def chainable(self) -> bool:
        return self.chain is not None


class Registry:
    """An ordered set of task families; task id = position. Immutable; see :meth:`with_task`."""

    def __init__(self, tasks: Sequence[TaskDef]):
        tasks = tuple(tasks)
        if not tasks:
            raise ValueError("a Registry needs at least one TaskDef")
        names = [t.name for t in tasks]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"task names registered twice: {dup}")
        self.tasks = tasks
        self.names = tuple(names)
        self.ids = {n: i for i, n in enumerate(names)}
        self.n = len(tasks)
        self.max_time_limit = max(t.time_limit for t in tasks)

    def with_task(self, task: TaskDef) -> Registry:
        """A new registry with ``task`` appended (id ``self.n``; existing ids unchanged)."""
        return Registry(self.tasks + (task,))

    def task_id(self, task) -> int:
        """Task name or id → id, with a clear error for anything unknown."""
        if isinstance(task, str):
            if task not in self.ids:
                raise ValueError(f"unknown task {task!r}; expected one of {', '.join(self.names)}")
            return self.ids[task]
        t = int(task)
        if not 0 <= t < self.n:
            raise ValueError(f"task id must be in [0, {self.n}), got {t}")
        return t

    # --- per-task tables (numpy, indexed by task id) ----------------------------------------------
    def table(self, fn: Callable[[TaskDef], object], dtype) -> np.ndarray:
        """(n_tasks, ...) array of ``fn(task)`` in registry order."""
        return np.asarray([fn(t) for t in self.tasks], dtype)

    @functools.cached_property
    def instruction_tables(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        """(instructions, index (n_tasks, N_PARAPHRASES, N_DESC, N_DESC) int32, held_out (N,) bool).

        ``index[t, p, a, b]``: id of task t's paraphrase p with descriptor a and second argument b
        (-1 where the combination does not exist). Identical strings share one id.
        """
        strings: list[str] = []
        ids: dict[str, int] = {}
        held: list[bool] = []
        index = np.full((self.n, D.N_PARAPHRASES, D.N_DESC, D.N_DESC), -1, np.int32)
        for t, task in enumerate(self.tasks):
            for p, template in enumerate(task.templates):
                for a in _a_values(task):
                    for b in _b_values(task):
                        text = template.format(
                            a=D.describe(a) if task.a_kinds else "",
                            b=(
                                D.COLORS[b]
                                if task.b_arg == "cloth"
                                else D.describe(b)
                                if task.b_arg
                                else ""
                            ),
                        )
                        if text not in ids:
                            ids[text] = len(strings)
                            strings.append(text)
                            held.append(p >= D.N_TRAIN_PARAPHRASES)
                        index[t, p, a, b] = ids[text]
        return tuple(strings), index, np.array(held)

    def chain_family_mask(self, families: Sequence[str] | None = None) -> np.ndarray:
        """(n,) bool: the families a chain may draw sub-tasks from (``None``: every chainable one).

        Raises:
          ValueError: a name that is no family of this registry, or a family without a chain rule.
        """
        chainable = [t.name for t in self.tasks if t.chain is not None]
        if families is None:
            families = chainable
        unknown = [f for f in families if f not in self.names]
        if unknown:
            raise ValueError(f"chain families {unknown} are not task families; known: {self.names}")
        unchained = [f for f in families if f not in chainable]
        if unchained:
            raise ValueError(
                f"task families {unchained} take no part in chains; chainable: {chainable}"
            )
        if not families:
            raise ValueError("chain families: expected at least one family, got none")
        return np.array([t.name in families for t in self.tasks])

    def chain_candidates(self, objects: ChainObjects) -> np.ndarray:
        """(K, 4) every (task, obj_a, obj_b, plate) a chain may contain: the chainable families'
        argument rows, grouped by ``ChainRule.order`` then registry order."""
        chainable = [i for i, t in enumerate(self.tasks) if t.chain is not None]
        chainable.sort(key=lambda i: self.tasks[i].chain.order)  # stable: ties keep registry order
        rows = [(i, *r) for i in chainable for r in self.tasks[i].chain.args(objects)]
        if not rows:
            raise ValueError(f"no chainable task family among {', '.join(self.names)}")
        return np.array(rows, np.int32)


def _b_values(task: TaskDef) -> list[int]:
    if task.b_arg is None:
        return [0]
    if task.b_arg == "cloth":
        return list(range(len(D.COLORS)))
    kinds = (D.KIND_BLOCK, D.KIND_BRICK) if task.b_arg == "block" else tuple(range(D.N_KINDS))
    return [c * D.N_KINDS + k for c in range(len(D.COLORS)) for k in kinds]


def _a_values(task: TaskDef) -> list[int]:
    if not task.a_kinds:
        return [0]
    kinds = set(task.a_kinds) | {D.UNSEEN_SHAPE[k] for k in task.a_kinds}
    return [c * D.N_KINDS + k for c in range(len(D.COLORS)) for k in sorted(kinds)]


@functools.lru_cache(maxsize=1)
def default_registry() -> Registry:
    """The suite's task families: every module of ``falcon_jax.envs.families``, by its ``ORDER``."""
    from falcon_jax.envs import families

    return Registry(families.discover())
