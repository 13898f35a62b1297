"""Statistics of an experiment: intervals over seeds and over pooled episodes.

Two intervals answer two questions and both are reported:

- **over seeds** (:func:`seed_interval`): mean ± 95 % Student-t interval of the per-seed success
  rates (n seeds, n − 1 degrees of freedom) — how much the result moves with the training seed;
  undefined for one seed.
- **over episodes** (:func:`pooled_wilson`): the 95 % Wilson score interval of all episodes of all
  seeds pooled — the binomial uncertainty of the evaluation alone (it ignores seed variation, so
  it is the narrower of the two when seeds disagree).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from falcon_jax.policy.metrics import Z_95, wilson_interval

# Student t quantiles t_{0.975, df} for df = 1..30 (to 6 decimals); larger df use the
# Cornish-Fisher expansion (:func:`t_quantile_975`), within 1e-5 of the exact value there.
T_975 = (
    12.706205,
    4.302653,
    3.182446,
    2.776445,
    2.570582,
    2.446912,
    2.364624,
    2.306004,
    2.262157,
    2.228139,
    2.200985,
    2.178813,
    2.160369,
    2.144787,
    2.131450,
    2.119905,
    2.109816,
    2.100922,
    2.093024,
    2.085963,
    2.079614,
    2.073873,
    2.068658,
    2.063899,
    2.059539,
    2.055529,
    2.051831,
    2.048407,
    2.045230,
    2.042272,
)


def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` >= 1 degrees of freedom."""
    if df < 1:
        raise ValueError(f"t_quantile_975: df must be >= 1, got {df}")
    if df <= len(T_975):
        return T_975[df - 1]
    z, v = Z_95, float(df)  # Abramowitz & Stegun 26.7.5
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    g4 = (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160
    return z + g1 / v + g2 / v**2 + g3 / v**3 + g4 / v**4


def seed_interval(rates: Sequence[float]) -> dict:
    """Mean and 95 % t-interval of per-seed rates.

    Returns:
      ``{"mean", "half_width", "low", "high", "seeds"}``; ``half_width`` / ``low`` / ``high`` are
      ``None`` for a single seed (no variance to estimate). ``low`` / ``high`` are not clipped to
      [0, 1]: they are the interval of the mean as the t model gives it.
    """
    x = np.asarray(rates, np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"seed_interval: expected a non-empty list of rates, got shape {x.shape}")
    mean = float(x.mean())
    if x.size == 1:
        return dict(mean=mean, half_width=None, low=None, high=None, seeds=1)
    half = t_quantile_975(x.size - 1) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return dict(mean=mean, half_width=half, low=mean - half, high=mean + half, seeds=int(x.size))


def pooled_wilson(successes: Sequence[int], episodes: Sequence[int]) -> dict:
    """95 % Wilson interval of the pooled episodes: ``{"successes", "episodes", "rate", "low",
    "high"}``."""
    k, n = int(np.sum(successes)), int(np.sum(episodes))
    lo, hi = wilson_interval(k, n)
    return dict(successes=k, episodes=n, rate=k / n, low=float(lo), high=float(hi))


def summarise_success(per_seed: Mapping[int, Mapping]) -> list[dict]:
    """Per (task, variation) and overall: both intervals of one arm.

    Args:
      per_seed: seed → an evaluation result (``falcon_jax.policy.evaluate.evaluate``'s dict:
        ``rows`` of ``{"task", "variation", "success", "episodes"}``).

    Returns:
      rows ``{"task", "variation", "per_seed": [rate...], "seeds": seed_interval(...),
      "pooled": pooled_wilson(...)}`` in the evaluation's order, then ``task = "all"``.
    """
    seeds = sorted(per_seed)
    groups: dict[tuple, list] = {}
    for s in seeds:
        for r in per_seed[s]["rows"]:
            count = round(float(r["success"]) * int(r["episodes"]))
            groups.setdefault((r["task"], r["variation"]), []).append((count, int(r["episodes"])))
    for key, values in groups.items():
        if len(values) != len(seeds):
            raise ValueError(f"summarise_success: {key} was evaluated for {len(values)} of {seeds}")
    rows = []
    for (task, variation), values in groups.items():
        rows.append(_row(task, variation, values))
    totals = [
        (
            sum(c for (c, _) in (v[i] for v in groups.values())),
            sum(n for (_, n) in (v[i] for v in groups.values())),
        )
        for i in range(len(seeds))
    ]
    rows.append(_row("all", "all", totals))
    return rows


def _row(task: str, variation: str, values: Sequence[tuple[int, int]]) -> dict:
    rates = [c / n for c, n in values]
    return dict(
        task=task,
        variation=variation,
        per_seed=rates,
        seeds=seed_interval(rates),
        pooled=pooled_wilson([c for c, _ in values], [n for _, n in values]),
    )


def summarise_chains(per_seed: Mapping[int, Mapping], chain_length: int = 5) -> list[dict]:
    """CALVIN-style chains: per k in 1..``chain_length`` (success of k in a row) and the average
    length, both intervals where they apply (the average length has no Wilson interval).

    Args:
      per_seed: seed → an evaluation result with ``chains`` (``chain_metrics``' dict).
    """
    seeds = sorted(per_seed)
    missing = [s for s in seeds if "chains" not in per_seed[s]]
    if missing:
        raise ValueError(f"summarise_chains: seeds {missing} have no chain evaluation")
    chains = [per_seed[s]["chains"] for s in seeds]
    rows = []
    for k in range(1, chain_length + 1):
        counts = [round(c[f"success_{k}"] * c["num_sequences"]) for c in chains]
        totals = [int(c["num_sequences"]) for c in chains]
        row = _row(f"{k} in a row", "chains", list(zip(counts, totals)))
        rows.append(row)
    lengths = [float(c["avg_len"]) for c in chains]
    rows.append(
        dict(task="avg. len", variation="chains", per_seed=lengths, seeds=seed_interval(lengths))
    )
    return rows


def paired_difference(values: Sequence[float], reference: Sequence[float]) -> dict:
    """Seed-paired difference of two arms' per-seed results (the overall success rate or the
    average chain length): arms of one seed share the stages they have in common and meet the
    same episodes, so the per-seed difference removes what the seed does to both.

    Args:
      values, reference: per-seed values of the arm and of the reference arm, in seed order.

    Returns:
      ``{"per_seed": [arm − reference ...], "seeds": seed_interval(differences), "resolved",
      "above", "below"}``: ``resolved`` is True when the 95 % t-interval of the mean difference
      excludes 0 (None for one seed); ``above`` / ``below`` count the seeds whose difference is
      positive / negative.
    """
    a, b = np.asarray(values, np.float64), np.asarray(reference, np.float64)
    if a.ndim != 1 or a.shape != b.shape or a.size == 0:
        raise ValueError(
            f"paired_difference: expected two equal-length, non-empty per-seed lists, got shapes "
            f"{a.shape} and {b.shape}"
        )
    d = a - b
    interval = seed_interval(d.tolist())
    resolved = (
        None if interval["low"] is None else bool(interval["low"] > 0 or interval["high"] < 0)
    )
    return dict(
        per_seed=d.tolist(),
        seeds=interval,
        resolved=resolved,
        above=int((d > 0).sum()),
        below=int((d < 0).sum()),
    )
