"""DINOv2-with-registers patch embed against Hugging Face ``Dinov2WithRegistersModel`` (torch CPU)."""

import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from falcon_jax.convert.common import ConversionError  # noqa: E402
from falcon_jax.convert.esm import convert_dinov2_state_dict, dinov2_hf_to_official  # noqa: E402
from falcon_jax.models.esm import ESMConfig  # noqa: E402
from falcon_jax.models.esm.dino import DinoPatchEmbed  # noqa: E402


def _config():
    # The fixture ESM at width 32 (2 heads) with one aggregator pair; its camera head (unused
    # here) keeps the fixture's 4 heads.
    return ESMConfig.tiny(
        embed_dim=32, num_heads=2, depth=1, dpt_layers=(0, 0, 0, 0), camera_num_heads=4
    )


def _hf_model(cfg):
    hf_cfg = transformers.Dinov2WithRegistersConfig(**cfg.dino_to_hf())
    torch.manual_seed(0)
    model = transformers.Dinov2WithRegistersModel(hf_cfg).eval()
    with torch.no_grad():  # every weight random, so a wrong mapping cannot hide behind 0/1 inits
        for name, p in model.named_parameters():
            if name.endswith("weight") and p.ndim >= 2:
                p.copy_(torch.randn_like(p) / np.sqrt(p[0].numel()))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.2 * torch.randn_like(p))
            else:
                p.copy_(0.3 * torch.randn_like(p))
    return model


def test_patch_embed_matches_hf_non_square(highest_precision):
    cfg = _config()
    model = _hf_model(cfg)
    rng = np.random.default_rng(0)
    pixels = rng.standard_normal((2, 3, 56, 84)).astype(
        np.float32
    )  # 4×6 patch grid: pos-embed interpolated
    with torch.no_grad():
        ref = model(pixel_values=torch.from_numpy(pixels)).last_hidden_state[:, 1 + 4 :].numpy()
    official = dinov2_hf_to_official(model.state_dict())
    assert "blocks.1.attn.qkv.weight" in official and official[
        "blocks.1.attn.qkv.weight"
    ].shape == (96, 32)
    params, report = convert_dinov2_state_dict(official, cfg)
    assert report.allowed_unused == ["mask_token"]
    out = DinoPatchEmbed(cfg).apply({"params": params}, jnp.asarray(pixels.transpose(0, 2, 3, 1)))
    out = np.asarray(out)
    assert out.shape == ref.shape == (2, 24, 32)
    rel = np.abs(out - ref).max() / np.abs(ref).max()
    assert rel <= 1e-5, rel


def test_hf_mapping_rejects_unknown_keys():
    cfg = _config()
    sd = dict(_hf_model(cfg).state_dict())
    sd["pooler.dense.weight"] = torch.zeros(2, 2)
    with pytest.raises(ConversionError, match="pooler.dense.weight"):
        dinov2_hf_to_official(sd)
