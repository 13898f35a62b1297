"""Batched ray-cast renderer in pure JAX: RGB, metric depth and validity for the tabletop scene.

Why not ``mjx.render``: it needs the Warp implementation for *both* model and data and a render
context sized for a fixed number of worlds, so it cannot share a jit with the JAX (``impl="jax"``)
physics that CPU tests and the demo run, and every batch size needs its own context. The scene is
made of boxes, spheres, capsules and planes only, so exact analytic ray casting (the same
intersections ``mjx.ray`` computes, plus the surface normal it does not return) is cheap, runs
anywhere XLA runs, vmaps over worlds, and fuses with the policy in one jitted loop. Measurements
are in docs/envs.md; ``tests/test_envs_render.py`` checks the depth against ``mjx.ray``.

Conventions (docs/design.md): OpenCV pinhole camera (x right, y down, z forward), pixel (u, v)
has its centre at the continuous image coordinate (u, v), so the principal point of a centred
camera is ((W - 1) / 2, (H - 1) / 2). ``depth`` is the z coordinate in the camera frame (metres),
``depth_mask`` is False where the ray leaves the scene.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_EPS = 1e-6
_INF = 1e9
FAR = 6.0  # rays that travel farther than this count as background (invalid depth)

# Light: a distant sun from above the front right, a soft ambient term and a camera-side fill.
_SUN_DIR = np.array([0.35, 0.45, 0.82]) / np.linalg.norm([0.35, 0.45, 0.82])  # towards the sun
_AMBIENT = 0.38
_DIFFUSE = 0.62
_BACKGROUND = np.array([0.80, 0.82, 0.85])


@dataclasses.dataclass(frozen=True)
class GeomTable:
    """Static description of the geoms the cameras can see, grouped by primitive type.

    Each ``*_ids`` is a tuple of model geom ids; ``order`` concatenates them in the order the
    renderer reports hits (an index into ``order`` is what ``cast`` returns as ``hit``).
    """

    box_ids: tuple[int, ...]
    sphere_ids: tuple[int, ...]
    capsule_ids: tuple[int, ...]
    plane_ids: tuple[int, ...]

    @property
    def order(self) -> np.ndarray:
        return np.array(
            self.box_ids + self.sphere_ids + self.capsule_ids + self.plane_ids, np.int32
        )

    @classmethod
    def from_model(cls, m: mujoco.MjModel, groups=(0, 2)) -> GeomTable:
        keep = np.isin(m.geom_group, groups) & (m.geom_rgba[:, 3] > 0)
        ids = {
            t: tuple(int(i) for i in np.nonzero(keep & (m.geom_type == t))[0])
            for t in (
                mujoco.mjtGeom.mjGEOM_BOX,
                mujoco.mjtGeom.mjGEOM_SPHERE,
                mujoco.mjtGeom.mjGEOM_CAPSULE,
                mujoco.mjtGeom.mjGEOM_PLANE,
            )
        }
        other = keep & ~np.isin(m.geom_type, list(ids))
        if other.any():
            raise ValueError(
                f"renderer supports box/sphere/capsule/plane geoms; got types "
                f"{sorted(set(m.geom_type[other].tolist()))} for geoms {np.nonzero(other)[0]}"
            )
        return cls(
            ids[mujoco.mjtGeom.mjGEOM_BOX],
            ids[mujoco.mjtGeom.mjGEOM_SPHERE],
            ids[mujoco.mjtGeom.mjGEOM_CAPSULE],
            ids[mujoco.mjtGeom.mjGEOM_PLANE],
        )


# --- camera geometry --------------------------------------------------------------------------


def intrinsics(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """(3, 3) pixel intrinsics of a MuJoCo camera with vertical field of view ``fovy_deg``."""
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2)
    return np.array(
        [[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]], np.float32
    )


# MuJoCo cameras look along -z with y up; OpenCV cameras look along +z with y down.
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0]).astype(np.float32)


def extrinsics_from_mujoco(cam_pos: jax.Array, cam_xmat: jax.Array) -> jax.Array:
    """World→camera OpenCV ``[R | t]`` (3, 4) from a MuJoCo camera position and frame (3, 3)."""
    rot = (cam_xmat @ _MJ_TO_CV).T  # world→camera
    return jnp.concatenate([rot, -(rot @ cam_pos)[:, None]], axis=1)


def pixel_rays(k: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H·W, 3) unnormalised ray directions in the OpenCV camera frame, z = 1."""
    v, u = np.meshgrid(
        np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij"
    )
    x = (u - k[0, 2]) / k[0, 0]
    y = (v - k[1, 2]) / k[1, 1]
    return np.stack([x, y, np.ones_like(x)], -1).reshape(-1, 3).astype(np.float32)


