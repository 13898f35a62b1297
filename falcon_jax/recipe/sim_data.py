"""Simulated training data on demand: collect expert demonstrations (RLDS) and convert them into the
random-access store, cached on disk — what ``config.prepare`` of ``configs/demo.py`` asks for.

The cache key is a hash of the collection settings, so changing a task list, the episode count,
the resolution or the seed collects afresh instead of silently reusing stale data.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

from falcon_jax.recipe.configs_lib import to_jsonable


def dataset_name(prepare: Any) -> str:
    """``<name>`` as configured (the name the data config trains on)."""
    return str(to_jsonable(prepare)["name"])


def _fingerprint(p: dict) -> str:
    keys = ("tasks", "episodes", "resolution", "seed", "variations", "max_steps")
    return hashlib.sha256(
        json.dumps({k: p.get(k) for k in keys}, sort_keys=True).encode()
    ).hexdigest()[:10]


def prepare(prepare_cfg: Any, data_cfg: Any) -> dict:
    """Makes sure ``<data_dir>/<name>/train`` exists; collects and converts when it does not.

    Args:
      prepare_cfg: ``name``, ``tasks``, ``episodes`` (per task × variation), ``resolution``, ``seed``,
        ``variations``, ``rlds_dir`` (where the RLDS copy is kept), optional ``max_steps``.
      data_cfg: the ``data`` section (its ``data_dir`` is the store root).

    Returns:
      ``{"store": path, "rlds": path, "collected": bool, "summary": ...}``.
    """
    from falcon_jax.data.registry import spec_for_sim
    from falcon_jax.data.store import store_path

    p = dict(to_jsonable(prepare_cfg))
    data = dict(to_jsonable(data_cfg))
    name = p["name"]
    root = data["data_dir"]
    store = store_path(root, name, "train")
    marker = os.path.join(root, name, "prepare.json")
    fp = _fingerprint(p)
    if os.path.exists(os.path.join(store, "meta.json")) and os.path.exists(marker):
        with open(marker) as f:
            if json.load(f).get("fingerprint") == fp:
                print(f"[data] using cached simulated dataset {store}")
                return {"store": store, "collected": False}
        raise ValueError(
            f"{root}/{name} was prepared with other collection settings; delete it or rename "
            f"config.prepare.name (fingerprint {fp} differs)"
        )
    from falcon_jax.data.ingest import convert_rlds
    from falcon_jax.envs.collect import collect

    rlds_dir = os.path.join(p.get("rlds_dir", "data/sim"), fp)
    rlds_path = os.path.join(rlds_dir, name)
    summary = None
    if not os.path.isdir(rlds_path):
        print(
            f"[data] collecting {p['episodes']} expert episodes x {len(p['tasks'])} tasks at "
            f"{p['resolution']}² into {rlds_dir}"
        )
        summary = collect(
            list(p["tasks"]),
            int(p["episodes"]),
            rlds_dir,
            resolution=int(p["resolution"]),
            seed=int(p.get("seed", 0)),
            variations=tuple(p.get("variations", ("default",))),
            name=name,
            max_steps=p.get("max_steps"),
        )
        print(
            f"[data] expert success {100 * summary['expert_success']:.0f} %, {summary['written']} episodes, "
            f"{summary['frames']} frames in {summary['seconds']:.0f} s"
        )
    convert_rlds(rlds_dir, name, root, spec=spec_for_sim(name))
    os.makedirs(os.path.dirname(marker), exist_ok=True)
    with open(marker, "w") as f:
        json.dump({"fingerprint": fp, "prepare": p, "summary": summary}, f, indent=2, default=str)
    return {"store": store, "rlds": rlds_path, "collected": True, "summary": summary}
