"""Content-addressed stage and evaluation results under the experiments' workdir.

    <workdir>/
        data/                      simulated demonstrations (RLDS copy + store), shared
        tokenizers/<key>/          one tokenizer per (tokenizer, data, vocabulary) setting
        stages/<stage>-<key>/      one trained stage: <stage>/checkpoints/ + complete.json
        evals/<key>.json           one finished evaluation (policy stage key, eval, test inputs)
        <experiment>/              results.json, results.md, success.png

A key is the first 12 hex digits of the SHA-256 of the JSON of what the result depends on, so two
arms (or two experiments) whose stage has the same settings and the same upstream stages share one
directory. A stage counts as finished only when its ``complete.json`` exists; it and every
evaluation file are written to a temporary name and renamed, so a killed run leaves either the
whole file or none.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from typing import Any

from falcon_jax.recipe.configs_lib import model_config_from, to_jsonable

COMPLETE = "complete.json"
KEY_LENGTH = 12
# What ESM pre-training reads of the model section (recipe.task's ESM task: the ESM tower, its
# pixel range and the image size). Only these enter its key, so arms that differ in the head,
# the fusion or the ESM conditioning of stages 1 / 2 share one pre-trained ESM.
ESM_PRETRAIN_MODEL_FIELDS = ("esm", "esm_pixel_range")


def digest(doc: Any) -> str:
    """The key of a JSON-able document (order of dict keys does not matter)."""
    text = json.dumps(to_jsonable(doc), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:KEY_LENGTH]


def write_json_atomic(doc: Any, path: str) -> None:
    """Writes ``doc`` to ``path`` through a temporary file and a rename (never half a file)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(to_jsonable(doc), f, indent=2, sort_keys=True, default=str)
    os.replace(tmp, path)


def read_json(path: str) -> Any | None:
    """The JSON in ``path``, or ``None`` when it is missing or unreadable (a torn write)."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def tokenizer_doc(config: Any) -> dict:
    """What the run's tokenizer depends on: its settings, the training data, the vocabulary."""
    return dict(
        tokenizer=to_jsonable(config.tokenizer),
        data=to_jsonable(config.data),
        prepare=to_jsonable(config.get("prepare")),
        vocab_size=int(config.model.vlm.text.vocab_size),
    )


# What Kosmos-VLA-2D ignores (it has no ESM branch): reset to their defaults in the 2D stage's key,
# so FALCON arms that differ only there (fusion, ESM conditioning) share one 2D model.
SPATIAL_ONLY_HEAD_FIELDS = (
    "spatial_dim",
    "fusion",
    "pooling",
    "adapter_widths",
    "cross_attention_heads",
    "vlm_tokens",
)
SPATIAL_ONLY_MODEL_FIELDS = (
    "esm_pixel_range",
    "esm_depth",
    "esm_camera",
    "esm_depth_fraction",
    "esm_camera_fraction",
    "esm_frozen",
)


def two_d_model(config: Any):
    """The Kosmos-VLA-2D model of ``config`` with the fields it ignores at their defaults."""
    import dataclasses

    from falcon_jax.models.falcon import FalconConfig
    from falcon_jax.models.head import HeadConfig

    mc = model_config_from(config, two_d=True)
    head_defaults = {f: getattr(HeadConfig(), f) for f in SPATIAL_ONLY_HEAD_FIELDS}
    model_defaults = {
        f.name: f.default
        for f in dataclasses.fields(FalconConfig)
        if f.name in SPATIAL_ONLY_MODEL_FIELDS
    }
    head_defaults["spatial_dim"] = mc.head.spatial_dim  # no default that every width accepts
    head = dataclasses.replace(mc.head, **head_defaults)
    return dataclasses.replace(mc, head=head, **model_defaults)


def stage_model_doc(config: Any, kind: str) -> dict:
    """The model a stage of ``kind`` trains, as it enters the stage's key."""
    if kind == "vla_2d":
        return to_jsonable(two_d_model(config))
    full = to_jsonable(model_config_from(config))
    if kind == "esm_pretrain":
        doc = {k: full[k] for k in ESM_PRETRAIN_MODEL_FIELDS}
        doc["image_size"] = model_config_from(config).image_size
        return doc
    return full


def stage_doc(config: Any, name: str, upstream: Mapping[int, str], tokenizer_key: str) -> dict:
    """What stage ``name`` of ``config`` depends on: its own section (with each ``init_from``
    source replaced by the key of the stage it reads, ``upstream[i]``), the model it trains, the
    data as the stage loads it, the loss, the seed, the collected data and the tokenizer."""
    from falcon_jax.recipe.stages import stage_data_config

    stage = dict(to_jsonable(config.stages[name]))
    kind = stage["kind"]
    init = []
    for i, entry in enumerate(stage.get("init_from", [])):
        entry = dict(entry)
        if i in upstream:
            entry["source"] = f"key:{upstream[i]}"
        init.append(entry)
    stage["init_from"] = init
    model = two_d_model(config) if kind == "vla_2d" else model_config_from(config)
    return dict(
        kind=kind,
        stage=stage,
        model=stage_model_doc(config, kind),
        data=stage_data_config(config, name, model),
        loss=None if kind == "esm_pretrain" else to_jsonable(config.get("loss", {})),
        seed=int(config.seed),
        prepare=to_jsonable(config.get("prepare")),
        tokenizer=tokenizer_key,
    )
