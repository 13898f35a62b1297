"""Colours, object kinds and paraphrase counts: the vocabulary task declarations and instructions use.

Descriptors are ``colour * N_KINDS + kind`` (e.g. ``describe(0) == "red block"``).
"""

from __future__ import annotations

import numpy as np

from falcon_jax.envs.scene import OBJECT_KINDS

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
# Unseen shape for each seen kind.
UNSEEN_SHAPE = {KIND_BLOCK: KIND_BRICK, KIND_CAN: KIND_BOTTLE}

N_PARAPHRASES = 6
N_TRAIN_PARAPHRASES = 4  # paraphrases 4 and 5 are held out


def describe(desc: int) -> str:
    color, kind = divmod(int(desc), N_KINDS)
    return f"{COLORS[color]} {OBJECT_KINDS[kind]}"
