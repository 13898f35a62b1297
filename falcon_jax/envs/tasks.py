"""Task families, language, colours and variation axes of the tabletop suite (static tables only).

Everything here is plain Python / numpy computed once; the environment turns the tables into
device arrays so one jitted ``reset`` serves a batch that mixes tasks, variations and
instructions through traced integer ids.

Instruction ids: ``instructions()[i]`` is a string; ``instruction_index[t, p, a, b]`` maps task
``t``, paraphrase ``p`` (0–3 training templates, 4–5 held-out templates), object descriptor ``a``
and second argument ``b`` to an id (``-1`` where the combination does not exist). Descriptors are
``colour * len(OBJECT_KINDS) + kind``; for ``pick_place`` the second argument is a cloth colour.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from falcon_jax.envs.scene import OBJECT_KINDS

# --- colours -------------------------------------------------------------------------------------
COLORS = ("red", "green", "blue", "yellow", "orange", "purple", "pink", "cyan", "white")
COLOR_RGB = np.array(
    [
        (0.85, 0.12, 0.10),
        (0.16, 0.62, 0.20),
        (0.14, 0.30, 0.86),
        (0.96, 0.82, 0.10),
        (0.97, 0.50, 0.08),
        (0.52, 0.20, 0.70),
        (1.00, 0.52, 0.74),
        (0.10, 0.80, 0.86),
        (0.96, 0.96, 0.94),
    ],
    np.float32,
)
N_SEEN_COLORS = 6  # red … purple in training; pink, cyan, white are the unseen colours
KIND_BLOCK, KIND_CAN, KIND_BRICK, KIND_BOTTLE = range(4)
N_KINDS = len(OBJECT_KINDS)
N_DESC = len(COLORS) * N_KINDS

N_PARAPHRASES = 6
N_TRAIN_PARAPHRASES = 4  # paraphrases 4 and 5 are held out

# --- task families ---------------------------------------------------------------------------------
# Per task: instruction templates ({a} the manipulated object, {b} the reference), time limit in
# 10 Hz control steps, which object kinds may play A, and what B is (None, "block", "object",
# "cloth").


@dataclasses.dataclass(frozen=True)
class TaskDef:
    name: str
    templates: tuple[str, ...]  # N_PARAPHRASES templates; the last two are held out
    time_limit: int
    a_kinds: tuple[int, ...]  # seen kinds A may take ( () = no object argument)
    b_arg: str | None = None  # None | "block" | "object" | "cloth"
    chainable: bool = True  # may appear in a long-horizon chain


TASKS: tuple[TaskDef, ...] = (
    TaskDef(
        "lift",
        (
            "lift the {a}",
            "pick up the {a}",
            "grasp the {a} and lift it",
            "raise the {a} off the table",
            "hold the {a} up in the air",
            "take the {a} and hold it up",
        ),
        60,
        (KIND_BLOCK, KIND_CAN),
        chainable=False,
    ),
    TaskDef(
        "pick_place",
        (
            "put the {a} on the {b} cloth",
            "place the {a} onto the {b} cloth",
            "move the {a} to the {b} cloth",
            "set the {a} down on the {b} cloth",
            "transfer the {a} onto the {b} cloth",
            "the {a} belongs on the {b} cloth",
        ),
        110,
        (KIND_BLOCK, KIND_CAN),
        "cloth",
    ),
    TaskDef(
        "stack",
        (
            "stack the {a} on the {b}",
            "put the {a} on top of the {b}",
            "place the {a} onto the {b}",
            "stack the {a} on top of the {b}",
            "build a tower with the {a} above the {b}",
            "set the {a} on the {b} to make a stack",
        ),
        110,
        (KIND_BLOCK,),
        "block",
    ),
    TaskDef(
        "open_drawer",
        (
            "open the drawer",
            "pull the drawer open",
            "slide the drawer out",
            "pull out the drawer",
            "unlock the drawer",
            "get the drawer open",
        ),
        70,
        (),
    ),
    TaskDef(
        "close_drawer",
        (
            "close the drawer",
            "push the drawer shut",
            "slide the drawer in",
            "push in the drawer",
            "shut the drawer",
            "put the drawer back in",
        ),
        70,
        (),
    ),
    TaskDef(
        "drawer_place",
        (
            "open the drawer and put the {a} inside",
            "open the drawer and place the {a} in it",
            "pull the drawer out and put the {a} in the drawer",
            "open the drawer, then drop the {a} into it",
            "unlock the drawer and put the {a} inside",
            "store the {a} in the drawer after opening it",
        ),
        170,
        (KIND_BLOCK,),
    ),
    TaskDef(
        "shelf_top",
        (
            "place the {a} on the top shelf",
            "put the {a} on the top shelf",
            "move the {a} onto the top shelf",
            "set the {a} on the high shelf",
            "position the {a} on the upper shelf",
            "lift the {a} up onto the highest level of the shelf",
        ),
        120,
        (KIND_BLOCK, KIND_CAN),
    ),
    TaskDef(
        "shelf_bottom",
        (
            "place the {a} on the bottom shelf",
            "put the {a} on the bottom shelf",
            "move the {a} onto the bottom shelf",
            "set the {a} on the low shelf",
            "put the {a} on the lower shelf",
            "position the {a} on the lowest level of the shelf",
        ),
        120,
        (KIND_BLOCK, KIND_CAN),
    ),
    TaskDef(
        "push_left",
        (
            "push the {a} to the left",
            "slide the {a} left",
            "push the {a} left",
            "nudge the {a} towards the left",
            "shove the {a} leftwards",
            "move the {a} left without lifting it",
        ),
        70,
        (KIND_BLOCK,),
    ),
    TaskDef(
        "push_right",
        (
            "push the {a} to the right",
            "slide the {a} right",
            "push the {a} right",
            "nudge the {a} towards the right",
            "shove the {a} rightwards",
            "move the {a} right without lifting it",
        ),
        70,
        (KIND_BLOCK,),
    ),
    TaskDef(
        "light_on",
        (
            "turn on the light",
            "switch the light on",
            "press the button to turn on the light",
            "turn the lamp on",
            "make the lamp glow",
            "light up the lamp",
        ),
        50,
        (),
    ),
    TaskDef(
        "light_off",
        (
            "turn off the light",
            "switch the light off",
            "press the button to turn off the light",
            "turn the lamp off",
            "make the lamp go dark",
            "switch off the lamp",
        ),
        50,
        (),
    ),
    TaskDef(
        "move_near",
        (
            "move the {a} near the {b}",
            "put the {a} next to the {b}",
            "place the {a} close to the {b}",
            "bring the {a} near the {b}",
            "position the {a} beside the {b}",
            "the {a} should end up next to the {b}",
        ),
        110,
        (KIND_BLOCK, KIND_CAN),
        "object",
    ),
)
TASK_NAMES = tuple(t.name for t in TASKS)
TASK_ID = {n: i for i, n in enumerate(TASK_NAMES)}
N_TASKS = len(TASKS)
MAX_TIME_LIMIT = max(t.time_limit for t in TASKS)
# Unseen shape for each seen kind.
UNSEEN_SHAPE = {KIND_BLOCK: KIND_BRICK, KIND_CAN: KIND_BOTTLE}


def describe(desc: int) -> str:
    color, kind = divmod(int(desc), N_KINDS)
    return f"{COLORS[color]} {OBJECT_KINDS[kind]}"


def _b_values(task: TaskDef) -> list[int]:
    if task.b_arg is None:
        return [0]
    if task.b_arg == "cloth":
        return list(range(len(COLORS)))
    kinds = (KIND_BLOCK, KIND_BRICK) if task.b_arg == "block" else tuple(range(N_KINDS))
    return [c * N_KINDS + k for c in range(len(COLORS)) for k in kinds]


def _a_values(task: TaskDef) -> list[int]:
    if not task.a_kinds:
        return [0]
    kinds = set(task.a_kinds) | {UNSEEN_SHAPE[k] for k in task.a_kinds}
    return [c * N_KINDS + k for c in range(len(COLORS)) for k in sorted(kinds)]


@functools.lru_cache(maxsize=1)
def instruction_tables() -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Returns (instructions, index (N_TASKS, N_PARAPHRASES, N_DESC, N_DESC) int32, held_out (N,) bool).

    Identical strings produced by different tasks share one id.
    """
    strings: list[str] = []
    ids: dict[str, int] = {}
    held: list[bool] = []
    index = np.full((N_TASKS, N_PARAPHRASES, N_DESC, N_DESC), -1, np.int32)
    for t, task in enumerate(TASKS):
        assert len(task.templates) == N_PARAPHRASES, task.name
        for p, template in enumerate(task.templates):
            for a in _a_values(task):
                for b in _b_values(task):
                    text = template.format(
                        a=describe(a) if task.a_kinds else "",
                        b=(
                            COLORS[b]
                            if task.b_arg == "cloth"
                            else describe(b)
                            if task.b_arg
                            else ""
                        ),
                    )
                    if text not in ids:
                        ids[text] = len(strings)
                        strings.append(text)
                        held.append(p >= N_TRAIN_PARAPHRASES)
                    index[t, p, a, b] = ids[text]
    return tuple(strings), index, np.array(held)


