"""Parameter trees as path → leaf maps: flattening, unflattening and counting.

A leaf module (numpy only), so the model, the converters, the trainer and the summaries share one
path convention (``"vlm/text/layers/..."``, ``/``-separated) and one parameter count.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


def flatten_tree(tree: Any, sep: str = "/") -> dict[str, Any]:
    """Nested mappings → {'a/b/c': leaf}."""
    flat: dict[str, Any] = {}

    def rec(node, path):
        if isinstance(node, Mapping):
            for k, v in node.items():
                rec(v, path + (str(k),))
        else:
            flat[sep.join(path)] = node

    rec(tree, ())
    return flat


def unflatten_tree(flat: Mapping[str, Any], sep: str = "/") -> dict:
    """{'a/b/c': leaf} → nested dicts (inverse of :func:`flatten_tree`)."""
    tree: dict = {}
    for path, leaf in flat.items():
        node = tree
        parts = path.split(sep)
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = leaf
    return tree


def count_params(tree: Any) -> int:
    """Number of scalars in the tree's leaves (arrays or ``jax.ShapeDtypeStruct``)."""
    return int(sum(int(np.prod(v.shape)) for v in flatten_tree(tree).values()))
