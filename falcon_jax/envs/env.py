"""The MJX tabletop environment: pure ``reset`` / ``step`` over a pytree ``State``.

Follows MuJoCo Playground's contract (docs/envs.md): functions of a single world, batched with
``jax.vmap``, whole rollouts under ``jax.jit`` / ``lax.scan``; the RNG lives in ``state.info``.
Task, variation and instruction are traced integers, so one compiled ``reset`` serves a batch that
mixes them, and ``set_subtask`` switches the active subtask mid-episode (long-horizon chains).

Action (7,): delta TCP position (x, y, z) × ``POS_SCALE`` m, delta roll-pitch-yaw × ``ROT_SCALE``
rad (each in [-1, 1], clipped), gripper > 0 open / ≤ 0 close (−1 close, +1 open by convention).
Control at 10 Hz (``CONTROL_DT``) with ``n_substeps`` physics steps of ``SIM_DT``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from falcon_jax.envs import chains as C
from falcon_jax.envs import registry as G
from falcon_jax.envs import render as R
from falcon_jax.envs import scene as S
from falcon_jax.envs import tasks as T
from falcon_jax.envs.success import SceneView, SubtaskObjects

POS_SCALE = 0.025  # metres per unit action (0.25 m/s at 10 Hz)
ROT_SCALE = 0.15  # radians per unit action
N_OBJ = S.N_BLOCKS + S.N_CANS

# Error bits of ``state.info["error"]`` (set inside jit; the eager API raises instead).
ERR_NAN_ACTION = 1
ERR_BAD_TASK = 2
ERR_BAD_VARIATION = 4
ERR_NAN_STATE = 8
ERROR_NAMES = {
    ERR_NAN_ACTION: "non-finite action",
    ERR_BAD_TASK: "task id out of range",
    ERR_BAD_VARIATION: "variation id out of range",
    ERR_NAN_STATE: "simulation state became non-finite",
}

CHAIN_LEN = C.CHAIN_LEN


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment settings.

    resolution: side and wrist image height = width (multiple of 14; 224 at full size, 56 or 84 for
    the CPU demo). render: produce images (False: proprio / camera parameters only, for fast
    expert rollouts). shadows: cast shadow rays (one extra ray per pixel). wrist_shadows: the same
    for the wrist camera. n_substeps: physics steps per 10 Hz control step.
    """

    resolution: int = 224
    render: bool = True
    shadows: bool = True
    wrist_shadows: bool = False
    n_substeps: int = 5

    def __post_init__(self):
        if self.resolution <= 0 or self.resolution % 14:
            raise ValueError(
                f"EnvConfig.resolution must be a positive multiple of 14, got {self.resolution}"
            )
        if self.n_substeps < 1:
            raise ValueError(f"EnvConfig.n_substeps must be >= 1, got {self.n_substeps}")
        if abs(self.n_substeps * S.SIM_DT - S.CONTROL_DT) > 1e-9:
            raise ValueError(
                f"EnvConfig.n_substeps * SIM_DT must equal CONTROL_DT = {S.CONTROL_DT} s "
                f"(10 Hz control), got {self.n_substeps} × {S.SIM_DT}"
            )

    @classmethod
    def full(cls) -> EnvConfig:
        return cls(resolution=224)

    @classmethod
    def tiny(cls) -> EnvConfig:
        return cls(resolution=56)

    @classmethod
    def from_dict(cls, d: dict) -> EnvConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(
                f"unknown EnvConfig keys {unknown}; expected a subset of {sorted(names)}"
            )
        return cls(**d)


@struct.dataclass
class Episode:
    """Per-episode constants and the active subtask (all arrays, so batches can mix them)."""

    task: jax.Array  # () int32
    variation: jax.Array  # () int32
    instruction: jax.Array  # () int32, index into env.instructions
    paraphrase: jax.Array  # () int32
    obj_a: jax.Array  # () int32 slot of the manipulated object (-1: none)
    obj_b: jax.Array  # () int32 reference slot (stack / move_near) (-1: none)
    plate: jax.Array  # () int32 target cloth (pick_place) (-1: none)
    desc: jax.Array  # (N_OBJ,) int32 colour * N_KINDS + kind of every slot
    active: jax.Array  # (N_OBJ,) bool slot is on the table
    obj_half: jax.Array  # (N_OBJ, 3) collision half extents
    plate_color: jax.Array  # (N_PLATES,) int32
    plate_active: jax.Array  # (N_PLATES,) bool
    geom_size: jax.Array  # (ngeom, 3) per-episode geom sizes (object scale, pedestal)
    geom_rgba: jax.Array  # (ngeom, 4) per-episode colours
    table: jax.Array  # () int32 table texture
    extrinsics: jax.Array  # (3, 4) side camera, world→camera OpenCV
    time_limit: jax.Array  # () int32 control steps for the active subtask
    axes: jax.Array  # (8,) float32 variation axis values (tasks.Variation.as_array order)


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    episode: Episode
    info: dict[str, Any]
    metrics: dict[str, jax.Array]


