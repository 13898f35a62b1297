"""Building blocks for the ml_collections files under ``configs/``.

Config files stay short and declarative: they pick model sizes (``model_section``), a data
section, and a list of training stages (``stage``). Everything becomes plain nested dicts in a
``ConfigDict`` so any field can be overridden from the command line
(``--config.model.head.chunk=10``); :func:`model_config_from` turns the ``model`` section back into
the frozen :class:`FalconConfig` with strict key checking.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import ml_collections

from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.falcon import FalconConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.vlm import Kosmos2Config

STAGE_KINDS = ("esm_pretrain", "vla_2d", "stage1", "stage2")


def _plain(value: Any) -> Any:
    """Dataclass / ConfigDict / tuple trees → plain dicts and lists."""
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, ml_collections.ConfigDict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def model_section(vlm: Kosmos2Config, esm: ESMConfig | None, head: HeadConfig, **options) -> dict:
    """The ``config.model`` section as a plain dict (``esm=None`` → Kosmos-VLA-2D)."""
    cfg = FalconConfig(vlm=vlm, esm=esm, head=head, **options)  # validates the combination
    out = _plain(cfg)
    return out


def model_config_from(config: Any, *, two_d: bool = False) -> FalconConfig:
    """``config.model`` (ConfigDict or dict) → :class:`FalconConfig`.

    Args:
      two_d: build the Kosmos-VLA-2D variant of the same model (no ESM, no adapter), as the
        ``vla_2d`` stage trains it.
    """
    section = config.model if hasattr(config, "model") else config
    d = _plain(section)
    if two_d:
        d["esm"] = None
        d["head"] = dict(d["head"], use_spatial=False)
    return FalconConfig.from_dict(d)


def to_jsonable(value: Any) -> Any:
    """A ConfigDict (or any config tree) as JSON-serialisable plain data (saved in checkpoints)."""
    return _plain(value)


def stage(
    kind: str,
    *,
    steps: int,
    batch_size: int,
    lr: float,
    warmup_steps: int = 0,
    schedule: str = "constant",
    weight_decay: float = 0.0,
    grad_clip: float = 0.0,
    accumulate: int = 1,
    ema_decay: float = 0.0,
    init_from: tuple = (),
    **extra,
) -> dict:
    """One training stage.

    Args:
      kind: one of ``STAGE_KINDS``; selects the trainable-parameter rules (falcon_jax.train.falcon_task).
      init_from: where parameters come from before training starts: a tuple of
        ``{"source": "stage:<name>" | "<checkpoint dir>", "paths": "<regex over param paths>"}``;
        parameters not covered keep their fresh initialisation (e.g. the zero-initialised adapter).
    """
    if kind not in STAGE_KINDS:
        raise ValueError(f"stage kind must be one of {STAGE_KINDS}, got {kind!r}")
    d = dict(
        kind=kind,
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=warmup_steps,
        schedule=schedule,
        weight_decay=weight_decay,
        grad_clip=grad_clip,
        accumulate=accumulate,
        ema_decay=ema_decay,
        init_from=[dict(x) for x in init_from],
    )
    d.update(extra)
    return d
