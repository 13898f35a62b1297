"""RLDS / Open X-Embodiment / CALVIN data pipeline on grain (see docs/data.md).

Importing this package never imports TensorFlow: only :mod:`falcon_jax.data.rlds_reader`
(used by ``python -m falcon_jax.data.ingest``) does.
"""

from falcon_jax.data.config import FALCON_PROMPT, DataConfig, DatasetEntry, falcon_prompt
from falcon_jax.data.errors import DataValidationError
from falcon_jax.data.images import AugmentConfig
from falcon_jax.data.mixes import NAMED_MIXES, resolve_mix
from falcon_jax.data.pipeline import DataInfo, make_dataset, make_eval_dataset
from falcon_jax.data.registry import OXE_DATASETS, DatasetSpec, get_spec
from falcon_jax.data.stats import compute_statistics, normalize_actions, unnormalize_actions

__all__ = [
    "FALCON_PROMPT",
    "NAMED_MIXES",
    "OXE_DATASETS",
    "AugmentConfig",
    "DataConfig",
    "DataInfo",
    "DataValidationError",
    "DatasetEntry",
    "DatasetSpec",
    "compute_statistics",
    "falcon_prompt",
    "get_spec",
    "make_dataset",
    "make_eval_dataset",
    "normalize_actions",
    "resolve_mix",
    "unnormalize_actions",
]