# --- variation axes ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variation:
    """Values of every variation axis for one episode.

    scale: multiplier of the task objects' size (A and B). support: height (m) of the pedestal
    under A (0 = none). unseen_colors: A and B take the unseen colours (pink, cyan, white).
    unseen_shape: A is a brick instead of a block / a bottle instead of a can. table: table-top
    texture (0 wood = training; 1 blue cloth, 2 green felt, 3 marble = unseen backgrounds).
    distractors: number of extra objects (0–3). held_out_paraphrase: instruction from the held-out
    templates. camera: perturb the side camera pose (±2 cm, ±2°).
    """

    scale: float = 1.0
    support: float = 0.0
    unseen_colors: bool = False
    unseen_shape: bool = False
    table: int = 0
    distractors: int = 1
    held_out_paraphrase: bool = False
    camera: bool = False

    def __post_init__(self):
        if not 0.5 <= self.scale <= 1.5:
            raise ValueError(f"Variation.scale must be in [0.5, 1.5], got {self.scale}")
        if not 0.0 <= self.support <= 0.08:
            raise ValueError(f"Variation.support must be in [0, 0.08] m, got {self.support}")
        if self.table not in range(4):
            raise ValueError(f"Variation.table must be 0..3, got {self.table}")
        if self.distractors not in range(4):
            raise ValueError(f"Variation.distractors must be 0..3, got {self.distractors}")

    def as_array(self) -> np.ndarray:
        return np.array(
            [
                self.scale,
                self.support,
                self.unseen_colors,
                self.unseen_shape,
                self.table,
                self.distractors,
                self.held_out_paraphrase,
                self.camera,
            ],
            np.float32,
        )