def _yaw_quat(yaw):
    return jnp.stack(
        [jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1
    )


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _quat_to_mat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            jnp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            jnp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _small_rotation(axis_angle):
    """Rotation matrix of a small axis-angle vector (3,) (Rodrigues)."""
    theta = jnp.linalg.norm(axis_angle) + 1e-12
    k = axis_angle / theta
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return jnp.eye(3) + jnp.sin(theta) * kx + (1 - jnp.cos(theta)) * kx @ kx


class TabletopEnv:
    """The suite's environment. Construct with :func:`make_env` (cached per config).

    Public attributes: ``registry`` (the task families, ``registry.Registry``), ``task_names``,
    ``variation_names``, ``instructions`` (tuple of str), ``held_out_instruction`` (bool numpy
    array over instruction ids), ``config``, ``mj_model``, ``mjx_model``, ``index`` (scene ids),
    ``side_intrinsics`` (3, 3).

    Everything task-specific comes from ``registry`` (default: ``registry.default_registry()``),
    as per-task arrays indexed by the traced task id, in registry order.
    """

    def __init__(self, config: EnvConfig = EnvConfig(), registry: G.Registry | None = None):
        self.config = config
        self.registry = reg = registry if registry is not None else G.default_registry()
        self.index = S.build()
        m = self.index.model
        self.mj_model = m
        self.mjx_model = mjx.put_model(m, impl="jax")
        self._data0 = mjx.make_data(self.mjx_model)
        self.task_names = reg.names
        self.variation_names = T.VARIATION_NAMES
        self.instructions, index, held = reg.instruction_tables
        self.held_out_instruction = held
        self._instr_index = jnp.asarray(index)
        self._variation_table = jnp.asarray(T.VARIATION_TABLE)
        self._time_limits = jnp.asarray(reg.table(lambda t: t.time_limit, np.int32))
        self._geoms = R.GeomTable.from_model(m)
        res = config.resolution
        self.side_camera = R.Camera(res, res, S.SIDE_CAM_FOVY, depth=True, shadows=config.shadows)
        self.wrist_camera = R.Camera(
            res, res, S.WRIST_CAM_FOVY, depth=False, shadows=config.wrist_shadows
        )
        self.side_intrinsics = self.side_camera.k
        cam_xmat = np.zeros(9)
        mujoco.mju_quat2Mat(cam_xmat, m.cam_quat[self.index.side_cam])
        self._side_pos0 = np.asarray(m.cam_pos[self.index.side_cam], np.float32)
        self._side_mat0 = cam_xmat.reshape(3, 3).astype(np.float32)
        wrist_mat = np.zeros(9)
        mujoco.mju_quat2Mat(wrist_mat, m.cam_quat[self.index.wrist_cam])
        self._wrist_local = (
            np.asarray(m.cam_pos[self.index.wrist_cam], np.float32),
            wrist_mat.reshape(3, 3).astype(np.float32),
        )
        self._hand_body = m.body("hand").id
        # Static per-kind geometry (half extents at scale 1) for box slots and can slots.
        self._kind_half = jnp.array(
            [
                (S.BLOCK_HALF,) * 3,
                (S.CAN_CORE_HALF, S.CAN_CORE_HALF, S.CAN_HALF_HEIGHT),
                (0.032, 0.016, 0.016),  # brick
                (0.0165, 0.0165, 0.066),  # bottle
            ],
            jnp.float32,
        )
        self._kind_radius = jnp.array([0.0, S.CAN_RADIUS, 0.0, 0.021], jnp.float32)
        self._a_kinds = jnp.asarray(reg.table(lambda t: (list(t.a_kinds) + [-1, -1])[:2], np.int32))
        self._b_arg = jnp.asarray(reg.table(lambda t: G.B_ARGS.index(t.b_arg), np.int32))
        # Placement tables (registry.Placement), indexed by the traced task id in _reset.
        self._uses_cloths = jnp.asarray(reg.table(lambda t: t.b_arg == "cloth", bool))
        self._push_dir = jnp.asarray(reg.table(lambda t: t.placement.push_dir, np.float32))
        self._a_y_range = jnp.asarray(reg.table(lambda t: t.placement.a_y_range, np.float32))
        self._b_min_distance = jnp.asarray(
            reg.table(lambda t: t.placement.b_min_distance, np.float32)
        )
        self._drawer_random = jnp.asarray(
            reg.table(lambda t: t.placement.drawer_opening is not None, bool)
        )
        self._drawer_range = jnp.asarray(
            reg.table(lambda t: t.placement.drawer_opening or (0.0, 0.0), np.float32)
        )
        self._light_fixed = jnp.asarray(reg.table(lambda t: t.placement.light is not None, bool))
        self._light_start = jnp.asarray(reg.table(lambda t: bool(t.placement.light), bool))

    # ------------------------------------------------------------------ public helpers
    @property
    def action_size(self) -> int:
        return 7

    def task_id(self, task) -> int:
        return self.registry.task_id(task)

    def variation_id(self, variation) -> int:
        return T.variation_id(variation)

    def error_message(self, error: int) -> str:
        """Human-readable text for an ``info["error"]`` bitmask ('' when 0)."""
        return "; ".join(msg for bit, msg in ERROR_NAMES.items() if int(error) & bit)

    def check(self, state: State) -> None:
        """Raises ValueError if any world of a (batched) state carries an error flag."""
        err = np.asarray(state.info["error"])
        if err.any():
            bad = np.nonzero(err.reshape(-1))[0]
            raise ValueError(
                f"environment error in worlds {bad.tolist()}: "
                f"{self.error_message(int(np.bitwise_or.reduce(err.reshape(-1))))}"
            )

    def _model(self, episode: Episode) -> mjx.Model:
        # Object scale and pedestal height are per-episode: swap the sizes (and the bounding radii the
        # broad phase uses) into the shared model. Under vmap these leaves become batched.
        size = episode.geom_size
        rbound = jnp.linalg.norm(size, axis=-1)
        static_rbound = jnp.asarray(self.mj_model.geom_rbound)
        dyn = np.zeros(self.mj_model.ngeom, bool)
        dyn[self.index.obj_geom] = True
        dyn[self.index.pedestal_geom] = True
        rbound = jnp.where(jnp.asarray(dyn), rbound, static_rbound)
        # Inactive (parked) slots float with their weight compensated, so they rest without contacts.
        gravcomp = (
            jnp.asarray(self.mj_model.body_gravcomp, jnp.float32)
            .at[self.index.obj_body]
            .set(jnp.where(episode.active, 0.0, 1.0))
        )
        return self.mjx_model.replace(geom_size=size, geom_rbound=rbound, body_gravcomp=gravcomp)

    # ------------------------------------------------------------------ reset
    def reset(self, rng: jax.Array, task=0, variation=0, paraphrase=-1) -> State:
        """Starts an episode of ``task`` under ``variation``.

        Args:
          rng: PRNG key. task / variation: names or ids (ints may be traced). paraphrase: template
            index 0–5 to force one (-1: random within the variation's paraphrase set).
        Returns:
          the first State (observation rendered when ``config.render``).
        """
        n_tasks = self.registry.n
        if isinstance(task, str) or _is_concrete(task):
            task = self.registry.task_id(task)
        if isinstance(variation, str) or _is_concrete(variation):
            variation = T.variation_id(variation)
        if _is_concrete(paraphrase) and not -1 <= int(paraphrase) < T.N_PARAPHRASES:
            raise ValueError(
                f"paraphrase must be -1 or in [0, {T.N_PARAPHRASES}), got {paraphrase}"
            )
        task = jnp.asarray(task, jnp.int32)
        variation = jnp.asarray(variation, jnp.int32)
        error = (
            jnp.where((task < 0) | (task >= n_tasks), ERR_BAD_TASK, 0)
            | jnp.where(
                (variation < 0) | (variation >= len(T.VARIATION_NAMES)), ERR_BAD_VARIATION, 0
            )
        ).astype(jnp.int32)
        task = jnp.clip(task, 0, n_tasks - 1)
        variation = jnp.clip(variation, 0, len(T.VARIATION_NAMES) - 1)
        axes = self._variation_table[variation]
        return self._reset(
            rng, task, variation, axes, jnp.asarray(paraphrase, jnp.int32), error, chain=False
        )

    def _reset(self, rng, task, variation, axes, paraphrase, error, chain: bool) -> State:
        idx = self.index
        keys = jax.random.split(rng, 16)
        scale = axes[T.AX_SCALE]
        support = axes[T.AX_SUPPORT]
        unseen_colors = axes[T.AX_COLORS] > 0.5
        unseen_shape = axes[T.AX_SHAPE] > 0.5
        n_distractors = axes[T.AX_DISTRACTORS].astype(jnp.int32)

        # --- roles: A, B and which slots they occupy -----------------------------------------------
        a_opts = self._a_kinds[task]
        n_opts = jnp.sum(a_opts >= 0)
        a_kind = a_opts[jax.random.randint(keys[0], (), 0, jnp.maximum(n_opts, 1))]
        has_a = n_opts > 0
        b_arg = self._b_arg[task]
        b_kind = jnp.where(
            b_arg == 1,
            T.KIND_BLOCK,
            jnp.where(jax.random.bernoulli(keys[1]), T.KIND_CAN, T.KIND_BLOCK),
        )
        has_b = (b_arg == 1) | (b_arg == 2)
        if chain:
            has_a, a_kind = jnp.bool_(True), jnp.int32(T.KIND_BLOCK)
            has_b, b_kind = jnp.bool_(True), jnp.int32(T.KIND_BLOCK)
        is_box_slot = jnp.arange(N_OBJ) < S.N_BLOCKS
        slot_a = jnp.where(a_kind == T.KIND_CAN, S.N_BLOCKS, 0)
        slot_b_first = jnp.where(b_kind == T.KIND_CAN, S.N_BLOCKS, 0)
        slot_b = jnp.where(slot_b_first == slot_a, slot_a + 1, slot_b_first)
        slot_a = jnp.where(has_a, slot_a, -1)
        slot_b = jnp.where(has_b, slot_b, -1)
        slots = jnp.arange(N_OBJ)
        used = (slots == slot_a) | (slots == slot_b)
        # Distractors: a random order of the remaining slots; the first n are placed. Drawing the
        # order always (not only when needed) keeps every other random quantity independent of n.
        order = jax.random.permutation(keys[2], N_OBJ)
        order = order[jnp.argsort(used[order], stable=True)]  # free slots first
        n_free = N_OBJ - jnp.sum(used)
        if chain:
            n_distractors = jnp.int32(2)
        n_d = jnp.minimum(n_distractors, n_free)
        dist_slots = order[:3]
        if chain:
            dist_slots = jnp.array([2, S.N_BLOCKS, 3], jnp.int32)  # block 2 and can 0
        dist_on = jnp.arange(3) < n_d
        active = used | jnp.any((slots[:, None] == dist_slots[None]) & dist_on[None], axis=1)

        # --- kinds, sizes and colours per slot --------------------------------------------------------
        seen_kind = jnp.where(is_box_slot, T.KIND_BLOCK, T.KIND_CAN)
        kind = jnp.where(
            (slots == slot_a) & unseen_shape,
            jnp.where(is_box_slot, T.KIND_BRICK, T.KIND_BOTTLE),
            seen_kind,
        )
        task_obj = (slots == slot_a) | (slots == slot_b)
        obj_scale = jnp.where(task_obj, scale, 1.0)
        obj_half = self._kind_half[kind] * obj_scale[:, None]
        seen_perm = jax.random.permutation(keys[3], T.N_SEEN_COLORS)
        unseen_perm = T.N_SEEN_COLORS + jax.random.permutation(
            keys[4], len(T.COLORS) - T.N_SEEN_COLORS
        )
        color = seen_perm[slots % T.N_SEEN_COLORS]
        color = jnp.where((slots == slot_a) & unseen_colors, unseen_perm[0], color)
        color = jnp.where((slots == slot_b) & unseen_colors, unseen_perm[1], color)
        desc = color * T.N_KINDS + kind
        plate_perm = jax.random.permutation(keys[5], T.N_SEEN_COLORS)
        plate_color = plate_perm[: S.N_PLATES]
        uses_cloths = self._uses_cloths[task]
        plate_active = jnp.broadcast_to(uses_cloths | chain, (S.N_PLATES,))

        # --- positions: sequential rejection sampling over fixed candidate sets ---------------------------
        n_cand = 64
        # items: A, B, plate0, plate1, D0, D1, D2
        item_slot = jnp.concatenate([jnp.stack([slot_a, slot_b, -1, -1]), dist_slots])
        item_on = jnp.concatenate([jnp.stack([slot_a >= 0, slot_b >= 0]), plate_active, dist_on])
        item_r = jnp.array([0.04, 0.04, 0.075, 0.075, 0.04, 0.04, 0.04])
        lo = jnp.array([S.WORK_X[0], S.WORK_Y[0]])
        hi = jnp.array([S.WORK_X[1], S.WORK_Y[1]])
        cand = jax.random.uniform(keys[6], (7, n_cand, 2), minval=lo, maxval=hi)
        # Per-task placement (registry.Placement). The chain scene's task is a constant: behind
        # the barrier XLA cannot fold these lookups, so A's y maps exactly as for a traced task id
        # (folded, XLA cancels the ÷ 0.48 · 0.48 below and A moves by 1 ulp).
        ptask = jax.lax.optimization_barrier(task) if chain else task
        a_lo_y, a_hi_y = self._a_y_range[ptask, 0], self._a_y_range[ptask, 1]
        push_dir = self._push_dir[ptask]
        b_min_distance = self._b_min_distance[ptask]
        # A's y range (pushes need room on the pushing side).
        cand_a = (
            cand[0]
            .at[:, 1]
            .set(
                a_lo_y
                + (cand[0, :, 1] - S.WORK_Y[0]) / (S.WORK_Y[1] - S.WORK_Y[0]) * (a_hi_y - a_lo_y)
            )
        )
        cand = cand.at[0].set(cand_a)
        placed = jnp.zeros((7, 2))
        for i in range(7):
            c = cand[i]
            # The open drawer (and its knob) reaches into the back-left corner of the workspace; keep
            # everything out of it so the drawer never sweeps objects and the fingers never land on it.
            ok = ~((c[:, 0] > S.DRAWER_KEEPOUT[0]) & (c[:, 1] > S.DRAWER_KEEPOUT[1]))
            slack = jnp.full((n_cand,), jnp.inf)
            for j in range(i):
                d = jnp.linalg.norm(c - placed[j], axis=-1)
                slack = jnp.minimum(
                    slack, jnp.where(item_on[j], d - (item_r[i] + item_r[j] + 0.03), jnp.inf)
                )
            if i > 0:
                # Keep the push corridor of A free.
                rel = c - placed[0]
                in_corridor = (
                    (jnp.abs(rel[:, 0]) < 0.09)
                    & (rel[:, 1] * push_dir > -0.02)
                    & (rel[:, 1] * push_dir < 0.22)
                )
                ok &= ~((push_dir != 0) & in_corridor)
            if i == 1:
                # Some tasks (move_near) start with A and B apart.
                far = jnp.linalg.norm(c - placed[0], axis=-1) > b_min_distance
                ok &= ~(b_min_distance > 0) | far
            # The first candidate that keeps every clearance (uniform over the free area); in a crowded
            # scene where none does, the one with the largest clearance.
            free = ok & (slack > 0)
            pick = jnp.where(
                jnp.any(free), jnp.argmax(free), jnp.argmax(jnp.where(ok, slack, -jnp.inf))
            )
            placed = placed.at[i].set(c[pick])
        yaw = jax.random.uniform(keys[7], (N_OBJ,), minval=-0.6, maxval=0.6)

        # Slot positions.
        obj_xy = jnp.zeros((N_OBJ, 2))
        for i in range(7):
            if i in (2, 3):
                continue
            s = item_slot[i]
            obj_xy = jnp.where((slots == s)[:, None] & item_on[i], placed[i][None], obj_xy)
        park = jnp.stack([S.PARK_X - S.PARK_SPACING * slots, jnp.zeros(N_OBJ)], -1).astype(
            jnp.float32
        )
        obj_xy = jnp.where(active[:, None], obj_xy, park)
        base_z = jnp.where(active, jnp.where(slots == slot_a, support, 0.0), S.PARK_Z)
        # 0.5 mm of clearance: objects settle onto all four corners at once instead of starting in
        # an exactly-touching (numerically degenerate) contact.
        obj_z = base_z + obj_half[:, 2] + 5e-4
        obj_yaw = jnp.where(active, yaw, 0.0)

        # --- articulated state --------------------------------------------------------------------
        lo, hi = self._drawer_range[task, 0], self._drawer_range[task, 1]
        opening0 = jnp.where(
            self._drawer_random[task], jax.random.uniform(keys[8], (), minval=lo, maxval=hi), 0.0
        )
        light_rand = jax.random.bernoulli(keys[9])
        light0 = jnp.where(self._light_fixed[task], self._light_start[task], light_rand)
        if chain:
            opening0 = jnp.where(jax.random.bernoulli(keys[8], 0.3), 0.14, 0.0)
        grip_noise = jax.random.uniform(keys[10], (3,), minval=-1.0, maxval=1.0) * jnp.array(
            [0.03, 0.03, 0.02]
        )

        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        for s in range(N_OBJ):
            adr = int(idx.obj_qpos[s])
            qpos = qpos.at[adr : adr + 3].set(jnp.array([obj_xy[s, 0], obj_xy[s, 1], obj_z[s]]))
            qpos = qpos.at[adr + 3 : adr + 7].set(_yaw_quat(obj_yaw[s]))
        g = idx.gripper_qpos
        qpos = qpos.at[g[:3]].set(grip_noise)
        qpos = qpos.at[g[3:]].set(0.0)
        qpos = qpos.at[idx.finger_qpos].set(S.FINGER_MAX)
        qpos = qpos.at[idx.drawer_qpos].set(-opening0)
        qpos = qpos.at[idx.button_qpos].set(0.0)

        # Mocap: cloths and pedestal.
        mocap = jnp.asarray(
            self.mj_model.body_pos[self.mj_model.body_mocapid >= 0][
                np.argsort(self.mj_model.body_mocapid[self.mj_model.body_mocapid >= 0])
            ],
            jnp.float32,
        )
        for p in range(S.N_PLATES):
            pos = jnp.where(
                plate_active[p],
                jnp.array([placed[2 + p, 0], placed[2 + p, 1], 0.0]),
                jnp.asarray(mocap[idx.plate_mocap[p]]),
            )
            mocap = mocap.at[idx.plate_mocap[p]].set(pos)
        use_pedestal = (support > 1e-4) & (slot_a >= 0)
        # Pushes run along a raised slab instead (the block would fall off a pedestal).
        ped_y = placed[0, 1] + push_dir * S.PUSH_SLAB_OFFSET
        ped_pos = jnp.where(
            use_pedestal, jnp.stack([placed[0, 0], ped_y, support / 2]), mocap[idx.pedestal_mocap]
        )
        mocap = mocap.at[idx.pedestal_mocap].set(ped_pos)

        # --- per-episode geom sizes and colours -------------------------------------------------------
        geom_size = jnp.asarray(self.mj_model.geom_size, jnp.float32)
        geom_size = geom_size.at[idx.obj_geom].set(obj_half)
        can_vis = idx.obj_visual_geom[S.N_BLOCKS :]
        can_r = self._kind_radius[kind[S.N_BLOCKS :]] * obj_scale[S.N_BLOCKS :]
        can_len = obj_half[S.N_BLOCKS :, 2] - can_r
        geom_size = geom_size.at[can_vis].set(
            jnp.stack([can_r, can_len, jnp.zeros_like(can_r)], -1)
        )
        ped_half = jnp.where(use_pedestal, support / 2, 0.015)
        ped_xy = jnp.where(push_dir != 0, jnp.array(S.PUSH_SLAB_HALF), jnp.array(S.PEDESTAL_HALF))
        geom_size = geom_size.at[idx.pedestal_geom].set(jnp.concatenate([ped_xy, ped_half[None]]))
        rgb = jnp.asarray(T.COLOR_RGB)
        geom_rgba = jnp.asarray(self.mj_model.geom_rgba, jnp.float32)
        obj_rgba = jnp.concatenate([rgb[color], jnp.ones((N_OBJ, 1))], -1)
        geom_rgba = geom_rgba.at[idx.obj_visual_geom].set(obj_rgba)
        # Cloths: lighter, fabric-like versions of their colour.
        plate_rgba = jnp.concatenate([0.55 * rgb[plate_color] + 0.4, jnp.ones((S.N_PLATES, 1))], -1)
        geom_rgba = geom_rgba.at[idx.plate_geom].set(plate_rgba)

        # --- side camera (optionally perturbed) -------------------------------------------------------
        cam_on = axes[T.AX_CAMERA] > 0.5
        dpos = jax.random.uniform(keys[11], (3,), minval=-0.02, maxval=0.02)
        drot = jax.random.uniform(keys[12], (3,), minval=-1.0, maxval=1.0) * math.radians(2.0)
        cam_pos = jnp.asarray(self._side_pos0) + jnp.where(cam_on, dpos, 0.0)
        cam_mat = jnp.where(cam_on, _small_rotation(drot), jnp.eye(3)) @ jnp.asarray(
            self._side_mat0
        )
        extr = R.extrinsics_from_mujoco(cam_pos, cam_mat)

        held_out = axes[T.AX_PARAPHRASE] > 0.5
        para_rand = jnp.where(
            held_out,
            T.N_TRAIN_PARAPHRASES
            + jax.random.randint(keys[13], (), 0, T.N_PARAPHRASES - T.N_TRAIN_PARAPHRASES),
            jax.random.randint(keys[13], (), 0, T.N_TRAIN_PARAPHRASES),
        )
        para = jnp.where(paraphrase >= 0, paraphrase, para_rand)

        episode = Episode(
            task=task,
            variation=variation,
            instruction=jnp.int32(0),
            paraphrase=para,
            obj_a=slot_a,
            obj_b=slot_b,
            plate=jnp.where(uses_cloths, 0, -1),
            desc=desc,
            active=active,
            obj_half=obj_half,
            plate_color=plate_color,
            plate_active=plate_active,
            geom_size=geom_size,
            geom_rgba=geom_rgba,
            table=axes[T.AX_TABLE].astype(jnp.int32),
            extrinsics=extr,
            time_limit=self._time_limits[task],
            axes=axes,
        )
        episode = episode.replace(instruction=self._instruction(episode))

        data = self._data0.replace(
            qpos=qpos,
            qvel=jnp.zeros_like(self._data0.qvel),
            mocap_pos=mocap,
            ctrl=self._ctrl(qpos, jnp.float32(1.0)),
        )
        data = mjx.kinematics(self._model(episode), data)
        info = {
            "rng": keys[14],
            "step": jnp.int32(0),  # control steps since the subtask started
            "episode_step": jnp.int32(0),
            "success": jnp.bool_(False),  # latched
            "success_now": jnp.bool_(False),
            "grasped": jnp.bool_(False),  # latched sub-goals
            "lifted": jnp.bool_(False),
            "drawer_opened": jnp.bool_(False),
            "pressed": jnp.bool_(False),
            "light_on": light0,
            "button_down": jnp.bool_(False),
            "command": jnp.float32(1.0),  # last gripper command (+1 open)
            "error": error,
            "start_obj_pos": jnp.zeros((N_OBJ, 3)),
            "start_drawer": jnp.float32(0.0),
            "start_light": light0,
            "chain": jnp.full((CHAIN_LEN, 4), -1, jnp.int32),
            "chain_index": jnp.int32(0),
        }
        state = State(
            data=data,
            obs={},
            reward=jnp.float32(0.0),
            done=jnp.bool_(False),
            episode=episode,
            info=info,
            metrics={"success": jnp.float32(0.0), "grasped": jnp.float32(0.0)},
        )
        state = self._mark_start(state)
        return state.replace(obs=self.observe(state))

    def _instruction(self, ep: Episode) -> jax.Array:
        a_desc = jnp.where(ep.obj_a >= 0, ep.desc[jnp.maximum(ep.obj_a, 0)], 0)
        b_desc = jnp.where(ep.obj_b >= 0, ep.desc[jnp.maximum(ep.obj_b, 0)], 0)
        b = jnp.where(
            self._b_arg[ep.task] == 3,
            ep.plate_color[jnp.maximum(ep.plate, 0)],
            jnp.where(self._b_arg[ep.task] == 0, 0, b_desc),
        )
        a = jnp.where(self._a_kinds[ep.task, 0] >= 0, a_desc, 0)
        return self._instr_index[ep.task, ep.paraphrase, a, b]

    def _ctrl(self, qpos, command):
        g = self.index.gripper_qpos
        finger = jnp.where(command > 0, S.FINGER_MAX, 0.0)
        return jnp.concatenate([qpos[g], jnp.stack([finger, finger])]).astype(jnp.float32)

    def _mark_start(self, state: State) -> State:
        """Records the references a subtask's success is judged against (CALVIN's start_info)."""
        info = dict(state.info)
        info["start_obj_pos"] = state.data.xpos[self.index.obj_body]
        info["start_drawer"] = self._drawer_opening(state.data)
        info["start_light"] = state.info["light_on"]
        return state.replace(info=info)

    # ------------------------------------------------------------------ step
    def step(self, state: State, action: jax.Array) -> State:
        """One 10 Hz control step. ``action`` is (7,) (vmap for batches); see the module docstring."""
        action = jnp.asarray(action)
        if action.shape != (7,):
            raise ValueError(
                f"action must have shape (7,) for one world (vmap over batches), got "
                f"{tuple(action.shape)}"
            )
        if not jnp.issubdtype(action.dtype, jnp.floating):
            raise ValueError(f"action must be floating point, got dtype {action.dtype}")
        if _is_concrete(action) and not bool(jnp.all(jnp.isfinite(action))):
            raise ValueError(f"action contains non-finite values: {np.asarray(action).tolist()}")
        bad = ~jnp.all(jnp.isfinite(action))
        a = jnp.where(bad, 0.0, jnp.clip(action.astype(jnp.float32), -1.0, 1.0))
        idx = self.index
        d = state.data
        ep = state.episode
        g = idx.gripper_qpos
        q = d.qpos[g]
        # Targets relative to the *measured* pose (CALVIN-style relative actions; no wind-up).
        pos_t = q[:3] + a[:3] * POS_SCALE
        pos_t = jnp.clip(
            pos_t,
            jnp.array(S.EE_LOW) - jnp.array(S.GRIPPER_HOME),
            jnp.array(S.EE_HIGH) - jnp.array(S.GRIPPER_HOME),
        )
        rot_t = q[3:] + jnp.stack([a[5], a[4], a[3]]) * ROT_SCALE  # joints are yaw, pitch, roll
        lim = jnp.array([S.ROT_LIMIT[2], S.ROT_LIMIT[1], S.ROT_LIMIT[0]])
        rot_t = jnp.clip(rot_t, -lim, lim)
        command = jnp.where(bad, state.info["command"], jnp.where(a[6] > 0, 1.0, -1.0))
        finger = jnp.where(command > 0, S.FINGER_MAX, 0.0)
        m = self._model(ep)
        finger_step = S.FINGER_SPEED * S.SIM_DT

        def substep(dd, _):
            # The finger targets move at FINGER_SPEED (like a real gripper's rate limit): a target that
            # jumps would close the fingers by centimetres per physics step and squeeze objects out.
            f_prev = dd.ctrl[6:8]
            f_target = f_prev + jnp.clip(finger - f_prev, -finger_step, finger_step)
            dd = dd.replace(ctrl=jnp.concatenate([pos_t, rot_t, f_target]))
            return mjx.step(m, dd), None

        d_new, _ = jax.lax.scan(substep, d, None, length=self.config.n_substeps)
        # A non-finite action was replaced by a zero action above (the world holds still) and is
        # flagged; a non-finite physics state is flagged too. (Reverting the whole mjx.Data with a
        # tree-wide jnp.where deadlocks XLA:CPU for larger vmapped batches, so the flag is the guard.)
        finite = jnp.all(jnp.isfinite(d_new.qpos)) & jnp.all(jnp.isfinite(d_new.qvel))

        info = dict(state.info)
        info["error"] = (
            state.info["error"]
            | jnp.where(bad, ERR_NAN_ACTION, 0)
            | jnp.where(finite, 0, ERR_NAN_STATE)
        ).astype(jnp.int32)
        info["command"] = command
        # Button → lamp: a press toggles the light on its rising edge.
        down = d_new.qpos[idx.button_qpos] < -S.BUTTON_PRESSED
        rising = down & ~state.info["button_down"]
        info["light_on"] = jnp.where(rising, ~state.info["light_on"], state.info["light_on"])
        info["button_down"] = down
        info["step"] = state.info["step"] + 1
        info["episode_step"] = state.info["episode_step"] + 1
        state = state.replace(data=d_new, info=info)
        state = self._evaluate(state, pressed=rising)
        return state.replace(obs=self.observe(state))

    # ------------------------------------------------------------------ success
    def _drawer_opening(self, d) -> jax.Array:
        return -d.qpos[self.index.drawer_qpos]

    def object_poses(self, state: State):
        """(N_OBJ, 3) positions and (N_OBJ,) yaw angles of every slot."""
        d = state.data
        pos = d.xpos[self.index.obj_body]
        mat = d.xmat[self.index.obj_body].reshape(-1, 3, 3)
        yaw = jnp.arctan2(mat[:, 1, 0], mat[:, 0, 0])
        return pos, yaw

    def tcp(self, state: State) -> jax.Array:
        return state.data.site_xpos[self.index.tcp_site]

    def finger_opening(self, state: State) -> jax.Array:
        return jnp.sum(state.data.qpos[self.index.finger_qpos])

    def _held(self, state: State, slot) -> jax.Array:
        s = jnp.maximum(slot, 0)
        pos, _ = self.object_poses(state)
        half = state.episode.obj_half[s]
        tcp = self.tcp(state)
        opening = self.finger_opening(state)
        near = (jnp.linalg.norm(tcp[:2] - pos[s, :2]) < 0.03) & (
            jnp.abs(tcp[2] - pos[s, 2]) < half[2] + 0.02
        )
        # Closed on it: the fingers stopped on the object, whichever faces they pinch: not wider than
        # its longest side (+ 8 mm), not narrower than its shortest side less 1 cm a side (the soft
        # contacts let the fingers sink in by ~5 mm, see scene.FINGER_FORCE), never fully closed.
        lo = jnp.maximum(2 * jnp.minimum(half[0], half[1]) - 0.02, 0.004)
        gripping = (opening < 2 * jnp.maximum(half[0], half[1]) + 0.008) & (opening > lo)
        return (slot >= 0) & near & gripping

    def subtask_objects(self, state: State) -> SubtaskObjects:
        """The subtask's A and B, drawer, cloth and TCP (success.SubtaskObjects) of one world."""
        ep = state.episode
        pos, _ = self.object_poses(state)
        a = jnp.maximum(ep.obj_a, 0)
        b = jnp.maximum(ep.obj_b, 0)
        return SubtaskObjects(
            pos=pos,
            pa=pos[a],
            ha=ep.obj_half[a],
            pb=pos[b],
            hb=ep.obj_half[b],
            start_a=state.info["start_obj_pos"][a],
            bottom_a=pos[a][2] - ep.obj_half[a][2],
            drawer_opening=self._drawer_opening(state.data),
            plate_xy=state.data.mocap_pos[jnp.asarray(self.index.plate_mocap)][
                jnp.maximum(ep.plate, 0), :2
            ],
            tcp=self.tcp(state),
            state=state,
        )

    def scene_view(self, state: State) -> SceneView:
        """What the success predicates read (success.SceneView) for one world."""
        info = state.info
        held_a = self._held(state, state.episode.obj_a)
        return SceneView(
            **vars(self.subtask_objects(state)),
            held_a=held_a,
            released=~held_a,
            start_drawer=info["start_drawer"],
            light=info["light_on"],
            start_light=info["start_light"],
        )

    def predicates(self, state: State) -> jax.Array:
        """Success of every task family judged on ``state`` (n_tasks,) bool in registry order,
        relative to the subtask's start references in ``state.info``."""
        view = self.scene_view(state)
        return jnp.stack([t.success(view) for t in self.registry.tasks])

    def _evaluate(self, state: State, pressed) -> State:
        ep = state.episode
        info = dict(state.info)
        now = self.predicates(state)[ep.task]
        pos, _ = self.object_poses(state)
        a = jnp.maximum(ep.obj_a, 0)
        held = self._held(state, ep.obj_a)
        info["success_now"] = now
        info["success"] = info["success"] | now
        info["grasped"] = info["grasped"] | held
        info["lifted"] = info["lifted"] | (held & (pos[a, 2] - info["start_obj_pos"][a, 2] > 0.03))
        info["drawer_opened"] = info["drawer_opened"] | (self._drawer_opening(state.data) > 0.10)
        info["pressed"] = info["pressed"] | pressed
        timeout = info["step"] >= ep.time_limit
        done = info["success"] | timeout | (info["error"] != 0)
        metrics = {
            "success": info["success"].astype(jnp.float32),
            "grasped": info["grasped"].astype(jnp.float32),
        }
        return state.replace(info=info, done=done, reward=now.astype(jnp.float32), metrics=metrics)

    # ------------------------------------------------------------------ observations
    def proprio(self, state: State) -> jax.Array:
        """(8,) end-effector xyz, roll, pitch, yaw, gripper opening (m), gripper command (±1)."""
        q = state.data.qpos[self.index.gripper_qpos]
        return jnp.concatenate(
            [
                self.tcp(state),
                jnp.stack([q[5], q[4], q[3]]),
                jnp.stack([self.finger_opening(state), state.info["command"]]),
            ]
        ).astype(jnp.float32)

    def wrist_extrinsics(self, state: State) -> jax.Array:
        d = state.data
        hpos = d.xpos[self._hand_body]
        hmat = d.xmat[self._hand_body].reshape(3, 3)
        lpos, lmat = self._wrist_local
        return R.extrinsics_from_mujoco(hpos + hmat @ jnp.asarray(lpos), hmat @ jnp.asarray(lmat))

    def observe(self, state: State) -> dict[str, jax.Array]:
        """The observation dict (docs/design.md simulated RLDS schema, keys without 'observation/')."""
        obs = {
            "state": self.proprio(state),
            "intrinsics": jnp.asarray(self.side_intrinsics),
            "extrinsics": state.episode.extrinsics.astype(jnp.float32),
        }
        if not self.config.render:
            return obs
        rgb, depth, mask = self.render_side(state)
        wrist, _, _ = self.render_camera(state, self.wrist_camera, self.wrist_extrinsics(state))
        obs.update(image=rgb, depth=depth, depth_mask=mask, wrist_image=wrist)
        return obs

    def render_camera(self, state: State, cam: R.Camera, extr: jax.Array):
        ep = state.episode
        d = state.data
        rgba = ep.geom_rgba
        lamp = self.index.lamp_geom
        rgba = rgba.at[lamp].set(
            jnp.where(
                state.info["light_on"],
                jnp.array([1.0, 0.93, 0.45, 1.0]),
                jnp.array([0.42, 0.42, 0.4, 1.0]),
            )
        )
        return R.render_camera(
            self._geoms,
            cam,
            extr,
            d.geom_xpos,
            d.geom_xmat,
            ep.geom_size,
            rgba,
            table_geom=self.index.table_geom,
            table_id=ep.table,
            emissive_geom=lamp,
            emissive=state.info["light_on"],
        )

    def render_side(self, state: State, camera: R.Camera | None = None):
        return self.render_camera(state, camera or self.side_camera, state.episode.extrinsics)

    # ------------------------------------------------------------------ subtasks and chains
    def set_subtask(self, state: State, task, obj_a=-1, obj_b=-1, plate=-1, paraphrase=0) -> State:
        """Switches the active subtask without resetting the scene (jittable; ints may be traced).

        Success of the new subtask is judged relative to the current state (CALVIN's task oracle).
        """
        if isinstance(task, str) or _is_concrete(task):
            task = self.registry.task_id(task)
        ep = state.episode.replace(
            task=jnp.asarray(task, jnp.int32),
            obj_a=jnp.asarray(obj_a, jnp.int32),
            obj_b=jnp.asarray(obj_b, jnp.int32),
            plate=jnp.asarray(plate, jnp.int32),
            paraphrase=jnp.asarray(paraphrase, jnp.int32),
        )
        ep = ep.replace(instruction=self._instruction(ep), time_limit=self._time_limits[ep.task])
        info = dict(state.info)
        for k in ("success", "success_now", "grasped", "lifted", "drawer_opened", "pressed"):
            info[k] = jnp.bool_(False)
        info["step"] = jnp.int32(0)
        state = state.replace(episode=ep, info=info, done=jnp.bool_(False))
        state = self._mark_start(state)
        return state.replace(obs=self.observe(state))

    def reset_chain(self, rng: jax.Array, variation=0, paraphrase=-1, families=None) -> State:
        """Starts a CALVIN-style chain: a scene with three blocks, a can, two cloths, the drawer,
        shelf and lamp, a sampled feasible sequence of 5 subtasks in ``info["chain"]`` (rows: task,
        obj_a, obj_b, plate) and the first subtask active. Advance with :meth:`next_subtask`.
        ``families`` (static): the family names the subtasks are drawn from (:meth:`sample_chain`)."""
        if isinstance(variation, str) or _is_concrete(variation):
            variation = T.variation_id(variation)
        variation = jnp.asarray(variation, jnp.int32)
        k_scene, k_chain, k_para = jax.random.split(rng, 3)
        axes = self._variation_table[variation]
        state = self._reset(
            k_scene,
            # Any task whose placement adds nothing: the chain scene overrides A, B and the
            # distractors, and the first subtask replaces the task.
            jnp.int32(self.registry.task_id("stack")),
            variation,
            axes,
            jnp.asarray(paraphrase, jnp.int32),
            jnp.int32(0),
            chain=True,
        )
        chain = self.sample_chain(k_chain, state, families)
        info = dict(state.info)
        info["chain"] = chain
        info["chain_index"] = jnp.int32(0)
        state = state.replace(info=info)
        return self._activate_chain_step(state)

    def _activate_chain_step(self, state: State) -> State:
        row = state.info["chain"][jnp.clip(state.info["chain_index"], 0, CHAIN_LEN - 1)]
        return self.set_subtask(state, row[0], row[1], row[2], row[3], state.episode.paraphrase)

    def next_subtask(self, state: State) -> State:
        """Activates the next subtask of the chain (the index saturates at the last one)."""
        info = dict(state.info)
        info["chain_index"] = jnp.minimum(state.info["chain_index"] + 1, CHAIN_LEN - 1)
        return self._activate_chain_step(state.replace(info=info))

    def chain_candidates(self) -> np.ndarray:
        """(K, 4) every (task, obj_a, obj_b, plate) a chain may contain, over the chain scene's
        objects (box slots 0–2, can slot 4) and cloths 0–1 (registry.Registry.chain_candidates)."""
        return self.registry.chain_candidates(C.CHAIN_OBJECTS)

    def sample_chain(self, rng: jax.Array, state: State, families=None) -> jax.Array:
        """Samples CHAIN_LEN subtasks that are feasible in sequence from ``state`` (jittable).

        An abstract scene state is rolled forward (chains.sample_chain): drawer open/closed, light
        on/off, and for each object whether it is still free on the table (not placed, stacked,
        shelved or in the drawer) and its approximate position; each step picks uniformly among
        the feasible candidates of ``families`` (static names; ``None``: every chainable family),
        never repeating the previous task family. A step with no feasible candidate, and every
        step after it, is ``chains.NO_FEASIBLE_ROW``.
        """
        pos, _ = self.object_poses(state)
        return C.sample_chain(
            self.registry,
            rng,
            free=state.episode.active,
            plate_free=state.episode.plate_active,
            xy=pos[:, :2],
            plate_xy=state.data.mocap_pos[jnp.asarray(self.index.plate_mocap)][:, :2],
            drawer_open=self._drawer_opening(state.data) > 0.05,
            light=state.info["light_on"],
            families=families,
        )


@functools.lru_cache(maxsize=8)
def make_env(config: EnvConfig = EnvConfig()) -> TabletopEnv:
    """The environment for ``config`` (cached, so jitted methods are shared across callers)."""
    return TabletopEnv(config)
