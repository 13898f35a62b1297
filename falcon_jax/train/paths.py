"""'/'-joined parameter paths: the names every stage and sharding rule matches against.

A Flax parameter tree ``{"head": {"Dense_0": {"kernel": ...}}}`` has the leaf path
``"head/Dense_0/kernel"``. Sequence indices (tuples, lists, the stacked states of optax) appear as
their integer, named-tuple fields by their name, so optimizer-state leaves have paths such as
``"1/inner_states/head/inner_state/0/mu/head/Dense_0/kernel"``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import jax


def _key_name(entry: Any) -> str:
    # jax.tree_util key types: DictKey(.key), GetAttrKey(.name), SequenceKey(.idx),
    # FlattenedIndexKey(.key). Anything else falls back to str().
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def key_names(key_path: tuple) -> tuple[str, ...]:
    """A jax key path as a tuple of plain strings."""
    return tuple(_key_name(k) for k in key_path)


def path_string(key_path: tuple) -> str:
    """A jax key path as a '/'-joined string."""
    return "/".join(key_names(key_path))


def is_none(x: Any) -> bool:
    return x is None


def leaves_with_paths(tree: Any, *, keep_none: bool = False) -> Iterator[tuple[str, Any]]:
    """Yields ``(path, leaf)`` in tree-flatten order.

    Args:
      tree: any pytree.
      keep_none: also yield ``None`` placeholders (the frozen side of a partitioned tree).
    """
    flat, _ = jax.tree_util.tree_flatten_with_path(tree, is_leaf=is_none if keep_none else None)
    for key_path, leaf in flat:
        yield path_string(key_path), leaf


def map_with_paths(fn: Callable[[str, Any], Any], tree: Any, *rest: Any) -> Any:
    """``jax.tree.map`` whose function also receives the leaf's '/'-joined path.

    ``None`` leaves of ``tree`` are passed through untouched (they mark the other side of a
    partitioned tree).
    """

    def wrapped(key_path, leaf, *others):
        if leaf is None:
            return None
        return fn(path_string(key_path), leaf, *others)

    return jax.tree_util.tree_map_with_path(wrapped, tree, *rest, is_leaf=is_none)
