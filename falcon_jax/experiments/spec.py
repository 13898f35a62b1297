"""Experiment declarations: ``configs/experiments/<name>.py`` → an :class:`Experiment` of arms.

An experiment file's ``get_config()`` (or ``get_config(size)``, when an arm depends on the size:
``"tiny"`` / ``"small"``) returns a ConfigDict with:

- ``name``: the file's stem; ``claim``: the paper's claim the experiment measures (one paragraph);
- ``base``: the training config under ``configs/`` every arm starts from (``"demo"``);
- ``common``: overrides applied to every arm (the data the experiment trains on);
- ``sizes``: ``{size: overrides}``, this experiment's part of each size (its tasks, episode
  counts); an ``eval`` entry there applies over the experiment's ``eval``;
- ``eval``: the evaluation every arm runs (``falcon_jax.policy.evaluate.EvalConfig`` fields over the
  base config's ``eval``), one for all arms so they meet the same episodes;
- ``measure``: ``"success"`` (per task × variation) or ``"chains"`` (CALVIN-style 1..5 in a row);
- ``esm_quality`` (optional): the ESM's own quality on held-out scenes, measured for every arm
  that pre-trains an ESM (:mod:`falcon_jax.experiments.esm_quality`: ``episodes``, ``seed``,
  ``batch_size``, ``batches``, ``inputs``);
- ``comparisons`` (optional): ``[[arm, reference], ...]``, the seed-paired differences the
  report tables (:func:`falcon_jax.experiments.stats.paired_difference`: the arm's overall
  success, or average chain length, minus the reference's, per seed);
- ``arms``: a list of ``dict(name=..., overrides=..., test_inputs=...)``, in table order. An arm's
  ``overrides`` are nested dicts (:func:`at` / :func:`merge` build them) applied strictly to the
  base: an unknown key is an error naming the arm and the key. ``test_inputs`` is what the policy
  feeds the ESM at evaluation (:data:`TEST_INPUTS`). The arm's policy is the checkpoint of its last
  ``run_stages`` entry.

Overrides are applied in this order: size model (:mod:`falcon_jax.experiments.sizes`), the
experiment's ``sizes[size]``, ``common``, the arm's ``overrides``; then ``eval``.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

import ml_collections

from falcon_jax.experiments.esm_quality import check_section
from falcon_jax.recipe.configs_lib import ConfigError, load_config_file, to_jsonable

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CONFIG_DIR = os.path.join(REPO, "configs")
EXPERIMENT_DIR = os.path.join(CONFIG_DIR, "experiments")
EXPERIMENTS = ("main", "modality", "fusion", "esm", "long_horizon")
MEASURES = ("success", "chains")
# What the policy feeds the ESM at test: (use_depth, use_camera); None = as the arm trained.
TEST_INPUTS: Mapping[str, tuple[bool, bool] | None] = {
    "as_trained": None,
    "rgb": (False, False),
    "depth": (True, False),
    "depth_pose": (True, True),
}
EXPERIMENT_KEYS = (
    "name",
    "claim",
    "base",
    "common",
    "sizes",
    "eval",
    "measure",
    "arms",
    "esm_quality",
    "comparisons",
)
ARM_KEYS = ("name", "overrides", "test_inputs")


def at(path: str, value: Any) -> dict:
    """``at("model.head.fusion", "film")`` → ``{"model": {"head": {"fusion": "film"}}}``."""
    out: Any = value
    for key in reversed(path.split(".")):
        out = {key: out}
    return out


def merge(*trees: Mapping) -> dict:
    """Deep merge of nested override dicts; later trees win leaf by leaf."""
    out: dict = {}
    for tree in trees:
        for k, v in dict(tree).items():
            if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
                out[k] = merge(out[k], v)
            else:
                out[k] = copy.deepcopy(to_jsonable(v) if isinstance(v, Mapping) else v)
    return out


def _coerce(value: Any, like: Any) -> Any:
    """``value`` in the container type of ``like`` (configs hold tuples, JSON trees lists)."""
    if isinstance(like, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(like, list) and isinstance(value, tuple):
        return list(value)
    return value


def _optional_keys(prefix: str) -> tuple[str, ...]:
    """Keys a section reads when present though the base config may leave them out: a stage's
    (``config.stages.<name>``) are the recipe's ``STAGE_KEYS``."""
    from falcon_jax.recipe.task import STAGE_KEYS

    parts = prefix.split(".")
    return STAGE_KEYS if len(parts) == 3 and parts[:2] == ["config", "stages"] else ()


