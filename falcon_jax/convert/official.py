"""A small, stable API for checking falcon_jax against the official implementation.

Everything here runs the project's real modules (the ones ``train.py`` and ``eval.py`` use) on
weights converted from official names, taking and returning arrays in the **official layouts**
(channels-first images, ``(B, T, 1, D)`` action tokens, ...). See ``tests/test_official_api.py``
and ``shared/fixtures/README.md``.

    from falcon_jax.convert import official
    esm = official.load_esm(params, hyperparameters)          # ESM (VGGT_Camera_Replace_Depth)
    fc = official.load_fc_head(head_params, head_hp, esm)     # FCDecoder_ESM
    lstm = official.load_lstm_head(head_params, head_hp, esm) # LSTMDecoder_ESM (+ reset/step)
    kosmos = official.load_kosmos2(state_dict, hf_config)     # HF Kosmos2ForConditionalGeneration
    official.action_loss(arm, gripper, labels_arm, labels_gripper, labels_mask)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.convert.common import StateDict, check_tree_shapes
from falcon_jax.convert.esm import OfficialESM, load_esm  # noqa: F401  (re-exported)
from falcon_jax.convert.heads import convert_head, head_config_from_official
from falcon_jax.convert.kosmos2 import load_kosmos2  # noqa: F401  (re-exported)
from falcon_jax.models.head import HeadConfig, SpatialActionHead
from falcon_jax.models.losses import action_loss as _action_loss

__all__ = [
    "load_esm",
    "load_fc_head",
    "load_lstm_head",
    "load_kosmos2",
    "action_loss",
    "select_frames_vla",
    "OfficialFCHead",
    "OfficialLSTMHead",
]


def select_frames_vla(num_frames: int, fraction: float, batch: int) -> np.ndarray:
    """Official VLA-path frame selection (``select_*_infer``): the first ``int(round(S·fraction))``
    frames (Python rounding: 0.5·1 → 0). The official depth selection picks frame 0 plus *random*
    others; only 0.0 and 1.0 are deterministic, and for those this prefix rule is identical."""
    n = int(round(num_frames * float(fraction)))
    return np.broadcast_to(np.arange(num_frames) < n, (batch, num_frames)).copy()


def _official_images(images) -> jax.Array:
    images = jnp.asarray(images, jnp.float32)
    if images.ndim != 5 or images.shape[2] != 3:
        raise ValueError(f"images: expected official (B, T, 3, H, W), got {images.shape}")
    return jnp.transpose(images, (0, 1, 3, 4, 2))


def _tokens(tok_seq) -> jax.Array:
    tok = jnp.asarray(tok_seq, jnp.float32)
    if tok.ndim != 4 or tok.shape[2] != 1:
        raise ValueError(f"tok_seq: expected official (B, T, latent=1, D), got {tok.shape}")
    return tok[:, :, 0]


def _head_from_official(
    head_params: Mapping[str, Any],
    hyperparameters: Mapping[str, Any],
    esm: OfficialESM,
    source: str,
) -> tuple[HeadConfig, dict]:
    params = {k: np.asarray(v) for k, v in head_params.items()}
    esm_keys = [k for k in params if k.startswith("vggt_net.")]
    if esm_keys:
        raise ValueError(
            f"{source}: pass the ESM separately (load_esm); found {len(esm_keys)} 'vggt_net.*' keys"
        )
    cfg = head_config_from_official(hyperparameters, {k: v.shape for k, v in params.items()})
    if cfg.use_spatial and cfg.spatial_dim != esm.config.token_dim:
        raise ValueError(
            f"{source}: adapter input {cfg.spatial_dim} != ESM token width {esm.config.token_dim}"
        )
    sd = StateDict(params, source=source)
    tree = convert_head(sd, cfg)
    sd.finish()
    model = SpatialActionHead(cfg)
    ref = jax.eval_shape(
        model.init,
        jax.random.PRNGKey(0),
        jnp.zeros((1, 1, cfg.feature_dim)),
        jnp.zeros((1, 1, 1, cfg.spatial_dim)),
    )["params"]
    check_tree_shapes(tree, ref, what=f"{source} head parameters")
    return cfg, jax.tree_util.tree_map(jnp.asarray, tree)


def _to_numpy(tree) -> dict:
    return {k: np.asarray(v) for k, v in tree.items()}


class OfficialFCHead:
    """``FCDecoder_ESM`` semantics on falcon_jax modules (see :func:`load_fc_head`)."""

    def __init__(
        self, config: HeadConfig, params: dict, esm: OfficialESM, hyperparameters: Mapping[str, Any]
    ):
        self.config = config
        self.params = params
        self.esm = esm
        self.camera_gt_pt = float(hyperparameters.get("camera_gt_pt", 0.0))
        self.depth_gt_pt = float(hyperparameters.get("depth_gt_pt", 0.0))
        head = SpatialActionHead(config)

        @jax.jit
        def run(head_params, esm_params, tok, images, esm_kwargs):
            spatial = esm.model.apply({"params": esm_params}, images, heads=(), **esm_kwargs)[
                "spatial_tokens"
            ]
            return head.apply({"params": head_params}, tok, spatial)

        self._run = run

    def __call__(
        self,
        tok_seq,
        images,
        depth=None,
        depth_mask=None,
        extrinsics=None,
        intrinsics=None,
        camera_gt_pt: float | None = None,
        depth_gt_pt: float | None = None,
    ) -> dict:
        """tok_seq (B, T, 1, D), images (B, T, 3, H, W) in [0, 1] (+ official depth / camera layouts)."""
        tok = _tokens(tok_seq)
        imgs = _official_images(images)
        b, t = imgs.shape[:2]
        if tok.shape[:2] != (b, t):
            raise ValueError(f"tok_seq (B, T) = {tok.shape[:2]} but images (B, T) = {(b, t)}")
        cam_pt = self.camera_gt_pt if camera_gt_pt is None else camera_gt_pt
        dep_pt = self.depth_gt_pt if depth_gt_pt is None else depth_gt_pt
        kwargs = {}
        if dep_pt > 0:
            if depth is None or depth_mask is None:
                raise ValueError("depth_gt_pt > 0 needs depth and depth_mask")
            kwargs["depth"] = jnp.asarray(depth, jnp.float32)[..., 0]
            kwargs["depth_mask"] = jnp.asarray(depth_mask, jnp.float32)
            kwargs["depth_frames"] = jnp.asarray(select_frames_vla(t, dep_pt, b))
        if cam_pt > 0:
            if extrinsics is None or intrinsics is None:
                raise ValueError("camera_gt_pt > 0 needs extrinsics and intrinsics")
            kwargs["extrinsics"] = jnp.asarray(extrinsics, jnp.float32)
            kwargs["intrinsics"] = jnp.asarray(intrinsics, jnp.float32)
            kwargs["camera_frames"] = jnp.asarray(select_frames_vla(t, cam_pt, b))
        out = self._run(self.params, self.esm.params, tok, imgs, kwargs)
        return _to_numpy(out)


class OfficialLSTMHead:
    """``LSTMDecoder_ESM`` semantics (see :func:`load_lstm_head`).

    ``__call__`` is the training path (a whole window from a zero state). ``reset`` / ``step`` is the
    official incremental inference path (behaviour 14): the ESM re-runs on the buffer of the last
    ``window`` images every call; while the history is not longer than ``window`` the LSTM advances
    one step with the carried state, afterwards the last ``window`` raw action tokens are re-run from
    a zero state with freshly computed spatial features. The LSTM head never conditions its ESM on
    depth or camera (B4).
    """

    def __init__(self, config: HeadConfig, params: dict, esm: OfficialESM):
        self.config = config
        self.params = params
        self.esm = esm
        head = SpatialActionHead(config)

        @jax.jit
        def spatial_fused(head_params, esm_params, images):
            spatial = esm.model.apply({"params": esm_params}, images, heads=())["spatial_tokens"]
            dummy = jnp.zeros(images.shape[:2] + (config.feature_dim,), jnp.float32)
            fused = head.apply(
                {"params": head_params}, dummy, spatial, method=SpatialActionHead.fuse
            )
            return fused

        @jax.jit
        def predict(head_params, fused, state):
            return head.apply(
                {"params": head_params}, fused, state, method=SpatialActionHead.predict
            )

        @jax.jit
        def full(head_params, esm_params, tok, images):
            spatial = esm.model.apply({"params": esm_params}, images, heads=())["spatial_tokens"]
            return head.apply({"params": head_params}, tok, spatial)

        self._spatial = spatial_fused
        self._predict = predict
        self._full = full
        self.reset()

    def __call__(self, tok_seq, images, **unused_conditioning) -> dict:
        out = self._full(self.params, self.esm.params, _tokens(tok_seq), _official_images(images))
        out = dict(out)
        h, c = out.pop("state")
        out["h_n"], out["c_n"] = h, c
        return _to_numpy(out)

    def reset(self) -> None:
        self._tokens: list = []
        self._images: list = []
        self._state = None

    def step(self, tok_seq, images) -> dict:
        """One call with one new frame: tok_seq (B, 1, 1, D), images (B, 1, 3, H, W)."""
        tok = _tokens(tok_seq)
        imgs = _official_images(images)
        if tok.shape[1] != 1 or imgs.shape[1] != 1:
            raise ValueError(
                f"step() takes one frame per call, got tok {tok.shape} / images {imgs.shape}"
            )
        w = self.config.window
        self._tokens.append(tok)
        self._images.append(imgs)
        if (
            len(self._tokens) > w
        ):  # history full: drop the oldest, re-run the window from zero state
            self._tokens = self._tokens[-w:]
            self._images = self._images[-w:]
            rerun = True
        else:
            rerun = False
        buffer = jnp.concatenate(self._images, axis=1)  # (B, n, H, W, 3), frame 0 = oldest
        aux = self._spatial(self.params, self.esm.params, buffer)
        adapted = aux["spatial_feat_adapted"]
        if rerun:
            rnn_input = jnp.concatenate(self._tokens, axis=1) + adapted
            pred = self._predict(self.params, rnn_input, None)
            self._state = None  # the official code does not carry state across re-runs
        else:
            rnn_input = tok + adapted[:, -1:]
            pred = self._predict(self.params, rnn_input, self._state)
            self._state = pred["state"]
        h, c = pred["state"]
        out = {
            "arm": pred["arm"][:, -1:],
            "gripper": pred["gripper"][:, -1:],
            "rnn_input": rnn_input,
            "rnn_out": pred["rnn_out"],
            "h_n": h,
            "c_n": c,
            "spatial_feat": aux["spatial_feat"],
            "spatial_feat_adapted": adapted,
        }
        return _to_numpy(out)


def load_fc_head(
    head_params: Mapping[str, Any], hyperparameters: Mapping[str, Any], esm: OfficialESM
) -> OfficialFCHead:
    """``FCDecoder_ESM`` from its official parameters (``spatial_injector.*``, ``mlp.*``,
    ``actions.*``, ``gripper.*``; the ESM is ``esm`` from :func:`load_esm`) and its constructor
    arguments (``in_features``, ``hidden_size``, ``fwd_pred_next_n``, ``camera_gt_pt``,
    ``depth_gt_pt``, ...). Calling it returns ``arm``, ``gripper``, ``spatial_feat``,
    ``spatial_feat_adapted``, ``fused`` and ``mlp_out`` as numpy arrays."""
    cfg, params = _head_from_official(head_params, hyperparameters, esm, "FCDecoder_ESM")
    if cfg.predictor != "mlp":
        raise ValueError("load_fc_head got LSTM parameters (rnn.*); use load_lstm_head")
    return OfficialFCHead(cfg, params, esm, hyperparameters)


def load_lstm_head(
    head_params: Mapping[str, Any], hyperparameters: Mapping[str, Any], esm: OfficialESM
) -> OfficialLSTMHead:
    """``LSTMDecoder_ESM`` from its official parameters and constructor arguments (see
    :class:`OfficialLSTMHead` for the training and incremental paths)."""
    cfg, params = _head_from_official(head_params, hyperparameters, esm, "LSTMDecoder_ESM")
    if cfg.predictor != "lstm":
        raise ValueError("load_lstm_head got FC parameters (mlp.*); use load_fc_head")
    return OfficialLSTMHead(cfg, params, esm)


def action_loss(arm, gripper, labels_arm, labels_gripper, labels_mask=None) -> dict:
    """Official ``BasePolicyHead.loss`` + the trainer's weighting (λ = 0.01, Huber δ = 1)."""
    mask = None if labels_mask is None else jnp.asarray(labels_mask).astype(bool)
    out = _action_loss(
        jnp.asarray(arm),
        jnp.asarray(gripper),
        jnp.asarray(labels_arm),
        jnp.asarray(labels_gripper),
        mask,
    )
    return {
        "loss_arm": np.asarray(out["loss_arm"]),
        "loss_gripper": np.asarray(out["loss_gripper"]),
        "acc_gripper": np.asarray(out["acc_gripper"]),
        "loss_total": np.asarray(out["loss"]),
    }
