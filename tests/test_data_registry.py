"""Every registered spec standardises synthetic steps built from the keys it declares; specific
per-dataset rewrites checked against values computed here; the registry file's loader and its
errors."""

from __future__ import annotations

import dataclasses
import importlib.resources
import json

import numpy as np
import pytest

from falcon_jax.data import NAMED_MIXES, OXE_DATASETS, resolve_mix
from falcon_jax.data.errors import DataValidationError
from falcon_jax.data.registry import (
    REGISTRY_FILE,
    DatasetSpec,
    Field,
    load_registry,
    required_keys,
)
from falcon_jax.data.transforms import standardize_episode

REQUIRED = [
    "bridge_orig",
    "bridge_dataset",
    "fractal20220817_data",
    "taco_play",
    "jaco_play",
    "berkeley_cable_routing",
    "roboturk",
    "viola",
    "berkeley_autolab_ur5",
    "toto",
    "language_table",
    "stanford_hydra_dataset_converted_externally_to_rlds",
    "austin_buds_dataset_converted_externally_to_rlds",
    "nyu_franka_play_dataset_converted_externally_to_rlds",
    "furniture_bench_dataset_converted_externally_to_rlds",
    "austin_sailor_dataset_converted_externally_to_rlds",
    "austin_sirius_dataset_converted_externally_to_rlds",
    "dlr_edan_shared_control_converted_externally_to_rlds",
    "iamlab_cmu_pickup_insert_converted_externally_to_rlds",
    "utaustin_mutex",
    "berkeley_fanuc_manipulation",
    "cmu_stretch",
    "bc_z",
    "fmb_dataset",
    "dobbe",
    "droid",
]
N = 5