def project(points: jax.Array, k: jax.Array, extr: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Projects world points (..., 3) to pixels (..., 2) and returns them with camera depth (...)."""
    cam = points @ extr[:, :3].T + extr[:, 3]
    uv = cam[..., :2] / cam[..., 2:3] * jnp.array([k[0, 0], k[1, 1]]) + jnp.array(
        [k[0, 2], k[1, 2]]
    )
    return uv, cam[..., 2]


# --- ray–primitive intersections (all broadcast over rays R and geoms G) ------------------------


def _to_local(origin, dirs, pos, mat):
    """origin (R|1, 3), dirs (R, 3), pos (G, 3), mat (G, 3, 3) → local (R|1, G, 3), (R, G, 3)."""
    lo = jnp.einsum("gji,rgj->rgi", mat, origin[:, None, :] - pos[None])
    ld = jnp.einsum("gji,rj->rgi", mat, dirs)
    return lo, ld


def _box_hits(lo, ld, half):
    """Slab test. Returns t (R, G) (≥ 0 or _INF) and the local normal (R, G, 3)."""
    inv = 1.0 / jnp.where(jnp.abs(ld) < _EPS, jnp.where(ld < 0, -_EPS, _EPS), ld)
    t1 = (-half[None] - lo) * inv
    t2 = (half[None] - lo) * inv
    tnear_ax = jnp.minimum(t1, t2)
    tnear = tnear_ax.max(-1)
    tfar = jnp.maximum(t1, t2).min(-1)
    hit = (tnear <= tfar) & (tnear > _EPS)
    axis = jnp.argmax(tnear_ax, -1)
    onehot = jax.nn.one_hot(axis, 3, dtype=ld.dtype)
    normal = -onehot * jnp.sign(ld)
    return jnp.where(hit, tnear, _INF), normal


def _sphere_hits(lo, ld, radius):
    b = (lo * ld).sum(-1)
    a = (ld * ld).sum(-1)
    c = (lo * lo).sum(-1) - radius[None] ** 2
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    hit = (disc >= 0) & (t > _EPS)
    p = lo + t[..., None] * ld
    return jnp.where(hit, t, _INF), p / radius[None, :, None]


def _capsule_hits(lo, ld, radius, half_len):
    """Capsule along local z: cylinder |xy| = r for |z| ≤ h, spheres of radius r at z = ±h."""
    r = radius[None]
    h = half_len[None]
    a = (ld[..., :2] ** 2).sum(-1)
    b = (lo[..., :2] * ld[..., :2]).sum(-1)
    c = (lo[..., :2] ** 2).sum(-1) - r * r
    disc = b * b - a * c
    tc = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, _EPS)
    zc = lo[..., 2] + tc * ld[..., 2]
    cyl_ok = (disc >= 0) & (a > _EPS) & (tc > _EPS) & (jnp.abs(zc) <= h)
    t_best = jnp.where(cyl_ok, tc, _INF)
    for sign in (1.0, -1.0):
        lc = lo - jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), sign * h], -1)
        bs = (lc * ld).sum(-1)
        aa = (ld * ld).sum(-1)
        cs = (lc * lc).sum(-1) - r * r
        ds = bs * bs - aa * cs
        ts = (-bs - jnp.sqrt(jnp.maximum(ds, 0.0))) / aa
        zs = lo[..., 2] + ts * ld[..., 2]
        ok = (ds >= 0) & (ts > _EPS) & (sign * zs >= h)
        t_best = jnp.where(ok & (ts < t_best), ts, t_best)
    p = lo + jnp.minimum(t_best, 10.0)[..., None] * ld
    axis_pt = jnp.clip(p[..., 2], -h, h)
    n = p - jnp.stack([jnp.zeros_like(axis_pt), jnp.zeros_like(axis_pt), axis_pt], -1)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), _EPS)
    return t_best, n


def _plane_hits(lo, ld):
    t = -lo[..., 2] / jnp.where(jnp.abs(ld[..., 2]) < _EPS, -_EPS, ld[..., 2])
    hit = (ld[..., 2] < 0) & (t > _EPS)
    n = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], ld.dtype), ld.shape)
    return jnp.where(hit, t, _INF), n


def cast(table: GeomTable, geom_xpos, geom_xmat, geom_size, origin, dirs):
    """Closest hit of each ray.

    Args:
      table: which geoms to test.
      geom_xpos, geom_xmat, geom_size: (ngeom, 3), (ngeom, 3, 3), (ngeom, 3) world poses and sizes.
      origin: (3,) shared ray origin or (R, 3) one per ray.
      dirs: (R, 3) unit directions in the world frame.

    Returns:
      t (R,) distance along the ray (``_INF`` where nothing is hit), hit (R,) index into
      ``table.order``, normal (R, 3) unit world normal at the hit.
    """
    origin = origin.reshape(-1, 3)
    ts, normals = [], []
    xmat = geom_xmat.reshape(-1, 3, 3)
    for ids, kind in (
        (table.box_ids, "box"),
        (table.sphere_ids, "sphere"),
        (table.capsule_ids, "capsule"),
        (table.plane_ids, "plane"),
    ):
        if not ids:
            continue
        ids_a = np.array(ids)
        mat = xmat[ids_a]
        lo, ld = _to_local(origin, dirs, geom_xpos[ids_a], mat)
        size = geom_size[ids_a]
        if kind == "box":
            t, n = _box_hits(lo, ld, size)
        elif kind == "sphere":
            t, n = _sphere_hits(lo, ld, size[:, 0])
        elif kind == "capsule":
            t, n = _capsule_hits(lo, ld, size[:, 0], size[:, 1])
        else:
            t, n = _plane_hits(lo, ld)
        ts.append(t)
        normals.append(jnp.einsum("gij,rgj->rgi", mat, n))  # local → world
    t_all = jnp.concatenate(ts, axis=1)
    n_all = jnp.concatenate(normals, axis=1)
    hit = jnp.argmin(t_all, axis=1)
    t = jnp.take_along_axis(t_all, hit[:, None], axis=1)[:, 0]
    normal = jnp.take_along_axis(n_all, hit[:, None, None], axis=1)[:, 0]
    return t, hit, normal


def _any_hit(table: GeomTable, geom_xpos, geom_xmat, geom_size, origins, dirs, max_t):
    """Whether each ray (origins (R, 3), dirs (R, 3)) hits any geom before ``max_t``."""
    t, _, _ = cast(table, geom_xpos, geom_xmat, geom_size, origins, dirs)
    return t < max_t


# --- shading ---------------------------------------------------------------------------------


def _table_texture(xy: jax.Array, table_id: jax.Array) -> jax.Array:
    """Procedural table-top colours (R, 3). 0: light wood, 1: dark blue checked cloth,
    2: green felt with a coarse grid, 3: grey marble-like stripes."""
    x, y = xy[:, 0], xy[:, 1]
    grain = 0.5 + 0.5 * jnp.sin(y * 90.0 + 2.0 * jnp.sin(x * 13.0) + 0.7 * jnp.sin(y * 7.0))
    wood = jnp.array([0.66, 0.50, 0.34]) * (0.88 + 0.14 * grain[:, None])
    check = ((jnp.floor(x / 0.05) + jnp.floor(y / 0.05)) % 2)[:, None]
    cloth = jnp.array([0.16, 0.22, 0.42]) * (0.85 + 0.2 * check)
    grid = (jnp.abs(jnp.mod(x, 0.1) - 0.05) < 0.003) | (jnp.abs(jnp.mod(y, 0.1) - 0.05) < 0.003)
    felt = jnp.where(grid[:, None], jnp.array([0.75, 0.8, 0.7]), jnp.array([0.22, 0.45, 0.25]))
    vein = 0.5 + 0.5 * jnp.sin(x * 40.0 + y * 25.0 + 3.0 * jnp.sin(y * 11.0))
    marble = jnp.array([0.72, 0.72, 0.74]) * (0.9 + 0.12 * vein[:, None])
    return jnp.stack([wood, cloth, felt, marble])[table_id]


N_TABLE_TEXTURES = 4


@dataclasses.dataclass(frozen=True)
class Camera:
    """One camera's static image settings."""

    height: int
    width: int
    fovy: float
    depth: bool = True  # compute depth / mask (the wrist camera skips them)
    shadows: bool = True

    @property
    def k(self) -> np.ndarray:
        return intrinsics(self.height, self.width, self.fovy)


def render_camera(
    table: GeomTable,
    cam: Camera,
    extr: jax.Array,
    geom_xpos,
    geom_xmat,
    geom_size,
    geom_rgba,
    *,
    table_geom: int,
    table_id: jax.Array,
    emissive_geom: int,
    emissive: jax.Array,
):
    """Renders one camera of one world.

    Args:
      table: visible geoms; cam: resolution and field of view; extr: (3, 4) world→camera OpenCV.
      geom_xpos (ngeom, 3), geom_xmat (ngeom, 3, 3) or (ngeom, 9), geom_size (ngeom, 3),
      geom_rgba (ngeom, 4): per-world geometry and colours.
      table_geom / table_id: which geom carries the procedural table texture, and which texture.
      emissive_geom / emissive: a geom drawn unshaded (the lamp) when ``emissive`` is True.

    Returns:
      rgb (H, W, 3) uint8, depth (H, W) float32 (metres, z in the camera frame; 0 where invalid),
      mask (H, W) bool.
    """
    rot, trans = extr[:, :3], extr[:, 3]
    cam_pos = -rot.T @ trans
    rays_cam = jnp.asarray(pixel_rays(cam.k, cam.height, cam.width))
    z_per_t = 1.0 / jnp.linalg.norm(rays_cam, axis=-1)  # depth per unit distance along the ray
    dirs = (rays_cam * z_per_t[:, None]) @ rot  # camera → world (R^T applied row-wise)
    t, hit, normal = cast(table, geom_xpos, geom_xmat, geom_size, cam_pos, dirs)
    valid = t < FAR
    order = jnp.asarray(table.order)
    gid = order[hit]
    point = cam_pos[None] + t[:, None] * dirs
    # Face the normal towards the camera (planes and boxes seen from inside stay lit).
    normal = jnp.where(((normal * dirs).sum(-1) > 0)[:, None], -normal, normal)
    albedo = geom_rgba[gid, :3]
    albedo = jnp.where((gid == table_geom)[:, None], _table_texture(point[:, :2], table_id), albedo)
    sun = jnp.asarray(_SUN_DIR, jnp.float32)
    lambert = jnp.maximum((normal * sun).sum(-1), 0.0)
    if cam.shadows:
        shadow_origin = point + 2e-3 * normal
        lit = ~_any_hit(
            table,
            geom_xpos,
            geom_xmat,
            geom_size,
            shadow_origin,
            jnp.broadcast_to(sun, dirs.shape),
            FAR,
        )
        lambert = lambert * jnp.where(lit, 1.0, 0.25)
    fill = 0.12 * jnp.maximum(-(normal * dirs).sum(-1), 0.0)  # camera-side fill light
    color = albedo * (_AMBIENT + _DIFFUSE * lambert + fill)[:, None]
    glow = emissive & (gid == emissive_geom)
    color = jnp.where(glow[:, None], geom_rgba[gid, :3], color)
    color = jnp.where(valid[:, None], color, jnp.asarray(_BACKGROUND, jnp.float32))
    rgb = jnp.clip(color * 255.0 + 0.5, 0, 255).astype(jnp.uint8).reshape(cam.height, cam.width, 3)
    if not cam.depth:
        return rgb, None, None
    depth = jnp.where(valid, t * z_per_t, 0.0).astype(jnp.float32).reshape(cam.height, cam.width)
    return rgb, depth, valid.reshape(cam.height, cam.width)