def apply_tree(config: Any, tree: Mapping, where: str, prefix: str = "config") -> None:
    """Sets every leaf of the nested dict ``tree`` in ``config`` (in place).

    A mapping value descends into the section of the same name, any other value replaces the
    field (sections may be replaced by a whole mapping only where the field is not a section). A
    stage may also get a key of the recipe's ``STAGE_KEYS`` that the base leaves unset (e.g.
    ``condition_scheme``).

    Raises:
      ConfigError: an unknown key (naming ``where``, the full path and the section's keys) or a
        value ml_collections refuses for the field's type.
    """
    for key, value in dict(tree).items():
        path = f"{prefix}.{key}"
        is_section = isinstance(config, (ml_collections.ConfigDict, dict))
        if is_section and key not in config and key in _optional_keys(prefix):
            config[key] = copy.deepcopy(value)  # a key the section reads but the base leaves unset
            continue
        if not is_section or key not in config:
            keys = ", ".join(sorted(config)) if is_section else "(not a section)"
            raise ConfigError(f"{where}: unknown config key {path}; {prefix} has keys {keys}")
        current = config[key]
        if isinstance(value, Mapping) and isinstance(current, (ml_collections.ConfigDict, dict)):
            apply_tree(current, value, where, path)
            continue
        try:
            config[key] = _coerce(copy.deepcopy(value), current)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: {path}: {e}") from None


@dataclasses.dataclass(frozen=True)
class Arm:
    """One arm: its name, its overrides (nested dict), the built training config and what the
    policy feeds the ESM at test."""

    name: str
    overrides: Mapping
    config: ml_collections.ConfigDict
    test_inputs: str

    @property
    def policy_stage(self) -> str:
        """The stage whose checkpoint is the arm's policy (its last ``run_stages`` entry)."""
        return list(self.config.run_stages)[-1]


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    path: str
    claim: str
    size: str
    measure: str
    eval: Mapping
    arms: tuple[Arm, ...]
    esm_quality: Mapping | None = None  # esm_quality.check_section's output
    comparisons: tuple[tuple[str, str], ...] = ()  # (arm, reference): seed-paired differences

    def arm(self, name: str) -> Arm:
        for a in self.arms:
            if a.name == name:
                return a
        raise KeyError(f"experiment {self.name!r} has no arm {name!r}; arms: {self.arm_names}")

    @property
    def arm_names(self) -> list[str]:
        return [a.name for a in self.arms]


def experiment_path(name: str, config_dir: str | None = None) -> str:
    path = os.path.join(config_dir or EXPERIMENT_DIR, f"{name}.py")
    if not os.path.isfile(path):
        known = sorted(
            f[:-3]
            for f in os.listdir(config_dir or EXPERIMENT_DIR)
            if f.endswith(".py") and not f.startswith("_")
        )
        raise ConfigError(f"no experiment {name!r}: {path} does not exist; experiments: {known}")
    return path


def base_config(base: str, size: str) -> ml_collections.ConfigDict:
    """``configs/<base>.py`` with the model, data and steps of ``size``."""
    from falcon_jax.experiments.sizes import apply_size

    config = load_config_file(os.path.join(CONFIG_DIR, f"{base}.py"))
    return apply_size(config, size)


def build_arm_config(
    base: ml_collections.ConfigDict,
    trees: Sequence[Mapping],
    eval_trees: Sequence[Mapping],
    where: str,
) -> ml_collections.ConfigDict:
    """A deep copy of ``base`` with ``trees`` applied in order, then ``eval_trees`` to its
    ``eval`` section."""
    config = copy.deepcopy(base)
    for tree in trees:
        apply_tree(config, tree, where)
    if "eval" not in config:
        raise ConfigError(f"{where}: the base config has no eval section")
    for tree in eval_trees:
        apply_tree(config.eval, tree, f"{where} (experiment eval)", "config.eval")
    return config


