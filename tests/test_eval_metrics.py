"""Evaluation metrics on scripted outcomes: chains, tables, confidence intervals, the plot."""

import numpy as np
import pytest

from falcon_jax.policy.metrics import (
    chain_metrics,
    chain_table,
    plot_success,
    success_figure,
    success_table,
    wilson_interval,
)


def test_chain_metrics_from_counts_and_from_per_subtask_success():
    counts = np.array([0, 1, 5, 3, 5, 2])
    m = chain_metrics(counts)
    assert m["success_1"] == pytest.approx(5 / 6)
    assert m["success_2"] == pytest.approx(4 / 6)
    assert m["success_3"] == pytest.approx(3 / 6)
    assert m["success_4"] == pytest.approx(2 / 6)
    assert m["success_5"] == pytest.approx(2 / 6)
    assert m["avg_len"] == pytest.approx(16 / 6)
    assert m["num_sequences"] == 6
    # per-sub-task outcomes: a success after the first failure does not count (CALVIN stops there)
    per = np.array([[1, 1, 0, 1, 1], [0, 1, 1, 1, 1], [1, 1, 1, 1, 1]], bool)
    m2 = chain_metrics(per)
    assert m2["avg_len"] == pytest.approx((2 + 0 + 5) / 3)
    assert m2["success_3"] == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match=r"values must lie in \[0, 5\]"):
        chain_metrics(np.array([6]))
    with pytest.raises(ValueError, match=r"expected \(N, 5\)"):
        chain_metrics(np.ones((2, 4), bool))
    assert "| 83.3 % |" in chain_table(m)


def test_wilson_interval_matches_hand_computed_values():
    z2 = 1.959963984540054**2
    # 0 of 10: [0, z² / (n + z²)]; 10 of 10 mirrors it
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(z2 / (10 + z2), abs=1e-12)
    assert float(hi) == pytest.approx(0.27754, abs=1e-5)
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0, abs=1e-12) and lo == pytest.approx(10 / (10 + z2), abs=1e-12)
    # 5 of 10: centre 0.5, half-width z/(1 + z²/n) · sqrt(0.025 + z²/400) = 0.26335
    lo, hi = wilson_interval(5, 10)
    assert (float(lo), float(hi)) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    # 12 of 16 (a demo cell): centre 0.70160, half-width 0.19658
    lo, hi = wilson_interval(np.array([12]), np.array([16]))
    assert (float(lo[0]), float(hi[0])) == pytest.approx((0.50502, 0.89818), abs=1e-5)
    # the bounds at 0 and n successes are exact for every n (rounding left 0 of 7 at 2.8e-17,
    # above its own rate, which broke the plot's error bars)
    ns = np.arange(1, 200)
    assert np.all(wilson_interval(np.zeros_like(ns), ns)[0] == 0.0)
    assert np.all(wilson_interval(ns, ns)[1] == 1.0)
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        wilson_interval(3, 2)


def test_tables_and_plot(tmp_path):
    rows = [
        dict(task="lift", variation="default", success=0.75, episodes=8, baseline_noop=0.0),
        dict(task="lift", variation="scale", success=0.5, episodes=8, baseline_noop=0.0),
        dict(
            task="press_button", variation="default", success=1.0, episodes=8, baseline_noop=0.125
        ),
    ]
    md = success_table(rows, "demo")
    assert "| lift | default | 75.0 % | 8 | 0.0 % |" in md
    plot_success({"falcon": rows}, str(tmp_path / "s.png"))
    assert (tmp_path / "s.png").stat().st_size > 1000


def _rows(*cells):
    return [dict(task=t, variation="default", success=s, episodes=n) for t, s, n in cells]


def test_plot_names_policies_marks_zero_and_draws_wilson_intervals():
    import matplotlib.pyplot as plt

    series = {
        "falcon": _rows(("lift", 0.75, 16), ("light_on", 0.0, 16)),
        "vla_2d": _rows(("lift", 0.5, 16)),  # not run on light_on
        "noop": _rows(("lift", 0.0, 16), ("light_on", 0.0, 16)),
        "my_policy": _rows(("lift", 1.0, 16), ("light_on", 1.0, 16)),
    }
    fig = success_figure(series, "t")
    try:
        (ax,) = fig.axes
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        assert legend == ["FALCON", "Kosmos-VLA-2D", "no-op", "my_policy"]
        assert [t.get_text() for t in ax.get_xticklabels()] == ["lift", "light_on"]
        bars = [c for c in ax.containers if c.__class__.__name__ == "BarContainer"]
        heights = [[p.get_height() for p in b.patches] for b in bars]
        assert heights == [[75.0, 0.0], [50.0, 0.0], [0.0, 0.0], [100.0, 100.0]]
        # three measured 0 % (FALCON light_on, no-op twice) labelled "0"; one "n/a" (not run)
        texts = [t.get_text() for t in ax.texts]
        assert texts.count("0") == 3 and texts.count("n/a") == 1
        # the 0 % markers are drawn at y = 0, one per measured zero
        markers = [ln for ln in ax.lines if ln.get_gid() == "zero"]
        assert len(markers) == 3 and all(list(ln.get_ydata()) == [0] for ln in markers)
        # error bars are the Wilson intervals: 12/16 → [50.50, 89.82] %, 0/16 → [0, 19.36] %
        errs = [c for c in ax.containers if c.__class__.__name__ == "ErrorbarContainer"]
        falcon_segments = errs[0].lines[2][0].get_segments()
        (lo1, hi1), (lo2, hi2) = [(seg[0][1], seg[1][1]) for seg in falcon_segments]
        assert (lo1, hi1) == pytest.approx((50.502, 89.818), abs=1e-2)
        assert (lo2, hi2) == pytest.approx((0.0, 19.357), abs=1e-2)
        assert len(errs[1].lines[2][0].get_segments()) == 1  # Kosmos-VLA-2D: lift only
    finally:
        plt.close(fig)
