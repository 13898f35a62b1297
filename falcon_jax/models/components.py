"""The one map from parameter paths to named components, and what a training stage trains.

Every leaf of a FALCON, Kosmos-VLA-2D or ESM parameter tree belongs to exactly one component of
:data:`COMPONENTS` (matched on its '/'-joined path, ``"vlm/text_model/layers/fc1/kernel"``); a leaf
that belongs to none is an :class:`UncoveredParameterError` naming its path. Everything that asks
"which parameters are the adapter?" asks this module:

- a training stage is data — the set of components it trains (``config.stages.<name>.trains``,
  default: its kind's entry in :data:`STAGE_PRESETS`); the optimiser's rules and groups, and with
  them the frozen-parameter dtype, follow from it (``falcon_jax.recipe.task.stage_config``);
- the FLOP model's gradient paths (:func:`gradient_path`, used by ``falcon_jax.models.cost``);
- the parameter counts of ``python -m falcon_jax.recipe.summary`` (:func:`count_by_component`);
- which subtrees ``init_from`` copies for a list of components (:func:`subtree_prefixes`).

Each component also names the components its output flows into (``feeds``), the data-flow graph
from which gradient paths are derived: a component's backward pass runs when it lies downstream of
a trained component and upstream of the loss.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import jax
import numpy as np

from falcon_jax.models.example import batch_spec
from falcon_jax.models.falcon import FALCON
from falcon_jax.models.head import fusion


class UncoveredParameterError(ValueError):
    """A parameter path belongs to no component of :data:`COMPONENTS`."""


@dataclasses.dataclass(frozen=True)
class Component:
    """A named part of the parameter tree.

    Attributes:
      name: what stages, counts and messages call it.
      prefixes: '/'-joined paths: ``"a/b/"`` is the subtree ``a/b``, ``"a"`` (no trailing slash)
        the single leaf ``a``.
      feeds: the components this one's output flows into on the way to a loss.
      parts: ``(part, prefix)`` sub-trees the FLOP model counts apart (leaves outside every part
        belong to the part named like the component).
      doc: one line for the summary table and for error messages.
    """

    name: str
    prefixes: tuple[str, ...]
    feeds: tuple[str, ...] = ()
    parts: tuple[tuple[str, str], ...] = ()
    doc: str = ""


COMPONENTS: tuple[Component, ...] = (
    Component(
        "vision", ("vlm/vision_model/",), ("connector",), doc="Kosmos-2 CLIP ViT vision tower"
    ),
    Component(
        "connector",
        ("vlm/image_to_text_projection/",),
        ("vlm",),
        doc="Kosmos-2 image-to-text resampler",
    ),
    Component(
        "vlm",
        ("vlm/text_model/",),
        ("fusion",),
        parts=(("embedding_table", "vlm/text_model/embed_tokens/"),),
        doc="Kosmos-2 text decoder (token embeddings, layers, final norm)",
    ),
    Component("action_token", ("action_token",), ("vlm",), doc="the learned [ACT] embedding"),
    Component(
        "esm",
        ("esm/aggregator/",),
        ("adapter", "esm_heads"),
        parts=(
            ("dino", "esm/aggregator/patch_embed/"),
            ("depth_embed", "esm/aggregator/depth_patch_embed/"),
            ("pose_embed", "esm/aggregator/pose_embedding/"),
        ),
        doc="ESM backbone: DINOv2 patch embed, depth / pose embeds, alternating-attention layers",
    ),
    Component(
        "esm_heads",
        ("esm/camera_head/", "esm/depth_head/", "esm/point_head/"),
        doc="ESM camera / depth / point heads (only ESM pre-training's loss reads them)",
    ),
    Component(
        "adapter",
        ("head/spatial_injector/",),
        ("fusion",),
        doc="zero-initialised spatial adapter (spatial tokens -> action-feature width)",
    ),
    Component(
        "fusion",
        (f"head/{fusion.PARAM_SCOPE}/",),
        ("predictor",),
        doc="the fusion variant's own module (film, cross-attention; add / vlm_tokens have none)",
    ),
    Component(
        "predictor",
        ("head/mlp/", "head/rnn/"),
        ("arm_head", "gripper_head"),
        doc="FC decoder (window 1) or stacked LSTM (history)",
    ),
    Component("arm_head", ("head/actions/",), doc="MLP head: chunk of 6-DoF deltas (tanh)"),
    Component("gripper_head", ("head/gripper/",), doc="MLP head: chunk of gripper logits"),
)
COMPONENT_NAMES: tuple[str, ...] = tuple(c.name for c in COMPONENTS)
_BY_NAME = {c.name: c for c in COMPONENTS}

# The losses and the components they read: gradients start there.
ACTION_LOSS = ("arm_head", "gripper_head")
ESM_LOSS = ("esm_heads",)

# What Kosmos-VLA-2D has (no ESM branch): the 2D stage's preset and what stage 1 loads from it.
VLA_2D = ("vision", "connector", "vlm", "action_token", "predictor", "arm_head", "gripper_head")


@dataclasses.dataclass(frozen=True)
class StagePreset:
    """What a stage kind trains when its config says nothing else.

    Attributes:
      trains: the trained components (``config.stages.<name>.trains`` replaces them).
      lr_scale: component -> multiple of the stage's ``lr`` (``component_lr`` overrides it).
    """

    trains: tuple[str, ...]
    lr_scale: Mapping[str, float] = dataclasses.field(default_factory=dict)


# The paper's recipe (App. A / B, official B11: the action token trains in stage 1 too).
STAGE_PRESETS: Mapping[str, StagePreset] = {
    "esm_pretrain": StagePreset(("esm", "esm_heads"), lr_scale={"esm_heads": 10.0}),
    "vla_2d": StagePreset(VLA_2D),
    "stage1": StagePreset(("adapter", "fusion", "action_token")),
    "stage2": StagePreset(("vision", "connector", "vlm", "action_token", "adapter", "fusion")),
}
STAGE_KINDS: tuple[str, ...] = tuple(STAGE_PRESETS)

# Layer stacks of nn.scan (parameters stacked on a leading layer axis that FSDP never shards).
SCANNED_STACKS = (
    "esm/aggregator/aa_layers/",
    "esm/aggregator/patch_embed/blocks/",
    "esm/camera_head/trunk/",
    "vlm/text_model/layers/",
    "vlm/vision_model/layers/",
)


# ----------------------------------------------------------------------------- paths


def _matches(path: str, prefix: str) -> bool:
    return path.startswith(prefix) if prefix.endswith("/") else path == prefix


def prefix_regex(prefix: str) -> str:
    """The ``re.fullmatch`` regex of a component prefix (``"a/"`` -> ``a/.*``, ``"a"`` -> ``a``)."""
    return re.escape(prefix) + (".*" if prefix.endswith("/") else "")


def _path(key_path: tuple) -> str:
    names = []
    for k in key_path:
        if not isinstance(k, jax.tree_util.DictKey):
            raise TypeError(f"parameter trees are nested dicts; got the key {k!r} in {key_path!r}")
        names.append(str(k.key))
    return "/".join(names)


def leaf_paths(params: Any) -> Iterator[tuple[str, Any]]:
    """``(path, leaf)`` of a parameter tree (nested dicts), '/'-joined, in tree-flatten order."""
    flat, _ = jax.tree_util.tree_flatten_with_path(params)
    for key_path, leaf in flat:
        yield _path(key_path), leaf


def _known() -> str:
    return ", ".join(f"{c.name} ({' '.join(c.prefixes)})" for c in COMPONENTS)


def component_of(path: str) -> str:
    """The component of the parameter at ``path``.

    Raises:
      UncoveredParameterError: naming the path and every component's prefixes.
    """
    for c in COMPONENTS:
        if any(_matches(path, p) for p in c.prefixes):
            return c.name
    raise UncoveredParameterError(
        f"parameter {path!r} belongs to no component of falcon_jax.models.components "
        f"(add its module to COMPONENTS); components: {_known()}"
    )


def part_of(path: str) -> str:
    """The FLOP model's finer part of ``path``: a component's named part, else the component."""
    c = _BY_NAME[component_of(path)]
    for part, prefix in c.parts:
        if _matches(path, prefix):
            return part
    return c.name


def label_components(params: Any) -> Any:
    """A tree like ``params`` holding each leaf's component name.

    Raises:
      UncoveredParameterError: listing every uncovered path.
    """
    uncovered = []

    def label(key_path, _):
        path = _path(key_path)
        try:
            return component_of(path)
        except UncoveredParameterError:
            uncovered.append(path)
            return ""

    tree = jax.tree_util.tree_map_with_path(label, params)
    if uncovered:
        raise UncoveredParameterError(
            f"{len(uncovered)} parameters belong to no component of falcon_jax.models.components "
            f"(add their modules to COMPONENTS): {', '.join(uncovered)}; components: {_known()}"
        )
    return tree


def _size(leaf: Any) -> int:
    return int(math.prod(leaf.shape))


def count_by_component(params: Any) -> dict[str, int]:
    """{component: number of scalars} over :data:`COMPONENTS` (0 where a tree has none)."""
    label_components(params)  # every leaf covered, or an error listing the uncovered ones
    counts = dict.fromkeys(COMPONENT_NAMES, 0)
    for path, leaf in leaf_paths(params):
        counts[component_of(path)] += _size(leaf)
    return counts


def count_by_part(params: Any) -> dict[str, int]:
    """{part: number of scalars} (:func:`part_of`), for the FLOP model."""
    label_components(params)
    counts: dict[str, int] = {}
    for path, leaf in leaf_paths(params):
        part = part_of(path)
        counts[part] = counts.get(part, 0) + _size(leaf)
    return counts


def abstract_params(model_config, batch_size: int = 1) -> Any:
    """Parameter ShapeDtypeStructs of the FALCON model ``model_config`` (``jax.eval_shape``)."""
    model = FALCON(model_config)
    spec = batch_spec(model_config, batch_size)
    variables = jax.eval_shape(
        lambda: model.init(
            jax.random.PRNGKey(0), {k: np.zeros(v.shape, v.dtype) for k, v in spec.items()}
        )
    )
    return variables["params"]


def check_names(names: Iterable[str], where: str) -> tuple[str, ...]:
    """``names`` as a tuple in :data:`COMPONENTS` order.

    Raises:
      ValueError: an unknown name, naming it, ``where`` and the known components.
    """
    names = [names] if isinstance(names, str) else list(names)
    unknown = [n for n in names if n not in _BY_NAME]
    if unknown:
        raise ValueError(
            f"{where}: unknown component(s) {', '.join(map(repr, unknown))}; "
            f"components are {', '.join(COMPONENT_NAMES)}"
        )
    return tuple(n for n in COMPONENT_NAMES if n in set(names))


def subtree_prefixes(names: Iterable[str], params: Any, where: str) -> list[str]:
    """The subtree paths (no trailing '/') of components ``names`` that exist in ``params``.

    Raises:
      ValueError: an unknown component, or one with no parameter in ``params``.
    """
    paths = [p for p, _ in leaf_paths(params)]
    out = []
    for name in check_names(names, where):
        found = [p for p in _BY_NAME[name].prefixes if any(_matches(q, p) for q in paths)]
        if not found:
            raise ValueError(
                f"{where}: component {name!r} ({' '.join(_BY_NAME[name].prefixes)}) has no "
                "parameter in this stage's model"
            )
        out += [p.rstrip("/") for p in found]
    return out


# ----------------------------------------------------------------------------- stages


def preset(kind: str) -> StagePreset:
    """The :class:`StagePreset` of a stage kind (ValueError naming the kinds otherwise)."""
    if kind not in STAGE_PRESETS:
        raise ValueError(f"stage kind must be one of {STAGE_KINDS}, got {kind!r}")
    return STAGE_PRESETS[kind]


def stage_trains(stage: Mapping[str, Any] | str, name: str = "") -> tuple[str, ...]:
    """The components a stage trains: ``stage["trains"]`` when set, else its kind's preset.

    Args:
      stage: ``config.stages.<name>`` (a mapping with ``kind`` and optional ``trains``) or a kind.
      name: the stage's name, for messages.
    """
    if isinstance(stage, str):
        return preset(stage).trains
    where = f"stages.{name or stage['kind']}.trains"
    trains = stage.get("trains")
    if trains is None:
        return preset(stage["kind"]).trains
    preset(stage["kind"])  # the kind must exist either way
    return check_names(trains, where)


def _downstream(
    start: Iterable[str], *, spatial_into_vlm: bool, stop_gradient: Iterable[str]
) -> set[str]:
    feeds = {c.name: set(c.feeds) for c in COMPONENTS}
    if spatial_into_vlm:  # "vlm_tokens" fusion: the adapter's tokens enter the VLM sequence
        feeds["adapter"].add("vlm")
    for name in stop_gradient:
        feeds[name] = set()
    seen, todo = set(), list(start)
    while todo:
        c = todo.pop()
        if c not in seen:
            seen.add(c)
            todo += sorted(feeds[c])
    return seen


def gradient_path(
    trains: Iterable[str],
    *,
    loss: Iterable[str] = ACTION_LOSS,
    spatial_into_vlm: bool = False,
    stop_gradient: Iterable[str] = ("esm",),
) -> frozenset[str]:
    """Components whose backward pass runs: downstream of a trained one and upstream of the loss.

    Args:
      trains: the trained components.
      loss: the components the loss reads (:data:`ACTION_LOSS` / :data:`ESM_LOSS`).
      spatial_into_vlm: the adapter's output enters the VLM ("vlm_tokens" fusion).
      stop_gradient: components whose output is under ``stop_gradient`` (the ESM of stages 1 / 2,
        ``FalconConfig.esm_frozen``).
    """
    trains = check_names(trains, "gradient_path")
    stop = tuple(stop_gradient)
    down = _downstream(trains, spatial_into_vlm=spatial_into_vlm, stop_gradient=stop)
    loss = set(loss)
    reach = {
        c
        for c in COMPONENT_NAMES
        if _downstream([c], spatial_into_vlm=spatial_into_vlm, stop_gradient=stop) & loss
    }
    return frozenset(down & reach)


def unreached(
    trains: Iterable[str],
    *,
    loss: Iterable[str] = ACTION_LOSS,
    spatial_into_vlm: bool = False,
    stop_gradient: Iterable[str] = ("esm",),
) -> tuple[str, ...]:
    """The trained components no gradient of ``loss`` reaches (they could only decay)."""
    path = gradient_path(
        trains, loss=loss, spatial_into_vlm=spatial_into_vlm, stop_gradient=stop_gradient
    )
    return tuple(c for c in check_names(trains, "unreached") if c not in path)
