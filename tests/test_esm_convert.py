"""ESM converter: full-size key list, strictness, layouts, parameter counts."""

import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from falcon_jax.convert.common import ConversionError
from falcon_jax.convert.esm import convert_esm_state_dict, official_esm_shapes
from falcon_jax.models.esm import ESMConfig, esm_param_counts
from falcon_jax.models.esm.dpt_head import PatchConvTranspose


def official_full_key_list(point_head=False):
    """The full-size official ESM state dict, written from falcon_official.md §8.2 and vggt.md §5."""
    C, D, L = 1024, 2048, 24
    k = {}

    def lin(name, o, i, bias=True):
        k[f"{name}.weight"] = (o, i)
        if bias:
            k[f"{name}.bias"] = (o,)

    def ln(name, n):
        k[f"{name}.weight"] = (n,)
        k[f"{name}.bias"] = (n,)

    def conv(name, o, i, ks, bias=True):
        k[f"{name}.weight"] = (o, i, ks, ks)
        if bias:
            k[f"{name}.bias"] = (o,)

    def block(name, dim, qk):
        ln(f"{name}.norm1", dim)
        lin(f"{name}.attn.qkv", 3 * dim, dim)
        if qk:
            ln(f"{name}.attn.q_norm", 64)
            ln(f"{name}.attn.k_norm", 64)
        lin(f"{name}.attn.proj", dim, dim)
        k[f"{name}.ls1.gamma"] = (dim,)
        ln(f"{name}.norm2", dim)
        lin(f"{name}.mlp.fc1", 4 * dim, dim)
        lin(f"{name}.mlp.fc2", dim, 4 * dim)
        k[f"{name}.ls2.gamma"] = (dim,)

    pe = "aggregator.patch_embed"
    k[f"{pe}.cls_token"] = (1, 1, C)
    k[f"{pe}.pos_embed"] = (1, 1370, C)
    k[f"{pe}.register_tokens"] = (1, 4, C)
    k[f"{pe}.mask_token"] = (1, C)
    conv(f"{pe}.patch_embed.proj", C, 3, 14)
    for i in range(L):
        block(f"{pe}.blocks.{i}", C, False)
    ln(f"{pe}.norm", C)
    for i in range(L):
        block(f"aggregator.frame_blocks.{i}", C, True)
        block(f"aggregator.global_blocks.{i}", C, True)
    k["aggregator.camera_token"] = (1, 2, 1, C)
    k["aggregator.register_token"] = (1, 2, 4, C)
    k["aggregator.camera_placeholder"] = (1, 1, C)
    k["aggregator.depth_placeholder"] = (1, 1, C)
    lin("aggregator.pose_embedding", C, 9)
    conv("aggregator.depth_patch_embed.proj", C, 2, 14)
    for i in range(4):
        block(f"camera_head.trunk.{i}", D, False)
    ln("camera_head.token_norm", D)
    ln("camera_head.trunk_norm", D)
    k["camera_head.empty_pose_tokens"] = (1, 1, 9)
    lin("camera_head.embed_pose", D, 9)
    lin("camera_head.poseLN_modulation.1", 3 * D, D)
    lin("camera_head.pose_branch.fc1", D // 2, D)
    lin("camera_head.pose_branch.fc2", 9, D // 2)
    for head, out_dim in (("depth_head", 2),) + ((("point_head", 4),) if point_head else ()):
        ln(f"{head}.norm", D)
        for j, oc in enumerate((256, 512, 1024, 1024)):
            conv(f"{head}.projects.{j}", oc, D, 1)
        k[f"{head}.resize_layers.0.weight"] = (256, 256, 4, 4)
        k[f"{head}.resize_layers.0.bias"] = (256,)
        k[f"{head}.resize_layers.1.weight"] = (512, 512, 2, 2)
        k[f"{head}.resize_layers.1.bias"] = (512,)
        conv(f"{head}.resize_layers.3", 1024, 1024, 3)
        for j, oc in enumerate((256, 512, 1024, 1024)):
            conv(f"{head}.scratch.layer{j + 1}_rn", 256, oc, 3, bias=False)
        for r in range(1, 5):
            conv(f"{head}.scratch.refinenet{r}.out_conv", 256, 256, 1)
            for u in (2,) if r == 4 else (1, 2):
                for c in (1, 2):
                    conv(f"{head}.scratch.refinenet{r}.resConfUnit{u}.conv{c}", 256, 256, 3)
        conv(f"{head}.scratch.output_conv1", 128, 256, 3)
        conv(f"{head}.scratch.output_conv2.0", 32, 128, 3)
        conv(f"{head}.scratch.output_conv2.2", out_dim, 32, 1)
    return k


def _fake(shapes):
    """Shape-only arrays: zero-strided views of one scalar, nothing allocated."""
    zero = np.zeros((), np.float32)
    return {name: np.broadcast_to(zero, shape) for name, shape in shapes.items()}


@pytest.mark.slow
def test_full_size_key_list_maps_completely():
    keys = official_full_key_list()
    counts = {
        p: sum(x.startswith(p) for x in keys)
        for p in ("aggregator.", "camera_head.", "depth_head.")
    }
    assert counts == {"aggregator.": 1216, "camera_head.": 69, "depth_head.": 62}
    cfg = ESMConfig.full()
    assert official_esm_shapes(cfg) == keys
    vla = {"model.act_head.vggt_net." + name: v for name, v in _fake(keys).items()}
    params, report = convert_esm_state_dict(vla, cfg, shapes_only=True)
    assert report.num_source_keys == len(keys) == 1347
    assert report.allowed_unused == [
        "model.act_head.vggt_net.aggregator.camera_placeholder",
        "model.act_head.vggt_net.aggregator.patch_embed.mask_token",
    ]
    qkv = params["aggregator"]["aa_layers"]["global_blocks"]["attn"]["qkv"]["kernel"]
    assert qkv.shape == (24, 1024, 3072)
    assert params["depth_head"]["resize_layers_0"]["kernel"].shape == (4, 4, 256, 256)
    total = sum(int(np.prod(s)) for s in keys.values())
    assert total == 1_158_356_212
    assert report.num_params == total - 2 * 1024


@pytest.mark.slow
def test_full_size_parameter_counts():
    counts = esm_param_counts(ESMConfig.full())
    assert counts["official_total"] == 1_158_356_212
    assert abs(counts["total"] - 1_158_356_212) <= 1e-3 * 1_158_356_212
    assert (
        counts["patch_embed"] == 304_372_736 - 1024
    )  # vggt.md §5 count includes the unused mask_token
    assert counts["camera_head"] == 216_174_610
    assert counts["depth_head"] == 32_654_562
    with_point = esm_param_counts(ESMConfig.full(point_head=True))
    assert with_point["point_head"] == 32_654_628
    assert with_point["total"] == counts["total"]  # reported separately
    assert official_esm_shapes(ESMConfig.full(point_head=True)) == official_full_key_list(
        point_head=True
    )


@pytest.fixture(scope="module")
def tiny_state(fixtures_dir):
    t = load_file(str(fixtures_dir / "esm.safetensors"))
    return {k[len("params.") :]: v for k, v in t.items() if k.startswith("params.")}


def test_missing_key_is_named(tiny_state):
    sd = dict(tiny_state)
    del sd["camera_head.trunk.1.mlp.fc2.bias"]
    with pytest.raises(
        ConversionError, match=r"missing key 'camera_head\.trunk\.1\.mlp\.fc2\.bias'"
    ):
        convert_esm_state_dict(sd, ESMConfig.tiny())


def test_extra_key_is_named(tiny_state):
    sd = dict(tiny_state)
    sd["depth_head.scratch.refinenet4.resConfUnit1.conv1.weight"] = np.zeros(
        (16, 16, 3, 3), np.float32
    )
    with pytest.raises(
        ConversionError,
        match=r"unmapped keys: depth_head\.scratch\.refinenet4\.resConfUnit1\.conv1\.weight",
    ):
        convert_esm_state_dict(sd, ESMConfig.tiny())


def test_misshaped_key_is_named(tiny_state):
    sd = dict(tiny_state)
    sd["aggregator.global_blocks.0.attn.q_norm.weight"] = np.zeros((32,), np.float32)
    with pytest.raises(
        ConversionError,
        match=r"'aggregator\.global_blocks\.0\.attn\.q_norm\.weight' has shape \(32,\), expected \(16,\)",
    ):
        convert_esm_state_dict(sd, ESMConfig.tiny())


def test_wrong_config_is_rejected(tiny_state):
    with pytest.raises(
        ConversionError, match=r"missing key 'aggregator\.frame_blocks\.2\.norm1\.weight'"
    ):
        convert_esm_state_dict(tiny_state, ESMConfig.tiny(depth=3))


def test_conv_transpose_matches_formula_and_torch(highest_precision):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    for stride in (2, 4):
        w = rng.standard_normal((4, 6, stride, stride)).astype(
            np.float32
        )  # torch [in, out, kh, kw]
        bias = rng.standard_normal((6,)).astype(np.float32)
        ct = torch.nn.ConvTranspose2d(4, 6, stride, stride=stride)
        ct.weight.data = torch.from_numpy(w)
        ct.bias.data = torch.from_numpy(bias)
        xx = rng.standard_normal((2, 4, 3, 5)).astype(np.float32)
        with torch.no_grad():
            ref = ct(torch.from_numpy(xx)).numpy()
        # The README formula, written out with loops.
        formula = np.zeros_like(ref)
        for i in range(3):
            for j in range(5):
                for a in range(stride):
                    for b in range(stride):
                        formula[:, :, stride * i + a, stride * j + b] = (
                            bias + xx[:, :, i, j] @ w[:, :, a, b]
                        )
        np.testing.assert_allclose(ref, formula, atol=1e-5)
        params = {"kernel": jnp.asarray(np.transpose(w, (2, 3, 0, 1))), "bias": jnp.asarray(bias)}
        out = PatchConvTranspose(6, stride).apply(
            {"params": params}, jnp.asarray(xx.transpose(0, 2, 3, 1))
        )
        np.testing.assert_allclose(np.asarray(out).transpose(0, 3, 1, 2), formula, atol=1e-5)