def _takes_size(path: str) -> bool:
    """Whether the experiment file's ``get_config`` takes the size (``get_config(size)``)."""
    import ast

    with open(path) as f:
        tree = ast.parse(f.read(), path)
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == "get_config":
            return bool(node.args.args)
    return False


def load_experiment(name: str, size: str = "tiny", config_dir: str | None = None) -> Experiment:
    """Loads and validates ``configs/experiments/<name>.py`` at ``size``.

    Raises:
      ConfigError: naming the file and the key — unknown experiment keys, an arm that overrides
        ``eval`` (every arm runs the experiment's evaluation), duplicate arm names, an unknown
        ``test_inputs`` or ``measure``, or any override that does not apply.
    """
    from falcon_jax.experiments.sizes import SIZES

    path = experiment_path(name, config_dir)
    raw = load_config_file(f"{path}:{size}" if _takes_size(path) else path)
    unknown = sorted(set(raw) - set(EXPERIMENT_KEYS))
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}; expected {list(EXPERIMENT_KEYS)}")
    if raw.get("name") != name:
        raise ConfigError(
            f"{path}: name must be {name!r} (the file's stem), got {raw.get('name')!r}"
        )
    if size not in SIZES:
        raise ConfigError(f"unknown size {size!r}; sizes: {list(SIZES)}")
    measure = raw.get("measure", "success")
    if measure not in MEASURES:
        raise ConfigError(f"{path}: measure must be one of {MEASURES}, got {measure!r}")
    sizes = to_jsonable(raw.get("sizes", {}))
    bad_sizes = sorted(set(sizes) - set(SIZES))
    if bad_sizes:
        raise ConfigError(f"{path}: sizes has unknown size(s) {bad_sizes}; sizes: {list(SIZES)}")
    base = base_config(raw.get("base", "demo"), size)
    common = to_jsonable(raw.get("common", {}))
    eval_section = to_jsonable(raw.get("eval", {}))
    size_tree = dict(sizes.get(size, {}))
    size_eval = size_tree.pop("eval", {})  # after the experiment's eval section
    arms, seen = [], set()
    for i, spec in enumerate(raw.get("arms", [])):
        spec = to_jsonable(spec)
        where = f"{path} arm {spec.get('name', i)!r}"
        bad = sorted(set(spec) - set(ARM_KEYS))
        if bad:
            raise ConfigError(f"{where}: unknown key(s) {bad}; expected {list(ARM_KEYS)}")
        arm_name = spec.get("name")
        if not arm_name or arm_name in seen:
            raise ConfigError(f"{where}: every arm needs a unique name (got {arm_name!r})")
        seen.add(arm_name)
        overrides = spec.get("overrides", {})
        if "eval" in overrides:
            raise ConfigError(
                f"{where}: overrides eval; every arm runs the experiment's eval section "
                "(the same episodes) — vary test_inputs instead"
            )
        test_inputs = spec.get("test_inputs", "as_trained")
        if test_inputs not in TEST_INPUTS:
            raise ConfigError(
                f"{where}: test_inputs must be one of {list(TEST_INPUTS)}, got {test_inputs!r}"
            )
        config = build_arm_config(
            base, [size_tree, common, overrides], [eval_section, size_eval], where
        )
        arms.append(Arm(arm_name, overrides, config, test_inputs))
    if not arms:
        raise ConfigError(f"{path}: no arms")
    try:
        esm_quality = check_section(
            to_jsonable(raw["esm_quality"]) if "esm_quality" in raw else None, path
        )
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if esm_quality and all(esm_stage(a.config) is None for a in arms):
        raise ConfigError(f"{path}: esm_quality is set but no arm runs an esm_pretrain stage")
    comparisons = _comparisons(raw.get("comparisons", []), [a.name for a in arms], path)
    experiment = Experiment(
        name=name,
        path=path,
        claim=str(raw.get("claim", "")),
        size=size,
        measure=measure,
        eval=to_jsonable(arms[0].config.eval),
        arms=tuple(arms),
        esm_quality=esm_quality,
        comparisons=comparisons,
    )
    for arm in arms:
        validate_arm(experiment, arm)
    return experiment


