"""Optimiser stages: which parameters train, with which AdamW hyper-parameters and schedule.

A :class:`StageConfig` is an ordered list of ``(regex, group)`` rules over '/'-joined parameter
paths (see :mod:`falcon_jax.train.paths`) plus a dict of groups. A group is either frozen (``None``
or ``"frozen"``) or a :class:`GroupConfig` (learning rate, warm-up, schedule, weight decay, Adam
betas). Every parameter must be matched (``re.fullmatch``) by **exactly one** rule; anything else
is a :class:`StageRulesError` naming the parameters and the rules, because a silently untrained or
silently trained parameter is the most expensive bug a staged recipe can have.

The optimizer (:class:`StageOptimizer`) works on the *trainable* half of the parameter tree only
(:func:`partition` replaces frozen leaves by ``None``), so

- the train step differentiates only with respect to trainable leaves (no weight gradients are
  computed for frozen branches),
- frozen groups hold no optimizer state at all (:func:`frozen_state_paths` checks it),
- frozen leaves never go through an optimizer update, so they stay bit-identical.

Each trainable group is ``scale_by_adam -> add_decayed_weights -> scale_by_learning_rate`` inside
``optax.multi_transform``: AdamW with decoupled weight decay exactly as ``torch.optim.AdamW`` (the
official trainer's optimiser; betas/eps default to PyTorch's). Optional global-norm clipping runs
before it, over all trainable gradients together (as ``torch.nn.utils.clip_grad_norm_``).
Gradient accumulation and EMA are implemented by the train step (:mod:`falcon_jax.train.step`),
from ``grad_accum_steps`` and ``ema_decay`` here.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax

from falcon_jax.nn.precision import canonical_dtype
from falcon_jax.train import paths as paths_lib
from falcon_jax.tree import check_keys

FROZEN = "frozen"
SCHEDULES = ("constant", "cosine")


class StageRulesError(ValueError):
    """The rules of a stage do not assign every parameter to exactly one group."""


def _reject_unknown(cls_name: str, d: Mapping[str, Any], allowed: Sequence[str]) -> None:
    check_keys(d, allowed, f"{cls_name}.from_dict")


@dataclasses.dataclass(frozen=True)
class GroupConfig:
    """AdamW hyper-parameters and learning-rate schedule of one trainable parameter group.

    Attributes:
      lr: peak learning rate.
      schedule: "constant" (the paper's recipe) or "cosine".
      warmup_steps: linear warm-up from 0 over this many optimizer updates. The lr of update ``n``
        (0-based) is ``lr * n / warmup_steps`` during warm-up, as Hugging Face's
        ``get_constant_schedule_with_warmup`` stepped once per update (so the very first update has
        lr 0 when warming up).
      decay_steps: cosine only: the update at which the cosine reaches ``lr * min_lr_ratio``
        (counted from 0, warm-up included); constant afterwards.
      min_lr_ratio: cosine floor as a fraction of ``lr``.
      weight_decay: decoupled weight decay (``p -= lr * wd * p``), PyTorch AdamW semantics.
      weight_decay_exclude: optional regex (fullmatch on the parameter path) of parameters that get
        no weight decay, e.g. ``r".*/(bias|scale)"``. The official trainer decays everything.
      b1, b2, eps: Adam moments and epsilon (PyTorch defaults).
    """

    lr: float
    schedule: str = "constant"
    warmup_steps: int = 0
    decay_steps: int | None = None
    min_lr_ratio: float = 0.0
    weight_decay: float = 0.0
    weight_decay_exclude: str | None = None
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8

    def __post_init__(self):
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"GroupConfig.lr: expected a finite positive float, got {self.lr!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"GroupConfig.schedule: expected one of {SCHEDULES}, got {self.schedule!r}"
            )
        if int(self.warmup_steps) != self.warmup_steps or self.warmup_steps < 0:
            raise ValueError(
                f"GroupConfig.warmup_steps: expected an int >= 0, got {self.warmup_steps!r}"
            )
        if self.schedule == "cosine":
            if self.decay_steps is None or self.decay_steps <= self.warmup_steps:
                raise ValueError(
                    "GroupConfig.decay_steps: the cosine schedule needs decay_steps > warmup_steps, "
                    f"got decay_steps={self.decay_steps!r}, warmup_steps={self.warmup_steps}"
                )
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(
                f"GroupConfig.min_lr_ratio: expected a value in [0, 1], got {self.min_lr_ratio!r}"
            )
        if self.weight_decay < 0:
            raise ValueError(f"GroupConfig.weight_decay: expected >= 0, got {self.weight_decay!r}")
        if not (0.0 <= self.b1 < 1.0 and 0.0 <= self.b2 < 1.0):
            raise ValueError(
                f"GroupConfig.b1/b2: expected values in [0, 1), got b1={self.b1!r}, b2={self.b2!r}"
            )
        if not self.eps > 0:
            raise ValueError(f"GroupConfig.eps: expected > 0, got {self.eps!r}")
        if self.weight_decay_exclude is not None:
            try:
                re.compile(self.weight_decay_exclude)
            except re.error as e:
                raise ValueError(
                    f"GroupConfig.weight_decay_exclude: invalid regex {self.weight_decay_exclude!r}: {e}"
                ) from e

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GroupConfig:
        _reject_unknown("GroupConfig", d, [f.name for f in dataclasses.fields(cls)])
        if "lr" not in d:
            raise ValueError(f"GroupConfig.from_dict: missing required key 'lr' in {dict(d)}")
        return cls(**dict(d))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def learning_rate_schedule(self) -> Callable[[jax.Array], jax.Array]:
        """``count -> lr`` where count is the number of updates already applied."""
        peak, warmup = float(self.lr), int(self.warmup_steps)
        floor = peak * float(self.min_lr_ratio)
        decay_steps = self.decay_steps

        def schedule(count):
            count = jnp.asarray(count, jnp.float32)
            warm = jnp.minimum(count / warmup, 1.0) if warmup > 0 else jnp.float32(1.0)
            if self.schedule == "constant":
                return peak * warm
            progress = jnp.clip((count - warmup) / (decay_steps - warmup), 0.0, 1.0)
            cosine = floor + (peak - floor) * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
            return jnp.where(count < warmup, peak * warm, cosine)

        return schedule


def _parse_group(name: str, value: Any) -> GroupConfig | None:
    if value is None or value == FROZEN:
        return None
    if isinstance(value, GroupConfig):
        return value
    if isinstance(value, Mapping):
        return GroupConfig.from_dict(value)
    raise ValueError(
        f"StageConfig.groups[{name!r}]: expected None / 'frozen', a GroupConfig or a dict, got {value!r}"
    )


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """One training stage: parameter-group rules, group hyper-parameters and step options.

    Attributes:
      name: used in messages and logs ("stage1", "kosmos_vla_2d", ...).
      rules: ordered ``(regex, group)`` pairs; each regex is ``re.fullmatch``-ed against every
        '/'-joined parameter path; each parameter must match exactly one rule.
      groups: group name -> :class:`GroupConfig`, or ``None`` for a frozen group.
      clip_grad_norm: global-norm clipping of the trainable gradients (``None`` = off, the
        official default in effect).
      grad_accum_steps: split each global batch into this many micro-batches inside the step.
      ema_decay: keep an exponential moving average of the trainable parameters (``None`` = off).
      frozen_dtype: storage dtype of frozen floating parameters ("float32" keeps them as loaded,
        "bfloat16" halves their memory); trainable parameters are always float32.
      allow_unused_rules: permit rules that match no parameter (for presets shared between models);
        by default such a rule is an error, since it usually is a typo.
    """

    name: str
    rules: tuple
    groups: Mapping[str, GroupConfig | None]
    clip_grad_norm: float | None = None
    grad_accum_steps: int = 1
    ema_decay: float | None = None
    frozen_dtype: str = "float32"
    allow_unused_rules: bool = False

    def __post_init__(self):
        rules = tuple(tuple(r) for r in self.rules)
        for i, rule in enumerate(rules):
            if len(rule) != 2 or not all(isinstance(x, str) for x in rule):
                raise ValueError(
                    f"StageConfig.rules[{i}]: expected a (regex, group) pair of strings, got {rule!r}"
                )
            try:
                re.compile(rule[0])
            except re.error as e:
                raise ValueError(
                    f"StageConfig.rules[{i}]: invalid regex {rule[0]!r}: {e}"
                ) from None
        groups = {str(k): _parse_group(k, v) for k, v in dict(self.groups).items()}
        for i, (regex, group) in enumerate(rules):
            if group not in groups:
                raise ValueError(
                    f"stage {self.name!r}: rule #{i} {regex!r} -> {group!r} names an unknown group; "
                    f"groups are {sorted(groups)}"
                )
        if not rules:
            raise ValueError(f"stage {self.name!r}: StageConfig.rules is empty")
        if self.clip_grad_norm is not None and not self.clip_grad_norm > 0:
            raise ValueError(
                f"StageConfig.clip_grad_norm: expected None or > 0, got {self.clip_grad_norm!r}"
            )
        if int(self.grad_accum_steps) != self.grad_accum_steps or self.grad_accum_steps < 1:
            raise ValueError(
                f"StageConfig.grad_accum_steps: expected an int >= 1, got {self.grad_accum_steps!r}"
            )
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(
                f"StageConfig.ema_decay: expected None or a value in (0, 1), got {self.ema_decay!r}"
            )
        canonical_dtype(self.frozen_dtype)  # raises on an unknown name
        object.__setattr__(self, "rules", rules)
        object.__setattr__(self, "groups", groups)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StageConfig:
        _reject_unknown("StageConfig", d, [f.name for f in dataclasses.fields(cls)])
        for key in ("name", "rules", "groups"):
            if key not in d:
                raise ValueError(f"StageConfig.from_dict: missing required key {key!r}")
        return cls(**dict(d))

    def to_dict(self) -> dict:
        """JSON-friendly form (stored with checkpoints, compared on resume)."""
        d = dataclasses.asdict(self)
        d["rules"] = [list(r) for r in self.rules]
        d["groups"] = {k: (None if v is None else v.to_dict()) for k, v in self.groups.items()}
        return d

    @property
    def trainable_groups(self) -> list[str]:
        return [g for g, cfg in self.groups.items() if cfg is not None]


def _format_rule(i: int, rule: tuple) -> str:
    return f"#{i} {rule[0]!r} -> {rule[1]}"


def label_params(params: Any, stage: StageConfig) -> Any:
    """The group name of every parameter (a tree like ``params`` with string leaves).

    Works on concrete arrays and on ``jax.eval_shape`` output alike.

    Raises:
      StageRulesError: a parameter matched by no rule or by several rules, or (unless
        ``stage.allow_unused_rules``) a rule that matches no parameter; the message lists them all.
    """
    compiled = [re.compile(regex) for regex, _ in stage.rules]
    uncovered: list[str] = []
    multiple: list[tuple[str, list[int]]] = []
    used = [0] * len(compiled)
    labels = {}

    def label(path: str, leaf: Any) -> str:
        hits = [i for i, rx in enumerate(compiled) if rx.fullmatch(path)]
        for i in hits:
            used[i] += 1
        if not hits:
            uncovered.append(path)
            return ""
        if len(hits) > 1:
            multiple.append((path, hits))
        labels[path] = stage.rules[hits[0]][1]
        return stage.rules[hits[0]][1]

    tree = paths_lib.map_with_paths(label, params)
    n = len(labels) + len(uncovered)
    problems = []
    if uncovered:
        problems.append(
            f"{len(uncovered)} of {n} parameters matched by no rule:\n"
            + "\n".join(f"  {p}" for p in uncovered)
        )
    if multiple:
        problems.append(
            f"{len(multiple)} of {n} parameters matched by more than one rule:\n"
            + "\n".join(
                f"  {p}: " + ", ".join(_format_rule(i, stage.rules[i]) for i in hits)
                for p, hits in multiple
            )
        )
    unused = [i for i, count in enumerate(used) if count == 0]
    if unused and not stage.allow_unused_rules:
        problems.append(
            "rules matching no parameter (a typo? set allow_unused_rules=True for shared presets):\n"
            + "\n".join(f"  {_format_rule(i, stage.rules[i])}" for i in unused)
        )
    if problems:
        rules = "\n".join(f"  {_format_rule(i, r)}" for i, r in enumerate(stage.rules))
        raise StageRulesError(
            f"stage {stage.name!r}: every parameter must be matched (re.fullmatch on its '/'-joined path) "
            f"by exactly one rule.\n" + "\n".join(problems) + f"\nrules:\n{rules}"
        )
    return tree


def trainable_mask(labels: Any, stage: StageConfig) -> Any:
    """``True`` for parameters of trainable groups (a bool tree like ``labels``)."""
    return jax.tree.map(lambda g: stage.groups[g] is not None, labels)


def partition(params: Any, mask: Any) -> tuple[Any, Any]:
    """Splits ``params`` into ``(trainable, frozen)`` trees of the same structure.

    Args:
      params: the full parameter tree.
      mask: a bool tree like ``params`` (``True`` = trainable), e.g. :func:`trainable_mask`.

    Returns:
      ``trainable`` holds the trainable leaves and ``None`` at frozen positions; ``frozen`` the
      reverse. ``None`` is an empty pytree node, so ``jax.grad`` / optax see only real leaves.
    """
    trainable = jax.tree.map(lambda p, m: p if m else None, params, mask)
    frozen = jax.tree.map(lambda p, m: None if m else p, params, mask)
    return trainable, frozen


def merge(trainable: Any, frozen: Any) -> Any:
    """Inverse of :func:`partition`."""
    return jax.tree.map(
        lambda t, f: f if t is None else t, trainable, frozen, is_leaf=paths_lib.is_none
    )


def _mask_like(trainable: Any, predicate: Callable[[str], bool]) -> Any:
    return paths_lib.map_with_paths(lambda path, _: predicate(path), trainable)


@dataclasses.dataclass(frozen=True)
class StageOptimizer:
    """A stage's optimizer bound to one parameter tree structure.

    Attributes:
      stage: the :class:`StageConfig`.
      labels: group name per parameter (tree like the params).
      mask: ``True`` per trainable parameter.
      tx: the optax transformation; it acts on the *trainable* tree of :meth:`partition`.
      schedules: trainable group -> ``count -> lr``.
    """

    stage: StageConfig
    labels: Any
    mask: Any
    tx: optax.GradientTransformation
    schedules: Mapping[str, Callable[[jax.Array], jax.Array]]

    def partition(self, params: Any) -> tuple[Any, Any]:
        return partition(params, self.mask)

    def merge(self, trainable: Any, frozen: Any) -> Any:
        return merge(trainable, frozen)

    def init(self, params: Any) -> Any:
        """Optimizer state for the trainable part of ``params`` (frozen leaves get none)."""
        return self.tx.init(self.partition(params)[0])

    def learning_rates(self, count: jax.Array) -> dict[str, jax.Array]:
        return {group: fn(count) for group, fn in self.schedules.items()}

    def cast_frozen(self, params: Any) -> Any:
        """Frozen floating leaves in ``stage.frozen_dtype``; trainable leaves in float32."""
        frozen_dtype = canonical_dtype(self.stage.frozen_dtype)

        def cast(p, trainable):
            if not jnp.issubdtype(p.dtype, jnp.floating):
                return p
            return p.astype(jnp.float32 if trainable else frozen_dtype)

        return jax.tree.map(cast, params, self.mask)

    def group_sizes(self, params: Any) -> dict[str, int]:
        """Number of scalars per group (frozen groups included), for logs."""
        sizes = {g: 0 for g in self.stage.groups}
        for (_, label), (_, p) in zip(
            paths_lib.leaves_with_paths(self.labels), paths_lib.leaves_with_paths(params)
        ):
            sizes[label] += int(math.prod(p.shape))
        return sizes


def make_optimizer(stage: StageConfig, params: Any) -> StageOptimizer:
    """Builds the optimizer of ``stage`` for the structure of ``params`` (arrays or abstract).

    Raises:
      StageRulesError: see :func:`label_params`; also when the stage trains nothing.
    """
    labels = label_params(params, stage)
    mask = trainable_mask(labels, stage)
    trainable_labels = jax.tree.map(lambda g, m: g if m else None, labels, mask)
    used_groups = {g for g in jax.tree.leaves(trainable_labels)}
    if not used_groups:
        raise StageRulesError(f"stage {stage.name!r}: every parameter is frozen; nothing to train")
    template = partition(params, mask)[0]

    transforms, schedules = {}, {}
    for group in sorted(used_groups):
        cfg = stage.groups[group]
        schedule = cfg.learning_rate_schedule()
        schedules[group] = schedule
        chain = [optax.scale_by_adam(b1=cfg.b1, b2=cfg.b2, eps=cfg.eps)]
        if cfg.weight_decay > 0:
            exclude = re.compile(cfg.weight_decay_exclude) if cfg.weight_decay_exclude else None
            decay_mask = _mask_like(
                template, lambda path: exclude is None or not exclude.fullmatch(path)
            )
            chain.append(optax.add_decayed_weights(cfg.weight_decay, mask=decay_mask))
        chain.append(optax.scale_by_learning_rate(schedule))
        transforms[group] = optax.chain(*chain)

    parts = []
    if stage.clip_grad_norm is not None:
        parts.append(optax.clip_by_global_norm(stage.clip_grad_norm))
    parts.append(optax.multi_transform(transforms, trainable_labels))
    tx = optax.chain(*parts)
    return StageOptimizer(stage=stage, labels=labels, mask=mask, tx=tx, schedules=schedules)


def frozen_state_paths(opt_state: Any, params: Any, mask: Any) -> list[str]:
    """Optimizer-state leaves that belong to frozen parameters (should be empty).

    A state leaf belongs to a parameter when the state leaf's path ends with the parameter's path
    and has its shape (how optax nests per-parameter moments inside its states).
    """
    frozen = {}
    for (path, p), (_, m) in zip(
        paths_lib.leaves_with_paths(params), paths_lib.leaves_with_paths(mask)
    ):
        if not m:
            frozen[tuple(path.split("/"))] = tuple(p.shape)
    offenders = []
    for path, leaf in paths_lib.leaves_with_paths(opt_state):
        if not hasattr(leaf, "shape"):
            continue
        keys = tuple(path.split("/"))
        for i in range(len(keys)):
            if frozen.get(keys[i:]) == tuple(leaf.shape):
                offenders.append(path)
                break
    return offenders


def assert_frozen_have_no_state(opt_state: Any, params: Any, mask: Any) -> None:
    """Raises ``AssertionError`` if any optimizer-state array belongs to a frozen parameter."""
    offenders = frozen_state_paths(opt_state, params, mask)
    if offenders:
        raise AssertionError(f"optimizer state holds arrays for frozen parameters: {offenders}")
