"""FALCON and Kosmos-VLA-2D, composed from the three model families.

Data flow per sample (B batch, T history frames):

    image_primary (B,T,H,W,3) uint8 ─┬─ CLIP-normalise ─ Kosmos-2 vision + connector ─ 64 tokens/frame ─┐
    image_wrist   (B,T,H,W,3) uint8 ─┘                                                                 │
    text_ids (B,L) ─ token embeddings ─────────────────────────────────────────────────────────────────┤
    action_token (D,) ─────────────────────────────────────────────────────────────────────────────────┤
                       [BOS][wrist 64][static 64][text][ACT][EOS] ─ Kosmos-2 text decoder ─ ACT state (B,T,D)
    image_primary ─ [0,1] ─ ESM (+ depth, pose) ─ spatial tokens (B,T,P,Ds) ─ pool ─ adapter ─(+)─ predictor
    (or esm_image_primary: the ESM's own pad-to-square frames, official SimplerEnv input)
                                                                                                 ─ arm (B,T,C,6), gripper (B,T,C,1)

The VLM sees every history frame as an independent sequence (official ``history_type="post"``);
the ESM sees the T frames of a sample jointly (S = T). Parameters: ``vlm``, ``action_token``,
``esm`` (absent for Kosmos-VLA-2D) and ``head``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from falcon_jax.batch_keys import ESM_IMAGE_KEY
from falcon_jax.models.esm import EmbodiedSpatialModel, ESMConfig
from falcon_jax.models.head import HeadConfig, SpatialActionHead
from falcon_jax.models.head.fusion import ADAPTER_INPUTS
from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.kosmos2 import Kosmos2
from falcon_jax.models.vlm.sequence import build_falcon_sequence
from falcon_jax.tree import checked_mapping

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
ESM_PIXEL_RANGES = ("unit", "byte")
PLACEMENTS = ("before_eos", "official")


@dataclasses.dataclass(frozen=True)
class FalconConfig:
    """The composed policy.

    Attributes:
      vlm: Kosmos-2 hyper-parameters.
      esm: ESM hyper-parameters; ``None`` builds Kosmos-VLA-2D (the paper's 2D baseline).
      head: action-head hyper-parameters (``head.use_spatial`` must agree with ``esm``).
      use_wrist: the VLM also reads the wrist view (official CALVIN configs; SimplerEnv: off).
      action_token_placement: "before_eos" (ours: ACT right before each sample's own EOS, identical
        for padded and unpadded text) or "official" (B9: at padded length − 1).
      esm_pixel_range: "unit" feeds the ESM images in [0, 1] (SimplerEnv / README path); "byte"
        feeds 0–255 as the official CALVIN wrapper does (B1) — required for parity with the released
        CALVIN checkpoints.
      esm_depth / esm_camera: condition the ESM on depth / camera pose when the batch provides them.
      esm_depth_fraction / esm_camera_fraction: official ``depth_gt_pt`` / ``camera_gt_pt``: the first
        ``round(T · fraction)`` frames get the condition (unless the batch carries explicit
        ``depth_frames`` / ``camera_frames`` masks, which take precedence).
      esm_frozen: stop gradients into the ESM (stage 1/2; the optimiser masks freeze it anyway, this
        also skips its backward pass when the ESM is not being trained).
    """

    vlm: Kosmos2Config
    esm: ESMConfig | None
    head: HeadConfig
    use_wrist: bool = False
    action_token_placement: str = "before_eos"
    esm_pixel_range: str = "unit"
    esm_depth: bool = False
    esm_camera: bool = False
    esm_depth_fraction: float = 1.0
    esm_camera_fraction: float = 1.0
    esm_frozen: bool = True

    def __post_init__(self):
        if self.action_token_placement not in PLACEMENTS:
            raise ValueError(
                f"action_token_placement must be one of {PLACEMENTS}, got {self.action_token_placement!r}"
            )
        if self.esm_pixel_range not in ESM_PIXEL_RANGES:
            raise ValueError(
                f"esm_pixel_range must be one of {ESM_PIXEL_RANGES}, got {self.esm_pixel_range!r}"
            )
        if (self.esm is None) == self.head.use_spatial:
            raise ValueError(
                "head.use_spatial must be True exactly when an ESM is configured "
                f"(esm={'set' if self.esm is not None else 'None'}, head.use_spatial={self.head.use_spatial})"
            )
        if self.head.feature_dim != self.vlm.embed_dim:
            raise ValueError(
                f"head.feature_dim {self.head.feature_dim} != VLM width {self.vlm.embed_dim}"
            )
        if self.esm is not None and self.head.spatial_dim != self.esm.token_dim:
            raise ValueError(
                f"head.spatial_dim {self.head.spatial_dim} != ESM token width {self.esm.token_dim}"
            )
        for name in ("esm_depth_fraction", "esm_camera_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        conditioned = [n for n in ("esm_depth", "esm_camera") if getattr(self, n)]
        if self.esm is not None and self.head.predictor == "lstm" and conditioned:
            # The official LSTM head never conditions its ESM (B4): no released checkpoint, no
            # parity target, and no serving path was ever tested for it.
            raise ValueError(
                f"head.predictor='lstm' cannot be combined with "
                f"{' and '.join(n + '=True' for n in conditioned)}: "
                "the LSTM head conditions its ESM on RGB only (official behaviour B4); set "
                "esm_depth=False and esm_camera=False, or use head.predictor='mlp'"
            )

    @property
    def is_2d(self) -> bool:
        return self.esm is None

    @property
    def image_size(self) -> int:
        return self.vlm.image_size

    @property
    def window(self) -> int:
        return self.head.window

    @property
    def spatial_into_vlm(self) -> bool:
        """The fusion variant inserts adapted spatial tokens into the VLM sequence."""
        return self.esm is not None and self.head.fusion_variant.feeds_vlm

    @property
    def extra_vlm_tokens(self) -> int:
        """Spatial tokens injected into each VLM sequence by the fusion variant, else 0."""
        if not self.spatial_into_vlm:
            return 0
        grid = (self.image_size // self.esm.patch_size) ** 2  # P spatial tokens per frame
        return ADAPTER_INPUTS[self.head.fusion_variant.adapter_input].count(self.head, grid)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FalconConfig:
        d = checked_mapping(d, cls, "FalconConfig.from_dict")
        vlm = d.pop("vlm")
        esm = d.pop("esm", None)
        head = d.pop("head")
        return cls(
            vlm=vlm if isinstance(vlm, Kosmos2Config) else Kosmos2Config.from_dict(vlm),
            esm=None
            if esm is None
            else (esm if isinstance(esm, ESMConfig) else ESMConfig.from_dict(esm)),
            head=head if isinstance(head, HeadConfig) else HeadConfig.from_dict(head),
            **d,
        )


def official_prefix_mask(num_frames: int, fraction: float, batch: int) -> jax.Array:
    """(B, T) mask selecting the first ``int(round(T·fraction))`` frames (Python rounding, B7)."""
    n = int(round(num_frames * fraction))
    return jnp.broadcast_to(jnp.arange(num_frames) < n, (batch, num_frames))


class FALCON(nn.Module):
    """FALCON (``config.esm`` set) or Kosmos-VLA-2D (``config.esm is None``)."""

    config: FalconConfig

    def setup(self):
        c = self.config
        self.vlm = Kosmos2(c.vlm)
        self.action_token = self.param(
            "action_token", nn.initializers.zeros, (c.vlm.embed_dim,), jnp.float32
        )
        if c.esm is not None:
            self.esm = EmbodiedSpatialModel(c.esm)
        self.head = SpatialActionHead(c.head)

    # ------------------------------------------------------------------ inputs

    def _check_batch(self, batch: Mapping[str, jax.Array]) -> tuple[int, int]:
        c = self.config
        for key in ("image_primary", "text_ids", "text_mask"):
            if key not in batch:
                raise ValueError(f"batch is missing {key!r} (has {sorted(batch)})")
        img = batch["image_primary"]
        s = c.image_size
        if img.ndim != 5 or img.shape[2:] != (s, s, 3):
            raise ValueError(f"image_primary: expected (B, T, {s}, {s}, 3), got {img.shape}")
        b, t = img.shape[:2]
        if c.use_wrist:
            if "image_wrist" not in batch:
                raise ValueError("config.use_wrist is on but the batch has no 'image_wrist'")
            if batch["image_wrist"].shape != img.shape:
                raise ValueError(
                    f"image_wrist: expected {img.shape}, got {batch['image_wrist'].shape}"
                )
        if ESM_IMAGE_KEY in batch and batch[ESM_IMAGE_KEY].shape != img.shape:
            raise ValueError(
                f"{ESM_IMAGE_KEY}: expected {img.shape} (as image_primary), got "
                f"{batch[ESM_IMAGE_KEY].shape}"
            )
        if batch["text_ids"].ndim != 2 or batch["text_ids"].shape[0] != b:
            raise ValueError(f"text_ids: expected (B={b}, L), got {batch['text_ids'].shape}")
        if batch["text_mask"].shape != batch["text_ids"].shape:
            raise ValueError(
                f"text_mask {batch['text_mask'].shape} != text_ids {batch['text_ids'].shape}"
            )
        return b, t

    @staticmethod
    def clip_pixels(images: jax.Array) -> jax.Array:
        """uint8 (..., H, W, 3) → CLIP-normalised float32."""
        x = images.astype(jnp.float32) / 255.0
        return (x - jnp.asarray(CLIP_MEAN)) / jnp.asarray(CLIP_STD)

    def esm_pixels(self, images: jax.Array) -> jax.Array:
        """uint8 (..., H, W, 3) → ESM input ([0, 1], or 0–255 under the official CALVIN scaling B1)."""
        x = images.astype(jnp.float32)
        return x if self.config.esm_pixel_range == "byte" else x / 255.0

    # ------------------------------------------------------------------ branches

    @staticmethod
    def esm_images(batch: Mapping[str, jax.Array]) -> jax.Array:
        """The ESM's third-view frames (B, T, H, W, 3) uint8: ``esm_image_primary`` when the
        batch has it (pad-to-square preprocessing), else ``image_primary``."""
        return batch[ESM_IMAGE_KEY] if ESM_IMAGE_KEY in batch else batch["image_primary"]

    def esm_patch_tokens(self, images: jax.Array) -> jax.Array:
        """uint8 (B, T, H, W, 3) third-view frames → (B, T, P, C) DINOv2 patch tokens of the ESM
        (per frame; what :meth:`spatial_tokens` takes as ``dino_tokens``)."""
        return self.esm.patch_tokens(self.esm_pixels(images))

    def spatial_tokens(
        self,
        batch: Mapping[str, jax.Array],
        *,
        heads=(),
        train: bool = False,
        dino_tokens: jax.Array | None = None,
    ) -> dict:
        """ESM on the T frames of each sample → dict with 'spatial_tokens' (B, T, P, Ds) (+ heads).

        ``dino_tokens`` (B, T, P, C): the frames' :meth:`esm_patch_tokens`, computed earlier."""
        c = self.config
        img = self.esm_images(batch)
        b, t = img.shape[:2]
        kwargs: dict = {}
        # (switch, the batch's two arrays → the ESM's arguments, frames option, its fraction)
        conditions = (
            (c.esm_depth, ("depth", "depth_mask"), "depth_frames", c.esm_depth_fraction),
            (c.esm_camera, ("extrinsics", "intrinsics"), "camera_frames", c.esm_camera_fraction),
        )
        for on, (first, second), frames, fraction in conditions:
            if not (on and f"{first}_primary" in batch):
                continue
            if f"{second}_primary" not in batch:
                raise ValueError(f"batch has '{first}_primary' but no '{second}_primary'")
            kwargs[first] = batch[f"{first}_primary"]
            kwargs[second] = batch[f"{second}_primary"]
            kwargs[frames] = batch.get(frames, official_prefix_mask(t, fraction, b))
        out = self.esm(
            self.esm_pixels(img), heads=heads, train=train, dino_tokens=dino_tokens, **kwargs
        )
        if c.esm_frozen:
            out = jax.tree_util.tree_map(jax.lax.stop_gradient, out)
        return out

    def action_features(
        self,
        batch: Mapping[str, jax.Array],
        extra_tokens: jax.Array | None = None,
        *,
        deterministic: bool = True,
    ) -> jax.Array:
        """VLM → the action token's final hidden state (B, T, D).

        Args:
          extra_tokens: optional (B, T, K, D) tokens inserted after the image tokens
            (a fusion that feeds the VLM, ``spatial_into_vlm``).
        """
        c = self.config
        img = batch["image_primary"]
        b, t = img.shape[:2]
        n = b * t
        frames = [img]
        if c.use_wrist:
            frames = [batch["image_wrist"], img]  # official order: wrist block before static block
        image_blocks = [
            self.vlm.encode_images(
                self.clip_pixels(f.reshape(n, *f.shape[2:])), deterministic=deterministic
            )
            for f in frames
        ]
        if extra_tokens is not None:
            image_blocks.append(extra_tokens.reshape(n, *extra_tokens.shape[2:]))
        ids, mask = batch["text_ids"], batch["text_mask"].astype(bool)
        tok = self.vlm.embed_tokens(
            ids
        )  # (B, L, D), embedded once per sample, shared by its T frames
        tok = jnp.broadcast_to(tok[:, None], (b, t) + tok.shape[1:]).reshape(n, *tok.shape[1:])
        mask = jnp.broadcast_to(mask[:, None], (b, t) + mask.shape[1:]).reshape(n, mask.shape[-1])
        act = jnp.broadcast_to(self.action_token.astype(tok.dtype), (n, 1, tok.shape[-1]))
        embeds, attn_mask, act_pos = build_falcon_sequence(
            tok, mask, image_blocks, act, placement=c.action_token_placement
        )
        hidden = self.vlm.decode(embeds, attn_mask, deterministic=deterministic)  # (N, L', D)
        feat = jnp.take_along_axis(hidden, act_pos[:, :, None], axis=1)[:, 0]  # (N, D)
        return feat.reshape(b, t, -1)

    def __call__(
        self,
        batch: Mapping[str, jax.Array],
        *,
        deterministic: bool = True,
        lstm_state: tuple | None = None,
        esm_heads: tuple = (),
        cache: WindowCache | None = None,
    ) -> dict:
        """Full policy forward: the one path of training's loss and of the policy
        (through :func:`falcon_forward`).

        Args:
          batch: the model inputs of docs/design.md (``image_primary`` (B, T, S, S, 3) uint8,
            ``text_ids`` / ``text_mask`` (B, L), optional ``image_wrist``, depth / camera keys).
          deterministic: disable dropout (inference); training passes False with a 'dropout' rng.
          lstm_state: optional carried LSTM state (official incremental path).
          esm_heads: ESM heads to run as well (none on the policy path; ``init`` creates every
            head's parameters regardless).
          cache: serving only — what earlier calls computed for the frames of this window; the
            frame observed now (``cache.newest``) is the only one the VLM / DINOv2 run on. Same
            outputs as without it.

        Returns:
          dict with ``arm`` (B, T, C, 6), ``gripper`` (B, T, C, 1), ``action_feature`` (B, T, D),
          ``fused`` and, for FALCON, ``spatial_tokens`` (B, T, P, Ds), ``dino_tokens``
          (B, T, P, C) when ``cache`` carries them, and the head intermediates.
        """
        c = self.config
        b, t = self._check_batch(batch)
        spatial = None
        out: dict = {}
        if c.esm is not None:
            dino = None
            if cache is not None and cache.dino_tokens is not None:
                newest = _take_slot(self.esm_images(batch), cache.newest)  # (B, 1, S, S, 3)
                new = self.esm_patch_tokens(newest)
                # cached values are float32 copies of the model's own dtype: the cast is exact
                dino = jnp.where(
                    cache.fresh[:, :, None, None], new, cache.dino_tokens.astype(new.dtype)
                )
                out["dino_tokens"] = dino
            esm_out = self.spatial_tokens(batch, heads=tuple(esm_heads), dino_tokens=dino)
            spatial = esm_out["spatial_tokens"]
            out.update(
                {k: v for k, v in esm_out.items() if k != "spatial_tokens" and k != "tokens_last"}
            )
            out["spatial_tokens"] = spatial
        extra = self.head.vlm_tokens(spatial) if c.extra_vlm_tokens else None
        if cache is not None and cache.features is not None:
            if c.extra_vlm_tokens and t > 1:  # a frame's tokens depend on the window it is in
                raise ValueError(
                    f"cache.features: head.fusion={c.head.fusion!r} feeds the VLM; with a window "
                    "every frame is recomputed"
                )
            views = {"image_primary"} | ({"image_wrist"} if c.use_wrist else set())
            newest = {
                k: (_take_slot(v, cache.newest) if k in views else v) for k, v in batch.items()
            }
            new = self.action_features(
                newest,
                None if extra is None else _take_slot(extra, cache.newest),
                deterministic=deterministic,
            )
            feat = jnp.where(cache.fresh[:, :, None], new, cache.features.astype(new.dtype))
        else:
            feat = self.action_features(batch, extra, deterministic=deterministic)
        out["action_feature"] = feat
        out.update(self.head(feat, spatial, lstm_state))
        return out


@flax.struct.dataclass
class WindowCache:
    """What a serving call already knows about the frames of its window (B envs, T slots).

    Attributes:
      newest: (B,) int32 slot showing the frame observed now.
      fresh: (B, T) bool, slots showing that frame (the padding rule may repeat it).
      features: (B, T, D) action features of the other slots (computed when each was newest), or
        ``None`` (the VLM runs on every slot).
      dino_tokens: (B, T, P, C) DINOv2 patch tokens of the other slots, or ``None``.
    """

    newest: jax.Array
    fresh: jax.Array
    features: jax.Array | None = None
    dino_tokens: jax.Array | None = None


def _take_slot(x: jax.Array, slot: jax.Array) -> jax.Array:
    """(B, T, ...) → (B, 1, ...): row ``slot[b]`` of each sample."""
    idx = slot.reshape((-1, 1) + (1,) * (x.ndim - 2)).astype(jnp.int32)
    return jnp.take_along_axis(x, idx, axis=1)


def falcon_forward(
    model: FALCON,
    params: Any,
    inputs: Mapping[str, jax.Array],
    *,
    dropout_rng: jax.Array | None = None,
    cache: WindowCache | None = None,
) -> dict:
    """The model step that training's loss and the policy both call: ``inputs`` (model input keys,
    see :meth:`FALCON.__call__`) → outputs. ``dropout_rng`` turns dropout on (training);
    ``cache`` is the serving window cache (policy)."""
    return model.apply(
        {"params": params},
        inputs,
        deterministic=dropout_rng is None,
        rngs=None if dropout_rng is None else {"dropout": dropout_rng},
        cache=cache,
    )
