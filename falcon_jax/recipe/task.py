"""FALCON on the generic trainer: stages as data, parameter initialisation and loss functions.

A stage (``config.stages.<name>``) declares its ``kind`` — the model and loss it runs — and
``trains``, the components of ``falcon_jax.models.components`` it trains (default: the kind's
``STAGE_PRESETS`` entry, the paper's recipe):

============  ======================================================
kind          model and loss
============  ======================================================
esm_pretrain  the ESM alone, VGGT camera / depth / point losses
vla_2d        Kosmos-VLA-2D (no ESM, no adapter), action loss
stage1        FALCON, action loss
stage2        FALCON, action loss
============  ======================================================

Every other component is frozen (stored in the stage's ``frozen_dtype``, no optimizer state, bit
for bit unchanged). :func:`stage_config` derives the trainer's rules and groups from ``trains``:
one group per component, so the trainer's log lists every component's size as trained / frozen.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp

from falcon_jax.models import components as C
from falcon_jax.models.example import example_batch
from falcon_jax.models.falcon import FALCON, FalconConfig, falcon_forward
from falcon_jax.models.losses import action_loss
from falcon_jax.recipe.configs_lib import model_config_from, to_jsonable
from falcon_jax.tree import check_keys

# The keys of ``config.stages.<name>`` (``falcon_jax.recipe.configs_lib.stage`` writes them).
STAGE_KEYS = (
    "kind",
    "steps",
    "batch_size",
    "lr",
    "warmup_steps",
    "schedule",
    "weight_decay",
    "grad_clip",
    "accumulate",
    "ema_decay",
    "init_from",
    "frozen_dtype",
    "trains",
    "component_lr",
    "condition_scheme",
    "condition_p",
)
# Keys stages had before ``trains``: what replaces each.
_REPLACED_KEYS = {
    "heads_lr": "component_lr={'esm_heads': <lr>}",
    "train_vision": "trains (leave 'vision' out to freeze the vision tower)",
    "train_action_token": "trains (leave 'action_token' out to freeze it)",
}


def check_stage_keys(name: str, stage: Mapping[str, Any]) -> None:
    """Raises ValueError for a key of ``config.stages.<name>`` the recipe does not read."""
    for key in stage:
        if key in _REPLACED_KEYS:
            raise ValueError(f"stages.{name}.{key} is gone; use {_REPLACED_KEYS[key]}")
    check_keys(stage, STAGE_KEYS, f"stages.{name}")


def component_lrs(name: str, stage: Mapping[str, Any]) -> dict[str, float]:
    """{trained component: learning rate}: ``component_lr`` where set, else the stage's ``lr``
    times the kind's preset multiple."""
    trains = C.stage_trains(stage, name)
    scale = C.preset(stage["kind"]).lr_scale
    given = dict(stage.get("component_lr") or {})
    C.check_names(given, f"stages.{name}.component_lr")
    not_trained = sorted(set(given) - set(trains))
    if not_trained:
        raise ValueError(
            f"stages.{name}.component_lr sets {not_trained}, which stages.{name}.trains "
            f"({', '.join(trains)}) does not train"
        )
    lr = float(stage["lr"])
    return {c: float(given[c]) if c in given else lr * scale.get(c, 1.0) for c in trains}


def stage_config(name: str, stage: Mapping[str, Any]) -> dict:
    """``config.stages.<name>`` → the trainer's ``StageConfig`` dict: one rule and one group per
    component, frozen (``None``) unless the stage trains it."""
    check_stage_keys(name, stage)
    lrs = component_lrs(name, stage)
    base = dict(
        schedule=stage.get("schedule", "constant"),
        warmup_steps=int(stage.get("warmup_steps", 0)),
        weight_decay=float(stage.get("weight_decay", 0.0)),
    )
    if base["schedule"] == "cosine":
        base["decay_steps"] = int(stage["steps"])
    rules = [[C.prefix_regex(prefix), c.name] for c in C.COMPONENTS for prefix in c.prefixes]
    groups = {c: (dict(base, lr=lrs[c]) if c in lrs else None) for c in C.COMPONENT_NAMES}
    clip = float(stage.get("grad_clip", 0.0))
    ema = float(stage.get("ema_decay", 0.0))
    return dict(
        name=name,
        rules=rules,
        groups=groups,
        clip_grad_norm=clip if clip > 0 else None,
        grad_accum_steps=int(stage.get("accumulate", 1)),
        ema_decay=ema if ema > 0 else None,
        frozen_dtype=stage.get("frozen_dtype", "float32"),
        # A component absent from a model (the ESM of Kosmos-VLA-2D, the fusion of "add") matches
        # nothing; the coverage of every leaf is checked by build_task's init_params.
        allow_unused_rules=True,
    )


