"""Parameter counts per component (``falcon_jax.models.components``), computed with
``jax.eval_shape`` (nothing is allocated).

python -m falcon_jax.recipe.summary --config configs/oxe.py          # table
python -m falcon_jax.recipe.summary --config configs/oxe.py --json   # {"vision": ..., "vlm": ..., ...}
"""

from __future__ import annotations

import json
import sys

from falcon_jax.models.components import abstract_params, count_by_component

__all__ = ["abstract_params", "format_table", "param_counts"]


def param_counts(model_config) -> dict:
    """{component: parameters} for every component of ``falcon_jax.models.components`` (0 where
    the model has none) and ``total``; a parameter of no component is an error naming it."""
    counts = count_by_component(abstract_params(model_config))
    counts["total"] = sum(counts.values())
    return counts


def format_table(counts: dict) -> str:
    rows = [(k, v) for k, v in counts.items() if k != "total"]
    width = max(len(k) for k, _ in rows + [("total", 0)])
    lines = [f"{'component':<{width}}  {'parameters':>15}  {'share':>6}"]
    total = counts["total"]
    for k, v in rows:
        lines.append(f"{k:<{width}}  {v:>15,}  {100.0 * v / max(total, 1):5.1f}%")
    lines.append(f"{'total':<{width}}  {total:>15,}  100.0%")
    return "\n".join(lines)


def main(argv=None):
    from absl import app, flags
    from ml_collections import config_flags

    flags_ = flags.FLAGS
    config_flags.DEFINE_config_file(
        "config", None, "ml_collections config file (e.g. configs/oxe.py)"
    )
    flags.DEFINE_bool("json", False, "print one JSON object instead of a table")

    def run(_):
        from falcon_jax.recipe.configs_lib import model_config_from

        mc = model_config_from(flags_.config)
        counts = param_counts(mc)
        if flags_.json:
            print(json.dumps(counts))
        else:
            print(format_table(counts))

    app.run(run, argv=argv or sys.argv)


if __name__ == "__main__":
    main()
