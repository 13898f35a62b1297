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
    hist = t - (history - 1) + np.arange(history)
    frame_mask = hist >= 0
    hist = np.maximum(hist, 0)
    steps = hist[:, None] + np.arange(chunk)[None, :]
    action_mask = (steps < length) & frame_mask[:, None]
    steps = np.minimum(steps, length - 1)
    return start + hist, start + steps, frame_mask, action_mask


class SampleIndex:
    """Maps a flat sample index to (episode, anchor step) without materialising all pairs."""

    def __init__(self, lengths: np.ndarray, episode_ids: np.ndarray, *, history: int,
                 pad_history: bool = True):
        lengths = np.asarray(lengths, np.int64)
        first = 0 if pad_history else history - 1
        self.first_anchor = int(first)
        self.counts = np.maximum(lengths - first, 0)
        self.episode_ids = np.asarray(episode_ids, np.int64)
        self.cum = np.concatenate([[0], np.cumsum(self.counts)])

    def __len__(self) -> int:
        return int(self.cum[-1])

    def locate(self, k: int) -> tuple[int, int]:
        """Flat sample ``k`` → (episode id, anchor step)."""
        if not 0 <= k < len(self):
            raise IndexError(f"sample {k} outside [0, {len(self)})")
        pos = int(np.searchsorted(self.cum, k, side="right") - 1)
        return int(self.episode_ids[pos]), int(k - self.cum[pos] + self.first_anchor)
