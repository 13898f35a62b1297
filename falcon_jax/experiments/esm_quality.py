"""The ESM's own quality on held-out simulated scenes (the paper's ESM depth table): depth AbsRel and
δ < 1.25 against the simulator's exact depth, and the camera head's field-of-view error, with RGB
only / + depth / + depth and pose as the ESM's input.

The held-out scenes are a collection of their own: the training collection's tasks and variations
with another name and seed (``heldout_prepare``), read through the data pipeline exactly as ESM
pre-training reads its frames (``recipe.stages.stage_data_config`` of the stage: one view, depth and
cameras), in order and without augmentation (``make_eval_dataset``). Depth is compared in the
frame VGGT's losses train the head for: the first camera's, at unit scale
(``esm_losses.normalize_ground_truth``), with no further alignment.

The depth prior (``prior``): one constant prediction for every held-out frame, the per-pixel mean
depth map of training-collection frames (:data:`PRIOR_BATCHES` batches of the section's batch
size, 256 frames at the defaults, strided over its last 90 % of episodes) in the same normalised
frame — what a model that ignores its input can reach; an ESM whose AbsRel is not below it has
learned no scene-specific depth.

Why no rotation / translation error: the suite's side camera does not move within an episode, and
the ESM pre-trains on windows of the model's history (one frame in the standard configs), so the
pose the camera head predicts relative to the first frame is the identity by construction; the
field of view is the camera quantity left to measure.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.tree import check_keys

# test-time ESM inputs: name -> (depth, camera)
ESM_INPUTS = {"rgb": (False, False), "depth": (True, False), "depth_pose": (True, True)}
DEFAULTS = dict(
    episodes=4, seed=1000, batch_size=16, batches=4, inputs=list(ESM_INPUTS), prior=True
)
# Frames of the training collection the depth prior (its per-pixel mean depth map) is taken from,
# in batches of the section's batch size.
PRIOR_BATCHES = 16
# the share of the held-out collection's episodes read (the pipeline's held-out tail; the rest
# only feeds the action statistics the pipeline computes and this evaluation ignores)
HELD_OUT_FRACTION = 0.9


def check_section(section: Mapping[str, Any] | None, where: str) -> dict | None:
    """``esm_quality`` of an experiment file with the defaults filled in, or None when absent.

    Raises:
      ValueError: an unknown key or ESM input, or a non-positive count (naming ``where``).
    """
    if section is None:
        return None
    section = dict(section)
    check_keys(section, DEFAULTS, f"{where}: esm_quality")
    out = {**DEFAULTS, **section}
    bad = [i for i in out["inputs"] if i not in ESM_INPUTS]
    if bad or not out["inputs"]:
        raise ValueError(
            f"{where}: esm_quality.inputs {list(out['inputs'])}: expected a non-empty subset of "
            f"{list(ESM_INPUTS)}"
        )
    for key in ("episodes", "batch_size", "batches"):
        if int(out[key]) < 1:
            raise ValueError(f"{where}: esm_quality.{key} must be >= 1, got {out[key]}")
    if not isinstance(out["prior"], bool):
        raise ValueError(f"{where}: esm_quality.prior must be true or false, got {out['prior']!r}")
    out["inputs"] = list(out["inputs"])
    return out


def _accumulate(totals: dict, sums: Mapping) -> None:
    """Adds one batch's metric sums (device scalars) into ``totals`` (floats)."""
    for k, v in sums.items():
        totals[k] = totals.get(k, 0.0) + float(np.asarray(v))