def _widths(spec):
    """Per-step widths of the keys the spec uses without a slice (so the arm sums to 6)."""
    parsed = [Field.parse(e) for e in spec.arm]
    whole = [f for f in parsed if f.kind == "key" and f.index is None]
    fixed = sum(
        f.size
        if f.kind in ("zeros", "ones")
        else (3 if f.kind == "quat2euler" else len(range(16)[f.index]))
        for f in parsed
        if f not in whole
    )
    out = {f.key: (6 - fixed) // len(whole) for f in whole}
    g = None if spec.gripper.startswith("const:") else Field.parse(spec.gripper)
    if g is not None and g.index is None:
        out[g.key] = 0  # a scalar per step
    return out


def _synthetic_steps(spec, rng):
    """Batched steps holding every key the spec reads: images uint8, numbers in [0, 1)."""
    steps: dict = {"is_first": np.arange(N) == 0}
    images = {f"observation/{k}" for k in spec.images.values()}
    widths = _widths(spec)
    for key in required_keys(spec):
        node = steps
        parts = key.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        if key in images:
            node[parts[-1]] = rng.integers(0, 256, (N, 8, 8, 3), dtype=np.uint8)
        elif key == spec.language and spec.language_encoding == "text":
            node[parts[-1]] = np.array([b"do the task"] * N, dtype=object)
        elif key == spec.language:
            codes = np.zeros((N, 16), np.int32)
            codes[:, :4] = [ord(c) for c in "push"]
            node[parts[-1]] = codes
        elif key.startswith("observation/") and key[12:] in spec.depth.values():
            node[parts[-1]] = rng.random((N, 8, 8)).astype(np.float32)
        elif key[12:] in spec.intrinsics.values():
            node[parts[-1]] = np.repeat(np.eye(3, dtype=np.float32)[None], N, 0)
        elif key[12:] in spec.extrinsics.values():
            node[parts[-1]] = np.repeat(np.eye(3, 4, dtype=np.float32)[None], N, 0)
        elif key[12:] in spec.depth_mask.values():
            node[parts[-1]] = np.ones((N, 8, 8), bool)
        elif key in widths:
            shape = (N, widths[key]) if widths[key] else (N,)
            node[parts[-1]] = rng.random(shape).astype(np.float32)
        else:
            node[parts[-1]] = rng.random((N, 16)).astype(np.float32)
    return steps


def test_registry_covers_the_required_datasets_and_mixes():
    assert not set(REQUIRED) - set(OXE_DATASETS)
    for name, entries in NAMED_MIXES.items():
        resolve_mix(name)  # no duplicates, positive weights
        missing = {n for n, _ in entries} - set(OXE_DATASETS)
        assert not missing, (name, missing)


@pytest.mark.parametrize("name", sorted(OXE_DATASETS))
def test_every_spec_standardises(name):
    spec = OXE_DATASETS[name]
    ep = standardize_episode(_synthetic_steps(spec, np.random.default_rng(0)), spec, episode=0)
    drop = int(spec.drop_first_step) + int(bool(spec.relabel_arm_from_state))
    assert ep.action.shape == (N - drop, 7) and ep.action.dtype == np.float32
    assert np.isfinite(ep.action).all()
    assert 0.0 <= ep.action[:, 6].min() and ep.action[:, 6].max() <= 1.0  # 1 = open convention
    assert sorted(ep.images) == sorted(spec.images)
    assert ep.proprio.shape[0] == N - drop
    if spec.language:
        assert ep.language in ("do the task", "push")


def test_specific_rewrites():
    rng = np.random.default_rng(1)
    # furniture_bench: arm = xyz ‖ euler(quaternion xyzw), gripper inverted
    spec = OXE_DATASETS["furniture_bench_dataset_converted_externally_to_rlds"]
    steps = _synthetic_steps(spec, rng)
    a = np.zeros((N, 8), np.float32)
    a[:, :3] = 0.1
    half = np.pi / 8  # a rotation of pi/4 about z
    a[:, 3:7] = [0, 0, np.sin(half), np.cos(half)]
    a[:, 7] = [0, 1, 1, 0, 0.3]
    steps["action"] = a
    ep = standardize_episode(steps, spec, episode=0)
    np.testing.assert_allclose(ep.action[:, 3:6], [[0, 0, np.pi / 4]] * N, atol=1e-6)
    np.testing.assert_allclose(ep.action[:, 6], [1, 0, 0, 1, 0.7], atol=1e-6)
    # berkeley_fanuc: no gripper action; 1 − gripper state (1 = closed)
    spec = OXE_DATASETS["berkeley_fanuc_manipulation"]
    steps = _synthetic_steps(spec, rng)
    steps["observation"]["state"][:, 6] = [1, 1, 0, 0, 1]
    ep = standardize_episode(steps, spec, episode=0)
    np.testing.assert_array_equal(ep.action[:, 6], [0, 0, 1, 1, 0])
    np.testing.assert_array_equal(ep.action[:, :6], steps["action"][:, :6])
    # droid: 1 − gripper position; base-frame velocities as the arm
    spec = OXE_DATASETS["droid"]
    steps = _synthetic_steps(spec, rng)
    ep = standardize_episode(steps, spec, episode=0)
    np.testing.assert_allclose(ep.action[:, 6], 1 - steps["action_dict"]["gripper_position"][:, 0])
    np.testing.assert_array_equal(
        ep.action[:, :6], steps["action_dict"]["cartesian_velocity"][:, :6]
    )
    # language_table: 2-D pushes, zero rotation, open gripper, code-point instruction
    spec = OXE_DATASETS["language_table"]
    steps = _synthetic_steps(spec, rng)
    ep = standardize_episode(steps, spec, episode=0)
    np.testing.assert_array_equal(ep.action[:, :2], steps["action"][:, :2])
    np.testing.assert_array_equal(ep.action[:, 2:6], 0.0)
    np.testing.assert_array_equal(ep.action[:, 6], 1.0)
    assert ep.language == "push"
    # cable routing: no gripper action stored → constant 0 (as upstream)
    spec = OXE_DATASETS["berkeley_cable_routing"]
    ep = standardize_episode(_synthetic_steps(spec, rng), spec, episode=0)
    np.testing.assert_array_equal(ep.action[:, 6], 0.0)


# --------------------------------------------------------------------------- the registry file
_ENTRY = {"name": "a", "images": {"primary": "im"}, "arm": ["action[:6]"], "gripper": "action[6]"}
_KNOWN_KEYS = sorted(f.name for f in dataclasses.fields(DatasetSpec))


def test_builtin_registry_is_the_package_data_file():
    resource = importlib.resources.files("falcon_jax.data") / REGISTRY_FILE
    assert resource.is_file()
    assert load_registry(resource.read_text(encoding="utf-8"), "x.json") == OXE_DATASETS
    # the alias is the same spec under the second builder name
    bridge = OXE_DATASETS["bridge_orig"]
    assert OXE_DATASETS["bridge_dataset"] == dataclasses.replace(bridge, name="bridge_dataset")
    # one entry pinned field by field (omitted keys take DatasetSpec's defaults)
    assert OXE_DATASETS["taco_play"].to_dict() == {
        "name": "taco_play",
        "images": {"primary": "rgb_static", "wrist": "rgb_gripper"},
        "arm": ["action/rel_actions_world[:6]"],
        "gripper": "action/rel_actions_world[6]",
        "gripper_rule": "clip01",
        "depth": {"primary": "depth_static", "wrist": "depth_gripper"},
        "proprio": ["observation/robot_obs[:6]", "zeros:1", "observation/robot_obs[6:7]"],
        "language": "observation/natural_language_instruction",
        "language_encoding": "text",
        "drop_first_step": False,
        "relabel_arm_from_state": "",
        "intrinsics": {},
        "extrinsics": {},
        "depth_mask": {},
        "notes": "proprio gripper = robot_obs[6] (gripper width, as the TFDS feature doc says); "
        "Octo/OpenVLA read robot_obs[7:8], which is the first joint angle.",
    }


def test_registry_file_round_trips_every_spec():
    doc = {"datasets": [s.to_dict() for s in OXE_DATASETS.values()]}
    assert load_registry(json.dumps(doc), "all.json") == OXE_DATASETS


@pytest.mark.parametrize(
    "doc, message",
    [
        (
            '{\n "datasets": [,]}',
            "file 'reg.json': not valid JSON (line 2 column 15: Expecting value)",
        ),
        ("[]", "file 'reg.json': expected a JSON object, got list"),
        (
            {"datasets": [], "alias": {}},
            "file 'reg.json': unknown keys ['alias'] (closest: 'alias' -> 'aliases'?); "
            "known keys: ['aliases', 'datasets']",
        ),
        ({"datasets": {}}, "key 'datasets' file 'reg.json': expected a list, got dict"),
        ({"aliases": []}, "key 'aliases' file 'reg.json': expected an object, got list"),
        ({"datasets": [3]}, "key 'datasets[0]' file 'reg.json': expected an object, got int"),
        (
            {"datasets": [{**_ENTRY, "gripper_rul": "invert"}]},
            "dataset 'a' key 'datasets[0]' file 'reg.json': dataset spec 'a': unknown keys "
            f"['gripper_rul'] (closest: 'gripper_rul' -> 'gripper_rule'?); known keys: "
            f"{_KNOWN_KEYS}",
        ),
        (
            {"datasets": [{k: v for k, v in _ENTRY.items() if k != "gripper"}]},
            "dataset 'a' key 'datasets[0]' file 'reg.json': dataset spec 'a': missing "
            "required keys ['gripper']",
        ),
        (
            {"datasets": [{**_ENTRY, "arm": ["action[:x]"]}]},
            "dataset 'a' key 'datasets[0]' file 'reg.json': field 'action[:x]': expected "
            "'path/to/key', 'path/to/key[a:b]' or 'path[i]'",
        ),
        (
            {"datasets": [_ENTRY, _ENTRY]},
            "dataset 'a' key 'datasets[1]' file 'reg.json': declared again (first at datasets[0])",
        ),
        (
            {"datasets": [_ENTRY], "aliases": {"b": "c"}},
            "dataset 'b' key \"aliases['b']\" file 'reg.json': names 'c', which the file does "
            "not declare; declared: ['a']",
        ),
        (
            {"datasets": [_ENTRY], "aliases": {"a": "a"}},
            "dataset 'a' key \"aliases['a']\" file 'reg.json': the alias is also a declared "
            "dataset",
        ),
    ],
)
def test_registry_file_errors_name_the_file_dataset_and_key(doc, message):
    text = doc if isinstance(doc, str) else json.dumps(doc)
    with pytest.raises(DataValidationError) as e:
        load_registry(text, "reg.json")
    assert str(e.value) == message
