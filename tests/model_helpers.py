"""Model configs shared by the model, policy and evaluation tests (no tests here)."""

import jax

from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.falcon import FalconConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.vlm.config import Kosmos2Config, Kosmos2TextConfig, Kosmos2VisionConfig


def micro_config(
    *, esm=True, predictor="mlp", fusion="add", depth=False, camera=False, wrist=False
) -> FalconConfig:
    """The smallest FALCON that still has every part (1 layer per stack, 28² images)."""
    vlm = Kosmos2Config(
        vision=Kosmos2VisionConfig(
            width=16, layers=1, heads=2, mlp_dim=32, image_size=28, patch_size=14
        ),
        text=Kosmos2TextConfig(
            vocab_size=64,
            width=16,
            layers=1,
            heads=2,
            ffn_dim=32,
            dropout=0.0,
            attention_dropout=0.0,
        ),
        latent_query_num=2,
    )
    esm_cfg = (
        ESMConfig.tiny(
            embed_dim=16,
            num_heads=2,
            depth=1,
            dino_depth=1,
            dino_num_heads=2,
            camera_trunk_depth=1,
            camera_num_heads=2,
            dpt_features=8,
            dpt_out_channels=(8, 8, 8, 8),
            dpt_layers=(0, 0, 0, 0),
        )
        if esm
        else None
    )
    head = HeadConfig.tiny(
        feature_dim=16,
        spatial_dim=32,
        chunk=2,
        hidden_size=8,
        adapter_widths=(8, 8),
        mlp_head_widths=(8, 8, 8),
        predictor=predictor,
        window=2 if predictor == "lstm" else 1,
        fusion=fusion,
        use_spatial=esm,
        cross_attention_heads=2,
        vlm_tokens=2,
    )
    return FalconConfig(
        vlm=vlm, esm=esm_cfg, head=head, use_wrist=wrist, esm_depth=depth, esm_camera=camera
    )


def init_params(model, batch, seed: int = 0):
    """``model.init(...)["params"]``, jitted, from an ``rbg`` key.

    Why rbg: XLA's CPU backend compiles every parameter's threefry hash as its own kernel (about
    50 ms each, 12 s for a micro FALCON's 243 leaves); the RngBitGenerator-based keys halve the
    compile. Only test initialisation uses them; the library's init and dropout keep threefry.
    """
    key = jax.random.key(seed, impl="rbg")
    return jax.jit(lambda k: model.init({"params": k}, batch))(key)["params"]


# The official release's config.json of a tiny SimplerEnv FC checkpoint (FCDecoder_ESM head,
# window 1, chunk 3, actions normalised to ±0.65): what the converter tests write beside last.pt.
OFFICIAL_CONFIG = {
    "window_size": 1,
    "fwd_pred_next_n": 3,
    "use_hand_rgb": False,
    "norm_action": True,
    "norm_min": -0.65,
    "norm_max": 0.65,
    "task_name": "simpler_bridge",
    "act_head": {
        "type": "FCDecoder_ESM",
        "hidden_size": 24,
        "in_features": 32,
        "fwd_pred_next_n": 3,
        "window_size": 1,
        "latent": 1,
        "down_sample": "none",
        "camera_gt_pt": 0.0,
        "depth_gt_pt": 1.0,
    },
}
