"""Action-chunk execution: open-loop chunks, receding horizon, temporal ensembling.

Pure functions over a small pytree state, so they run inside the same jitted loop as the
simulator. All actions here are already in environment units (un-normalised arm, gripper in
{0, 1} open probability votes).

- ``chunk``: predict every C steps, execute the whole chunk open-loop (official CALVIN ``--act_chunk``
  and the paper's real-robot mode).
- ``receding``: predict every ``replan_every`` = k < C steps, execute the first k actions.
- ``ensemble``: predict every step; execute at step t the mean over the last E chunks of the action
  each of them planned for t, ``mean_{i=0..min(E-1, t)} chunk_{t-i}[i]`` with uniform weights
  (official SimplerEnv wrapper, E = 5; B10: the CALVIN wrapper keeps E = 1, i.e. no ensembling).
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp

MODES = ("chunk", "receding", "ensemble")


@dataclasses.dataclass(frozen=True)
class ExecutionConfig:
    """How predicted chunks become executed actions.

    Attributes:
      mode: "chunk", "receding" or "ensemble".
      replan_every: k for "receding" (must be < chunk); "chunk" uses the chunk length, "ensemble" 1.
      ensemble_size: E, number of overlapping chunks averaged (≤ chunk).
      gripper_threshold: an averaged open vote above this opens the gripper.
    """

    mode: str = "ensemble"
    replan_every: int = 1
    ensemble_size: int = 5
    gripper_threshold: float = 0.5

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"execution mode must be one of {MODES}, got {self.mode!r}")
        if self.ensemble_size < 1 or self.replan_every < 1:
            raise ValueError(
                f"ensemble_size and replan_every must be >= 1, got {self.ensemble_size}, {self.replan_every}"
            )

    def steps_per_call(self, chunk: int) -> int:
        """Environment steps executed per policy call."""
        if self.mode == "chunk":
            return chunk
        if self.mode == "receding":
            if self.replan_every >= chunk:
                raise ValueError(
                    f"receding horizon needs replan_every < chunk ({chunk}), got {self.replan_every}"
                )
            return self.replan_every
        return 1


@flax.struct.dataclass
class EnsembleState:
    """Last E predicted chunks, newest first.

    Attributes:
      chunks: (B, E, C, A) in environment units.
      count: (B,) number of valid chunks (≤ E).
    """

    chunks: jax.Array
    count: jax.Array


def init_ensemble(batch: int, size: int, chunk: int, action_dim: int = 7) -> EnsembleState:
    return EnsembleState(
        jnp.zeros((batch, size, chunk, action_dim), jnp.float32), jnp.zeros((batch,), jnp.int32)
    )


def ensemble_push(state: EnsembleState, chunk: jax.Array) -> tuple[EnsembleState, jax.Array]:
    """Adds the newest chunk (B, C, A) and returns the ensembled action for this step (B, A).

    Chunk i (0 = newest) contributes its action at offset i; chunks whose offset falls outside
    the chunk length are ignored (needs E ≤ C to use all E).
    """
    b, e, c, a = state.chunks.shape
    chunks = jnp.concatenate([chunk[:, None].astype(jnp.float32), state.chunks[:, :-1]], axis=1)
    count = jnp.minimum(state.count + 1, e)
    offsets = jnp.arange(e)
    valid = (offsets[None] < count[:, None]) & (offsets[None] < c)  # (B, E)
    picked = chunks[:, offsets, jnp.minimum(offsets, c - 1)]  # (B, E, A): chunk i's plan for now
    w = valid.astype(jnp.float32)[..., None]
    action = jnp.sum(picked * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)
    return EnsembleState(chunks, count), action


def reset_where(state: EnsembleState, done: jax.Array) -> EnsembleState:
    """Clears the history of the environments where ``done`` (B,) is True."""
    keep = (~done).astype(jnp.int32)
    return EnsembleState(state.chunks * keep[:, None, None, None], state.count * keep)


def gripper_command(open_vote: jax.Array, threshold: float) -> jax.Array:
    """Averaged open vote in [0, 1] → environment gripper command (+1 open, −1 close)."""
    return jnp.where(open_vote > threshold, 1.0, -1.0)
