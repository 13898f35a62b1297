"""The supported-version check (falcon_jax/versions.py) and the lock files it must agree with."""

import pathlib
import sys

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

from falcon_jax import versions as V

ROOT = pathlib.Path(__file__).resolve().parent.parent
LOCKS = sorted((ROOT / "requirements").glob("cpu-py*.txt"))


def _pins(lock: pathlib.Path) -> dict[str, str]:
    pins = {}
    for line in lock.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", f"{lock.name}: {line!r} is not an exact pin"
            pins[V.canonicalize_name(req.name)] = spec.version
    return pins


def test_installed_environment_is_supported():
    assert V.problems(V.CHECKED) == [], V.table()


def test_ranges_merge_extras_derive_jaxlib_and_drop_self_references():
    ranges = V.supported_ranges(
        [
            "jax>=0.10,<0.13",
            "numpy>=1.26",
            'numpy<3; extra == "sim"',
            'mujoco==4.0.1; extra == "sim"',
            'falcon_jax[sim,rlds]; extra == "test"',
        ]
    )
    assert set(ranges) == {"jax", "jaxlib", "numpy", "mujoco"}
    assert ranges["jaxlib"] == ranges["jax"]
    assert Version("2.4.6") in ranges["numpy"] and Version("3.0.0") not in ranges["numpy"]
    assert Version("1.25.0") not in ranges["numpy"]
    assert Version("4.1.0") not in ranges["mujoco"]


def test_mismatched_simulator_pair_names_the_package_and_the_supported_pin():
    ranges = V.supported_ranges(
        ['mujoco==4.0.1; extra == "sim"', 'mujoco-mjx==3.17.0; extra == "sim"']
    )
    installed = {"mujoco": "4.1.0", "mujoco-mjx": "3.17.0"}
    with pytest.raises(V.UnsupportedVersionError) as err:
        V.require(V.SIMULATOR, "the suite", ranges=ranges, installed=installed)
    message = str(err.value)
    assert message.startswith("the suite cannot run with the installed dependencies: ")
    assert "mujoco 4.1.0 installed, falcon_jax supports mujoco==4.0.1" in message
    assert "mujoco-mjx 3.17.0" not in message  # the in-range half of the pair is not blamed
    assert "make test" in message and "requirements/cpu-py3XX.txt" in message
    # Both halves out of range: both named; a package that is not installed is not blamed.
    installed = {"mujoco": "4.1.0", "mujoco-mjx": "4.1.0"}
    assert len(V.problems(V.SIMULATOR, ranges, installed)) == 2
    assert V.problems(V.SIMULATOR, ranges, {"mujoco": None, "mujoco-mjx": None}) == []


def test_envs_import_refuses_an_unsupported_mujoco(monkeypatch):
    real = V.installed_version
    monkeypatch.setattr(
        V, "installed_version", lambda name: "4.1.0" if name == "mujoco" else real(name)
    )
    # Re-run the package's __init__ alone (its submodules stay loaded; monkeypatch restores it).
    monkeypatch.delitem(sys.modules, "falcon_jax.envs", raising=False)
    with pytest.raises(
        V.UnsupportedVersionError, match=r"falcon_jax\.envs .*mujoco 4\.1\.0 installed"
    ):
        import falcon_jax.envs  # noqa: F401


def test_lock_files_exist_and_satisfy_pyproject_ranges():
    assert [p.name for p in LOCKS] == ["cpu-py311.txt", "cpu-py312.txt"]
    ranges = V.supported_ranges()
    for lock in LOCKS:
        pins = _pins(lock)
        for name in V.CHECKED:
            assert name in pins, f"{lock.name} pins no {name}"
        outside = [
            f"{name}=={version} vs {ranges[name]}"
            for name, version in pins.items()
            if name in ranges and Version(version) not in ranges[name]
        ]
        assert outside == [], f"{lock.name} is stale (run bash requirements/lock.sh): {outside}"
    # One tested set: the locks of both Pythons name the same version of every checked package.
    first, *rest = (_pins(lock) for lock in LOCKS)
    for other in rest:
        assert {n: first[n] for n in V.CHECKED} == {n: other[n] for n in V.CHECKED}
