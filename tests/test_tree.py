"""falcon_jax.tree: the one path convention, parameter count and config-to-plain-data rule."""

import dataclasses

import ml_collections
import numpy as np
import pytest

from falcon_jax.tree import check_keys, count_params, flatten_tree, plain, unflatten_tree


def test_flatten_unflatten_and_count_by_hand():
    tree = {"vlm": {"w": np.zeros((2, 3)), "b": np.zeros(3)}, "head": {"k": np.zeros((4, 1, 2))}}
    flat = flatten_tree(tree)
    assert sorted(flat) == ["head/k", "vlm/b", "vlm/w"]
    assert unflatten_tree(flat).keys() == tree.keys()
    assert count_params(tree) == 6 + 3 + 8


@dataclasses.dataclass(frozen=True)
class _Inner:
    sizes: tuple = (1, 2)


@dataclasses.dataclass(frozen=True)
class _Outer:
    name: str = "x"
    inner: _Inner = _Inner()
    views: tuple = ("primary", "wrist")


def test_plain_turns_dataclasses_configdicts_and_tuples_into_plain_data():
    cd = ml_collections.ConfigDict({"a": {"b": (1, 2)}, "c": [_Inner()]})
    assert plain(cd) == {"a": {"b": [1, 2]}, "c": [{"sizes": [1, 2]}]}
    assert plain(_Outer()) == {
        "name": "x",
        "inner": {"sizes": [1, 2]},
        "views": ["primary", "wrist"],
    }
    kept = plain(_Outer(), keep_tuples=True)
    assert kept["views"] == ("primary", "wrist") and kept["inner"]["sizes"] == (1, 2)
    leaf = np.arange(3)
    assert plain({"x": leaf})["x"] is leaf  # arrays stay arrays
    assert plain(_Outer) is _Outer  # a class is a leaf, not a dataclass instance


def test_check_keys_names_the_place_the_unknown_keys_the_closest_and_all_known():
    check_keys({"name": 1}, _Outer, "Outer")  # known: no error
    with pytest.raises(ValueError) as e:
        check_keys({"nmae": 1, "zzz": 2, "views": 3}, _Outer, "config.outer")
    assert str(e.value) == (
        "config.outer: unknown keys ['nmae', 'zzz'] (closest: 'nmae' -> 'name'?); "
        "known keys: ['inner', 'name', 'views']"
    )
    with pytest.raises(KeyError, match=r"^\"x: unknown keys \['b'\]; known keys: \['a'\]\"$"):
        check_keys(["b"], ("a",), "x", error=KeyError)
