"""FALCON on the generic trainer: stage presets, parameter initialisation and loss functions.

Stages (``config.stages.<name>.kind``) and what they train (paper App. A, official B11):

============  ======================================================  =========================
kind          trainable                                               frozen
============  ======================================================  =========================
esm_pretrain  ESM backbone (DINOv2 + aggregator, lr 1e-6) and heads   —  (the tree is the ESM)
              (camera / depth / point, lr 1e-5)
vla_2d        everything of Kosmos-VLA-2D (VLM, action token, head)   —
stage1        adapter (+ action token, as the official code trains    VLM, ESM, predictor
              it always)
stage2        VLM + adapter (+ action token)                          ESM, predictor
============  ======================================================  =========================

Every parameter is matched by exactly one rule (``falcon_jax.train.optim``), so a renamed module
fails loudly instead of silently training or freezing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax.numpy as jnp

from falcon_jax.configs_lib import model_config_from, to_jsonable
from falcon_jax.models.example import example_batch
from falcon_jax.models.falcon import FALCON, FalconConfig, falcon_forward
from falcon_jax.models.losses import action_loss

ADAPTER = r"head/(spatial_injector|cross_attn)/.*"
PREDICTOR = r"head/(mlp|rnn|actions|gripper)/.*"
ESM_BACKBONE = r"esm/aggregator/.*"
ESM_HEADS = r"esm/(camera_head|depth_head|point_head)/.*"
# Parameters stacked on a leading layer axis by nn.scan: FSDP never shards that axis.
SCANNED_PARAMS = (
    r"esm/aggregator/aa_layers/.*",
    r"esm/aggregator/patch_embed/blocks/.*",
    r"esm/camera_head/trunk/.*",
    r"vlm/text_model/layers/.*",
    r"vlm/vision_model/layers/.*",
)


def stage_rules(
    kind: str, *, train_action_token: bool = True, train_vision: bool = True
) -> tuple[list, list]:
    """(rules, trainable group names) of a stage kind over the FALCON / ESM parameter tree."""
    token_group = "adapter" if kind == "stage1" else "vlm"
    token = ("action_token", token_group if train_action_token else "frozen")
    if kind == "esm_pretrain":
        return [(ESM_BACKBONE, "backbone"), (ESM_HEADS, "heads")], ["backbone", "heads"]
    if kind == "vla_2d":
        return [(r"vlm/.*", "vlm"), ("action_token", "vlm"), (PREDICTOR, "vlm")], ["vlm"]
    if kind == "stage1":
        return [
            (ADAPTER, "adapter"),
            token,
            (r"vlm/.*", "frozen"),
            (r"esm/.*", "frozen"),
            (PREDICTOR, "frozen"),
        ], ["adapter"]
    if kind == "stage2":
        vision = [
            (r"vlm/vision_model/.*", "vlm" if train_vision else "frozen"),
            (r"vlm/(?!vision_model/).*", "vlm"),
        ]
        return [(ADAPTER, "vlm"), token, *vision, (r"esm/.*", "frozen"), (PREDICTOR, "frozen")], [
            "vlm"
        ]
    raise ValueError(f"unknown stage kind {kind!r}")


def stage_config(name: str, stage: Mapping[str, Any]) -> dict:
    """``config.stages.<name>`` → the trainer's ``StageConfig`` dict."""
    kind = stage["kind"]
    rules, groups = stage_rules(
        kind,
        train_action_token=stage.get("train_action_token", True),
        train_vision=stage.get("train_vision", True),
    )
    group = dict(
        lr=float(stage["lr"]),
        schedule=stage.get("schedule", "constant"),
        warmup_steps=int(stage.get("warmup_steps", 0)),
        weight_decay=float(stage.get("weight_decay", 0.0)),
    )
    if group["schedule"] == "cosine":
        group["decay_steps"] = int(stage["steps"])
    out_groups: dict = {"frozen": None}
    for g in groups:
        cfg = dict(group)
        if kind == "esm_pretrain" and g == "heads":
            cfg["lr"] = float(stage.get("heads_lr", 10 * group["lr"]))
        out_groups[g] = cfg
    clip = float(stage.get("grad_clip", 0.0))
    ema = float(stage.get("ema_decay", 0.0))
    return dict(
        name=name,
        rules=[list(r) for r in rules],
        groups=out_groups,
        clip_grad_norm=clip if clip > 0 else None,
        grad_accum_steps=int(stage.get("accumulate", 1)),
        ema_decay=ema if ema > 0 else None,
        frozen_dtype=stage.get("frozen_dtype", "float32"),
        allow_unused_rules=True,  # one preset serves 2D/3D models and every fusion variant
    )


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
    loss_cfg = dict(to_jsonable(config.get("loss", {})))
    if kind == "esm_pretrain":
        return _esm_task(config, stage)
    mc = model_config_from(config, two_d=(kind == "vla_2d"))
    model = FALCON(mc)
    window = int(config.data.window)
    text_len = int(config.data.text_length)

    def init_params(rng):
        batch = example_batch(mc, 1, window=window, text_len=text_len)
        return model.init({"params": rng, "dropout": rng}, batch)["params"]

    arm_loss = loss_cfg.get("arm", "huber")
    gripper_weight = float(loss_cfg.get("gripper_weight", 0.01))
    use_dropout = bool(loss_cfg.get("dropout", True))

    def loss_fn(params, batch, rng):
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

    return FalconTask(kind=kind, model_config=mc, init_params=init_params, loss_fn=loss_fn)


def _esm_task(config: Any, stage: Mapping[str, Any]) -> FalconTask:
    from falcon_jax.models import esm_losses
    from falcon_jax.models.esm import EmbodiedSpatialModel, init_esm, sample_condition_masks

    mc = model_config_from(config)
    if mc.esm is None:
        raise ValueError("esm_pretrain needs config.model.esm")
    esm_cfg = mc.esm
    model = EmbodiedSpatialModel(esm_cfg)
    scheme = stage.get("condition_scheme", "bernoulli")
    p = float(stage.get("condition_p", 0.66))
    heads = ("camera", "depth") + (("point",) if esm_cfg.point_head else ())
    pixel_scale = 255.0 if mc.esm_pixel_range == "byte" else 1.0
    size = mc.image_size
    window = int(config.data.window)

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
        kind="esm_pretrain", model_config=mc, init_params=init_params, loss_fn=loss_fn
    )
