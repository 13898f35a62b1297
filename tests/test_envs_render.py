"""Rendering: depth against mjx.ray, camera parameters against known points, schema, visuals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from falcon_jax.envs import env as E
from falcon_jax.envs import render as R
from falcon_jax.envs import video


@pytest.fixture(scope="module")
def env():
    return E.make_env(E.EnvConfig(resolution=56, render=True))


@pytest.fixture(scope="module")
def state(env):
    return jax.jit(env.reset)(jax.random.PRNGKey(5), 1, 0)  # pick_place, default


def test_observation_schema(env, state):
    obs = state.obs
    h = w = env.config.resolution
    expect = {
        "image": ((h, w, 3), np.uint8),
        "wrist_image": ((h, w, 3), np.uint8),
        "depth": ((h, w), np.float32),
        "depth_mask": ((h, w), np.bool_),
        "intrinsics": ((3, 3), np.float32),
        "extrinsics": ((3, 4), np.float32),
        "state": ((8,), np.float32),
    }
    assert set(obs) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert obs[k].shape == shape and obs[k].dtype == dtype, k
    mask = np.asarray(obs["depth_mask"])
    depth = np.asarray(obs["depth"])
    assert mask.mean() > 0.9 and np.all(depth[mask] > 0.2) and np.all(depth[~mask] == 0)
    assert np.asarray(obs["image"]).std() > 10 and np.asarray(obs["wrist_image"]).std() > 5


def test_depth_matches_mjx_ray(env, state):
    """Rendered depth == mjx.ray distance × cos(angle to the optical axis), per pixel."""
    k = env.side_intrinsics
    extr = np.asarray(state.episode.extrinsics)
    rot, trans = extr[:, :3], extr[:, 3]
    cam = -rot.T @ trans
    rays = R.pixel_rays(k, 56, 56)
    rng = np.random.default_rng(0)
    pix = rng.choice(56 * 56, 64, replace=False)
    dirs = rays[pix] / np.linalg.norm(rays[pix], axis=-1, keepdims=True)
    world_dirs = dirs @ rot
    m = env._model(state.episode)
    # mjx.ray sees collision and visual geoms alike; exclude collision-only geoms (group 1).
    ray = jax.jit(
        jax.vmap(
            lambda v: mjx.ray(m, state.data, jnp.asarray(cam), v, geomgroup=(1, 0, 1, 0, 0, 0))
        )
    )
    dist, gid = ray(jnp.asarray(world_dirs, jnp.float32))
    dist, gid = np.asarray(dist), np.asarray(gid)
    depth = np.asarray(state.obs["depth"]).reshape(-1)[pix]
    mask = np.asarray(state.obs["depth_mask"]).reshape(-1)[pix]
    hit = gid >= 0
    assert hit.sum() > 40
    np.testing.assert_array_equal(mask[hit], True)
    np.testing.assert_allclose(depth[hit], dist[hit] * dirs[hit, 2], rtol=1e-4, atol=1e-4)


def test_camera_parameters_project_known_points(env, state):
    """A known 3-D point (an object's top-face centre) lands on a pixel whose depth and colour
    belong to that object; the table plane back-projects to z = 0."""
    k = np.asarray(state.obs["intrinsics"], np.float64)
    extr = np.asarray(state.obs["extrinsics"], np.float64)
    ep = state.episode
    a = int(ep.obj_a)
    top = np.asarray(state.data.xpos[env.index.obj_body[a]], np.float64) + [
        0,
        0,
        float(ep.obj_half[a, 2]),
    ]
    uv, z = R.project(jnp.asarray(top), jnp.asarray(k), jnp.asarray(extr))
    u, v = (int(round(float(c))) for c in uv)
    assert 0 <= u < 56 and 0 <= v < 56
    depth = np.asarray(state.obs["depth"])
    assert depth[v, u] == pytest.approx(float(z), abs=0.01)
    rgb = np.asarray(state.obs["image"])[v, u] / 255.0
    albedo = np.asarray(ep.geom_rgba[env.index.obj_visual_geom[a], :3])
    # shading scales the albedo: same chromaticity
    cos = rgb @ albedo / (np.linalg.norm(rgb) * np.linalg.norm(albedo) + 1e-9)
    assert cos > 0.97
    # OpenCV convention: the camera centre maps to depth 0 and the extrinsics are a rotation
    rot = extr[:, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-5)
    # back-project the bottom-row pixels onto known planes
    mask = np.asarray(state.obs["depth_mask"])
    vv, uu = np.nonzero(mask)
    sel = vv == vv.max()
    pts_cam = (
        np.stack(
            [(uu[sel] - k[0, 2]) / k[0, 0], (vv[sel] - k[1, 2]) / k[1, 1], np.ones(sel.sum())], -1
        )
        * depth[vv[sel], uu[sel]][:, None]
    )
    pts = (pts_cam - extr[:, 3]) @ rot
    # the bottom row sees the table top (z = 0), the floor (z = -0.75) and two table legs
    on_plane = (np.abs(pts[:, 2]) < 2e-3) | (np.abs(pts[:, 2] + 0.75) < 2e-3)
    assert on_plane.mean() > 0.75 and on_plane.sum() > 30


def test_visuals(env, state, tmp_path):
    frames = np.stack([np.asarray(state.obs["image"])] * 3)
    obs = jax.tree_util.tree_map(lambda x: np.stack([np.asarray(x)] * 3), state.obs)
    gif = video.save_video(video.side_by_side(obs, upscale=2), str(tmp_path / "roll.gif"))
    assert gif.endswith(".gif") and (tmp_path / "roll.gif").stat().st_size > 1000
    png = video.contact_sheet(obs, str(tmp_path / "sheet.png"), title="test")
    assert (tmp_path / "sheet.png").stat().st_size > 5000 and png.endswith(".png")
    with pytest.raises(ValueError, match="frames must be"):
        video.save_video(frames[..., 0], str(tmp_path / "bad.gif"))
