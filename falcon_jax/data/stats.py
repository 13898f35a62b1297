"""Per-dataset action / proprio statistics and (un)normalisation.

Statistics are computed in **one streaming pass** over the memory-mapped store arrays:

* mean / std by Chan's parallel update in float64, min / max, counts;
* q01 / q99 **exactly** (``numpy.quantile``, linear interpolation — the Octo/OpenVLA estimator)
  while the dataset has at most ``exact_limit`` transitions, which keeps every value;
* beyond that, a per-dimension **adaptive histogram sketch** with ``bins`` bins: the range starts
  at the first chunk's [min, max] and doubles (merging bin pairs exactly) whenever a value falls
  outside, so one pass suffices and memory is O(bins × dims). Quantiles are interpolated inside
  the bin; the error is at most one bin width, ≤ 2·(max − min)/bins (documented in docs/data.md).

The result is a plain JSON-serialisable dict (the trainer stores it in every checkpoint; the
policy un-normalises with it), cached on disk under a hash of the store contents, the episode
subset, the dataset spec and the estimator settings.

Normalisation (``normalize_actions``): ``bounds_q99`` (default, OpenVLA's BOUNDS_Q99) maps
[q01, q99] → [−1, 1] and clips; ``bounds`` does the same with [min, max]; ``normal`` is a z-score;
``none`` is the identity. Dimensions with ``mask`` False (the gripper) pass through unchanged.
Degenerate dimensions (q99 − q01 < 1e-8, e.g. language_table's zero rotations) map to 0 and
un-normalise to q01 — never NaN. Works on numpy arrays and on jax arrays (also under ``jit``).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from falcon_jax.data.errors import DataValidationError, where

STATS_VERSION = 1
NORMALIZATIONS = ("bounds_q99", "bounds", "normal", "none")
_EPS = 1e-8


class RunningStats:
    """Streaming per-dimension moments, extrema and q01/q99 (exact or histogram sketch)."""

    def __init__(self, dim: int, *, exact_limit: int = 1_000_000, bins: int = 16384):
        if bins % 2:
            raise ValueError(f"bins must be even, got {bins}")
        self.dim, self.exact_limit, self.bins = dim, exact_limit, bins
        self.count = 0
        self.mean = np.zeros(dim, np.float64)
        self.m2 = np.zeros(dim, np.float64)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)
        self._values: list[np.ndarray] | None = []
        self._lo: np.ndarray | None = None
        self._width: np.ndarray | None = None
        self._hist: np.ndarray | None = None

    # ------------------------------------------------------------------ update
    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, self.dim)
        n = x.shape[0]
        if n == 0:
            return
        b_mean = x.mean(0)
        b_m2 = ((x - b_mean) ** 2).sum(0)
        tot = self.count + n
        delta = b_mean - self.mean
        self.mean = self.mean + delta * (n / tot)
        self.m2 = self.m2 + b_m2 + delta**2 * (self.count * n / tot)
        self.count = tot
        self.min = np.minimum(self.min, x.min(0))
        self.max = np.maximum(self.max, x.max(0))
        if self._values is not None:
            self._values.append(x.copy())
            if self.count > self.exact_limit:
                allv = np.concatenate(self._values)
                self._values = None
                self._init_hist(allv.min(0), allv.max(0))
                self._add_hist(allv)
        else:
            self._add_hist(x)

    def _init_hist(self, lo: np.ndarray, hi: np.ndarray) -> None:
        width = np.maximum((hi - lo) / self.bins, 1e-12)
        self._lo, self._width = lo.copy(), width * (1 + 1e-9)
        self._hist = np.zeros((self.dim, self.bins), np.int64)

    def _grow(self, d: int, lo: float, hi: float) -> None:
        """Doubles the range of dim ``d`` until it covers [lo, hi], merging bin pairs."""
        while lo < self._lo[d] or hi >= self._lo[d] + self.bins * self._width[d]:
            merged = self._hist[d].reshape(-1, 2).sum(1)
            half = self.bins // 2
            new = np.zeros(self.bins, np.int64)
            if lo < self._lo[d]:  # extend downwards: old range becomes the upper half
                new[half:] = merged
                self._lo[d] -= self.bins * self._width[d]
            else:  # extend upwards
                new[:half] = merged
            self._hist[d] = new
            self._width[d] *= 2

    def _add_hist(self, x: np.ndarray) -> None:
        for d in range(self.dim):
            col = x[:, d]
            self._grow(d, float(col.min()), float(col.max()))
            idx = np.floor((col - self._lo[d]) / self._width[d]).astype(np.int64)
            np.add.at(self._hist[d], np.clip(idx, 0, self.bins - 1), 1)

    # ------------------------------------------------------------------ results
    @property
    def exact(self) -> bool:
        return self._values is not None

    def quantile(self, q: float) -> np.ndarray:
        if self.count == 0:
            raise ValueError("no values")
        if self._values is not None:
            return np.quantile(np.concatenate(self._values), q, axis=0)
        out = np.empty(self.dim)
        for d in range(self.dim):
            cdf = np.cumsum(self._hist[d])
            target = q * self.count
            b = int(np.searchsorted(cdf, target, side="left"))
            b = min(b, self.bins - 1)
            before = cdf[b - 1] if b > 0 else 0
            frac = (target - before) / max(self._hist[d][b], 1)
            out[d] = self._lo[d] + (b + np.clip(frac, 0.0, 1.0)) * self._width[d]
        return np.clip(out, self.min, self.max)

    def result(self, mask: Sequence[bool] | None = None) -> dict[str, Any]:
        std = np.sqrt(self.m2 / max(self.count, 1))
        out = {
            "mean": self.mean.tolist(),
            "std": std.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "q01": self.quantile(0.01).tolist(),
            "q99": self.quantile(0.99).tolist(),
            "count": int(self.count),
            "exact_quantiles": bool(self.exact),
        }
        if mask is not None:
            out["mask"] = [bool(m) for m in mask]
        return out


def default_action_mask(dim: int = 7) -> list[bool]:
    """Every dim normalised except the last (the gripper)."""
    return [True] * (dim - 1) + [False]


def compute_statistics(
    store,
    rows: np.ndarray | None = None,
    *,
    num_trajectories: int,
    spec_fingerprint: str = "",
    cache_dir: str | None = None,
    exact_limit: int = 1_000_000,
    bins: int = 16384,
    chunk: int = 65536,
    verbose: bool = False,
) -> dict[str, Any]:
    """Action / proprio statistics of ``store`` restricted to frame ``rows`` (default: all).

    Cached as ``stats_<hash>.json`` next to the store (or in ``cache_dir``; falls back to
    ``~/.cache/falcon_jax/stats`` when the store directory is read-only).
    """
    rows_key = (
        hashlib.sha256(np.ascontiguousarray(rows).tobytes()).hexdigest()[:16]
        if rows is not None
        else "all"
    )
    key_src = json.dumps(
        [STATS_VERSION, store.meta["content_hash"], rows_key, spec_fingerprint, exact_limit, bins]
    )
    key = hashlib.sha256(key_src.encode()).hexdigest()[:20]
    candidates = (
        [cache_dir] if cache_dir else [store.path, os.path.expanduser("~/.cache/falcon_jax/stats")]
    )
    for d in candidates:
        p = os.path.join(d, f"stats_{key}.json")
        if os.path.exists(p):
            with open(p) as f:
                return json.load(f)
    actions = store.actions
    proprio = store.proprio
    a_stats = RunningStats(actions.shape[1], exact_limit=exact_limit, bins=bins)
    p_stats = RunningStats(proprio.shape[1], exact_limit=exact_limit, bins=bins)
    idx = np.arange(actions.shape[0]) if rows is None else np.asarray(rows)
    for i in range(0, idx.size, chunk):
        sel = idx[i : i + chunk]
        a_stats.update(actions[sel])
        p_stats.update(proprio[sel])
    if a_stats.count == 0:
        raise DataValidationError(f"{where(store.name)}: no transitions to compute statistics")
    result = {
        "stats_version": STATS_VERSION,
        "dataset": store.name,
        "hash": key,
        "num_transitions": int(a_stats.count),
        "num_trajectories": int(num_trajectories),
        "action": a_stats.result(default_action_mask(actions.shape[1])),
        "proprio": p_stats.result([True] * proprio.shape[1]),
    }
    for d in candidates:
        try:
            os.makedirs(d, exist_ok=True)
            tmp = os.path.join(d, f"stats_{key}.json.tmp{os.getpid()}")
            with open(tmp, "w") as f:
                json.dump(result, f, indent=1)
            os.replace(tmp, os.path.join(d, f"stats_{key}.json"))
            break
        except OSError:
            continue
    return result


def fixed_bounds_statistics(
    low: float | Sequence[float],
    high: float | Sequence[float],
    dim: int = 7,
    *,
    name: str = "fixed",
) -> dict[str, Any]:
    """Statistics that make ``bounds_q99`` a fixed [low, high] → [−1, 1] map of the arm dims
    (CALVIN / RoboVLMs ``norm_action`` with ±0.65)."""
    lo = np.broadcast_to(np.asarray(low, np.float64), (dim - 1,)).tolist() + [0.0]
    hi = np.broadcast_to(np.asarray(high, np.float64), (dim - 1,)).tolist() + [1.0]
    block = {
        "mean": [0.0] * dim,
        "std": [1.0] * dim,
        "min": lo,
        "max": hi,
        "q01": lo,
        "q99": hi,
        "count": 0,
        "exact_quantiles": True,
        "mask": default_action_mask(dim),
    }
    return {
        "stats_version": STATS_VERSION,
        "dataset": name,
        "hash": "fixed",
        "num_transitions": 0,
        "num_trajectories": 0,
        "action": block,
    }


# --------------------------------------------------------------------------- (un)normalise
def _xp(x):
    if "jax" in sys.modules:
        import jax

        if isinstance(x, jax.Array):
            import jax.numpy as jnp

            return jnp
    return np


def _block(stats: Mapping[str, Any], key: str = "action") -> Mapping[str, Any]:
    return stats[key] if key in stats and isinstance(stats[key], Mapping) else stats


def _bounds(block: Mapping[str, Any], mode: str):
    if mode == "bounds_q99":
        return np.asarray(block["q01"], np.float32), np.asarray(block["q99"], np.float32)
    if mode == "bounds":
        return np.asarray(block["min"], np.float32), np.asarray(block["max"], np.float32)
    raise ValueError(mode)


def normalize_actions(actions, stats, mask=None, *, mode=None, key="action"):
    """Raw actions (…, D) → normalised (see the module docstring). numpy- and jnp-friendly.

    Args:
      actions: (…, D) array.
      stats: a statistics dict (``{"action": {...}}``) or its per-key block.
      mask: (D,) sequence of bool, True where a dim is normalised; default the block's ``mask``
        (gripper off).
      mode: ``bounds_q99`` (default, or the block's ``normalization``), ``bounds``, ``normal``,
        ``none``.
      key: the block of ``stats`` to use when ``stats`` holds several.
    """
    return _normalization(actions, stats, mask, mode, key, inverse=False)


def unnormalize_actions(actions, stats, mask=None, *, mode=None, key="action"):
    """Inverse of :func:`normalize_actions` (inside the clipping range); the same arguments."""
    return _normalization(actions, stats, mask, mode, key, inverse=True)


def _normalization(actions, stats: Mapping[str, Any], mask, mode, key: str, *, inverse: bool):
    """The per-dim affine map of ``mode`` (``inverse``: its inverse) on the masked dims of
    (…, D) ``actions``; degenerate dims (std or range below _EPS) normalise to 0."""
    block = _block(stats, key)
    mode = mode or block.get("normalization", "bounds_q99")
    if mode not in NORMALIZATIONS:
        raise DataValidationError(f"normalization {mode!r} unknown; expected {NORMALIZATIONS}")
    if mode == "none":  # the identity reads no mask
        return actions
    dim = actions.shape[-1]
    m = np.asarray(block.get("mask", [True] * dim) if mask is None else mask, bool)
    if m.shape != (dim,):
        raise DataValidationError(f"mask has shape {m.shape}, actions have {dim} dims")
    xp = _xp(actions)
    a = xp.asarray(actions, xp.float32)
    if mode == "normal":
        mean = np.asarray(block["mean"], np.float32)
        std = np.asarray(block["std"], np.float32)
        degenerate = std < _EPS
        if inverse:
            out = a * np.where(degenerate, 0.0, std) + mean
        else:
            out = xp.where(degenerate, 0.0, (a - mean) / np.where(degenerate, 1.0, std))
    else:
        lo, hi = _bounds(block, mode)
        if inverse:
            out = (a + 1.0) / 2.0 * np.maximum(hi - lo, 0.0) + lo
        else:
            degenerate = (hi - lo) < _EPS
            y = xp.clip(2.0 * (a - lo) / np.where(degenerate, 1.0, hi - lo) - 1.0, -1.0, 1.0)
            out = xp.where(degenerate, 0.0, y)
    return xp.where(m, out, a)