def _check_gradients_reach(name: str, stage: Mapping[str, Any], mc: FalconConfig | None) -> None:
    """Every trained component must receive a gradient of the stage's loss."""
    trains = C.stage_trains(stage, name)
    if stage["kind"] == "esm_pretrain":
        missing = C.unreached(trains, loss=C.ESM_LOSS, stop_gradient=())
        loss = "the ESM pre-training loss (it reads esm_heads)"
    else:
        if mc.esm is not None and mc.esm_frozen and "esm" in trains:
            raise ValueError(
                f"stages.{name}.trains has 'esm' but model.esm_frozen=True stops the ESM's "
                "gradients; set model.esm_frozen=False to train it"
            )
        missing = C.unreached(
            trains,
            spatial_into_vlm=mc.extra_vlm_tokens > 0,
            stop_gradient=("esm",) if mc.esm_frozen else (),
        )
        loss = "the action loss (it reads arm_head and gripper_head)"
    if missing:
        raise ValueError(
            f"stages.{name}.trains has {', '.join(map(repr, missing))}, which {loss} never "
            "reaches: it would only decay"
        )


def _covered(init_params: Callable) -> Callable:
    """``init_params`` whose tree is checked leaf by leaf against the component map."""

    def init(rng):
        params = init_params(rng)
        C.label_components(params)  # static: the tree's paths, also under jit / eval_shape
        return params

    return init


@dataclasses.dataclass
class FalconTask:
    """What the trainer needs for one stage: ``init_params`` and ``loss_fn``.

    Attributes:
      kind: the stage kind.
      model_config: the (2D for ``vla_2d``) model of this stage.
      init_params: ``rng -> params``.
      loss_fn: ``(params, batch, rng) -> (loss, metrics)``.
    """

    kind: str
    model_config: FalconConfig
    init_params: Callable
    loss_fn: Callable


def build_task(config: Any, stage_name: str) -> FalconTask:
    """The task of stage ``stage_name`` of ``config`` (an ml_collections config of configs/)."""
    stage = config.stages[stage_name]
    kind = stage["kind"]
    check_stage_keys(stage_name, stage)
    loss_cfg = dict(to_jsonable(config.get("loss", {})))
    if kind == "esm_pretrain":
        _check_gradients_reach(stage_name, stage, None)
        return _esm_task(config, stage_name, stage)
    mc = model_config_from(config, two_d=(kind == "vla_2d"))
    _check_gradients_reach(stage_name, stage, mc)
    conditioning = _vla_conditioning(stage_name, stage, mc)
    model = FALCON(mc)
    window = mc.window
    text_len = int(config.data.text_length)

    def init_params(rng):
        batch = example_batch(mc, 1, window=window, text_len=text_len)
        return model.init({"params": rng, "dropout": rng}, batch)["params"]

    arm_loss = loss_cfg.get("arm", "huber")
    gripper_weight = float(loss_cfg.get("gripper_weight", 0.01))
    use_dropout = bool(loss_cfg.get("dropout", True))

    def loss_fn(params, batch, rng):
        if conditioning is not None:  # which samples' ESM sees depth / pose this step
            b, t = batch["image_primary"].shape[:2]
            key = jax.random.fold_in(rng, _CONDITION_STREAM)
            depth_frames, camera_frames = conditioning(key, b, t)
            batch = dict(batch, depth_frames=depth_frames, camera_frames=camera_frames)
        out = falcon_forward(model, params, batch, dropout_rng=rng if use_dropout else None)
        mask = batch["action_mask"] & batch["frame_mask"][..., None]
        labels = batch["action"]
        losses = action_loss(
            out["arm"],
            out["gripper"],
            labels[..., :6],
            labels[..., 6],
            mask,
            arm_loss=arm_loss,
            gripper_weight=gripper_weight,
        )
        metrics = {k: v for k, v in losses.items() if k != "loss"}
        # The loss is a masked mean: weight micro-batches by their valid rows under accumulation.
        metrics["loss_weight"] = jnp.sum(mask.astype(jnp.float32))
        return losses["loss"], metrics

    return FalconTask(
        kind=kind, model_config=mc, init_params=_covered(init_params), loss_fn=loss_fn
    )


# fold_in tag of the conditioning masks' key in a VLA stage (apart from the dropout stream).
_CONDITION_STREAM = 0x434F4E44


