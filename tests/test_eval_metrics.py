"""Evaluation metrics on scripted outcomes."""

import numpy as np
import pytest

from falcon_jax.policy.metrics import chain_metrics, chain_table, plot_success, success_table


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
    plot_success(rows, str(tmp_path / "s.png"))
    assert (tmp_path / "s.png").stat().st_size > 1000