def mean_depth_map(depths: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> np.ndarray:
    """The per-pixel mean of valid depth over frames: (N_i, H, W) arrays → (H, W); a pixel never
    valid gets the mean of all valid pixels."""
    total = sum(np.where(m, d, 0.0).sum(0) for d, m in zip(depths, masks, strict=True))
    count = sum(np.asarray(m, np.float64).sum(0) for m in masks)
    if not np.any(count):
        raise ValueError("mean_depth_map: no valid depth pixel")
    fallback = total.sum() / count.sum()
    return np.where(count > 0, total / np.maximum(count, 1), fallback)


def heldout_prepare(prepare: Mapping[str, Any], section: Mapping[str, Any]) -> dict:
    """The held-out collection: ``prepare``'s tasks, variations and resolution, ``section``'s
    episode count and seed, its own dataset name (never trained on)."""
    p = dict(prepare)
    p["name"] = f"{prepare['name']}_esm_heldout_s{int(section['seed'])}"
    p["seed"] = int(section["seed"])
    p["episodes"] = int(section["episodes"])
    return p


def heldout_data(config: Any, stage: str, section: Mapping[str, Any], **fields) -> tuple:
    """(held-out ``prepare``, data config): the held-out collection of ``config.prepare``, made
    when missing, read as ``stage`` reads its training data (``stage_data_config``), in order and
    without augmentation, ``section['batches']`` batches of ``section['batch_size']``; ``fields``
    override the data config further (e.g. ``load_depth``)."""
    from falcon_jax.recipe import sim_data
    from falcon_jax.recipe.configs_lib import model_config_from, to_jsonable
    from falcon_jax.recipe.stages import stage_data_config

    prepare = heldout_prepare(to_jsonable(config.prepare), section)
    data = stage_data_config(config, stage, model_config_from(config))
    data.update(
        datasets=[prepare["name"]],
        mix="",
        val_fraction=HELD_OUT_FRACTION,
        batch_size=int(section["batch_size"]),
        eval_num_batches=int(section["batches"]),
        **fields,
    )
    sim_data.prepare(prepare, data)
    return prepare, data


def evaluate_esm_quality(
    checkpoint: str, config: Any, stage: str, section: Mapping[str, Any]
) -> dict[str, dict]:
    """Runs the ESM of ``checkpoint`` (an ``esm_pretrain`` stage, or any checkpoint with ``esm``
    parameters) on the held-out scenes of ``config.prepare`` with each of ``section['inputs']``.

    Args:
      checkpoint: the stage's checkpoint directory.
      config: the training config the stage ran with (its ``prepare``, ``data``, ``model``).
      stage: the stage whose data settings the frames follow.
      section: :func:`check_section`'s output.

    Returns:
      ``{input: {"abs_rel", "delta_1_25", "fov_deg", "pixels", "frames"}}``
      (:func:`falcon_jax.models.esm_metrics.finish`), and with ``section['prior']`` the depth
      prior's ``{"prior": {"abs_rel", "delta_1_25", "fov_deg": None, "pixels"}}``.
    """
    import jax
    import jax.numpy as jnp

    from falcon_jax.data import make_eval_dataset
    from falcon_jax.models import esm_losses, esm_metrics
    from falcon_jax.models.esm import EmbodiedSpatialModel, esm_param_shapes
    from falcon_jax.models.vlm.tokenizer import tokenizer_from_dict
    from falcon_jax.recipe.configs_lib import model_config_from, to_jsonable
    from falcon_jax.train.checkpoints import ParamSource, checkpoint_assets, load_params

    mc = model_config_from(config)
    if mc.esm is None:
        raise ValueError(f"esm_quality: the model of {checkpoint!r} has no ESM")
    _, data = heldout_data(config, stage, section, load_depth=True, load_camera=True)
    _, assets = checkpoint_assets(checkpoint)
    zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), esm_param_shapes(mc.esm))
    params, _ = load_params({"esm": zeros}, [ParamSource({"esm": "esm"}, checkpoint=checkpoint)])
    model = EmbodiedSpatialModel(mc.esm)
    pixel_scale = 255.0 if mc.esm_pixel_range == "byte" else 1.0
    size = int(mc.image_size)

    @functools.partial(jax.jit, static_argnames=("use_depth", "use_camera"))
    def batch_sums(esm_params, batch, use_depth: bool, use_camera: bool):
        images = batch["image_primary"].astype(jnp.float32) * (pixel_scale / 255.0)
        frames = batch["frame_mask"].astype(bool)
        valid = batch["depth_mask_primary"].astype(bool) & frames[:, :, None, None]
        conditioning = {}
        if use_depth:
            conditioning.update(depth=batch["depth_primary"], depth_mask=valid)
        if use_camera:
            conditioning.update(
                extrinsics=batch["extrinsics_primary"], intrinsics=batch["intrinsics_primary"]
            )
        out = model.apply({"params": esm_params}, images, heads=("camera", "depth"), **conditioning)
        gt = esm_losses.normalize_ground_truth(
            batch["extrinsics_primary"],
            batch["depth_primary"],
            valid,
            intrinsics=batch["intrinsics_primary"],
        )
        return {
            **esm_metrics.depth_error_sums(out["depth"][..., 0], gt["depth"], valid),
            **esm_metrics.fov_error_sums(
                out["pose_enc"], batch["intrinsics_primary"], (size, size), frames
            ),
        }

    @jax.jit
    def normalized_depth(batch):
        """(B, S, H, W) ground-truth depth in the first camera's unit scale, and its validity."""
        valid = (
            batch["depth_mask_primary"].astype(bool)
            & batch["frame_mask"].astype(bool)[:, :, None, None]
        )
        gt = esm_losses.normalize_ground_truth(
            batch["extrinsics_primary"],
            batch["depth_primary"],
            valid,
            intrinsics=batch["intrinsics_primary"],
        )
        return gt["depth"], valid

    tokenizer = tokenizer_from_dict(assets["tokenizer"])
    # the held-out frames are read once; every ESM input runs on the same batches
    iterator, _ = make_eval_dataset(data, tokenizer)
    batches = list(iterator)
    results = {}
    for name in section["inputs"]:
        use_depth, use_camera = ESM_INPUTS[name]
        totals: dict[str, float] = {}
        for batch in batches:
            sums = batch_sums(params["esm"], batch, use_depth=use_depth, use_camera=use_camera)
            _accumulate(totals, sums)
        results[name] = esm_metrics.finish(totals)
    if section["prior"]:
        # the training collection's frames, read as its held-out tail is (its last 90 % of
        # episodes, strided)
        train = dict(
            data, datasets=list(to_jsonable(config.data.datasets)), eval_num_batches=PRIOR_BATCHES
        )
        train_iterator, _ = make_eval_dataset(train, tokenizer)
        seen = [jax.device_get(normalized_depth(b)) for b in train_iterator]
        # the pixels depth_error_sums counts: valid and of positive depth
        prior = mean_depth_map(
            [d.reshape((-1,) + d.shape[-2:]) for d, _ in seen],
            [(m & (d > 0)).reshape((-1,) + m.shape[-2:]) for d, m in seen],
        )
        totals = {}
        for batch in batches:
            gt, valid = normalized_depth(batch)
            pred = jnp.broadcast_to(jnp.asarray(prior, gt.dtype), gt.shape)
            _accumulate(totals, esm_metrics.depth_error_sums(pred, gt, valid))
        if not totals.get("pixels"):
            raise ValueError("esm_quality: the depth prior saw no valid held-out depth pixel")
        results["prior"] = dict(
            abs_rel=totals["abs_rel"] / totals["pixels"],
            delta_1_25=totals["delta"] / totals["pixels"],
            fov_deg=None,
            pixels=int(totals["pixels"]),
        )
    return results
