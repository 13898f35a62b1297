"""Parameter counts per component, computed with ``jax.eval_shape`` (nothing is allocated).

python -m falcon_jax.summary --config configs/oxe.py          # table
python -m falcon_jax.summary --config configs/oxe.py --json   # {"vlm": ..., "esm": ..., ...}
"""

from __future__ import annotations

import json
import math
import sys

import jax
import numpy as np


def _count(tree) -> int:
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


def abstract_params(model_config, batch_size: int = 1):
    """Parameter ShapeDtypeStructs of the FALCON model described by ``model_config``."""
    from falcon_jax.models.example import batch_spec
    from falcon_jax.models.falcon import FALCON

    model = FALCON(model_config)
    spec = batch_spec(model_config, batch_size)
    variables = jax.eval_shape(
        lambda: model.init(
            jax.random.PRNGKey(0), {k: np.zeros(v.shape, v.dtype) for k, v in spec.items()}
        )
    )
    return variables["params"]


def param_counts(model_config) -> dict:
    """{'vlm', 'esm' (without the optional point head), 'esm_point_head', 'adapter',
    'action_head' (predictor + action/gripper MLPs), 'action_token', 'total'} as integers."""
    params = abstract_params(model_config)
    head = dict(params["head"])
    adapter = {k: head.pop(k) for k in ("spatial_injector", "cross_attn") if k in head}
    esm = dict(params.get("esm", {}))
    point = esm.pop("point_head", {})
    counts = {
        "vlm": _count(params["vlm"]),
        "esm": _count(esm),
        "esm_point_head": _count(point),
        "adapter": _count(adapter),
        "action_head": _count(head),
        "action_token": _count(params["action_token"]),
    }
    counts["total"] = _count(params)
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
        from falcon_jax.configs_lib import model_config_from

        mc = model_config_from(flags_.config)
        counts = param_counts(mc)
        if flags_.json:
            print(json.dumps(counts))
        else:
            print(format_table(counts))

    app.run(run, argv=argv or sys.argv)


if __name__ == "__main__":
    main()
