"""Action losses (official ``BasePolicyHead.loss`` + the trainer's weighting).

``loss = loss_arm + λ·loss_gripper`` with the arm term Huber (smooth-L1, δ = 1; the official code)
or MSE (the paper's equation), the gripper term binary cross-entropy on logits, λ = 0.01, both
averaged over the valid (b, t, c) rows of the chunk-validity mask.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

ARM_LOSSES = ("huber", "mse")


def huber(x: jax.Array, delta: float) -> jax.Array:
    """Elementwise Huber / smooth-L1 of a residual, PyTorch ``huber_loss`` semantics."""
    a = jnp.abs(x)
    return jnp.where(a < delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def action_loss(
    arm: jax.Array,
    gripper_logits: jax.Array,
    labels_arm: jax.Array,
    labels_gripper: jax.Array,
    mask: jax.Array | None = None,
    *,
    arm_loss: str = "huber",
    huber_delta: float = 1.0,
    gripper_weight: float = 0.01,
) -> dict:
    """Masked action loss.

    Args:
      arm: (B, T, C, A) predicted arm actions (after tanh).
      gripper_logits: (B, T, C, 1) or (B, T, C) gripper logits.
      labels_arm: (B, T, C, A) arm targets in [-1, 1].
      labels_gripper: (B, T, C) gripper targets in {0, 1} (1 = open).
      mask: (B, T, C) validity of each chunk step (official ``chunck_mask``); None = all valid.
      arm_loss: "huber" (official) or "mse" (paper).
      gripper_weight: λ, weight of the gripper term in ``loss``.

    Returns:
      dict with scalars ``loss``, ``loss_arm``, ``loss_gripper``, ``acc_gripper``. With an all-False
      mask the losses are 0 (not NaN).
    """
    if arm_loss not in ARM_LOSSES:
        raise ValueError(f"arm_loss must be one of {ARM_LOSSES}, got {arm_loss!r}")
    if arm.shape != labels_arm.shape:
        raise ValueError(
            f"arm prediction {arm.shape} and labels {labels_arm.shape} differ in shape"
        )
    logits = gripper_logits[..., 0] if gripper_logits.ndim == arm.ndim else gripper_logits
    if logits.shape != labels_gripper.shape:
        raise ValueError(
            f"gripper logits {logits.shape} and labels {labels_gripper.shape} differ in shape"
        )
    if mask is None:
        mask = jnp.ones(logits.shape, bool)
    if mask.shape != logits.shape:
        raise ValueError(f"mask {mask.shape} does not match the chunk shape {logits.shape}")
    arm = arm.astype(jnp.float32)
    labels_arm = labels_arm.astype(jnp.float32)
    logits = logits.astype(jnp.float32)
    labels_gripper = labels_gripper.astype(jnp.float32)
    w = mask.astype(jnp.float32)
    rows = jnp.maximum(jnp.sum(w), 1.0)

    resid = arm - labels_arm
    per_elem = huber(resid, huber_delta) if arm_loss == "huber" else resid * resid
    loss_arm = jnp.sum(per_elem * w[..., None]) / (rows * arm.shape[-1])

    # BCE with logits, numerically stable form: max(x, 0) - x·y + log(1 + exp(-|x|)).
    bce = jnp.maximum(logits, 0.0) - logits * labels_gripper + jnp.log1p(jnp.exp(-jnp.abs(logits)))
    loss_gripper = jnp.sum(bce * w) / rows
    correct = ((jax.nn.sigmoid(logits) > 0.5).astype(jnp.float32) == labels_gripper).astype(
        jnp.float32
    )
    acc_gripper = jnp.sum(correct * w) / rows
    return {
        "loss": loss_arm + gripper_weight * loss_gripper,
        "loss_arm": loss_arm,
        "loss_gripper": loss_gripper,
        "acc_gripper": acc_gripper,
    }
