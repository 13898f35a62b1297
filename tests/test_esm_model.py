"""ESM model behaviour: conditioning masks, invariants, input validation, training gradients."""

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.convert.esm import convert_esm_state_dict, random_official_esm_state_dict
from falcon_jax.models.esm import (
    EmbodiedSpatialModel,
    esm_param_shapes,
    normalize_extrinsics,
    sample_condition_masks,
    select_frames_official,
)
from falcon_jax.models.esm.model import CONDITIONING, HEADS, validate_esm_inputs
from falcon_jax.models.sizes import ESM_SIZES


def small_config(**kw):
    """The ``tiny`` ESM size at 28² with two camera iterations."""
    return ESM_SIZES["tiny"].config(**{"img_size": 28, "camera_iterations": 2, **kw})


def random_rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def random_inputs(rng, b, s, h, w):
    images = rng.uniform(size=(b, s, h, w, 3)).astype(np.float32)
    depth = rng.uniform(0.5, 3.0, size=(b, s, h, w)).astype(np.float32)
    mask = (rng.uniform(size=(b, s, h, w)) > 0.2).astype(np.float32)
    ext = np.zeros((b, s, 3, 4), np.float32)
    for i in range(b):
        for j in range(s):
            ext[i, j, :, :3] = random_rotation(rng)
            ext[i, j, :, 3] = rng.standard_normal(3)
    intr = np.tile(
        np.array([[40.0, 0, w / 2], [0, 42.0, h / 2], [0, 0, 1]], np.float32), (b, s, 1, 1)
    )
    return images, depth, mask, ext, intr


def conditioning(depth, mask, ext, intr, dframes, cframes) -> dict:
    """The ESM's depth / camera keyword arguments (``CONDITIONING``) from these arrays."""
    return dict(zip(CONDITIONING, (depth, mask, dframes, intr, ext, cframes), strict=True))


def random_params(cfg, seed=0):
    """Fixture-style random weights through the converter (no ``init`` compile on the CPU)."""
    params, _ = convert_esm_state_dict(random_official_esm_state_dict(cfg, seed), cfg)
    return {"params": jax.tree_util.tree_map(jnp.asarray, params)}


@pytest.fixture(scope="module")
def model():
    cfg = small_config()
    m = EmbodiedSpatialModel(cfg)
    variables = random_params(cfg)

    @jax.jit
    def run(variables, images, depth, mask, ext, intr, dframes, cframes):
        cond = conditioning(depth, mask, ext, intr, dframes, cframes)
        return m.apply(variables, images, heads=("camera",), **cond)

    @jax.jit
    def run_plain(variables, images):
        return m.apply(variables, images, heads=("camera",))

    return cfg, m, variables, run, run_plain


# ----------------------------------------------------------------------------- conditioning masks


@pytest.mark.parametrize("scheme", ["official", "bernoulli"])
def test_sampled_masks_reach_all_four_combinations(scheme):
    depth, cam = sample_condition_masks(jax.random.PRNGKey(3), 256, 3, scheme=scheme)
    depth, cam = np.asarray(depth), np.asarray(cam)
    assert depth.shape == cam.shape == (256, 3) and depth.dtype == bool
    combos = {(bool(d.any()), bool(c.any())) for d, c in zip(depth, cam)}
    assert combos == {(False, False), (False, True), (True, False), (True, True)}
    # Per sample, not per batch: the selections differ across the batch.
    assert len({tuple(r) for r in cam}) > 1 and len({tuple(r) for r in depth}) > 1
    again = sample_condition_masks(jax.random.PRNGKey(3), 256, 3, scheme=scheme)
    np.testing.assert_array_equal(np.asarray(again[0]), depth)