def _vla_conditioning(name: str, stage: Mapping[str, Any], mc: FalconConfig) -> Callable | None:
    """A VLA stage's stochastic conditioning: with ``condition_scheme`` set, each step draws the
    ``depth_frames`` / ``camera_frames`` masks (:func:`sample_condition_masks`, ``condition_p``)
    instead of the release's deterministic first-frames fraction, so the head also trains on the
    ESM tokens of samples without depth / pose (what it meets when a sensor is missing at test).
    Returns ``(key, B, T) -> (depth_frames, camera_frames)``, each (B, T) bool, or None."""
    from falcon_jax.models.esm import sample_condition_masks
    from falcon_jax.models.esm.conditioning import SCHEMES

    if stage.get("condition_scheme") is None:
        if "condition_p" in stage:
            raise ValueError(
                f"stages.{name}.condition_p is set but condition_scheme is not; set "
                f"stages.{name}.condition_scheme ({' or '.join(map(repr, SCHEMES))}) too"
            )
        return None
    scheme, p = _condition_settings(name, stage, default_scheme=None)
    if mc.esm is None or not (mc.esm_depth or mc.esm_camera):
        raise ValueError(
            f"stages.{name}.condition_scheme={scheme!r}, but the stage's model conditions its ESM "
            "on nothing (model.esm_depth / model.esm_camera are off, or it has no ESM)"
        )
    return lambda key, b, t: sample_condition_masks(key, b, t, scheme=scheme, p=p)


def _condition_settings(
    name: str, stage: Mapping[str, Any], *, default_scheme: str | None
) -> tuple[str, float]:
    """A stage's ``condition_scheme`` (``default_scheme`` when unset) and ``condition_p`` (the
    paper's 0.66 when unset), checked, naming the stage."""
    from falcon_jax.models.esm.conditioning import PAPER_P, SCHEMES

    scheme = stage.get("condition_scheme", default_scheme)
    if scheme not in SCHEMES:
        raise ValueError(
            f"stages.{name}.condition_scheme must be {' or '.join(map(repr, SCHEMES))}, "
            f"got {scheme!r}"
        )
    p = float(stage.get("condition_p", PAPER_P))
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"stages.{name}.condition_p must be in [0, 1], got {p}")
    return scheme, p


def _esm_task(config: Any, name: str, stage: Mapping[str, Any]) -> FalconTask:
    from falcon_jax.models import esm_losses
    from falcon_jax.models.esm import EmbodiedSpatialModel, init_esm, sample_condition_masks

    mc = model_config_from(config)
    if mc.esm is None:
        raise ValueError("esm_pretrain needs config.model.esm")
    esm_cfg = mc.esm
    model = EmbodiedSpatialModel(esm_cfg)
    scheme, p = _condition_settings(name, stage, default_scheme="bernoulli")
    heads = ("camera", "depth") + (("point",) if esm_cfg.point_head else ())
    pixel_scale = 255.0 if mc.esm_pixel_range == "byte" else 1.0
    size = mc.image_size
    window = mc.window  # the frames per sample the data pipeline gives (stage_data_config)

    def init_params(rng):
        return {"esm": init_esm(esm_cfg, rng, num_frames=window, image_hw=(size, size))["params"]}

    def loss_fn(params, batch, rng):
        images = batch["image_primary"].astype(jnp.float32) * (pixel_scale / 255.0)
        b, s = images.shape[:2]
        depth_frames, camera_frames = sample_condition_masks(rng, b, s, scheme=scheme, p=p)
        valid = batch["depth_mask_primary"].astype(bool) & batch["frame_mask"][:, :, None, None]
        out = model.apply(
            {"params": params["esm"]},
            images,
            heads=heads,
            depth=batch["depth_primary"],
            depth_mask=valid,
            depth_frames=depth_frames,
            extrinsics=batch["extrinsics_primary"],
            intrinsics=batch["intrinsics_primary"],
            camera_frames=camera_frames,
        )
        losses = esm_losses.esm_loss(
            out,
            {
                "extrinsics": batch["extrinsics_primary"],
                "intrinsics": batch["intrinsics_primary"],
                "depth": batch["depth_primary"],
                "point_mask": valid,
            },
            frame_mask=batch["frame_mask"],
        )
        metrics = {k: v for k, v in losses.items() if k != "objective" and jnp.ndim(v) == 0}
        return losses["objective"], metrics

    return FalconTask(
        kind="esm_pretrain", model_config=mc, init_params=_covered(init_params), loss_fn=loss_fn
    )