VARIATIONS: dict[str, Variation] = {
    "default": Variation(),
    "scale_small": Variation(scale=0.75),  # 3 cm blocks (the paper's "smaller block")
    "scale_large": Variation(scale=1.25),  # 5 cm blocks
    "height_3cm": Variation(support=0.03),
    "height_6cm": Variation(support=0.06),  # the paper's "two 3 cm blocks below the cup"
    "unseen_color": Variation(unseen_colors=True),
    "unseen_shape": Variation(unseen_shape=True),
    "unseen_object": Variation(unseen_colors=True, unseen_shape=True),
    "background_1": Variation(table=1),
    "background_2": Variation(table=2),
    "background_3": Variation(table=3),
    "no_distractors": Variation(distractors=0),
    "clutter": Variation(distractors=3),
    "paraphrase": Variation(held_out_paraphrase=True),
    "camera": Variation(camera=True),
}
VARIATION_NAMES = tuple(VARIATIONS)
VARIATION_ID = {n: i for i, n in enumerate(VARIATION_NAMES)}
VARIATION_TABLE = np.stack([v.as_array() for v in VARIATIONS.values()])  # (N_VARIATIONS, 8)
(AX_SCALE, AX_SUPPORT, AX_COLORS, AX_SHAPE, AX_TABLE, AX_DISTRACTORS, AX_PARAPHRASE, AX_CAMERA) = (
    range(8)
)


def task_id(task) -> int:
    """Task name or id → id, with a clear error for anything unknown."""
    if isinstance(task, str):
        if task not in TASK_ID:
            raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASK_NAMES)}")
        return TASK_ID[task]
    t = int(task)
    if not 0 <= t < N_TASKS:
        raise ValueError(f"task id must be in [0, {N_TASKS}), got {t}")
    return t


def variation_id(variation) -> int:
    if isinstance(variation, str):
        if variation not in VARIATION_ID:
            raise ValueError(
                f"unknown variation {variation!r}; expected one of {', '.join(VARIATION_NAMES)}"
            )
        return VARIATION_ID[variation]
    v = int(variation)
    if not 0 <= v < len(VARIATION_NAMES):
        raise ValueError(f"variation id must be in [0, {len(VARIATION_NAMES)}), got {v}")
    return v
