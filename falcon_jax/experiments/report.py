"""Experiment reports: ``<workdir>/<name>/{results.json, results.md, success.png}`` and the
sections of docs/results.md that ``python -m falcon_jax.experiments report`` rebuilds from them.

Each table cell reads ``mean ± half-width`` (95 % t-interval over the per-seed success rates) and,
in brackets, the 95 % Wilson interval of all episodes pooled (:mod:`falcon_jax.experiments.stats`).
"""

from __future__ import annotations

import datetime
import os
import shutil
import subprocess
from collections.abc import Mapping, Sequence

from falcon_jax.experiments import store
from falcon_jax.experiments.spec import EXPERIMENTS, REPO
from falcon_jax.experiments.stats import (
    paired_difference,
    seed_interval,
    summarise_chains,
    summarise_success,
)
from falcon_jax.policy.metrics import plot_success, policy_label, save_figure

RESULTS_DOC = os.path.join(REPO, "docs", "results.md")
NOT_RUN = "Not run yet: no results of this experiment exist (no numbers are shown until one has)."


def _commit() -> str:
    """``git describe``-like provenance: the commit, ``+dirty`` with uncommitted changes."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short=10", "HEAD"], cwd=REPO, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return (head or "unknown") + ("+dirty" if dirty else "")


def _device() -> str:
    import jax

    d = jax.devices()[0]
    return f"{jax.device_count()} x {d.device_kind} ({d.platform})"


def _percent(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}"


def cell(row: Mapping, *, rate: bool = True) -> str:
    """``"62.5 ± 12.0 % [51–73]"`` (t-interval over seeds, Wilson over pooled episodes), or for a
    non-rate (average length) ``"2.40 ± 0.31"``."""
    s = row["seeds"]
    if not rate:
        half = "n/a" if s["half_width"] is None else f"{s['half_width']:.2f}"
        return f"{s['mean']:.2f} ± {half}"
    text = f"{_percent(s['mean'])} ± {_percent(s['half_width'])} %"
    if "pooled" in row:
        p = row["pooled"]
        text += f" [{100 * p['low']:.0f}–{100 * p['high']:.0f}]"
    return text


def summary_table(doc: Mapping) -> str:
    """Markdown: one row per (task, variation) (or chain metric), one column per arm."""
    arms = doc["arm_order"]
    summaries = {a: doc["arms"][a]["summary"] for a in arms}
    first = summaries[arms[0]]
    head = "| task | variation | " + " | ".join(arms) + " |"
    lines = [head, "|" + "|".join("---" for _ in range(len(arms) + 2)) + "|"]
    for i, row in enumerate(first):
        cells = []
        for a in arms:
            r = summaries[a][i]
            cells.append(cell(r, rate="pooled" in r))
        lines.append(f"| {row['task']} | {row['variation']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ESM quality metrics: (key, column title, scale for the table, digits)
ESM_METRICS = (
    ("abs_rel", "AbsRel", 1.0, 3),
    ("delta_1_25", "δ < 1.25 (%)", 100.0, 1),
    ("fov_deg", "FoV error (°)", 1.0, 2),
)


# The depth prior's row (esm_quality: the training frames' mean depth map for every frame).
PRIOR_LABEL = "none: the training frames' mean depth map"


def summarise_esm(per_seed: Mapping[int, Mapping[str, Mapping]]) -> dict:
    """seed → ``{input: metrics}`` → ``{input: {metric: seed_interval or None}}`` (None: a metric
    the row does not have, e.g. the depth prior's field of view)."""
    seeds = sorted(per_seed)
    inputs = list(per_seed[seeds[0]])

    def interval(i, m):
        values = [per_seed[s][i].get(m) for s in seeds]
        return None if any(v is None for v in values) else seed_interval(values)

    return {i: {m: interval(i, m) for m, *_ in ESM_METRICS} for i in inputs}


def esm_table(doc: Mapping) -> str:
    """Markdown: one row per (arm, ESM input), mean ± 95 % t half-width over seeds."""
    lines = [
        "| arm | ESM input | " + " | ".join(t for _, t, _, _ in ESM_METRICS) + " |",
        "|" + "|".join("---" for _ in range(len(ESM_METRICS) + 2)) + "|",
    ]
    for arm, entry in doc["esm_quality"].items():
        for inputs, metrics in entry["summary"].items():
            cells = []
            for m, _, scale, digits in ESM_METRICS:
                s = metrics.get(m)
                if s is None:
                    cells.append("–")
                    continue
                half = "n/a" if s["half_width"] is None else f"{scale * s['half_width']:.{digits}f}"
                cells.append(f"{scale * s['mean']:.{digits}f} ± {half}")
            label = PRIOR_LABEL if inputs == "prior" else inputs
            lines.append(f"| {arm} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparisons(experiment, arms: Mapping[str, Mapping]) -> list[dict]:
    """The experiment's seed-paired differences of the overall result (success over every task
    and variation, or the average chain length: each summary's last row)."""
    out = []
    for arm, reference in experiment.comparisons:
        overall, ref = arms[arm]["summary"][-1], arms[reference]["summary"][-1]
        out.append(
            dict(
                arm=arm,
                reference=reference,
                metric=overall["task"],
                **paired_difference(overall["per_seed"], ref["per_seed"]),
            )
        )
    return out


def comparison_table(rows: Sequence[Mapping]) -> str:
    """Markdown: one row per (arm, reference) pair — the per-seed differences, their mean ± 95 %
    t half-width, and whether that interval excludes 0. Rates are in points (percent)."""
    lines = [
        "| arm − reference | per seed | mean ± 95 % t | resolved |",
        "|---|---|---|---|",
    ]
    for r in rows:
        rate = r["metric"] == "all"
        scale, unit, digits = (100.0, " points", 1) if rate else (1.0, "", 2)
        per_seed = ", ".join(f"{scale * d:+.{digits}f}" for d in r["per_seed"])
        s = r["seeds"]
        half = "n/a" if s["half_width"] is None else f"{scale * s['half_width']:.{digits}f}"
        n = len(r["per_seed"])
        if r["resolved"] is None:
            verdict = "n/a (one seed)"
        elif r["resolved"]:
            verdict = "yes: " + ("above" if s["low"] > 0 else "below") + " 0"
        else:
            verdict = f"no ({r['above']} of {n} seeds above 0, {r['below']} below)"
        lines.append(
            f"| {r['arm']} − {r['reference']} | {per_seed} | {scale * s['mean']:+.{digits}f} ± "
            f"{half}{unit} | {verdict} |"
        )
    return "\n".join(lines)


def experiment_markdown(doc: Mapping, *, plot: str | None) -> str:
    seeds = ", ".join(str(s) for s in doc["seeds"])
    lines = [
        f"Size `{doc['size']}`, seeds {seeds}, commit `{doc['commit']}`, device {doc['device']}, "
        f"{doc['date']} (`python -m falcon_jax.experiments run {doc['experiment']} "
        f"--seeds {','.join(str(s) for s in doc['seeds'])} --size {doc['size']}`).",
        "",
        "Cells: mean ± 95 % t-interval over the per-seed rates (n − 1 degrees of freedom) "
        "[95 % Wilson interval over all episodes pooled], in %.",
        "",
        summary_table(doc),
    ]
    arms = doc["arm_order"]
    tests = [f"{a}: {doc['arms'][a]['test_inputs']}" for a in arms]
    lines += ["", "ESM inputs at test: " + ", ".join(tests) + "."]
    if doc.get("comparisons"):
        what = (
            "average chain length"
            if doc["comparisons"][0]["metric"] != "all"
            else "overall success (every task and variation), in points"
        )
        lines += [
            "",
            f"Paired by seed ({what}): each seed's arm minus the same seed's reference — arms of "
            "one seed share every stage they have in common and meet the same episodes; mean ± "
            "95 % t-interval over seeds (n − 1 degrees of freedom), *resolved* when it excludes 0.",
            "",
            comparison_table(doc["comparisons"]),
        ]
    if plot:
        lines += ["", f"![{doc['experiment']}]({plot})"]
    if doc.get("esm_quality"):
        section = doc["esm_quality_settings"]
        lines += [
            "",
            f"ESM quality on held-out scenes ({section['episodes']} episodes per task and "
            f"variation, collection seed {section['seed']}, {section['batches']} batches of "
            f"{section['batch_size']} frames; `falcon_jax/experiments/esm_quality.py`): depth "
            "against the simulator's exact depth in the first camera's unit scale, the camera "
            "head's field of view against the true intrinsics; mean ± 95 % t-interval over seeds."
            + (
                f" The row *{PRIOR_LABEL}* is no model: one constant prediction, the per-pixel "
                "mean of the training collection's depth in the same frame."
                if section.get("prior")
                else ""
            ),
            "",
            esm_table(doc),
        ]
    return "\n".join(lines)


def chain_figure(summaries: Mapping[str, Sequence[Mapping]], title: str):
    """Success of k instructions in a row (k = 1..5), one line per arm: the pooled rate with its
    95 % Wilson interval as error bars (each k's share of all chains of all seeds); the legend
    gives the average length, mean ± 95 % t-interval over seeds.

    Args:
      summaries: ``{arm: summarise_chains rows}`` in legend order.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    names = list(summaries)
    for j, name in enumerate(names):
        rows = [r for r in summaries[name] if "pooled" in r]
        length = next(r for r in summaries[name] if r["task"] == "avg. len")["seeds"]
        k = np.arange(1, len(rows) + 1) + (j - (len(names) - 1) / 2) * 0.06
        rate = np.array([100 * r["pooled"]["rate"] for r in rows])
        low = np.array([100 * r["pooled"]["low"] for r in rows])
        high = np.array([100 * r["pooled"]["high"] for r in rows])
        half = "" if length["half_width"] is None else f" ± {length['half_width']:.2f}"
        ax.errorbar(
            k,
            rate,
            yerr=np.stack([rate - low, high - rate]),
            marker="o",
            capsize=3,
            label=f"{policy_label(name)} (avg. len {length['mean']:.2f}{half})",
        )
    ax.set_xticks(range(1, len(rows) + 1))
    ax.set_xlabel("instructions completed in a row")
    ax.set_ylabel("chains (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def write_experiment_results(
    experiment,
    seeds: Sequence[int],
    per_arm: Mapping[str, Mapping[int, dict]],
    stage_keys: Mapping[str, Mapping[int, dict]],
    workdir: str,
    *,
    seconds: float,
    esm_results: Mapping[str, Mapping[int, dict]] | None = None,
) -> dict:
    """Writes ``<workdir>/<name>/{results.json, results.md, success.png}``; returns the document."""
    out = os.path.join(workdir, experiment.name)
    os.makedirs(out, exist_ok=True)
    summarise = summarise_chains if experiment.measure == "chains" else summarise_success
    arms = {}
    for arm in experiment.arms:
        results = per_arm[arm.name]
        arms[arm.name] = dict(
            test_inputs=arm.test_inputs,
            overrides=arm.overrides,
            policy_stage=arm.policy_stage,
            stages={str(s): stage_keys[arm.name][s] for s in seeds},
            per_seed={str(s): results[s] for s in seeds},
            summary=summarise({s: results[s] for s in seeds}),
        )
    doc = dict(
        experiment=experiment.name,
        claim=experiment.claim,
        size=experiment.size,
        measure=experiment.measure,
        seeds=list(seeds),
        eval=experiment.eval,
        arm_order=experiment.arm_names,
        arms=arms,
        commit=_commit(),
        device=_device(),
        date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        seconds=seconds,
    )
    if experiment.comparisons:
        doc["comparisons"] = comparisons(experiment, arms)
    measured = {a: r for a, r in (esm_results or {}).items() if r and all(s in r for s in seeds)}
    if measured:
        doc["esm_quality_settings"] = dict(experiment.esm_quality)
        doc["esm_quality"] = {
            a: dict(per_seed={str(s): r[s] for s in seeds}, summary=summarise_esm(r))
            for a, r in measured.items()
        }
    png = None
    title = f"{experiment.name}: pooled over seeds {', '.join(map(str, seeds))}"
    if experiment.measure == "chains":
        fig = chain_figure({a: arms[a]["summary"] for a in experiment.arm_names}, title)
        png = save_figure(fig, os.path.join(out, "success.png"))
    else:
        series = {
            a: [
                dict(
                    task=r["task"],
                    variation=r["variation"],
                    success=r["pooled"]["rate"],
                    episodes=r["pooled"]["episodes"],
                )
                for r in arms[a]["summary"]
                if r["task"] != "all"
            ]
            for a in experiment.arm_names
        }
        png = plot_success(series, os.path.join(out, "success.png"), title=title)
    text = f"## {experiment.name}\n\n" + experiment_markdown(
        doc, plot=os.path.basename(png) if png else None
    )
    with open(os.path.join(out, "results.md.tmp"), "w") as f:
        f.write(text + "\n")
    os.replace(os.path.join(out, "results.md.tmp"), os.path.join(out, "results.md"))
    store.write_json_atomic(doc, os.path.join(out, "results.json"))
    return doc


# ----------------------------------------------------------------------------- docs/results.md


def section_markers(name: str) -> tuple[str, str]:
    return f"<!-- experiment:{name} begin -->", f"<!-- experiment:{name} end -->"


def section_body(name: str, workdir: str, figure_dir: str, doc_path: str) -> str:
    """The docs section of one experiment: its stored results, or :data:`NOT_RUN`."""
    doc = store.read_json(os.path.join(workdir, name, "results.json"))
    if doc is None:
        return NOT_RUN
    plot = None
    png = os.path.join(workdir, name, "success.png")
    if os.path.isfile(png):
        os.makedirs(figure_dir, exist_ok=True)
        target = os.path.join(figure_dir, f"{name}.png")
        shutil.copyfile(png, target)
        plot = os.path.relpath(target, os.path.dirname(os.path.abspath(doc_path)))
    return experiment_markdown(doc, plot=plot)


def rebuild_docs(
    workdir: str,
    doc_path: str = RESULTS_DOC,
    names: Sequence[str] = EXPERIMENTS,
    figure_dir: str | None = None,
) -> str:
    """Replaces every experiment section of ``doc_path`` (between its markers) with the stored
    results; text outside the markers is kept; each section's plot is copied to
    ``figure_dir`` (default: beside the page, ``docs/results.md`` → ``docs/results/``). Returns
    the new text.

    Raises:
      ValueError: a section's markers are missing from ``doc_path``.
    """
    if figure_dir is None:  # docs/results.md -> docs/results/
        figure_dir = os.path.splitext(doc_path)[0]
    with open(doc_path) as f:
        text = f.read()
    for name in names:
        begin, end = section_markers(name)
        if begin not in text or end not in text:
            raise ValueError(f"{doc_path}: no section markers for experiment {name!r} ({begin})")
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        body = section_body(name, workdir, figure_dir, doc_path)
        text = f"{head}{begin}\n{body}\n{end}{tail}"
    with open(doc_path + ".tmp", "w") as f:
        f.write(text)
    os.replace(doc_path + ".tmp", doc_path)
    return text