def test_official_scheme_structure():
    depth, cam = map(
        np.asarray, sample_condition_masks(jax.random.PRNGKey(5), 4000, 4, scheme="official")
    )
    # Camera frames are a prefix; depth frames always include frame 0 when any.
    assert np.all(cam[:, 1:] <= cam[:, :-1])
    assert np.all(depth.any(1) <= depth[:, 0])
    # P(no frame) = 0.33 + 0.67 / (S + 1) for each modality.
    expected = 0.33 + 0.67 / 5
    assert abs((~cam.any(1)).mean() - expected) < 0.03
    assert abs((~depth.any(1)).mean() - expected) < 0.03
    # Given a count k, every other depth frame is equally likely.
    counts = depth[depth.sum(1) == 2][:, 1:].mean(0)
    np.testing.assert_allclose(counts, 1 / 3, atol=0.06)


def test_bernoulli_rate():
    depth, cam = map(
        np.asarray,
        sample_condition_masks(jax.random.PRNGKey(7), 2000, 4, scheme="bernoulli", p=0.66),
    )
    assert abs(depth.mean() - 0.66) < 0.02 and abs(cam.mean() - 0.66) < 0.02
    with pytest.raises(ValueError, match="scheme must be 'official' or 'bernoulli'"):
        sample_condition_masks(jax.random.PRNGKey(0), 2, 2, scheme="uniform")


def test_select_frames_official_banker_rounding():
    assert select_frames_official(1, 0.5) == []  # round(0.5) == 0
    assert select_frames_official(5, 0.5) == [0, 1]  # round(2.5) == 2
    assert select_frames_official(3, 0.5) == [0, 1]  # round(1.5) == 2
    assert select_frames_official(4, 1.0, kind="depth") == [0, 1, 2, 3]
    assert select_frames_official(4, 0.0, kind="depth") == []
    picked = select_frames_official(5, 0.6, kind="depth", rng=np.random.default_rng(0))
    assert len(picked) == 3 and picked[0] == 0 and picked == sorted(set(picked))
    with pytest.raises(ValueError, match="pass rng"):
        select_frames_official(5, 0.6, kind="depth")


# ----------------------------------------------------------------------------- masks are honoured


def test_unselected_frames_do_not_matter(model):
    cfg, _, variables, run, _ = model
    rng = np.random.default_rng(0)
    images, depth, mask, ext, intr = random_inputs(rng, 2, 3, 28, 42)
    dframes = np.array([[True, False, True], [False, False, False]])
    cframes = np.array([[True, True, False], [True, False, False]])
    base = run(variables, images, depth, mask, ext, intr, dframes, cframes)
    # Depth / mask of an unselected frame, extrinsics of an unselected frame: no effect at all.
    d2, m2, e2 = depth.copy(), mask.copy(), ext.copy()
    d2[0, 1] *= 3.0
    m2[0, 1] = 1.0
    d2[1] = 7.0
    e2[0, 2, :, :3] = random_rotation(rng)
    e2[1, 1:, :, 3] += 5.0
    other = run(variables, images, d2, m2, e2, intr, dframes, cframes)
    for k in ("spatial_tokens", "pose_enc"):
        np.testing.assert_array_equal(np.asarray(other[k]), np.asarray(base[k]))
    # ... while a selected frame's depth or pose does change the tokens.
    d3 = depth.copy()
    d3[0, 2] = d3[0, 2] ** 2
    changed = run(variables, images, d3, mask, ext, intr, dframes, cframes)
    assert (
        np.abs(np.asarray(changed["spatial_tokens"]) - np.asarray(base["spatial_tokens"])).max()
        > 1e-4
    )
    e3 = ext.copy()
    e3[0, 1, :, 3] += 1.0
    changed = run(variables, images, depth, mask, e3, intr, dframes, cframes)
    assert (
        np.abs(np.asarray(changed["spatial_tokens"]) - np.asarray(base["spatial_tokens"])).max()
        > 1e-4
    )


