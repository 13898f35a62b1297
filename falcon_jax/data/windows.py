"""History windows and action chunks with padding masks.

A sample is anchored at step ``t`` of an episode of length ``L``:

* history frames ``t − T + 1 … t``: positions before the episode start are **padded with the
  first frame** and flagged False in ``frame_mask`` (Octo's ``timestep_pad_mask``);
* for each history frame ``j`` an action chunk ``a[j], a[j+1], …, a[j+C−1]``: steps beyond the
  episode end **repeat the last action** and are False in ``action_mask`` — the official
  ``chunck_mask`` (RoboVLMs right padding by repetition). Chunks of padded history frames are
  fully masked.

With ``pad_history=False`` only anchors with a full history (``t ≥ T − 1``) are sampled — the
official CALVIN windowing, which has no left padding.
"""

from __future__ import annotations

import numpy as np


def history_steps(t, history: int, pad_history: bool = True, xp=np):
    """The history rule, one declaration for training windows and for serving.

    The T slots of the window whose newest observed frame is episode step ``t`` show steps
    ``t − T + 1 … t``. Before the episode start: with ``pad_history`` the first frame is repeated
    on the left (what training saw); without it (training sampled only full windows) the window
    holds the steps observed so far left-aligned, ``0 … t``, followed by copies of step ``t``,
    and is read at slot ``t`` — the causal LSTM's output there is its zero-state run over the
    real frames only. Both rules agree for ``t ≥ T − 1``.

    Args:
      t: (...) int anchor / current steps. xp: ``numpy`` or ``jax.numpy``.

    Returns:
      steps (..., T) episode step of each slot, valid (..., T) bool (slot shows its own step),
      read (...) the slot whose prediction belongs to step ``t``.
    """
    t = xp.asarray(t)[..., None]
    j = xp.arange(history)
    first = t - (history - 1)
    if pad_history:
        steps = xp.maximum(first + j, 0)
        valid = first + j >= 0
        read = xp.full(t.shape[:-1], history - 1)
    else:
        steps = xp.minimum(xp.maximum(first, 0) + j, t)
        valid = xp.maximum(first, 0) + j <= t
        read = xp.minimum(t[..., 0], history - 1)
    return steps, valid, read


def window_rows(start: int, length: int, t: int, history: int, chunk: int):
    """Frame rows and masks of the window anchored at step ``t`` of an episode.

    Args:
      start: store row of the episode's first frame; length: its number of frames.
      t: anchor step in [0, length); history: T; chunk: C.

    Returns:
      frame_rows (T,) int64, action_rows (T, C) int64, frame_mask (T,) bool,
      action_mask (T, C) bool.
    """
    if not 0 <= t < length:
        raise IndexError(f"anchor step {t} outside an episode of {length} steps")
    # Anchors of pad_history=False samplers have a full history, where both rules agree.
    hist, frame_mask, _ = history_steps(t, history)
    steps = hist[:, None] + np.arange(chunk)[None, :]
    action_mask = (steps < length) & frame_mask[:, None]
    steps = np.minimum(steps, length - 1)
    return start + hist, start + steps, frame_mask, action_mask


class SampleIndex:
    """Maps a flat sample index to (episode, anchor step) without materialising all pairs.

    ``keep`` (optional, bool over the flat anchors) drops anchors — e.g. OpenVLA's DROID
    zero-action filter. It is stored as a bitmap with per-block counts (N/8 + N/512 bytes), so
    a 27 M-frame dataset costs ~4 MB per worker instead of a 100 MB index array.
    """

    _BLOCK = 4096

    def __init__(
        self,
        lengths: np.ndarray,
        episode_ids: np.ndarray,
        *,
        history: int,
        pad_history: bool = True,
        keep: np.ndarray | None = None,
    ):
        lengths = np.asarray(lengths, np.int64)
        first = 0 if pad_history else history - 1
        self.first_anchor = int(first)
        self.counts = np.maximum(lengths - first, 0)
        self.episode_ids = np.asarray(episode_ids, np.int64)
        self.cum = np.concatenate([[0], np.cumsum(self.counts)])
        self._bits = self._block_cum = None
        self._len = int(self.cum[-1])
        if keep is not None:
            keep = np.asarray(keep, bool)
            if keep.shape != (self._len,):
                raise ValueError(f"keep has shape {keep.shape}, expected ({self._len},)")
            pad = (-keep.size) % self._BLOCK
            blocks = np.pad(keep, (0, pad)).reshape(-1, self._BLOCK)
            self._block_cum = np.concatenate([[0], np.cumsum(blocks.sum(1))])
            self._bits = np.packbits(keep)
            self._len = int(keep.sum())

    def __len__(self) -> int:
        return self._len

    def _select(self, k: int) -> int:
        """Flat anchor position of the k-th kept anchor (rank/select on the bitmap)."""
        b = int(np.searchsorted(self._block_cum, k, side="right") - 1)
        lo = b * self._BLOCK // 8
        bits = np.unpackbits(self._bits[lo : lo + self._BLOCK // 8])
        return b * self._BLOCK + int(np.flatnonzero(bits)[k - self._block_cum[b]])

    def locate(self, k: int) -> tuple[int, int]:
        """Flat sample ``k`` → (episode id, anchor step)."""
        if not 0 <= k < len(self):
            raise IndexError(f"sample {k} outside [0, {len(self)})")
        if self._bits is not None:
            k = self._select(k)
        pos = int(np.searchsorted(self.cum, k, side="right") - 1)
        return int(self.episode_ids[pos]), int(k - self.cum[pos] + self.first_anchor)


def active_anchors(
    actions: np.ndarray, episodes: np.ndarray, *, first_anchor: int, chunk: int, eps: float = 1e-5
) -> np.ndarray:
    """Bool over the flat anchors of ``episodes`` ((start, length) rows): True where the
    anchor's action chunk has at least one step with a non-zero arm action (|a| > eps on any of
    the 6 arm dims). The chunk stops at the episode end."""
    out = []
    for start, length in np.asarray(episodes, np.int64):
        arm = np.asarray(actions[start : start + length, :6])
        moving = np.any(np.abs(arm) > eps, axis=1)
        cs = np.concatenate([[0], np.cumsum(moving)])
        t = np.arange(first_anchor, length)
        out.append(cs[np.minimum(t + chunk, length)] - cs[t] > 0)
    return np.concatenate(out) if out else np.zeros(0, bool)
