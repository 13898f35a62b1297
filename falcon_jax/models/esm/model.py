"""The Embodied Spatial Model: aggregator + camera head + DPT depth head (+ optional point head)."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from falcon_jax.models.esm.aggregator import Aggregator
from falcon_jax.models.esm.camera_head import CameraHead
from falcon_jax.models.esm.config import ESMConfig
from falcon_jax.models.esm.dpt_head import DPTHead
from falcon_jax.models.esm.geometry import (
    check_rigid_extrinsics,
    concrete_value,
    extrinsics_to_pose_encoding,
    normalize_depth,
    normalize_extrinsics,
)
from falcon_jax.tree import count_params

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HEADS = ("camera", "depth", "point")
# The optional depth / camera inputs of EmbodiedSpatialModel.__call__.
CONDITIONING = ("depth", "depth_mask", "depth_frames", "intrinsics", "extrinsics", "camera_frames")


def _is_concrete(x) -> bool:
    return x is not None and concrete_value(x) is not None


def validate_esm_inputs(config: ESMConfig, images, heads=(), **conditioning) -> None:
    """Raises ValueError (naming the argument, expected vs got) on malformed ESM inputs.

    ``conditioning``: the depth / camera keyword arguments of :meth:`EmbodiedSpatialModel.__call__`
    (``CONDITIONING``; None = not given). Shapes are always checked; the rigidity of the
    selected extrinsics only on concrete values.
    """
    unknown = sorted(set(conditioning) - set(CONDITIONING))
    if unknown:
        raise TypeError(f"validate_esm_inputs: unknown inputs {unknown}; expected {CONDITIONING}")
    depth, depth_mask, depth_frames, intrinsics, extrinsics, camera_frames = (
        conditioning.get(name) for name in CONDITIONING
    )
    if getattr(images, "ndim", None) != 5 or images.shape[-1] != 3:
        raise ValueError(
            f"images: expected (B, S, H, W, 3), got shape {getattr(images, 'shape', None)}"
        )
    b, s, h, w, _ = images.shape
    p = config.patch_size
    if h % p or w % p:
        raise ValueError(
            f"images: height and width must be multiples of the patch size {p}, got {h}×{w}"
        )
    bad = [x for x in heads if x not in HEADS]
    if bad:
        raise ValueError(f"heads: unknown {bad}; expected a subset of {HEADS}")
    if "point" in heads and not config.point_head:
        raise ValueError("heads: 'point' needs ESMConfig(point_head=True)")

    def check(name, x, shape):
        if x is None:
            return
        if tuple(x.shape) != tuple(shape):
            what = "frames" if len(x.shape) > 1 and x.shape[0] == b and x.shape[1] != s else "shape"
            detail = (
                f"{x.shape[1]} frames, images have {s}"
                if what == "frames"
                else f"shape {tuple(x.shape)}"
            )
            raise ValueError(
                f"{name}: expected shape {tuple(shape)} to match images {tuple(images.shape)}, got {detail}"
            )

    check("depth", depth, (b, s, h, w))
    check("depth_mask", depth_mask, (b, s, h, w))
    check("intrinsics", intrinsics, (b, s, 3, 3))
    check("extrinsics", extrinsics, (b, s, 3, 4))
    check("depth_frames", depth_frames, (b, s))
    check("camera_frames", camera_frames, (b, s))
    if depth is not None and depth_mask is None:
        raise ValueError(
            "depth_mask is required when depth is given (the official model feeds it as a channel)"
        )
    if depth is None and depth_mask is not None:
        raise ValueError("depth_mask given without depth")
    if depth_frames is not None and depth is None:
        raise ValueError("depth_frames given without depth")
    if (extrinsics is None) != (intrinsics is None):
        raise ValueError(
            "extrinsics and intrinsics must be given together (the pose encoding needs both)"
        )
    if camera_frames is not None and extrinsics is None:
        raise ValueError("camera_frames given without extrinsics / intrinsics")
    if _is_concrete(extrinsics) and (camera_frames is None or _is_concrete(camera_frames)):
        check_rigid_extrinsics(extrinsics, camera_frames, name="extrinsics")


class EmbodiedSpatialModel(nn.Module):
    """FALCON's ESM (official ``VGGT_Camera_Replace_Depth``), channels-last.

    Parameters: ``init`` always creates every parameter (aggregator with its depth / pose
    embeddings, camera head, depth head, and the point head when ``config.point_head``), whatever
    optional inputs and ``heads`` it is called with, so one parameter tree serves every call.
    """

    config: ESMConfig

    def setup(self):
        self.aggregator = Aggregator(self.config)
        self.camera_head = CameraHead(self.config)
        self.depth_head = DPTHead(self.config, output_dim=2, activation="exp")
        if self.config.point_head:
            self.point_head = DPTHead(self.config, output_dim=4, activation="inv_log")

    def patch_tokens(self, images) -> jax.Array:
        """(B, S, H, W, 3) images (as :meth:`__call__` reads them) → (B, S, P, C) DINOv2 patch
        tokens: the per-frame part of the ESM, which a policy caches across calls."""
        validate_esm_inputs(self.config, images)
        return self.aggregator(imagenet_normalize(images), patch_tokens_only=True)

    def __call__(
        self,
        images,
        *,
        depth=None,
        depth_mask=None,
        intrinsics=None,
        extrinsics=None,
        depth_frames=None,
        camera_frames=None,
        heads: Sequence[str] = ("camera", "depth"),
        return_layers: bool = False,
        train: bool = False,
        dino_tokens=None,
    ) -> dict:
        """Runs the ESM.

        Args:
          images: (B, S, H, W, 3) float RGB, used as given (ImageNet mean/std is applied inside,
            whatever the range: pass [0, 255] floats to reproduce the CALVIN path, B1); uint8 is
            read as 0–255 pixels and scaled to [0, 1].
          depth: (B, S, H, W) metric depth; needs ``depth_mask``.
          depth_mask: (B, S, H, W) bool / float validity.
          intrinsics, extrinsics: (B, S, 3, 3) pixel intrinsics and (B, S, 3, 4) world→camera.
          depth_frames, camera_frames: (B, S) bool; None = every frame when the input is given.
          heads: subset of ("camera", "depth", "point"); ``()`` runs (and traces) no head at all.
          return_layers: also return every aggregated layer.
          train: unused (the ESM has no dropout); accepted for a uniform model signature.
          dino_tokens: optional (B, S, P, C) output of :meth:`patch_tokens` for these images;
            the DINOv2 patch embed is then skipped (same result).

        Returns:
          dict with ``spatial_tokens`` (B, S, P, 2C), ``tokens_last`` (B, S, 5 + P, 2C), ``layers``
          (depth, B, S, 5 + P, 2C) when ``return_layers``; for "camera" ``pose_enc`` (B, S, 9) and
          ``pose_enc_iters`` (iterations, B, S, 9); for "depth" ``depth`` (B, S, H, W, 1) and
          ``depth_conf`` (B, S, H, W); for "point" ``world_points`` (B, S, H, W, 3) and
          ``world_points_conf`` (B, S, H, W).
        """
        del train
        cfg = self.config
        heads = tuple(heads)
        conditioning = dict(depth=depth, depth_mask=depth_mask, depth_frames=depth_frames)
        conditioning.update(
            intrinsics=intrinsics, extrinsics=extrinsics, camera_frames=camera_frames
        )
        validate_esm_inputs(cfg, images, heads, **conditioning)
        b, s, h, w, _ = images.shape
        initializing = self.is_initializing()
        if initializing:
            heads = HEADS if cfg.point_head else ("camera", "depth")
            # Dummy conditioning so the depth / pose embeddings get parameters too.
            if depth is None:
                depth = jnp.zeros((b, s, h, w), jnp.float32)
                depth_mask = jnp.zeros((b, s, h, w), jnp.float32)
                depth_frames = jnp.zeros((b, s), bool)
            if extrinsics is None:
                extrinsics = jnp.broadcast_to(jnp.eye(3, 4, dtype=jnp.float32), (b, s, 3, 4))
                intrinsics = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (b, s, 3, 3))
                camera_frames = jnp.zeros((b, s), bool)

        images = imagenet_normalize(images)

        depth_input = None
        if depth is not None:
            if depth_frames is None:
                depth_frames = jnp.ones((b, s), bool)
            depth_frames = jnp.asarray(depth_frames, bool)
            mask = jnp.asarray(depth_mask).astype(jnp.float32)
            normalized = normalize_depth(jnp.asarray(depth), mask, depth_frames)
            self.sow("intermediates", "depth_normalized", normalized)
            depth_input = jnp.stack([normalized, mask], axis=-1)

        pose_encoding = None
        if extrinsics is not None:
            if camera_frames is None:
                camera_frames = jnp.ones((b, s), bool)
            camera_frames = jnp.asarray(camera_frames, bool)
            rel = normalize_extrinsics(
                jnp.asarray(extrinsics, jnp.float32),
                camera_frames,
                mode=cfg.camera_norm,
                min_distance=cfg.camera_norm_min_distance,
            )
            pose_encoding = extrinsics_to_pose_encoding(
                rel, jnp.asarray(intrinsics, jnp.float32), (h, w)
            )
            self.sow("intermediates", "pose_encoding_gt", pose_encoding)

        dense_heads = [x for x in ("depth", "point") if x in heads]
        keep = set(range(cfg.depth)) if return_layers else {cfg.depth - 1}
        if dense_heads:
            keep |= set(cfg.dpt_layers)
        layers = self.aggregator(
            images,
            depth_input=depth_input,
            depth_frames=depth_frames,
            pose_encoding=pose_encoding,
            camera_frames=camera_frames,
            keep_layers=tuple(sorted(keep)),
            dino_tokens=dino_tokens,
        )
        tokens_last = layers[cfg.depth - 1]
        out = {
            "spatial_tokens": tokens_last[:, :, cfg.num_special_tokens :],
            "tokens_last": tokens_last,
        }
        if return_layers:
            out["layers"] = jnp.stack([layers[i] for i in range(cfg.depth)], axis=0)
        if "camera" in heads:
            iters = self.camera_head(tokens_last[:, :, 0])
            out["pose_enc_iters"] = iters
            out["pose_enc"] = iters[-1]
        dpt_inputs = [layers[i] for i in cfg.dpt_layers] if dense_heads else None
        if "depth" in heads:
            d, conf = self.depth_head(dpt_inputs, (h, w))
            out["depth"] = d
            out["depth_conf"] = conf
        if "point" in heads:
            pts, conf = self.point_head(dpt_inputs, (h, w))
            out["world_points"] = pts
            out["world_points_conf"] = conf
        return out


# ----------------------------------------------------------------------------- helpers


def imagenet_normalize(images: jax.Array) -> jax.Array:
    """ESM input → DINOv2 input: uint8 read as 0–255 pixels and scaled to [0, 1], floats used as
    given; then the ImageNet mean / std."""
    if jnp.issubdtype(images.dtype, jnp.integer):
        images = images.astype(jnp.float32) / 255.0
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    return (images.astype(jnp.float32) - mean) / std


def _init_inputs(config: ESMConfig, num_frames: int, image_hw: tuple[int, int] | None):
    hw = image_hw or (2 * config.patch_size, 2 * config.patch_size)
    return jax.ShapeDtypeStruct((1, num_frames) + tuple(hw) + (3,), jnp.float32)


def init_esm(
    config: ESMConfig,
    rng: jax.Array,
    *,
    num_frames: int = 1,
    image_hw: tuple[int, int] | None = None,
) -> dict:
    """Fresh parameters ``{"params": ...}`` of every ESM part (shapes do not depend on the input size)."""
    spec = _init_inputs(config, num_frames, image_hw)
    model = EmbodiedSpatialModel(config)
    return jax.jit(lambda k: model.init(k, jnp.zeros(spec.shape, spec.dtype)))(rng)


def esm_param_shapes(config: ESMConfig) -> dict:
    """``jax.eval_shape`` of the parameter tree: ShapeDtypeStructs, nothing allocated."""
    spec = _init_inputs(config, 1, None)
    model = EmbodiedSpatialModel(config)
    return jax.eval_shape(lambda k, x: model.init(k, x), jax.random.PRNGKey(0), spec)["params"]


def esm_param_counts(config: ESMConfig) -> dict[str, int]:
    """Parameter counts per part, from ``jax.eval_shape`` (no allocation).

    Keys: ``patch_embed`` (DINOv2), ``aggregator`` (everything under ``aggregator`` except the
    patch embed), ``camera_head``, ``depth_head``, ``point_head`` (0 when off), ``total`` (patch
    embed + aggregator + camera + depth heads: what the FALCON release holds) and ``official_total``
    (``total`` plus the two never-used official tensors ``aggregator.camera_placeholder`` and
    ``aggregator.patch_embed.mask_token``, which this port does not allocate).
    """
    shapes = esm_param_shapes(config)
    agg = dict(shapes["aggregator"])
    patch = count_params(agg.pop("patch_embed"))
    counts = {
        "patch_embed": patch,
        "aggregator": count_params(agg),
        "camera_head": count_params(shapes["camera_head"]),
        "depth_head": count_params(shapes["depth_head"]),
        "point_head": count_params(shapes["point_head"]) if "point_head" in shapes else 0,
    }
    counts["total"] = (
        counts["patch_embed"] + counts["aggregator"] + counts["camera_head"] + counts["depth_head"]
    )
    counts["official_total"] = counts["total"] + 2 * config.embed_dim
    return counts
