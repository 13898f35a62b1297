"""Trees: parameter trees as path → leaf maps (flattening, unflattening, counting) and config
trees as plain data (:func:`plain`).

A leaf module (numpy only), so the model, the converters, the trainer and the summaries share one
path convention (``"vlm/text/layers/..."``, ``/``-separated), one parameter count and one way of
turning a config (dataclass, ConfigDict, mapping) into plain nested dicts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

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


def plain(value: Any, *, keep_tuples: bool = False) -> Any:
    """A config-like tree as plain nested dicts and lists (what JSON and checkpoints store).

    Dataclasses become dicts field by field, objects with ``to_dict`` (ml_collections
    ``ConfigDict``) and mappings become dicts, lists and tuples become lists (``keep_tuples``:
    tuples stay tuples); every other leaf (numbers, strings, arrays) is returned as it is.
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: plain(getattr(value, f.name), keep_tuples=keep_tuples)
            for f in dataclasses.fields(value)
        }
    if hasattr(value, "to_dict") and not isinstance(value, type):
        value = value.to_dict()
    if isinstance(value, Mapping):
        return {k: plain(v, keep_tuples=keep_tuples) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        items = [plain(v, keep_tuples=keep_tuples) for v in value]
        return tuple(items) if keep_tuples and isinstance(value, tuple) else items
    return value


def check_keys(given: Any, known: Any, where: str, *, error: type[Exception] = ValueError) -> None:
    """The one unknown-key check of the config classes: raises ``error`` naming ``where``, the
    unknown keys, the closest known key of each and every known key.

    Args:
      given: the keys a user wrote (any iterable, e.g. a mapping).
      known: the valid keys, or a dataclass (type or instance) whose fields are the valid keys.
    """
    import difflib

    if dataclasses.is_dataclass(known):
        known = [f.name for f in dataclasses.fields(known)]
    known = sorted(known)
    unknown = sorted(set(given) - set(known))
    if not unknown:
        return
    hints = []
    for key in unknown:
        close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
        if close:
            hints.append(f"{key!r} -> {close[0]!r}?")
    hint = f" (closest: {', '.join(hints)})" if hints else ""
    raise error(f"{where}: unknown keys {unknown}{hint}; known keys: {known}")


class FromDict:
    """Mixin for frozen config dataclasses: ``Cls.from_dict(d)`` builds one from a mapping (or an
    ``ml_collections.ConfigDict``), unknown keys an error of :func:`check_keys` naming
    ``Cls.config_place`` (default ``"Cls.from_dict"``)."""

    config_place: ClassVar[str] = ""

    @classmethod
    def from_dict(cls, d: Any):
        return cls(**checked_mapping(d, cls, cls.config_place or f"{cls.__name__}.from_dict"))


def checked_mapping(d: Any, known: Any, where: str, *, error: type[Exception] = ValueError) -> dict:
    """``d`` as a dict (a ConfigDict through its ``to_dict``) whose keys :func:`check_keys` accepts;
    ``error`` naming ``where`` when it is no mapping or has unknown keys."""
    if not isinstance(d, Mapping) and callable(getattr(d, "to_dict", None)):
        d = d.to_dict()  # ml_collections.ConfigDict is not a Mapping; its to_dict() is
    if not isinstance(d, Mapping):
        raise error(f"{where}: expected a mapping, got {type(d).__name__}")
    check_keys(d, known, where, error=error)
    return dict(d)
