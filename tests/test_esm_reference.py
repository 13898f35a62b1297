"""ESM against an independent float64 NumPy reference written from the spec, at shapes and sizes
other than the fixtures' (B = 2, S = 3, non-square 28 × 42 images, width 32, pos-embed grid 3 → 2 × 3).

The reference reads the *official* state dict directly (not the converted tree) and uses the
official list-of-frames selection semantics, so it also checks the converter and the mask-based
conditioning. Its pieces are formulated differently from the JAX code on purpose: RoPE as pairwise
rotations, quaternions with SciPy, resizes as explicit weight matrices, convolutions as sums of shifts.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.special import erf

from falcon_jax.convert.esm import convert_esm_state_dict, random_official_esm_state_dict
from falcon_jax.models.esm import (
    EmbodiedSpatialModel,
    extrinsics_to_pose_encoding,
    matrix_to_quaternion,
)
from falcon_jax.models.sizes import ESM_SIZES

MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])


def config():
    """The ``tiny`` ESM size at 42² (grid 3), three camera iterations, DPT reading layers 0, 1, 1, 1."""
    return ESM_SIZES["tiny"].config(img_size=42, camera_iterations=3, dpt_layers=(0, 1, 1, 1))


# ----------------------------------------------------------------------------- NumPy building blocks


def ln(x, w=None, b=None, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    y = (x - mu) / np.sqrt(var + eps)
    return y if w is None else y * w + b


def gelu(x):
    return 0.5 * x * (1 + erf(x / math.sqrt(2)))


def linear(sd, name, x):
    return x @ sd[f"{name}.weight"].T + sd[f"{name}.bias"]


def rope(x, pos, base):
    """x (B, T, N, hd); first half rotated by y, second by x; pairs (i, i + d/2) rotate by p·base^(−2i/d)."""
    hd = x.shape[-1]
    d = hd // 2
    out = []
    for part, coord in ((x[..., :d], pos[:, 0]), (x[..., d:], pos[:, 1])):
        theta = coord[:, None] * base ** (-2.0 * np.arange(d // 2) / d)  # (T, d/2)
        c, s = np.cos(theta)[None, :, None], np.sin(theta)[None, :, None]
        a, b = part[..., : d // 2], part[..., d // 2 :]
        out += [a * c - b * s, b * c + a * s]
    return np.concatenate(out, axis=-1)


def attention(sd, name, x, heads, qk_norm=False, pos=None, base=100.0):
    b, t, c = x.shape
    hd = c // heads
    qkv = linear(sd, f"{name}.qkv", x).reshape(b, t, 3, heads, hd)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    if qk_norm:
        q = ln(q, sd[f"{name}.q_norm.weight"], sd[f"{name}.q_norm.bias"])
        k = ln(k, sd[f"{name}.k_norm.weight"], sd[f"{name}.k_norm.bias"])
    if pos is not None:
        q, k = rope(q, pos, base), rope(k, pos, base)
    logits = np.einsum("btnd,bsnd->bnts", q, k) / math.sqrt(hd)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    o = np.einsum("bnts,bsnd->btnd", p, v).reshape(b, t, c)
    return linear(sd, f"{name}.proj", o)


def block(sd, name, x, heads, eps, qk_norm=False, pos=None):
    h = ln(x, sd[f"{name}.norm1.weight"], sd[f"{name}.norm1.bias"], eps)
    x = x + sd[f"{name}.ls1.gamma"] * attention(sd, f"{name}.attn", h, heads, qk_norm, pos)
    h = ln(x, sd[f"{name}.norm2.weight"], sd[f"{name}.norm2.bias"], eps)
    h = linear(sd, f"{name}.mlp.fc2", gelu(linear(sd, f"{name}.mlp.fc1", h)))
    return x + sd[f"{name}.ls2.gamma"] * h


def conv(x, w, b=None, stride=1, pad=None):
    """x (N, H, W, I), torch weight (O, I, k, k), zero padding (k − 1)/2 by default."""
    k = w.shape[-1]
    pad = (k - 1) // 2 if pad is None else pad
    xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    ho = (x.shape[1] + 2 * pad - k) // stride + 1
    wo = (x.shape[2] + 2 * pad - k) // stride + 1
    out = np.zeros((x.shape[0], ho, wo, w.shape[0]))
    for a in range(k):
        for c in range(k):
            out += (
                xp[:, a : a + stride * ho : stride, c : c + stride * wo : stride] @ w[:, :, a, c].T
            )
    return out if b is None else out + b


def conv_transpose(x, w, b):
    """Kernel = stride, torch weight (I, O, s, s): out[s·i + a, s·j + c] = b + x[i, j] · w[:, :, a, c]."""
    s = w.shape[-1]
    n, h, wd, _ = x.shape
    out = np.zeros((n, h * s, wd * s, w.shape[1]))
    for a in range(s):
        for c in range(s):
            out[:, a::s, c::s] = x @ w[:, :, a, c] + b
    return out


def bicubic_aa_matrix(n_in, n_out, a=-0.5):
    """Resampling matrix (n_out, n_in) of antialiased bicubic (Keys kernel widened by the downscale)."""

    def keys(t):
        t = abs(t)
        if t <= 1:
            return (a + 2) * t**3 - (a + 3) * t**2 + 1
        if t < 2:
            return a * t**3 - 5 * a * t**2 + 8 * a * t - 4 * a
        return 0.0

    scale = n_in / n_out
    width = max(scale, 1.0)
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        center = (i + 0.5) * scale
        for j in range(n_in):
            m[i, j] = keys((j + 0.5 - center) / width)
        m[i] /= m[i].sum()
    return m


def bilinear_ac_matrix(n_in, n_out):
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        src = 0.0 if n_out == 1 else i * (n_in - 1) / (n_out - 1)
        lo = min(int(math.floor(src)), n_in - 1)
        hi = min(lo + 1, n_in - 1)
        m[i, lo] += 1 - (src - lo)
        m[i, hi] += src - lo
    return m


def resize(x, my, mx):
    return np.einsum("ih,nhwc,jw->nijc", my, x, mx)


def uv_embed(h, w, c, ar):
    diag = math.sqrt(ar * ar + 1)
    xs = np.linspace(-ar / diag * (w - 1) / w, ar / diag * (w - 1) / w, w)
    ys = np.linspace(-1 / diag * (h - 1) / h, 1 / diag * (h - 1) / h, h)
    q = c // 4
    omega = 100.0 ** (-np.arange(q) / q)
    ex = np.concatenate([np.sin(xs[:, None] * omega), np.cos(xs[:, None] * omega)], -1)  # (w, c/2)
    ey = np.concatenate([np.sin(ys[:, None] * omega), np.cos(ys[:, None] * omega)], -1)  # (h, c/2)
    return np.concatenate(
        [np.broadcast_to(ex[None], (h, w, c // 2)), np.broadcast_to(ey[:, None], (h, w, c // 2))],
        -1,
    )


def quaternion_xyzw(r):
    q = Rotation.from_matrix(r).as_quat()  # scalar-last
    return -q if q[3] < 0 else q


# ----------------------------------------------------------------------------- the NumPy ESM


def reference_esm(sd, cfg, images, depth, mask, ext, intr, depth_idx, cam_idx):
    sd = {k: v.astype(np.float64) for k, v in sd.items()}
    b, s, h, w, _ = images.shape
    p = cfg.patch_size
    gh, gw = h // p, w // p
    c = cfg.embed_dim
    n = b * s
    x = ((images - MEAN) / STD).reshape(n, h, w, 3)
    pe = "aggregator.patch_embed"
    tok = conv(
        x, sd[f"{pe}.patch_embed.proj.weight"], sd[f"{pe}.patch_embed.proj.bias"], stride=p, pad=0
    )
    grid = cfg.pos_embed_grid
    pos = sd[f"{pe}.pos_embed"][0]
    patch_pos = resize(
        pos[1:].reshape(1, grid, grid, c), bicubic_aa_matrix(grid, gh), bicubic_aa_matrix(grid, gw)
    )
    seq = np.concatenate(
        [np.broadcast_to(sd[f"{pe}.cls_token"], (n, 1, c)), tok.reshape(n, gh * gw, c)], 1
    )
    seq = seq + np.concatenate([pos[:1], patch_pos.reshape(gh * gw, c)], 0)
    seq = np.concatenate(
        [seq[:, :1], np.broadcast_to(sd[f"{pe}.register_tokens"], (n, 4, c)), seq[:, 1:]], 1
    )
    for i in range(cfg.dino_depth):
        seq = block(sd, f"{pe}.blocks.{i}", seq, cfg.dino_num_heads, 1e-6)
    patches = ln(seq, sd[f"{pe}.norm.weight"], sd[f"{pe}.norm.bias"], 1e-6)[:, 5:].reshape(
        b, s, gh * gw, c
    )

    add = np.broadcast_to(sd["aggregator.depth_placeholder"], (b, s, gh * gw, c)).copy()
    if depth_idx:
        for bi in range(b):
            dsel, msel = depth[bi, depth_idx], mask[bi, depth_idx]
            mean = dsel[msel > 0].mean()
            for j, si in enumerate(depth_idx):
                norm = dsel[j] / (mean + 1e-8) * msel[j]
                dm = np.stack([norm, msel[j]], -1)[None]
                dt = conv(
                    dm,
                    sd["aggregator.depth_patch_embed.proj.weight"],
                    sd["aggregator.depth_patch_embed.proj.bias"],
                    stride=p,
                    pad=0,
                )
                add[bi, si] = dt.reshape(gh * gw, c)
    patches = patches + add

    def first_other(t):
        return np.concatenate(
            [
                np.broadcast_to(t[:, :1], (b, 1) + t.shape[2:]),
                np.broadcast_to(t[:, 1:], (b, s - 1) + t.shape[2:]),
            ],
            1,
        )

    cam = first_other(sd["aggregator.camera_token"]).copy()
    if cam_idx:
        for bi in range(b):
            e = ext[bi, cam_idx].astype(np.float64)
            eh = np.concatenate([e, np.tile([[[0, 0, 0, 1.0]]], (len(cam_idx), 1, 1))], 1)
            rel = eh @ np.linalg.inv(eh[0])
            t = rel[:, :3, 3]
            scale = max(np.linalg.norm(t - t[0], axis=-1).mean(), 1e-6)
            for j, si in enumerate(cam_idx):
                k = intr[bi, si]
                pose = np.concatenate(
                    [
                        t[j] / scale,
                        quaternion_xyzw(rel[j, :3, :3]),
                        [2 * math.atan(h / 2 / k[1, 1]), 2 * math.atan(w / 2 / k[0, 0])],
                    ]
                )
                cam[bi, si, 0] = linear(sd, "aggregator.pose_embedding", pose)
    tokens = np.concatenate([cam, first_other(sd["aggregator.register_token"]), patches], 2)
    t_len = tokens.shape[2]
    ys, xs = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
    rpos = np.concatenate([np.zeros((5, 2)), np.stack([ys.ravel(), xs.ravel()], -1) + 1], 0)
    layers = []
    for i in range(cfg.depth):
        fr = block(
            sd,
            f"aggregator.frame_blocks.{i}",
            tokens.reshape(n, t_len, c),
            cfg.num_heads,
            1e-5,
            True,
            rpos,
        )
        fr = fr.reshape(b, s, t_len, c)
        gl = block(
            sd,
            f"aggregator.global_blocks.{i}",
            fr.reshape(b, s * t_len, c),
            cfg.num_heads,
            1e-5,
            True,
            np.tile(rpos, (s, 1)),
        ).reshape(b, s, t_len, c)
        layers.append(np.concatenate([fr, gl], -1))
        tokens = gl

    # Camera head.
    ch = "camera_head"
    x0 = ln(layers[-1][:, :, 0], sd[f"{ch}.token_norm.weight"], sd[f"{ch}.token_norm.bias"])
    raw, iters = None, []
    for _ in range(cfg.camera_iterations):
        inp = np.broadcast_to(sd[f"{ch}.empty_pose_tokens"], (b, s, 9)) if raw is None else raw
        e = linear(sd, f"{ch}.embed_pose", inp)
        mod = linear(sd, f"{ch}.poseLN_modulation.1", e / (1 + np.exp(-e)))
        shift, sc, gate = np.split(mod, 3, -1)
        hcur = gate * (ln(x0, eps=1e-6) * (1 + sc) + shift) + x0
        for j in range(cfg.camera_trunk_depth):
            hcur = block(sd, f"{ch}.trunk.{j}", hcur, cfg.camera_num_heads, 1e-5)
        hcur = ln(hcur, sd[f"{ch}.trunk_norm.weight"], sd[f"{ch}.trunk_norm.bias"])
        delta = linear(sd, f"{ch}.pose_branch.fc2", gelu(linear(sd, f"{ch}.pose_branch.fc1", hcur)))
        raw = delta if raw is None else raw + delta
        iters.append(np.concatenate([raw[..., :7], np.maximum(raw[..., 7:], 0)], -1))

    # DPT depth head.
    dh = "depth_head"
    ar = w / h
    feats = []
    for k, li in enumerate(cfg.dpt_layers):
        f = layers[li][:, :, 5:].reshape(n, gh, gw, 2 * c)
        f = ln(f, sd[f"{dh}.norm.weight"], sd[f"{dh}.norm.bias"])
        f = conv(f, sd[f"{dh}.projects.{k}.weight"], sd[f"{dh}.projects.{k}.bias"])
        f = f + 0.1 * uv_embed(gh, gw, f.shape[-1], ar)
        if k in (0, 1):
            f = conv_transpose(
                f, sd[f"{dh}.resize_layers.{k}.weight"], sd[f"{dh}.resize_layers.{k}.bias"]
            )
        elif k == 3:
            f = conv(
                f, sd[f"{dh}.resize_layers.3.weight"], sd[f"{dh}.resize_layers.3.bias"], stride=2
            )
        feats.append(conv(f, sd[f"{dh}.scratch.layer{k + 1}_rn.weight"]))

    def rcu(name, x):
        r = np.maximum(x, 0)
        y = conv(r, sd[f"{name}.conv1.weight"], sd[f"{name}.conv1.bias"])
        y = conv(np.maximum(y, 0), sd[f"{name}.conv2.weight"], sd[f"{name}.conv2.bias"])
        return y + r

    def fuse(name, x, skip, size):
        if skip is not None:
            x = x + rcu(f"{name}.resConfUnit1", skip)
        x = rcu(f"{name}.resConfUnit2", x)
        x = resize(
            x, bilinear_ac_matrix(x.shape[1], size[0]), bilinear_ac_matrix(x.shape[2], size[1])
        )
        return conv(x, sd[f"{name}.out_conv.weight"], sd[f"{name}.out_conv.bias"])

    sc_ = f"{dh}.scratch"
    out = fuse(f"{sc_}.refinenet4", feats[3], None, feats[2].shape[1:3])
    out = fuse(f"{sc_}.refinenet3", out, feats[2], feats[1].shape[1:3])
    out = fuse(f"{sc_}.refinenet2", out, feats[1], feats[0].shape[1:3])
    out = fuse(f"{sc_}.refinenet1", out, feats[0], (2 * feats[0].shape[1], 2 * feats[0].shape[2]))
    out = conv(out, sd[f"{sc_}.output_conv1.weight"], sd[f"{sc_}.output_conv1.bias"])
    out = resize(out, bilinear_ac_matrix(out.shape[1], h), bilinear_ac_matrix(out.shape[2], w))
    out = out + 0.1 * uv_embed(h, w, out.shape[-1], ar)
    out = conv(
        np.maximum(
            conv(out, sd[f"{sc_}.output_conv2.0.weight"], sd[f"{sc_}.output_conv2.0.bias"]), 0
        ),
        sd[f"{sc_}.output_conv2.2.weight"],
        sd[f"{sc_}.output_conv2.2.bias"],
    ).reshape(b, s, h, w, 2)
    return {
        "tokens_last": layers[-1],
        "spatial_tokens": layers[-1][:, :, 5:],
        "pose_enc_iters": np.stack(iters),
        "depth": np.exp(out[..., :1]),
        "depth_conf": 1 + np.exp(out[..., 1]),
    }


# ----------------------------------------------------------------------------- tests


def _inputs(rng, b, s, h, w):
    images = rng.uniform(size=(b, s, h, w, 3))
    depth = rng.uniform(0.5, 4.0, size=(b, s, h, w))
    mask = (rng.uniform(size=(b, s, h, w)) > 0.3).astype(np.float64)
    ext = np.zeros((b, s, 3, 4))
    for i in range(b):
        for j in range(s):
            ext[i, j, :, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            ext[i, j, :, 3] = rng.standard_normal(3)
    intr = np.zeros((b, s, 3, 3))
    intr[..., 0, 0] = rng.uniform(20, 60, (b, s))
    intr[..., 1, 1] = rng.uniform(20, 60, (b, s))
    intr[..., 2, 2] = 1
    intr[..., 0, 2], intr[..., 1, 2] = w / 2, h / 2
    return images, depth, mask, ext, intr


@pytest.mark.slow
def test_full_model_matches_numpy_reference(highest_precision):
    cfg = config()
    sd = random_official_esm_state_dict(cfg, seed=3)
    rng = np.random.default_rng(11)
    b, s, h, w = 2, 3, 28, 42
    images, depth, mask, ext, intr = _inputs(rng, b, s, h, w)
    depth_idx, cam_idx = [0, 2], [0, 1]  # official semantics: depth frame 0 + others, camera prefix
    ref = reference_esm(sd, cfg, images, depth, mask, ext, intr, depth_idx, cam_idx)

    params, _ = convert_esm_state_dict(sd, cfg)
    dmask = np.zeros((b, s), bool)
    dmask[:, depth_idx] = True
    cmask = np.zeros((b, s), bool)
    cmask[:, cam_idx] = True
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    out = jax.jit(
        lambda p: EmbodiedSpatialModel(cfg).apply(
            {"params": p},
            f32(images),
            depth=f32(depth),
            depth_mask=f32(mask),
            extrinsics=f32(ext),
            intrinsics=f32(intr),
            depth_frames=dmask,
            camera_frames=cmask,
            heads=("camera", "depth"),
        )
    )(params)
    for name, want in ref.items():
        got = np.asarray(out[name], np.float64)
        assert got.shape == want.shape, (name, got.shape, want.shape)
        err = np.abs(got - want).max() / max(1.0, np.abs(want).max())
        assert err < 2e-5, f"{name}: max|diff| / max(1, max|ref|) = {err:.3g}"


def test_pose_encoding_against_scipy():
    rng = np.random.default_rng(0)
    rots = Rotation.random(64, random_state=1).as_matrix()
    # Include the hard cases: identity, 180° turns about each axis, near-180° rotations.
    extra = [
        np.eye(3),
        np.diag([1.0, -1, -1]),
        np.diag([-1.0, 1, -1]),
        np.diag([-1.0, -1, 1]),
        Rotation.from_rotvec([0, math.pi - 1e-4, 0]).as_matrix(),
    ]
    rots = np.concatenate([rots, np.stack(extra)], 0)
    q = np.asarray(matrix_to_quaternion(jnp.asarray(rots, jnp.float32)), np.float64)
    want = np.stack([quaternion_xyzw(r) for r in rots])
    # q and −q are the same rotation when w = 0: compare up to that sign.
    sign = np.where(np.sum(q * want, -1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(q * sign, want, atol=2e-6)
    assert np.all(q[:, 3] >= 0)
    ext = np.concatenate([rots, rng.standard_normal((len(rots), 3, 1))], -1)
    intr = np.tile(np.array([[50.0, 0, 30], [0, 40, 20], [0, 0, 1]]), (len(rots), 1, 1))
    enc = np.asarray(
        extrinsics_to_pose_encoding(
            jnp.asarray(ext, jnp.float32), jnp.asarray(intr, jnp.float32), (28, 42)
        )
    )
    np.testing.assert_allclose(enc[:, :3], ext[:, :, 3], atol=1e-6)
    np.testing.assert_allclose(enc[:, 7], 2 * np.arctan(14 / 40), atol=1e-6)
    np.testing.assert_allclose(enc[:, 8], 2 * np.arctan(21 / 50), atol=1e-6)


def test_resizes_against_matrices():
    from falcon_jax.models.esm.dino import interpolate_pos_embed
    from falcon_jax.models.esm.dpt_head import resize_bilinear_align_corners

    rng = np.random.default_rng(2)
    pos = rng.standard_normal((1, 1 + 25, 6))
    for hw in ((4, 4), (3, 7), (6, 2)):
        got = np.asarray(interpolate_pos_embed(jnp.asarray(pos, jnp.float32), 5, hw))
        want = resize(
            pos[:, 1:].reshape(1, 5, 5, 6), bicubic_aa_matrix(5, hw[0]), bicubic_aa_matrix(5, hw[1])
        )
        np.testing.assert_allclose(got[:, 1:], want.reshape(1, -1, 6), atol=2e-6)
        np.testing.assert_array_equal(got[:, :1], pos[:, :1].astype(np.float32))
    x = rng.standard_normal((2, 3, 5, 4))
    for hw in ((6, 10), (28, 42), (3, 5), (1, 7)):
        got = np.asarray(resize_bilinear_align_corners(jnp.asarray(x, jnp.float32), hw))
        want = resize(x, bilinear_ac_matrix(3, hw[0]), bilinear_ac_matrix(5, hw[1]))
        np.testing.assert_allclose(got, want, atol=2e-6)
