"""Spatial-Enhanced Action Head: pooling, zero-initialised adapter, fusion variants, MLP / LSTM predictors."""

from falcon_jax.models.head.action_head import SpatialActionHead
from falcon_jax.models.head.config import HeadConfig

__all__ = ["SpatialActionHead", "HeadConfig"]