def test_no_conditioning_equals_empty_masks(model):
    """Passing no depth / camera is the same as passing them with no frame selected (placeholder path)."""
    cfg, m, variables, run, run_plain = model
    images, depth, mask, ext, intr = random_inputs(np.random.default_rng(1), 2, 3, 28, 42)
    none = np.zeros((2, 3), bool)
    masked = run(variables, images, depth, mask, ext, intr, none, none)
    plain = run_plain(variables, images)
    np.testing.assert_allclose(
        np.asarray(plain["spatial_tokens"]), np.asarray(masked["spatial_tokens"]), atol=2e-5
    )


def test_frame_order_equivariance_except_first_frame(model):
    """Global attention has no temporal position: permuting frames 1..S−1 permutes the outputs;
    frame 0 is special (its own camera / register tokens)."""
    cfg, _, variables, run, _ = model
    images, depth, mask, ext, intr = random_inputs(
        np.random.default_rng(2), 2, 3, 28, 42
    )  # shapes of the other tests: no recompile
    sel = np.ones((2, 3), bool)
    base = run(variables, images, depth, mask, ext, intr, sel, sel)
    perm = [0, 2, 1]
    permuted = run(
        variables,
        images[:, perm],
        depth[:, perm],
        mask[:, perm],
        ext[:, perm],
        intr[:, perm],
        sel,
        sel,
    )
    for k in ("spatial_tokens", "pose_enc"):
        np.testing.assert_allclose(np.asarray(permuted[k]), np.asarray(base[k])[:, perm], atol=3e-5)
    swap = [1, 0, 2]
    none = np.zeros((2, 3), bool)
    a = run(variables, images, depth, mask, ext, intr, none, none)["spatial_tokens"]
    b = run(
        variables,
        images[:, swap],
        depth[:, swap],
        mask[:, swap],
        ext[:, swap],
        intr[:, swap],
        none,
        none,
    )["spatial_tokens"]
    assert np.abs(np.asarray(b)[:, swap] - np.asarray(a)).max() > 1e-3


def test_policy_path_traces_no_head(model):
    cfg, m, variables, _, run_plain = model
    params = dict(flax.core.unfreeze(variables)["params"])
    for head in ("camera_head", "depth_head"):
        params.pop(head)  # heads=() must not even look for them
    images = np.random.default_rng(3).integers(0, 256, (2, 3, 28, 42, 3), dtype=np.uint8)
    out = jax.jit(lambda p, x: m.apply({"params": p}, x, heads=()))(params, images)
    assert set(out) == {"spatial_tokens", "tokens_last"}
    assert out["spatial_tokens"].shape == (2, 3, 6, 64) and out["tokens_last"].shape == (
        2,
        3,
        11,
        64,
    )
    ref = run_plain(variables, images.astype(np.float32) / 255.0)  # uint8 is read as 0–255 pixels
    np.testing.assert_allclose(
        np.asarray(out["spatial_tokens"]), np.asarray(ref["spatial_tokens"]), atol=1e-5
    )


def test_cached_dino_tokens_give_the_same_spatial_tokens(model):
    """``patch_tokens`` (per frame) + ``dino_tokens=`` is the policy's cache: same outputs, and a
    frame's tokens do not depend on the other frames of its window."""
    cfg, m, variables, _, _ = model
    images = np.random.default_rng(5).integers(0, 256, (2, 3, 28, 42, 3), dtype=np.uint8)
    tokens = jax.jit(lambda v, x: m.apply(v, x, method=m.patch_tokens))(variables, images)
    assert tokens.shape == (2, 3, 6, cfg.embed_dim)
    one = jax.jit(lambda v, x: m.apply(v, x, method=m.patch_tokens))(variables, images[:, 1:2])
    np.testing.assert_allclose(
        np.asarray(one[:, 0]), np.asarray(tokens[:, 1]), rtol=1e-5, atol=1e-6
    )
    run = jax.jit(lambda v, x, t: m.apply(v, x, heads=(), dino_tokens=t))
    ref = jax.jit(lambda v, x: m.apply(v, x, heads=()))(variables, images)
    got = run(variables, images, tokens)
    np.testing.assert_allclose(
        np.asarray(got["spatial_tokens"]), np.asarray(ref["spatial_tokens"]), rtol=1e-5, atol=1e-5
    )
    with pytest.raises(ValueError, match=r"dino_tokens: expected \(B, S, P, C\) = \(2, 3, 6, 32\)"):
        run(variables, images, tokens[:, :, :5])
    with pytest.raises(
        ValueError, match=r"images: expected \(B, S, H, W, 3\), got shape \(2, 28, 42, 3\)"
    ):
        m.apply(variables, images[:, 0], method=m.patch_tokens)


