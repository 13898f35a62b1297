"""The FALCON policy: checkpoint → executable 7-D actions for a batch of environments.

``FalconPolicy`` bundles what serving needs (model config, parameters, tokenizer, normalisation
statistics, execution mode) and exposes two levels:

- pure, jittable functions (``init_state``, ``step``) used by the batched closed-loop evaluator,
  where policy and simulator run in one ``lax.scan``;
- an eager ``__call__(observations, instructions)`` that validates raw inputs (shapes, dtypes,
  cameras, empty instructions) and keeps the state for you — the API for a real robot.

Observations use the simulator's keys: ``image`` (B, H, W, 3) uint8 (third view), optional
``wrist_image``, ``depth`` (B, H, W) float32 metres, ``depth_mask`` (B, H, W), ``intrinsics``
(B, 3, 3), ``extrinsics`` (B, 3, 4) world→camera. Images of another size are resized (bicubic).

History (LSTM heads): the policy caches the VLM action feature of the last H frames (the VLM sees
each frame independently, so a feature never changes once computed), re-runs the ESM on the last
H images jointly and the LSTM over the window from a zero state, and decodes the newest step. Frames
before the episode start are copies of the first frame, exactly how the data pipeline pads
training windows. (The official carried-state incremental path, behaviour 14, is available for
parity in ``falcon_jax.convert.official``.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from falcon_jax.data.stats import unnormalize_actions
from falcon_jax.models.falcon import FALCON, FalconConfig
from falcon_jax.models.vlm.fuse import fuse_qkv_params
from falcon_jax.policy.executor import (
    EnsembleState,
    ExecutionConfig,
    ensemble_push,
    gripper_command,
    init_ensemble,
    reset_where,
)


@flax.struct.dataclass
class PolicyState:
    """Per-environment policy memory.

    Attributes:
      t: (B,) policy calls since the episode (or sub-task) started.
      features: (B, H, D) cached VLM action features of the last H frames (oldest first).
      images: (B, H, S, S, 3) uint8 last H third-view frames for the ESM (oldest first).
      ensemble: last chunks for temporal ensembling.
      esm_tokens: (B, H, P, C) float32 DINOv2 patch tokens of those frames when the policy caches
        them (``cache_esm_tokens``), else (B, 0).
    """

    t: jax.Array
    features: jax.Array
    images: jax.Array
    ensemble: EnsembleState
    esm_tokens: jax.Array


def serving_config(
    mc: FalconConfig, *, unroll: bool = True, fuse_qkv: bool = True, forward_attention: bool = True
) -> FalconConfig:
    """``mc`` laid out for serving: every scanned layer stack fully unrolled (same parameters),
    Kosmos-2's q/k/v projections fused (parameters through :func:`fuse_qkv_params`) and "auto"
    attention switched to its forward-only form ("serve": no padding of odd lengths)."""
    vlm, esm = mc.vlm, mc.esm
    if unroll:
        vlm = dataclasses.replace(vlm, scan_unroll=max(vlm.vision.layers, vlm.text.layers))
        esm = (
            None
            if esm is None
            else dataclasses.replace(
                esm, scan_unroll=max(esm.depth, esm.dino_depth, esm.camera_trunk_depth)
            )
        )
    if fuse_qkv:
        vlm = dataclasses.replace(vlm, fused_qkv=True)
    # Forward-only program: cuDNN's inference kernel takes odd token counts (257, 261) unpadded.
    if forward_attention and vlm.attention_impl == "auto":
        vlm = dataclasses.replace(vlm, attention_impl="serve")
    if forward_attention and esm is not None and esm.attention_impl == "auto":
        esm = dataclasses.replace(esm, attention_impl="serve")
    return dataclasses.replace(mc, vlm=vlm, esm=esm)


class FalconPolicy:
    """See module docstring.

    Args:
      model_config: the trained model's :class:`FalconConfig`.
      params: its parameters.
      tokenizer: the run's tokenizer (``batch(texts, max_length)``).
      statistics: the action statistics the data pipeline normalised with (``{"action": {...}}``).
      execution: chunk execution mode.
      text_length: token budget of the instruction (as in training).
      unroll_scans: serve with the layer stacks unrolled (default: on GPUs); same parameters.
      fuse_qkv: serve Kosmos-2's self-attention with one fused q/k/v projection (default: on
        GPUs); ``params`` are given in the trained (HF) layout and ``self.params`` holds the
        fused tree that :meth:`step` takes.
      forward_attention: "auto" attention in its forward-only form (default on): no padding of
        odd sequence lengths for cuDNN (the policy is never differentiated).
      cache_esm_tokens: keep the DINOv2 patch tokens of the last H frames in the state, so a call
        runs the ESM's per-frame patch embed on the newest frame only (default: on when the ESM
        sees a history, H > 1; same outputs; P·C·4 bytes per frame and environment, 16 MB per
        environment for the full-size CALVIN window).
    """

    def __init__(
        self,
        model_config: FalconConfig,
        params: Any,
        tokenizer,
        statistics: Mapping[str, Any],
        execution: ExecutionConfig = ExecutionConfig(),
        text_length: int = 64,
        unroll_scans: bool | None = None,
        fuse_qkv: bool | None = None,
        forward_attention: bool = True,
        cache_esm_tokens: bool | None = None,
    ):
        on_gpu = jax.default_backend() == "gpu"
        if unroll_scans is None:  # loops over layers cost a launch + sync per layer on GPUs
            unroll_scans = on_gpu
        if fuse_qkv is None:  # at batch 1 each GEMM costs a launch and a partly idle GPU
            fuse_qkv = on_gpu
        model_config = serving_config(
            model_config,
            unroll=unroll_scans,
            fuse_qkv=fuse_qkv,
            forward_attention=forward_attention,
        )
        if model_config.vlm.fused_qkv:  # idempotent: an already fused tree passes through
            params = fuse_qkv_params(params)
        self.model_config = model_config
        self.params = params
        self.tokenizer = tokenizer
        self.statistics = statistics
        self.execution = execution
        self.text_length = int(text_length)
        self.model = FALCON(model_config)
        block = statistics.get("action", statistics)
        if block.get("normalization") == "normal":
            raise ValueError(
                "z-score ('normal') action statistics cannot invert bounded tanh outputs"
            )
        self.chunk = model_config.head.chunk
        self.window = model_config.window
        if cache_esm_tokens is None:  # a single-frame ESM has no history to reuse
            cache_esm_tokens = self.window > 1
        self.cache_esm_tokens = bool(cache_esm_tokens) and model_config.esm is not None
        self.steps_per_call = execution.steps_per_call(self.chunk)
        self._jit_step = jax.jit(self.step)
        self._state: PolicyState | None = None
        self._text: tuple | None = None

    # ------------------------------------------------------------------ loading

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint_dir: str,
        *,
        step: int | None = None,
        dataset: str | None = None,
        execution: ExecutionConfig = ExecutionConfig(),
    ) -> FalconPolicy:
        """Loads params + model config + tokenizer + statistics from a stage's ``checkpoints/`` dir.

        Args:
          dataset: which dataset's statistics to un-normalise with (default: the only / first one).
        """
        from falcon_jax.models.vlm.tokenizer import tokenizer_from_dict
        from falcon_jax.summary import abstract_params
        from falcon_jax.train.checkpoints import Checkpointer, ParamSource, load_params

        ckpt = Checkpointer(checkpoint_dir, read_only=True)
        latest = ckpt.latest_step() if step is None else step
        if latest is None:
            raise FileNotFoundError(f"no finalised checkpoint in {checkpoint_dir!r}")
        assets = ckpt.restore_assets(latest)
        ckpt.close()
        for key in ("model_config", "tokenizer", "statistics"):
            if key not in assets:
                raise ValueError(
                    f"checkpoint {checkpoint_dir!r} step {latest} has no {key!r} asset"
                )
        mc = FalconConfig.from_dict(assets["model_config"])
        abstract = abstract_params(mc)
        target = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), abstract)
        params, _ = load_params(
            target, [ParamSource(subtrees={"": ""}, checkpoint=checkpoint_dir, step=latest)]
        )
        stats_all = assets["statistics"]
        name = dataset or next(iter(stats_all))
        if name not in stats_all:
            raise ValueError(
                f"no statistics for dataset {name!r}; the checkpoint has {sorted(stats_all)}"
            )
        text_length = int(assets.get("config", {}).get("data", {}).get("text_length", 64))
        return cls(
            mc,
            params,
            tokenizer_from_dict(assets["tokenizer"]),
            stats_all[name],
            execution,
            text_length,
        )

    # ------------------------------------------------------------------ text

    def tokenize(self, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Instructions → (ids (N, L), mask (N, L)) with the FALCON prompt; empty ones are rejected."""
        from falcon_jax.data.config import falcon_prompt

        prompts = []
        for i, text in enumerate(instructions):
            if not isinstance(text, str) or not text.strip():
                raise ValueError(f"instruction {i} is empty ({text!r})")
            prompts.append(falcon_prompt(text))
        ids, mask = self.tokenizer.batch(prompts, self.text_length)
        return np.asarray(ids, np.int32), np.asarray(mask, bool)

    # ------------------------------------------------------------------ pure core

    def init_state(self, batch: int) -> PolicyState:
        s = self.model_config.image_size
        d = self.model_config.vlm.embed_dim
        e = self.execution.ensemble_size if self.execution.mode == "ensemble" else 1
        if self.cache_esm_tokens:
            esm = self.model_config.esm
            tokens = jnp.zeros(
                (batch, self.window, (s // esm.patch_size) ** 2, esm.embed_dim), jnp.float32
            )
        else:
            tokens = jnp.zeros((batch, 0), jnp.float32)
        return PolicyState(
            t=jnp.zeros((batch,), jnp.int32),
            features=jnp.zeros((batch, self.window, d), jnp.float32),
            images=jnp.zeros((batch, self.window, s, s, 3), jnp.uint8),
            ensemble=init_ensemble(batch, e, self.chunk),
            esm_tokens=tokens,
        )

    def reset(self, state: PolicyState, done: jax.Array) -> PolicyState:
        """Forgets the history of environments where ``done`` (B,) is True (episode or sub-task change)."""
        keep = ~done
        # t = 0 makes the next call overwrite every history buffer with its frame.
        return state.replace(
            t=jnp.where(keep, state.t, 0), ensemble=reset_where(state.ensemble, done)
        )

    def _resize(self, images: jax.Array) -> jax.Array:
        s = self.model_config.image_size
        if images.shape[-3:-1] == (s, s):
            return images
        out = jax.image.resize(images.astype(jnp.float32), images.shape[:-3] + (s, s, 3), "bicubic")
        return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)

    def _push_history(self, buf: jax.Array, new: jax.Array, t: jax.Array) -> jax.Array:
        """Appends ``new`` (B, ...) to a (B, H, ...) buffer; at t == 0 the whole buffer becomes ``new``
        (pre-episode frames are copies of the first frame, as in training)."""
        rolled = jnp.concatenate([buf[:, 1:], new[:, None]], axis=1)
        first = jnp.broadcast_to(new[:, None], buf.shape)
        sel = (t == 0).reshape((-1,) + (1,) * (buf.ndim - 1))
        return jnp.where(sel, first, rolled)

    def predict_chunk(
        self, params, state: PolicyState, obs: Mapping[str, jax.Array], text_ids, text_mask
    ):
        """One model call → (new state, chunk (B, C, 7) in environment units with gripper open votes)."""
        mc = self.model_config
        image = self._resize(obs["image"])
        batch = {"image_primary": image[:, None], "text_ids": text_ids, "text_mask": text_mask}
        if mc.use_wrist:
            batch["image_wrist"] = self._resize(obs["wrist_image"])[:, None]
        for key, ours in (
            ("depth", "depth_primary"),
            ("depth_mask", "depth_mask_primary"),
            ("intrinsics", "intrinsics_primary"),
            ("extrinsics", "extrinsics_primary"),
        ):
            if key in obs:
                batch[ours] = obs[key][:, None]
        variables = {"params": params}
        spatial = None
        if mc.esm is not None:
            images = self._push_history(state.images, image, state.t)
            esm_batch = dict(batch, image_primary=images)
            if self.window > 1:  # the LSTM head conditions its ESM on RGB only (B4)
                esm_batch = {
                    k: v
                    for k, v in esm_batch.items()
                    if not k.startswith(("depth", "intrinsics", "extrinsics"))
                }
            tokens = state.esm_tokens
            if (
                self.cache_esm_tokens
            ):  # per-frame DINOv2 on the newest frame only, the rest from the cache
                newest = self.model.apply(
                    variables, image[:, None], method=FALCON.esm_patch_tokens
                )[:, 0]
                tokens = self._push_history(tokens, newest, state.t)
            spatial = self.model.apply(
                variables,
                esm_batch,
                method=FALCON.spatial_tokens,
                dino_tokens=tokens if self.cache_esm_tokens else None,
            )["spatial_tokens"]
        else:
            images, tokens = state.images, state.esm_tokens
        extra = None
        if mc.esm is not None and mc.head.fusion == "vlm_tokens":
            extra = self.model.apply(
                variables, spatial[:, -1:], method=lambda m, s: m.head.vlm_tokens(s)
            )
        feat = self.model.apply(variables, batch, extra, method=FALCON.action_features)  # (B, 1, D)
        features = self._push_history(state.features, feat[:, 0].astype(jnp.float32), state.t)
        out = self.model.apply(variables, features, spatial, method=lambda m, f, s: m.head(f, s))
        arm = out["arm"][:, -1].astype(
            jnp.float32
        )  # (B, C, 6) normalised, newest step of the window
        open_prob = jax.nn.sigmoid(out["gripper"][:, -1].astype(jnp.float32))  # (B, C, 1)
        vote = (open_prob > 0.5).astype(jnp.float32)
        # Un-normalise with the training statistics; the gripper dim is masked out there.
        chunk = unnormalize_actions(jnp.concatenate([arm, vote], axis=-1), self.statistics)
        new_state = state.replace(features=features, images=images, esm_tokens=tokens)
        return new_state, chunk

    def step(self, params, state: PolicyState, obs: Mapping[str, jax.Array], text_ids, text_mask):
        """One policy call → (state, actions (B, k, 7)) for the next k = ``steps_per_call`` env steps.

        The gripper column is the environment command (+1 open / −1 close).
        """
        state, chunk = self.predict_chunk(params, state, obs, text_ids, text_mask)
        thr = self.execution.gripper_threshold
        if self.execution.mode == "ensemble":
            ens, action = ensemble_push(state.ensemble, chunk)
            state = state.replace(ensemble=ens)
            actions = action[:, None]
        else:
            actions = chunk[:, : self.steps_per_call]
        actions = jnp.concatenate(
            [actions[..., :6], gripper_command(actions[..., 6:], thr)], axis=-1
        )
        return state.replace(t=state.t + 1), actions

    # ------------------------------------------------------------------ eager API

    def validate_observations(self, obs: Mapping[str, Any], batch: int | None = None) -> int:
        """Checks raw observations; returns the batch size. Raises ValueError naming the problem."""
        mc = self.model_config
        if "image" not in obs:
            raise ValueError(
                f"observations need 'image' (B, H, W, 3) uint8; got keys {sorted(obs)}"
            )
        img = np.asarray(obs["image"])
        if img.ndim != 4 or img.shape[-1] != 3:
            raise ValueError(f"observations['image']: expected (B, H, W, 3), got {img.shape}")
        if img.dtype != np.uint8:
            raise ValueError(f"observations['image']: expected uint8 pixels, got {img.dtype}")
        b = img.shape[0]
        if batch is not None and b != batch:
            raise ValueError(f"observations['image'] has batch {b}, expected {batch}")
        needs = []
        if mc.use_wrist:
            needs.append(("wrist_image", 4, np.uint8))
        if mc.esm is not None and mc.esm_depth:
            needs += [("depth", 3, np.float32), ("depth_mask", 3, None)]
        if mc.esm is not None and mc.esm_camera:
            needs += [("intrinsics", 3, np.float32), ("extrinsics", 3, np.float32)]
        for key, ndim, dtype in needs:
            if key not in obs:
                raise ValueError(
                    f"this policy needs observations[{key!r}] (model config), but it is missing"
                )
            x = np.asarray(obs[key])
            if x.ndim != ndim or x.shape[0] != b:
                raise ValueError(
                    f"observations[{key!r}]: expected {ndim} dims with batch {b}, got {x.shape}"
                )
            if dtype is not None and x.dtype != dtype:
                raise ValueError(
                    f"observations[{key!r}]: expected {np.dtype(dtype).name}, got {x.dtype}"
                )
        if "intrinsics" in obs and np.asarray(obs["intrinsics"]).shape[1:] != (3, 3):
            raise ValueError(
                f"observations['intrinsics']: expected (B, 3, 3), got {np.asarray(obs['intrinsics']).shape}"
            )
        if "extrinsics" in obs and np.asarray(obs["extrinsics"]).shape[1:] != (3, 4):
            raise ValueError(
                f"observations['extrinsics']: expected (B, 3, 4), got {np.asarray(obs['extrinsics']).shape}"
            )
        if "depth" in obs and not np.all(
            np.isfinite(np.asarray(obs["depth"])[np.asarray(obs.get("depth_mask", True), bool)])
        ):
            raise ValueError("observations['depth'] has non-finite values inside depth_mask")
        return b

    def reset_all(self) -> None:
        """Starts a new episode for every environment (eager API)."""
        self._state = None
        self._text = None

    def __call__(self, observations: Mapping[str, Any], instructions: Sequence[str]) -> np.ndarray:
        """Raw observations of B environments + their instructions → actions (B, k, 7) to execute.

        k = 1 for temporal ensembling, the chunk length for open-loop chunks, ``replan_every`` for
        receding horizon. A changed instruction list starts new episodes.
        """
        b = self.validate_observations(observations)
        if len(instructions) != b:
            raise ValueError(f"got {len(instructions)} instructions for {b} environments")
        key = tuple(instructions)
        if self._state is None or self._text is None or self._text[0] != key:
            ids, mask = self.tokenize(instructions)
            self._text = (key, ids, mask)
            self._state = self.init_state(b)
        obs = {
            k: jnp.asarray(v)
            for k, v in observations.items()
            if k in ("image", "wrist_image", "depth", "depth_mask", "intrinsics", "extrinsics")
        }
        self._state, actions = self._jit_step(
            self.params, self._state, obs, self._text[1], self._text[2]
        )
        return np.asarray(actions)
