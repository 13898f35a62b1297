"""Evaluation metrics and reports: per-task success, CALVIN-style chains, Markdown / JSON / plots."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence

import numpy as np


def chain_metrics(completed: np.ndarray, chain_length: int = 5) -> dict:
    """CALVIN's long-horizon metrics from per-sequence outcomes.

    Args:
      completed: (N,) number of consecutive sub-tasks each sequence completed before its first
        failure (0..chain_length), or (N, chain_length) bool per-sub-task success (only the prefix
        before the first failure counts, as CALVIN stops a sequence at its first failure).

    Returns:
      ``{"success_1": ..., ..., "success_<L>": ..., "avg_len": ..., "num_sequences": N}`` where
      ``success_k`` is the fraction of sequences that completed at least k sub-tasks in a row.
    """
    c = np.asarray(completed)
    if c.ndim == 2:
        if c.shape[1] != chain_length:
            raise ValueError(f"completed: expected (N, {chain_length}), got {c.shape}")
        c = np.argmin(np.concatenate([c.astype(bool), np.zeros((c.shape[0], 1), bool)], 1), axis=1)
    if c.ndim != 1:
        raise ValueError(
            f"completed: expected (N,) or (N, {chain_length}), got {np.asarray(completed).shape}"
        )
    if c.size == 0:
        raise ValueError("completed: no sequences")
    if c.min() < 0 or c.max() > chain_length:
        raise ValueError(
            f"completed: values must lie in [0, {chain_length}], got [{c.min()}, {c.max()}]"
        )
    out = {f"success_{k}": float(np.mean(c >= k)) for k in range(1, chain_length + 1)}
    out["avg_len"] = float(np.mean(c))
    out["num_sequences"] = int(c.size)
    return out


def success_table(rows: Sequence[Mapping], title: str = "") -> str:
    """Markdown table of ``[{"task", "variation", "success", "episodes", ...}]`` rows."""
    cols = ["task", "variation", "success", "episodes"]
    extra = [k for r in rows for k in r if k not in cols]
    cols += sorted(set(extra), key=extra.index)
    lines = [f"### {title}", ""] if title else []
    lines.append("| " + " | ".join(cols) + " |")
    lines.append("|" + "|".join("---" for _ in cols) + "|")
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            cells.append(
                f"{100 * v:.1f} %" if c == "success" or c.startswith("baseline") else str(v)
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def chain_table(metrics: Mapping[str, float], title: str = "CALVIN-style chains") -> str:
    ks = sorted(int(k.split("_")[1]) for k in metrics if k.startswith("success_"))
    head = "| " + " | ".join(f"{k} in a row" for k in ks) + " | avg. len | sequences |"
    sep = "|" + "|".join("---" for _ in ks) + "|---|---|"
    body = (
        "| "
        + " | ".join(f"{100 * metrics[f'success_{k}']:.1f} %" for k in ks)
        + f" | {metrics['avg_len']:.2f} | {metrics['num_sequences']} |"
    )
    return "\n".join([f"### {title}", "", head, sep, body])


# Display names of the evaluated policies (result "name" -> label); other names show as they are.
POLICY_LABELS = {
    "falcon": "FALCON",
    "vla_2d": "Kosmos-VLA-2D",
    "kosmos_vla_2d": "Kosmos-VLA-2D",
    "noop": "no-op",
    "random": "random",
}

Z_95 = 1.959963984540054  # standard normal quantile of 0.975


def policy_label(name: str) -> str:
    return POLICY_LABELS.get(name, name)


def wilson_interval(successes, n, z: float = Z_95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial success rate (95 % for the default ``z``).

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n successes
    (0 of 10 episodes: [0, 0.278]), which matters for small evaluation grids.

    Args:
      successes, n: counts (scalars or arrays of one shape); ``n`` >= 1.

    Returns:
      ``(low, high)`` as float arrays of the broadcast shape.
    """
    k = np.asarray(successes, np.float64)
    n = np.asarray(n, np.float64)
    if np.any(n < 1) or np.any(k < 0) or np.any(k > n):
        raise ValueError(f"wilson_interval: expected 0 <= successes <= n, n >= 1; got {k}, {n}")
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # At 0 (n) successes the bound is exactly 0 (1); rounding would otherwise leave it a hair
    # above (below) the rate itself, an interval that misses its own point estimate.
    low = np.where(k == 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    high = np.where(k == n, 1.0, np.clip(centre + half, 0.0, 1.0))
    return low, high


def success_figure(series: Mapping[str, Sequence[Mapping]], title: str = "success rate"):
    """Grouped bar chart of success per task (and variation), one bar per policy, with 95 %
    Wilson intervals.

    Args:
      series: ``{policy name: rows}`` in legend order; each row ``{"task", "variation",
        "success", "episodes"}``. Names are shown through :data:`POLICY_LABELS`. A measured 0 %
        is drawn as a visible marker labelled "0"; a (task, variation) a policy was not run on
        is labelled "n/a".
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    all_rows = [r for rows in series.values() for r in rows]
    groups = list(dict.fromkeys((r["task"], r["variation"]) for r in all_rows))
    several_variations = len({v for _, v in groups}) > 1
    names = list(series)
    width = 0.8 / max(len(names), 1)
    x = np.arange(len(groups))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.5 + 0.35 * len(groups) * max(len(names), 2)), 4.2))
    fig.subplots_adjust(bottom=0.2)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, name in enumerate(names):
        found = {(r["task"], r["variation"]): r for r in series[name]}
        xs = x + (j - (len(names) - 1) / 2) * width
        color = colors[j % len(colors)]
        heights, lows, highs = [], [], []
        for g in groups:
            r = found.get(g)
            if r is None:
                heights.append(np.nan)
                lows.append(np.nan)
                highs.append(np.nan)
                continue
            n = int(r["episodes"])
            lo, hi = wilson_interval(round(float(r["success"]) * n), n)
            heights.append(100 * float(r["success"]))
            lows.append(100 * float(lo))
            highs.append(100 * float(hi))
        heights, lows, highs = map(np.asarray, (heights, lows, highs))
        ax.bar(xs, np.nan_to_num(heights), width, color=color, label=policy_label(name))
        ok = ~np.isnan(heights)
        ax.errorbar(
            xs[ok],
            heights[ok],
            yerr=np.stack([heights[ok] - lows[ok], highs[ok] - heights[ok]]),
            fmt="none",
            ecolor="black",
            elinewidth=0.8,
            capsize=2,
        )
        for xi, h in zip(xs, heights):
            if np.isnan(h):
                ax.text(xi, 1, "n/a", ha="center", va="bottom", fontsize=7, color="grey")
            elif h == 0:
                # A zero-height bar is invisible: mark the measured 0 % on the axis.
                ax.plot(
                    [xi], [0], marker="_", ms=12, mew=2.5, color=color, clip_on=False, gid="zero"
                )
                ax.text(
                    xi,
                    1.5,
                    "0",
                    ha="center",
                    va="bottom",
                    fontsize=7,
                    color=color,
                    bbox=dict(facecolor="white", edgecolor="none", pad=0.5),
                )
    labels = [f"{t}\n({v})" if several_variations else t for t, v in groups]
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=20, ha="right")
    ax.set_ylabel("success (%), 95 % Wilson CI")
    ax.set_ylim(0, 105)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_success(
    series: Mapping[str, Sequence[Mapping]], path: str, title: str = "success rate"
) -> str:
    """:func:`success_figure` saved as a PNG at ``path``; returns ``path``."""
    return save_figure(success_figure(series, title), path)


def save_figure(fig, path: str) -> str:
    """Saves a matplotlib figure as a 120-dpi PNG at ``path`` (its folder made) and closes it;
    returns ``path``."""
    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_json(obj, path: str) -> str:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)
    return path