def test_init_creates_every_parameter():
    cfg = small_config(point_head=True)
    shapes = esm_param_shapes(cfg)
    assert set(shapes) == {"aggregator", "camera_head", "depth_head", "point_head"}
    assert {"pose_embedding", "depth_patch_embed", "depth_placeholder"} <= set(shapes["aggregator"])
    assert shapes["point_head"]["scratch"]["output_conv2_2"]["kernel"].shape == (1, 1, 32, 4)
    # Whatever the call: init with images only creates the conditioning and head parameters too.
    m = EmbodiedSpatialModel(cfg)
    plain = jax.eval_shape(
        lambda k: m.init(k, jnp.zeros((1, 2, 28, 28, 3)), heads=()), jax.random.PRNGKey(0)
    )
    assert jax.tree_util.tree_structure(plain["params"]) == jax.tree_util.tree_structure(shapes)


def test_robust_camera_norm_removes_b8_noise():
    rng = np.random.default_rng(4)
    ext = np.zeros((1, 2, 3, 4), np.float32)
    ext[0, :, :, :3] = random_rotation(rng)
    ext[0, :, :, 3] = rng.standard_normal(3)  # a static camera seen twice
    off = np.asarray(normalize_extrinsics(jnp.asarray(ext), mode="official"))
    rob = np.asarray(normalize_extrinsics(jnp.asarray(ext), mode="robust"))
    np.testing.assert_array_equal(rob[..., 3], 0.0)
    np.testing.assert_array_equal(rob[0, 0, :, :3], np.eye(3, dtype=np.float32))
    np.testing.assert_allclose(off[..., :3], rob[..., :3], atol=1e-6)
    assert np.abs(off[..., 3]).max() > 1e-3  # round-off amplified by 1/1e-6 (behaviour B8)
    # With real motion both agree.
    ext[0, 1, :, 3] += 2.0
    np.testing.assert_allclose(
        np.asarray(normalize_extrinsics(jnp.asarray(ext), mode="robust")),
        np.asarray(normalize_extrinsics(jnp.asarray(ext), mode="official")),
        atol=1e-5,
    )