def _comparisons(raw: Any, arm_names: Sequence[str], path: str) -> tuple[tuple[str, str], ...]:
    """``[[arm, reference], ...]`` → pairs of distinct arm names, each pair once."""
    pairs = []
    for i, entry in enumerate(to_jsonable(raw)):
        if not isinstance(entry, (list, tuple)) or len(entry) != 2:
            raise ConfigError(
                f"{path}: comparisons[{i}] must be a pair [arm, reference], got {entry!r}"
            )
        pair = (str(entry[0]), str(entry[1]))
        unknown = [n for n in pair if n not in arm_names]
        if unknown:
            raise ConfigError(
                f"{path}: comparisons[{i}] names no arm {unknown[0]!r}; arms: {list(arm_names)}"
            )
        if pair[0] == pair[1] or pair in pairs:
            raise ConfigError(
                f"{path}: comparisons[{i}] {list(pair)} compares an arm with itself or repeats a pair"
            )
        pairs.append(pair)
    return tuple(pairs)


def esm_stage(config: Any) -> str | None:
    """The ``esm_pretrain`` stage among ``config.run_stages``, or None."""
    return next((s for s in config.run_stages if config.stages[s]["kind"] == "esm_pretrain"), None)


def validate_arm(experiment: Experiment, arm: Arm) -> None:
    """Checks what training and evaluation would reject late: every stage's keys and components,
    the (2D where trained so) model config, ``init_from`` references, the evaluation settings and
    that ``test_inputs`` only asks for conditioning the arm's model has.

    Raises:
      ConfigError: naming the experiment file, the arm and the offending stage or key.
    """
    from falcon_jax.policy.evaluate import EvalConfig
    from falcon_jax.recipe.configs_lib import model_config_from
    from falcon_jax.recipe.task import stage_config

    where = f"{experiment.path} arm {arm.name!r}"
    c = arm.config
    stages = list(c.run_stages)
    if not stages:
        raise ConfigError(f"{where}: run_stages is empty")
    try:
        model = model_config_from(c)
        for i, name in enumerate(stages):
            if name not in c.stages:
                raise ConfigError(f"{where}: run_stages names {name!r}; stages: {sorted(c.stages)}")
            stage = to_jsonable(c.stages[name])
            if stage["kind"] == "vla_2d":
                model_config_from(c, two_d=True)
            stage_config(name, stage)
            for j, entry in enumerate(stage.get("init_from", ())):
                source = str(entry["source"])
                up = source[len("stage:") :] if source.startswith("stage:") else None
                if up is not None and "|" not in source and up not in stages[:i]:
                    raise ConfigError(
                        f"{where}: stages.{name}.init_from[{j}] reads stage {up!r}, which "
                        f"does not run before it (run_stages {stages})"
                    )
        EvalConfig.from_dict(to_jsonable(c.eval))
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"{where}: {e}") from None
    wanted = TEST_INPUTS[arm.test_inputs]
    final_kind = c.stages[arm.policy_stage]["kind"]
    if final_kind == "esm_pretrain":
        raise ConfigError(f"{where}: the last stage {arm.policy_stage!r} trains no policy")
    if wanted is not None:
        has_esm = final_kind != "vla_2d" and model.esm is not None
        depth, camera = wanted
        if (depth and not (has_esm and model.esm_depth)) or (
            camera and not (has_esm and model.esm_camera)
        ):
            raise ConfigError(
                f"{where}: test_inputs {arm.test_inputs!r} feeds depth={depth} camera={camera}, "
                f"but the policy ({arm.policy_stage}) was trained with "
                f"esm_depth={has_esm and model.esm_depth}, esm_camera={has_esm and model.esm_camera}"
            )
