"""Embodied Spatial Model (ESM): FALCON's VGGT-style spatial encoder (official ``VGGT_Camera_Replace_Depth``).

Public API::

    from falcon_jax.models.esm import ESMConfig, EmbodiedSpatialModel, sample_condition_masks
    model = EmbodiedSpatialModel(ESMConfig.tiny())
    variables = init_esm(model.config, jax.random.PRNGKey(0))
    out = model.apply(variables, images, heads=())          # policy path: spatial tokens only
    out["spatial_tokens"]                                    # (B, S, P, 2C)

See ``docs/esm.md``.
"""

from falcon_jax.models.esm.conditioning import (
    frames_to_mask,
    sample_condition_masks,
    select_frames_official,
)
from falcon_jax.models.esm.config import ESMConfig
from falcon_jax.models.esm.geometry import (
    check_rigid_extrinsics,
    depth_to_world_points,
    extrinsics_to_pose_encoding,
    matrix_to_quaternion,
    normalize_depth,
    normalize_extrinsics,
    pose_encoding_to_extrinsics_intrinsics,
    quaternion_to_matrix,
)
from falcon_jax.models.esm.layers import rope_positions
from falcon_jax.models.esm.model import (
    HEADS,
    EmbodiedSpatialModel,
    esm_param_counts,
    esm_param_shapes,
    init_esm,
    validate_esm_inputs,
)

__all__ = [
    "ESMConfig",
    "EmbodiedSpatialModel",
    "HEADS",
    "init_esm",
    "esm_param_counts",
    "esm_param_shapes",
    "validate_esm_inputs",
    "sample_condition_masks",
    "select_frames_official",
    "frames_to_mask",
    "check_rigid_extrinsics",
    "depth_to_world_points",
    "extrinsics_to_pose_encoding",
    "pose_encoding_to_extrinsics_intrinsics",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "normalize_depth",
    "normalize_extrinsics",
    "rope_positions",
]
