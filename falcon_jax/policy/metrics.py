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


def plot_success(rows: Sequence[Mapping], path: str, title: str = "success rate") -> str:
    """Grouped bar chart: success per task, one bar per variation (and baseline when present)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    variations = list(dict.fromkeys(r["variation"] for r in rows))
    width = 0.8 / max(len(variations), 1)
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(tasks) * max(1, len(variations) / 2)), 4))
    for j, v in enumerate(variations):
        ys = [
            next((r["success"] for r in rows if r["task"] == t and r["variation"] == v), np.nan)
            for t in tasks
        ]
        ax.bar(np.arange(len(tasks)) + j * width, 100 * np.asarray(ys), width, label=v)
    ax.set_xticks(np.arange(len(tasks)) + width * (len(variations) - 1) / 2)
    ax.set_xticklabels(tasks, rotation=20, ha="right")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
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
