"""Model configs shared by the model, policy and evaluation tests (no tests here)."""

import math

import jax
import jax.numpy as jnp
from jax.extend.random import define_prng_impl

from falcon_jax.models.esm import ESMConfig
from falcon_jax.models.falcon import FalconConfig
from falcon_jax.models.head import HeadConfig
from falcon_jax.models.sizes import model_configs
from falcon_jax.models.vlm.config import Kosmos2Config, Kosmos2TextConfig, Kosmos2VisionConfig


def micro_config(
    *, esm=True, predictor="mlp", fusion="add", depth=False, camera=False, wrist=False
) -> FalconConfig:
    """The smallest FALCON that still has every part (1 layer per stack, 28² images): the
    ``micro`` size of falcon_jax.models.sizes."""
    window = 2 if predictor == "lstm" else 1
    head_fields = dict(predictor=predictor, window=window, fusion=fusion, use_spatial=esm)
    vlm, esm_cfg, head = model_configs("micro", head=head_fields)
    esm_cfg = esm_cfg if esm else None  # Kosmos-VLA-2D
    return FalconConfig(
        vlm=vlm, esm=esm_cfg, head=head, use_wrist=wrist, esm_depth=depth, esm_camera=camera
    )


def _mix32(x):
    """murmur3's 32-bit finaliser: a bijection of uint32 with full avalanche."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def _counter_seed(seed):
    s = jnp.asarray(seed).astype(jnp.uint32)
    return jnp.stack([_mix32(s), _mix32(s ^ jnp.uint32(0x9E3779B9))])


def _counter_fold_in(key, data):
    d = _mix32(jnp.asarray(data).astype(jnp.uint32) + jnp.uint32(0x632BE5AB))
    return jnp.stack([_mix32(key[0] ^ d), _mix32(key[1] + d)])


def _counter_split(key, shape):
    i = jax.lax.iota(jnp.uint32, math.prod(shape))
    halves = [_mix32(key[h] ^ _mix32(2 * i + jnp.uint32(h + 1))) for h in (0, 1)]
    return jnp.stack(halves, axis=-1).reshape(*shape, 2)


def _counter_bits(key, bit_width, shape):
    n = math.prod(shape)
    i = jax.lax.iota(jnp.uint32, n * (2 if bit_width == 64 else 1))
    words = _mix32(_mix32(i ^ key[0]) + key[1])
    if bit_width == 64:
        pairs = words.reshape(n, 2).astype(jnp.uint64)
        return ((pairs[:, 0] << 32) | pairs[:, 1]).reshape(shape)
    if bit_width < 32:
        return words.astype(jnp.dtype(f"uint{bit_width}")).reshape(shape)
    return words.reshape(shape)


# Test initialisation only. XLA's CPU backend expands every random draw into its own hash kernel
# (threefry: ~20 rounds; rbg's RngBitGenerator is expanded the same way), so initialising a micro
# FALCON's ~250 leaves took ~15 s of compilation, more than its forward + backward. A counter hash
# (two murmur3 finalisers, about a dozen integer ops per word) halves that. Statistical quality
# is irrelevant to a random init; the library's own init and dropout keep the default threefry.
COUNTER_HASH_PRNG = define_prng_impl(
    key_shape=(2,),
    seed=_counter_seed,
    split=_counter_split,
    random_bits=_counter_bits,
    fold_in=_counter_fold_in,
    name="counter_hash_test_init",
)


def init_params(model, batch, seed: int = 0):
    """``model.init(...)["params"]``, jitted, from a :data:`COUNTER_HASH_PRNG` key."""
    key = jax.random.key(seed, impl=COUNTER_HASH_PRNG)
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


def train_sentencepiece(directory, words, vocab_size: int = 32):
    """A unigram sentencepiece model over random sentences of ``words`` (``<dir>/sp.model``): the
    Kosmos-2 tokenizer of the tiny official-layout checkpoints."""
    import numpy as np
    import sentencepiece as spm

    rng = np.random.default_rng(0)
    lines = [" ".join(rng.choice(words, 8)) for _ in range(300)]
    (directory / "corpus.txt").write_text("\n".join(lines))
    spm.SentencePieceTrainer.train(
        input=str(directory / "corpus.txt"),
        model_prefix=str(directory / "sp"),
        vocab_size=vocab_size,
        model_type="unigram",
        character_coverage=1.0,
        minloglevel=2,
    )
    return directory / "sp.model"


def micro_esm_hyperparameters(fixture_hp: dict) -> dict:
    """The golden fixtures' official ESM constructor arguments shrunk to width 32, one
    aggregator, DINO and camera-trunk layer and an 8-channel DPT head (official names, for
    ``--esm_hyperparameters``)."""
    import copy

    hp = copy.deepcopy(fixture_hp)
    for key, section in hp.items():
        if not isinstance(section, dict):
            continue
        if "embed_dim" in section:
            section["embed_dim"] = 32
        if key.startswith("ReplaceAggregator_Depth") or key.startswith("aggregator.patch_embed"):
            section["depth"] = 1
        elif key.startswith("CameraHead") and "trunk_depth" in section:
            section.update(trunk_depth=1, dim_in=64)
        elif key.startswith("DPTHead") and "features" in section:
            section.update(
                dim_in=64, features=8, out_channels=[8, 8, 8, 8], intermediate_layer_idx=[0] * 4
            )
    hp.pop("builder_config", None)
    return hp


def write_official_checkpoint(directory, fixtures_dir, tokenizer_path, *, seed=0):
    """A micro official-layout SimplerEnv FC checkpoint: every key and shape the converter's
    tables give for the official VLA (HF Kosmos-2 ``model.backbone.*`` at 56², the action token,
    ``model.act_head.vggt_net.*`` of :func:`micro_esm_hyperparameters`, the FCDecoder_ESM head of
    :data:`OFFICIAL_CONFIG`), random values (std 0.05; the LM head tied to the embedding, as HF ties it), as ``last.safetensors`` beside its
    ``config.json``, ``hf_config.json`` and ``esm_hp.json``. Returns ``python -m
    falcon_jax.convert vla`` arguments for it (without ``--statistics`` / ``--out``)."""
    import json

    import numpy as np
    from safetensors.numpy import save_file

    from falcon_jax.convert.esm import official_esm_shapes
    from falcon_jax.convert.heads import official_head_shapes
    from falcon_jax.convert.kosmos2 import hf_key_shapes
    from falcon_jax.models.vlm.tokenizer import Kosmos2Tokenizer

    act = OFFICIAL_CONFIG["act_head"]
    vlm = Kosmos2Config(
        vision=Kosmos2VisionConfig(
            width=act["in_features"], layers=1, heads=4, mlp_dim=64, image_size=56, patch_size=14
        ),
        text=Kosmos2TextConfig(
            vocab_size=Kosmos2Tokenizer.from_file(str(tokenizer_path)).vocab_size,
            width=act["in_features"],
            layers=1,
            heads=4,
            ffn_dim=64,
        ),
        latent_query_num=4,
    )
    esm_hp = micro_esm_hyperparameters(
        json.loads((fixtures_dir / "esm.json").read_text())["hyperparameters"]
    )
    esm = ESMConfig.from_official_hyperparameters(esm_hp)
    head = HeadConfig.tiny(
        feature_dim=act["in_features"],
        spatial_dim=esm.token_dim,
        chunk=act["fwd_pred_next_n"],
        hidden_size=act["hidden_size"],
        adapter_widths=(16, 16),
        mlp_head_widths=(16, 16, 16),
    )
    shapes = {f"model.backbone.{k}": s for k, s in hf_key_shapes(vlm).items()}
    shapes.update({f"model.act_head.vggt_net.{k}": s for k, s in official_esm_shapes(esm).items()})
    shapes.update({f"model.act_head.{k}": s for k, s in official_head_shapes(head).items()})
    shapes["model.action_token"] = (act["in_features"],)
    rng = np.random.default_rng(seed)
    tensors = {k: (0.05 * rng.standard_normal(s)).astype(np.float32) for k, s in shapes.items()}
    text = "model.backbone.text_model."
    tensors[text + "lm_head.weight"] = tensors[text + "model.embed_tokens.weight"]  # tied (HF)
    save_file(tensors, str(directory / "last.safetensors"))
    (directory / "config.json").write_text(json.dumps(OFFICIAL_CONFIG))
    (directory / "hf_config.json").write_text(json.dumps(vlm.to_hf()))
    (directory / "esm_hp.json").write_text(json.dumps(esm_hp))
    args = ["vla", "--checkpoint", str(directory / "last.safetensors")]
    args += ["--config", str(directory / "config.json")]
    args += ["--hf_config", str(directory / "hf_config.json")]
    args += ["--esm_hyperparameters", str(directory / "esm_hp.json")]
    return args + ["--tokenizer", str(tokenizer_path)]


def write_micro_checkpoint(
    out, mc: FalconConfig, *, instructions, stats, seed=0, dataset="sim", params=None
):
    """A servable checkpoint of ``mc`` (``params``, default random, + the model_config /
    tokenizer / statistics / inputs assets ``FalconPolicy.from_checkpoint`` reads); ``stats``: the
    statistics of one dataset (``dataset``), the tokenizer's vocabulary from ``instructions``.
    Returns the checkpoint dir."""
    from falcon_jax.convert.__main__ import write_checkpoint
    from falcon_jax.data.inputs import ModelInputs
    from falcon_jax.models.example import example_batch
    from falcon_jax.models.falcon import FALCON
    from falcon_jax.models.vlm.tokenizer import WordTokenizer
    from falcon_jax.recipe.configs_lib import to_jsonable

    if params is None:
        batch = {k: jnp.asarray(v) for k, v in example_batch(mc, 1, text_len=16).items()}
        params = init_params(FALCON(mc), batch, seed)
    assets = {
        "model_config": to_jsonable(mc),
        "tokenizer": WordTokenizer.from_instructions(list(instructions)).to_dict(),
        "statistics": {dataset: stats},
        "inputs": ModelInputs.for_model(mc, {dataset: stats}, text_length=32).to_dict(),
    }
    return write_checkpoint(str(out), params, assets)