# ----------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            dict(images_hw=(30, 28)),
            r"images: height and width must be multiples of the patch size 14, got 30×28",
        ),
        (dict(depth=True), r"depth_mask is required when depth is given"),
        (
            dict(depth=True, mask=True, depth_frames_count=3),
            r"depth: expected shape \(1, 2, 28, 28\) to match images .* got 3 frames, images have 2",
        ),
        (
            dict(extrinsics_frames=3),
            r"intrinsics: expected shape \(1, 2, 3, 3\) .* got 3 frames, images have 2",
        ),
        (
            dict(extrinsics_frames=3, intrinsics_frames=2),
            r"extrinsics: expected shape \(1, 2, 3, 4\) .* got 3 frames, images have 2",
        ),
        (
            dict(extrinsics_frames=2, scale=1.1),
            r"extrinsics\[0, 1\]: rotation is not orthonormal \(max \|RᵀR − I\| = 0\.21 > 0\.001\)",
        ),
        (
            dict(extrinsics_frames=2, reflect=True),
            r"extrinsics\[0, 1\]: rotation has determinant -1, expected \+1",
        ),
        (dict(extrinsics_only=True), r"extrinsics and intrinsics must be given together"),
        (dict(heads=("point",)), r"heads: 'point' needs ESMConfig\(point_head=True\)"),
    ],
)
def test_bad_inputs_raise_clear_errors(model, kwargs, message):
    cfg, m, variables, _, _ = model
    h, w = kwargs.get("images_hw", (28, 28))
    images = np.zeros((1, 2, h, w, 3), np.float32)
    call = {}
    if kwargs.get("depth"):
        call["depth"] = np.ones((1, kwargs.get("depth_frames_count", 2), h, w), np.float32)
    if kwargs.get("mask"):
        call["depth_mask"] = np.ones((1, 2, h, w), np.float32)
    if "extrinsics_frames" in kwargs:
        n = kwargs["extrinsics_frames"]
        ext = np.tile(np.eye(3, 4, dtype=np.float32), (1, n, 1, 1))
        if kwargs.get("scale"):
            ext[0, 1, :, :3] *= kwargs["scale"]
        if kwargs.get("reflect"):
            ext[0, 1, 0, 0] = -1.0
        call["extrinsics"] = ext
        call["intrinsics"] = np.tile(
            np.eye(3, dtype=np.float32), (1, kwargs.get("intrinsics_frames", n), 1, 1)
        )
    if kwargs.get("extrinsics_only"):
        call["extrinsics"] = np.tile(np.eye(3, 4, dtype=np.float32), (1, 2, 1, 1))
    if "heads" in kwargs:
        call["heads"] = kwargs["heads"]
    with pytest.raises(ValueError, match=message):
        m.apply(variables, images, **call)


# ----------------------------------------------------------------------------- training


@pytest.mark.slow
def test_forward_backward_finite_with_all_heads():
    from falcon_jax.models.esm_losses import esm_loss

    cfg = small_config(point_head=True, depth=1, dpt_layers=(0, 0, 0, 0))
    m = EmbodiedSpatialModel(cfg)
    variables = random_params(cfg, seed=2)
    rng = np.random.default_rng(5)
    images, depth, mask, ext, intr = random_inputs(rng, 1, 2, 28, 28)
    dframes, cframes = sample_condition_masks(jax.random.PRNGKey(0), 1, 2)
    batch = dict(
        depth=jnp.asarray(depth),
        point_mask=jnp.asarray(mask > 0),
        extrinsics=jnp.asarray(ext),
        intrinsics=jnp.asarray(intr),
    )

    def loss_fn(params):
        cond = conditioning(depth, mask, ext, intr, dframes, cframes)
        out = m.apply({"params": params}, images, heads=HEADS, train=True, **cond)
        losses = esm_loss(out, batch)
        return losses["objective"], losses

    (loss, losses), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(variables["params"])
    assert np.isfinite(float(loss)) and float(loss) > 0
    assert {
        "loss_camera",
        "loss_conf_depth",
        "loss_reg_depth",
        "loss_grad_depth",
        "loss_conf_point",
    } <= set(losses)
    leaves = jax.tree_util.tree_leaves_with_path(jax.device_get(grads))  # host: no per-leaf compile
    assert all(np.isfinite(g).all() for _, g in leaves)
    norms = {jax.tree_util.keystr(p): float(np.abs(g).max()) for p, g in leaves}
    # The whole ESM trains: DINO, aggregator blocks and all three heads receive gradient.
    for part in ("'patch_embed'", "'aa_layers'", "'camera_head'", "'depth_head'", "'point_head'"):
        assert max(v for k, v in norms.items() if part in k) > 0, part


