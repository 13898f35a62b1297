"""Declarative registry of RLDS datasets: how each one maps onto the standard step schema.

Every dataset is described by a frozen :class:`DatasetSpec` — data, not code. The facts (camera
keys, action encodings, gripper conventions, per-dataset action rewrites) follow the Open
X-Embodiment registry as used by OpenVLA / FALCON (``prismatic/vla/datasets/rlds/oxe``, itself
derived from ``octo/data/oxe``); the transforms that interpret a spec are plain numpy in
:mod:`falcon_jax.data.transforms`.

The built-in specs are the package data file ``oxe_datasets.json`` beside this module
(:data:`REGISTRY_FILE`, read by :func:`load_registry` into :data:`OXE_DATASETS`): each entry is the
``DatasetSpec.from_dict`` mapping a user writes for a custom dataset, defaults omitted.

Standard step schema produced from a spec (per episode, N steps):

==================  ==================  ======================================================
``images[view]``    N encoded frames    ``view`` in ``primary`` / ``secondary`` / ``wrist``
``depth[view]``     (N, H, W) float32   optional, metres (as stored by the dataset)
``action``          (N, 7) float32      delta xyz (3), delta roll-pitch-yaw (3), gripper in
                                        [0, 1] with **1 = open**
``proprio``         (N, P) float32      dataset-specific state (zeros when the dataset has none)
``language``        str                 the instruction (empty when unlabeled)
==================  ==================  ======================================================

Field expressions
-----------------
A field is a ``/``-separated path into an RLDS step with an optional numpy slice or index:
``"action/world_vector"``, ``"observation/state[:6]"``, ``"action[-8:-2]"``,
``"action/gripper_closedness_action[0]"``. ``"zeros:N"`` / ``"ones:N"`` insert constants and
``"quat2euler:<field>"`` converts an ``(x, y, z, w)`` quaternion to roll-pitch-yaw.
A user's own RLDS dataset is declared the same way in a config (``DatasetSpec.from_dict``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import json
import re
from collections.abc import Mapping, Sequence
from typing import Any

from falcon_jax.data.errors import DataValidationError, where
from falcon_jax.tree import check_keys

VIEWS = ("primary", "secondary", "wrist")

GRIPPER_RULES = {
    "none": "value already in [0, 1] with 1 = open",
    "clip01": "clip to [0, 1] (−1/+1 close/open encodings)",
    "invert": "1 − value (dataset uses 1 = closed)",
    "clip01_invert": "1 − clip(value, 0, 1)",
    "rel2abs": "relative ±1 open/close commands → absolute state (Octo rel2abs_gripper_actions)",
    "binarize": "continuous position → {0, 1}, intermediate values take the next settled state",
    "pm1_to_01": "(value + 1) / 2 for −1 close / +1 open encodings (CALVIN, falcon_jax sim)",
    "bool": "cast a boolean open flag to float",
    "divide255_invert": "1 − value / 255",
}

LANGUAGE_ENCODINGS = ("text", "unicode_codepoints")

_FIELD_RE = re.compile(r"^(?P<path>[A-Za-z0-9_./-]+?)(?:\[(?P<index>[-0-9:]*)\])?$")


@dataclasses.dataclass(frozen=True)
class Field:
    """A parsed field expression (see the module docstring)."""

    expr: str
    kind: str  # "key", "zeros", "ones", "quat2euler"
    path: tuple[str, ...] = ()
    index: slice | int | None = None
    size: int = 0  # for constants

    @staticmethod
    def parse(expr: str) -> Field:
        if not isinstance(expr, str) or not expr:
            raise DataValidationError(f"field expression must be a non-empty string, got {expr!r}")
        for const in ("zeros", "ones"):
            if expr.startswith(const + ":"):
                try:
                    size = int(expr.split(":", 1)[1])
                except ValueError:
                    raise DataValidationError(f"field {expr!r}: expected '{const}:<int>'") from None
                return Field(expr, const, size=size)
        if expr.startswith("quat2euler:"):
            inner = Field.parse(expr.split(":", 1)[1])
            return Field(expr, "quat2euler", inner.path, inner.index)
        m = _FIELD_RE.match(expr)
        if m is None:
            raise DataValidationError(
                f"field {expr!r}: expected 'path/to/key', 'path/to/key[a:b]' or 'path[i]'"
            )
        index: slice | int | None = None
        if m.group("index") is not None:
            text = m.group("index")
            if ":" in text:
                lo, hi = (text.split(":") + [""])[:2]
                index = slice(int(lo) if lo else None, int(hi) if hi else None)
            else:
                index = int(text)
        return Field(expr, "key", tuple(m.group("path").split("/")), index)

    @property
    def key(self) -> str:
        return "/".join(self.path)


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """How one RLDS dataset becomes the standard schema.

    Attributes:
      name: the TFDS builder name (directory name under the data dir).
      images: view (``primary``/``secondary``/``wrist``) → image key under ``observation``.
      depth: view → depth key under ``observation`` (optional).
      arm: field expressions concatenated into the 6 arm dims (delta xyz + delta rpy).
      gripper: field expression of the gripper action, or ``"const:<v>"``.
      gripper_rule: one of :data:`GRIPPER_RULES`.
      proprio: field expressions concatenated into the proprio vector ([] → a single zero).
      language: field expression of the instruction ("" → the dataset has none).
      language_encoding: ``text`` or ``unicode_codepoints`` (language_table's int32 array).
      drop_first_step: drop step 0 (Bridge V2 stores an all-zero first action).
      relabel_arm_from_state: ``field`` of the EEF state whose forward difference replaces the
        arm action (Bridge: reached-state deltas); the last step is dropped.
      intrinsics / extrinsics: per-view keys under ``observation`` (falcon_jax sim data).
      depth_mask: per-view keys of boolean depth validity (falcon_jax sim data).
      image_encoding_hint: informational ("jpeg"/"png"/"raw") for the report.
      notes: free text shown in the report (divergences from upstream, filters).
    """

    name: str
    images: Mapping[str, str]
    arm: tuple[str, ...]
    gripper: str
    gripper_rule: str = "none"
    depth: Mapping[str, str] = dataclasses.field(default_factory=dict)
    proprio: tuple[str, ...] = ()
    language: str = "language_instruction"
    language_encoding: str = "text"
    drop_first_step: bool = False
    relabel_arm_from_state: str = ""
    intrinsics: Mapping[str, str] = dataclasses.field(default_factory=dict)
    extrinsics: Mapping[str, str] = dataclasses.field(default_factory=dict)
    depth_mask: Mapping[str, str] = dataclasses.field(default_factory=dict)
    notes: str = ""

    def __post_init__(self):
        object.__setattr__(self, "images", dict(self.images))
        object.__setattr__(self, "depth", dict(self.depth))
        object.__setattr__(self, "intrinsics", dict(self.intrinsics))
        object.__setattr__(self, "extrinsics", dict(self.extrinsics))
        object.__setattr__(self, "depth_mask", dict(self.depth_mask))
        object.__setattr__(self, "arm", tuple(self.arm))
        object.__setattr__(self, "proprio", tuple(self.proprio))
        self.validate()

    # ------------------------------------------------------------------ validation
    def validate(self) -> None:
        loc = f"dataset spec {self.name!r}"
        for table_name in ("images", "depth", "intrinsics", "extrinsics", "depth_mask"):
            table = getattr(self, table_name)
            bad = sorted(set(table) - set(VIEWS))
            if bad:
                raise DataValidationError(
                    f"{loc}: {table_name} has unknown views {bad}; expected a subset of {VIEWS}"
                )
        if not self.images:
            raise DataValidationError(f"{loc}: at least one camera view is required")
        if self.gripper_rule not in GRIPPER_RULES:
            raise DataValidationError(
                f"{loc}: gripper_rule {self.gripper_rule!r} unknown; expected one of "
                f"{sorted(GRIPPER_RULES)}"
            )
        if self.language_encoding not in LANGUAGE_ENCODINGS:
            raise DataValidationError(
                f"{loc}: language_encoding {self.language_encoding!r} unknown; expected one of "
                f"{LANGUAGE_ENCODINGS}"
            )
        if not self.arm:
            raise DataValidationError(f"{loc}: arm needs at least one field expression")
        for expr in self.arm + self.proprio:
            Field.parse(expr)
        if not self.gripper.startswith("const:"):
            Field.parse(self.gripper)
        else:
            try:
                float(self.gripper.split(":", 1)[1])
            except ValueError:
                raise DataValidationError(
                    f"{loc}: gripper {self.gripper!r}: expected 'const:<float>'"
                ) from None
        if self.language:
            Field.parse(self.language)
        if self.relabel_arm_from_state:
            Field.parse(self.relabel_arm_from_state)

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return {
            f.name: (dict(v) if isinstance(v, Mapping) else list(v) if isinstance(v, tuple) else v)
            for f in dataclasses.fields(self)
            for v in [getattr(self, f.name)]
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DatasetSpec:
        """Builds a spec from a plain dict (e.g. a config), rejecting unknown keys."""
        d = dict(d)
        check_keys(d, cls, f"dataset spec {d.get('name', '?')!r}", error=DataValidationError)
        missing = [k for k in ("name", "images", "arm", "gripper") if k not in d]
        if missing:
            raise DataValidationError(
                f"dataset spec {d.get('name', '?')!r}: missing required keys {missing}"
            )
        for k in ("arm", "proprio"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def fingerprint(self) -> str:
        """A stable hash of everything that changes the standardised output."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    @property
    def action_dim(self) -> int:
        return 7


REGISTRY_FILE = "oxe_datasets.json"  # package data beside this module


def load_registry(text: str, source: str) -> dict[str, DatasetSpec]:
    """The specs of a registry file: ``{"datasets": [mapping, ...], "aliases": {name: name}}``.

    Each ``datasets`` entry is a :meth:`DatasetSpec.from_dict` mapping (the format of a declared
    custom dataset, docs/data.md); an alias names a second builder of the same data (Bridge V2's
    ``bridge_dataset`` is ``bridge_orig``) and gets that spec under its own name. ``source``
    names the file in every error, with the dataset and the key at fault.
    """
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataValidationError(
            f"{where(file=source)}: not valid JSON (line {e.lineno} column {e.colno}: {e.msg})"
        ) from None
    if not isinstance(doc, dict):
        raise DataValidationError(
            f"{where(file=source)}: expected a JSON object, got {type(doc).__name__}"
        )
    check_keys(doc, ("datasets", "aliases"), where(file=source), error=DataValidationError)
    entries, aliases = doc.get("datasets", []), doc.get("aliases", {})
    if not isinstance(entries, list):
        raise DataValidationError(
            f"{where(key='datasets', file=source)}: expected a list, got {type(entries).__name__}"
        )
    if not isinstance(aliases, dict):
        raise DataValidationError(
            f"{where(key='aliases', file=source)}: expected an object, got {type(aliases).__name__}"
        )
    specs: dict[str, DatasetSpec] = {}
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise DataValidationError(
                f"{where(key=f'datasets[{i}]', file=source)}: expected an object, got "
                f"{type(entry).__name__}"
            )
        # Field.parse's messages name only the expression: the location adds the dataset
        loc = where(entry.get("name", "?"), key=f"datasets[{i}]", file=source)
        try:
            spec = DatasetSpec.from_dict(entry)
        except DataValidationError as e:
            raise DataValidationError(f"{loc}: {e}") from None
        if spec.name in specs:
            first = list(specs).index(spec.name)
            raise DataValidationError(f"{loc}: declared again (first at datasets[{first}])")
        specs[spec.name] = spec
    for alias, target in aliases.items():
        loc = where(alias, key=f"aliases[{alias!r}]", file=source)
        if alias in specs:
            raise DataValidationError(f"{loc}: the alias is also a declared dataset")
        if target not in specs:
            raise DataValidationError(
                f"{loc}: names {target!r}, which the file does not declare; declared: "
                f"{sorted(specs)}"
            )
        specs[alias] = dataclasses.replace(specs[target], name=alias)
    return specs


def _load_builtin_registry() -> dict[str, DatasetSpec]:
    resource = importlib.resources.files(__package__) / REGISTRY_FILE
    return load_registry(resource.read_text(encoding="utf-8"), str(resource))


OXE_DATASETS: dict[str, DatasetSpec] = _load_builtin_registry()


def get_spec(name: str, custom: Mapping[str, Any] | DatasetSpec | str | None = None) -> DatasetSpec:
    """The spec of a registered dataset, or a custom one declared in a config.

    ``custom`` may be a full spec dict, a :class:`DatasetSpec`, or the name of a registered spec
    to reuse under ``name`` (e.g. ``"falcon_sim"`` for any collection written by
    ``falcon_jax.envs.collect``).
    """
    if isinstance(custom, DatasetSpec):
        return custom
    if isinstance(custom, str) and custom:
        return dataclasses.replace(get_spec(custom), name=name)
    if custom:
        d = dict(custom)
        d.setdefault("name", name)
        return DatasetSpec.from_dict(d)
    if name not in OXE_DATASETS:
        raise DataValidationError(
            f"dataset {name!r} is not in the registry and no custom 'spec' was given; known: "
            f"{sorted(OXE_DATASETS)}"
        )
    return OXE_DATASETS[name]


def spec_for_sim(name: str) -> DatasetSpec:
    """The falcon_sim spec renamed to a particular collection."""
    return dataclasses.replace(OXE_DATASETS["falcon_sim"], name=name)


def required_keys(spec: DatasetSpec) -> list[str]:
    """Every step key the spec reads (for construction-time schema validation)."""
    keys = [
        f"observation/{k}"
        for table in (spec.images, spec.depth, spec.intrinsics, spec.extrinsics, spec.depth_mask)
        for k in table.values()
    ]
    exprs: Sequence[str] = list(spec.arm) + list(spec.proprio)
    if not spec.gripper.startswith("const:"):
        exprs = list(exprs) + [spec.gripper]
    if spec.language:
        exprs = list(exprs) + [spec.language]
    if spec.relabel_arm_from_state:
        exprs = list(exprs) + [spec.relabel_arm_from_state]
    for e in exprs:
        f = Field.parse(e)
        if f.kind in ("key", "quat2euler"):
            keys.append(f.key)
    return sorted(set(keys))
