"""Which versions of the key dependencies falcon_jax supports, and a check of the installed ones.

The supported ranges are declared once, in pyproject.toml; this module reads them back from the
installed package's metadata (or, in a checkout run without installation, from pyproject.toml itself)
so that a mismatched environment fails with one actionable message instead of an ``AttributeError``
deep inside MJX or orbax. ``falcon_jax.envs`` runs the check for the simulator pair at import;
``python -m falcon_jax.versions`` prints the whole table.
"""

from __future__ import annotations

import importlib.metadata as metadata
import pathlib
import sys
from collections.abc import Iterable, Mapping

from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name
from packaging.version import Version

DISTRIBUTION = "falcon_jax"
# The packages whose version mismatches have broken the project (or would, silently): the simulator
# pair (moves in lockstep), the JAX stack and the checkpoint format.
CHECKED = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx")
SIMULATOR = ("mujoco", "mujoco-mjx")
_PYPROJECT = pathlib.Path(__file__).resolve().parent.parent / "pyproject.toml"
_FIX = (
    "install the locked versions with `make test` / `make demo` (or "
    "`pip install -c requirements/cpu-py3XX.txt -e '.[sim,rlds]'`), or pin the pair named above"
)


class UnsupportedVersionError(ImportError):
    """An installed dependency is outside the range falcon_jax supports."""


def _declared_requirements() -> list[str]:
    """The requirement strings of falcon_jax (base and every extra).

    Read from the checkout's pyproject.toml when the package runs from one (an editable install's
    metadata is as old as its last `pip install`), else from the installed distribution's metadata.
    """
    if sys.version_info >= (3, 11) and _PYPROJECT.exists():
        import tomllib

        project = tomllib.loads(_PYPROJECT.read_text()).get("project", {})
        if canonicalize_name(project.get("name", "")) == canonicalize_name(DISTRIBUTION):
            reqs = list(project.get("dependencies", []))
            for extra in project.get("optional-dependencies", {}).values():
                reqs += extra
            return reqs
    try:
        return list(metadata.requires(DISTRIBUTION) or [])
    except metadata.PackageNotFoundError:
        return []


def supported_ranges(requirements: Iterable[str] | None = None) -> dict[str, SpecifierSet]:
    """``{canonical name: specifier}`` over the base dependencies and every extra.

    A package named in several places (base and an extra) must satisfy all of them. ``jaxlib`` is not a
    direct dependency: jax releases require the jaxlib of their own version, so it gets jax's range.
    """
    ranges: dict[str, SpecifierSet] = {}
    for line in _declared_requirements() if requirements is None else requirements:
        req = Requirement(line)
        name = canonicalize_name(req.name)
        if name == canonicalize_name(DISTRIBUTION):
            continue  # the self-references of the `test` / `all` extras
        ranges[name] = ranges.get(name, SpecifierSet()) & req.specifier
    if "jax" in ranges and "jaxlib" not in ranges:
        ranges["jaxlib"] = ranges["jax"]
    return ranges


def installed_version(name: str) -> str | None:
    """The installed distribution's version string, or ``None`` when it is not installed."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def problems(
    packages: Iterable[str],
    ranges: Mapping[str, SpecifierSet] | None = None,
    installed: Mapping[str, str | None] | None = None,
) -> list[str]:
    """One line per package of ``packages`` that is installed outside its supported range.

    A package that is not installed is not a problem here (importing it fails clearly on its own);
    ``installed`` overrides the lookup (tests).
    """
    ranges = supported_ranges() if ranges is None else ranges
    out = []
    for name in packages:
        key = canonicalize_name(name)
        version = installed.get(name) if installed is not None else installed_version(name)
        spec = ranges.get(key)
        if version is None or spec is None:
            continue
        if not spec.contains(Version(version), prereleases=True):
            out.append(f"{name} {version} installed, falcon_jax supports {name}{spec}")
    return out


def require(
    packages: Iterable[str],
    user: str,
    *,
    ranges: Mapping[str, SpecifierSet] | None = None,
    installed: Mapping[str, str | None] | None = None,
) -> None:
    """Raises :class:`UnsupportedVersionError` naming every out-of-range package ``user`` needs."""
    found = problems(packages, ranges, installed)
    if found:
        raise UnsupportedVersionError(
            f"{user} cannot run with the installed dependencies: "
            + "; ".join(found)
            + ". Fix: "
            + _FIX
        )


def table() -> str:
    """The checked packages, their installed versions and supported ranges, one per line."""
    ranges = supported_ranges()
    rows = []
    for name in CHECKED:
        version = installed_version(name) or "not installed"
        spec = ranges.get(canonicalize_name(name), SpecifierSet())
        ok = "ok" if not problems([name], ranges) else "UNSUPPORTED"
        rows.append(f"{name:18s} {version:14s} supported {str(spec) or 'any':18s} {ok}")
    return "\n".join(rows)


if __name__ == "__main__":
    print(table())
    sys.exit(1 if problems(CHECKED) else 0)