def test_bfloat16_policy_with_remat(model):
    """bf16 matmuls, float32 residual stream / LayerNorm / heads: outputs float32, ~1e-2 from float32."""
    cfg, _, variables, _, run_plain = model
    m16 = EmbodiedSpatialModel(small_config(dtype="bfloat16", remat=True))
    images = random_inputs(np.random.default_rng(6), 2, 3, 28, 42)[0]
    out16 = jax.jit(lambda v, x: m16.apply(v, x, heads=("camera",)))(variables, images)
    ref = run_plain(variables, images)
    for k in ("spatial_tokens", "pose_enc"):
        assert out16[k].dtype == jnp.float32
        a, b = np.asarray(ref[k]), np.asarray(out16[k])
        assert np.all(np.isfinite(b))
        assert np.abs(a - b).max() / np.abs(a).max() < 5e-2


def test_point_head_is_the_dpt_output_under_inverse_log_against_float64():
    """The point head = the DPT head's 3 value channels through sign(x)·(e^|x| − 1) and the
    confidence 1 + e^c, checked in float64 NumPy: the same DPT under the depth head's ``exp``
    activation exposes the pre-activation (its log), so one parameter tree serves both."""
    from falcon_jax.models.esm.dpt_head import DPTHead, inverse_log

    cfg = small_config(point_head=True)
    b, s, (h, w) = 1, 2, (28, 42)
    tokens = cfg.num_special_tokens + (h // 14) * (w // 14)
    rng = np.random.default_rng(0)
    layers = [
        jnp.asarray(rng.standard_normal((b, s, tokens, 2 * cfg.embed_dim)), jnp.float32)
        for _ in range(4)
    ]
    points_head = DPTHead(cfg, output_dim=4, activation="inv_log")
    params = points_head.init(jax.random.PRNGKey(1), layers, (h, w))
    pts, conf = points_head.apply(params, layers, (h, w))
    exp_vals, exp_conf = DPTHead(cfg, output_dim=4, activation="exp").apply(params, layers, (h, w))
    assert pts.shape == (b, s, h, w, 3) and conf.shape == (b, s, h, w)
    raw = np.log(np.asarray(exp_vals, np.float64))  # the pre-activation values
    assert np.abs(raw).max() > 0.05  # a real spread of signs and magnitudes
    assert (raw < 0).any() and (raw > 0).any()
    want = np.sign(raw) * np.expm1(np.abs(raw))
    np.testing.assert_allclose(np.asarray(pts, np.float64), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(conf), np.asarray(exp_conf))
    # the activation alone, float64 reference, incl. the exponent clamp far out
    x = np.array([-3.0, -0.5, 0.0, 0.25, 2.0, 200.0], np.float32)
    got = np.asarray(inverse_log(jnp.asarray(x)), np.float64)
    np.testing.assert_allclose(got[:5], np.sign(x[:5]) * np.expm1(np.abs(x[:5])), rtol=1e-6)
    assert np.isfinite(got[5]) and got[5] > 1e30


def test_validator_and_config_helpers_name_what_is_wrong():
    """The input validator refuses a misspelt conditioning name; the dtype and HF helpers name
    their bad argument and map the config's own fields."""
    cfg = small_config(dtype="bfloat16", head_dtype="float32", param_dtype="float32")
    images = np.zeros((1, 2, 28, 28, 3), np.float32)
    with pytest.raises(TypeError, match=r"unknown inputs \['dpeth'\]"):
        validate_esm_inputs(cfg, images, dpeth=np.ones((1, 2, 28, 28), np.float32))
    assert cfg.dtypes("trunk") == (jnp.bfloat16, jnp.float32)
    assert cfg.dtypes("head") == (jnp.float32, jnp.float32)
    with pytest.raises(ValueError, match=r"part must be 'trunk' or 'head', got 'heads'"):
        cfg.dtypes("heads")
    hf = cfg.dino_to_hf()
    assert (hf["hidden_size"], hf["num_hidden_layers"], hf["num_attention_heads"]) == (
        cfg.embed_dim,
        cfg.dino_depth,
        cfg.dino_num_heads,
    )
    assert hf["num_register_tokens"] == cfg.dino_num_register_tokens and hf["mlp_ratio"] == 4
