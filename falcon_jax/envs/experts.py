"""Scripted experts: closed-loop waypoint controllers for every task family, pure JAX.

Each task is a short program of phases (move above the object, descend, close, lift, carry,
lower, open, retreat, ...). A phase has a TCP target (recomputed every step from the *current*
scene, so the controller corrects for slips), a gripper command, a position tolerance, a minimum
dwell and a time-out. The action is the clipped proportional step towards the target in the
environment's own action units, plus per-episode waypoint offsets, a per-episode speed and small
per-step Gaussian action noise for diversity. The expert restarts its program whenever the
environment's subtask step counter is 0, so it also drives long-horizon chains.

``act`` has no Python control flow on traced values: it vmaps and jits with the environment.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from falcon_jax.envs import env as E
from falcon_jax.envs import scene as S
from falcon_jax.envs import tasks as T

N_PHASES = 16
CARRY_Z = 0.23  # TCP height while carrying (objects then clear the shelf's high tier)
PUSH_DISTANCE = 0.115  # how far pushes move the block (success needs 8 cm)
PUSH_STEP = 0.012  # push pace: TCP target this far ahead per control step (m)


@struct.dataclass
class ExpertConfig:
    """Noise knobs. action_noise: std of Gaussian noise on the 6 arm action dims; offset_xy: max
    waypoint offset (m) at grasp and place; speed: (min, max) per-episode proportional gain."""

    action_noise: float = struct.field(pytree_node=False, default=0.05)
    offset_xy: float = struct.field(pytree_node=False, default=0.004)
    speed: tuple[float, float] = struct.field(pytree_node=False, default=(0.75, 1.0))


@struct.dataclass
class ExpertState:
    rng: jax.Array
    phase: jax.Array  # () int32
    phase_steps: jax.Array  # () int32
    grasp_offset: jax.Array  # (2,)
    place_offset: jax.Array  # (2,)
    gain: jax.Array  # ()


def init(rng: jax.Array, config: ExpertConfig = ExpertConfig()) -> ExpertState:
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    o = config.offset_xy
    return ExpertState(
        rng=k4,
        phase=jnp.int32(0),
        phase_steps=jnp.int32(0),
        grasp_offset=jax.random.uniform(k1, (2,), minval=-o, maxval=o),
        place_offset=jax.random.uniform(k2, (2,), minval=-2 * o, maxval=2 * o),
        gain=jax.random.uniform(k3, (), minval=config.speed[0], maxval=config.speed[1]),
    )


class _Program:
    """Accumulates phases: target (3,), yaw, grip (+1 open / -1 close), tol, hold, max steps."""

    def __init__(self):
        self.rows = []

    def add(self, xyz, yaw, grip, tol=0.01, hold=0, max_steps=25):
        self.rows.append(
            (
                jnp.asarray(xyz, jnp.float32),
                jnp.asarray(yaw, jnp.float32),
                jnp.float32(grip),
                jnp.float32(tol),
                jnp.int32(hold),
                jnp.int32(max_steps),
            )
        )
        return self

    def finish(self):
        last = self.rows[-1]
        # Pad with a final "stay" phase that never ends.
        while len(self.rows) < N_PHASES:
            self.rows.append(
                (last[0], last[1], last[2], jnp.float32(0.0), jnp.int32(10**6), jnp.int32(10**6))
            )
        assert len(self.rows) == N_PHASES
        return tuple(jnp.stack([r[i] for r in self.rows]) for i in range(6))


def _grasp_yaw(yaw, kind):
    quarter = yaw - (jnp.pi / 2) * jnp.round(yaw / (jnp.pi / 2))
    half = yaw - jnp.pi * jnp.round(yaw / jnp.pi)
    return jnp.where(kind == T.KIND_BRICK, half, quarter)


def _programs(env: E.TabletopEnv, ex: ExpertState, state: E.State):
    ep = state.episode
    info = state.info
    pos, yaw = env.object_poses(state)
    q = state.data.qpos[env.index.gripper_qpos]
    cur_yaw = q[3]
    tcp = env.tcp(state)
    a = jnp.maximum(ep.obj_a, 0)
    b = jnp.maximum(ep.obj_b, 0)
    pa, ha = pos[a], ep.obj_half[a]
    kind_a = ep.desc[a] % T.N_KINDS
    bottom_a = pa[2] - ha[2]
    is_can = (kind_a == T.KIND_CAN) | (kind_a == T.KIND_BOTTLE)
    zg = jnp.maximum(pa[2] + jnp.where(is_can, 0.2 * ha[2], 0.0), bottom_a + 0.027)
    hang = zg - bottom_a  # TCP height above the object's bottom while it is held
    gyaw = _grasp_yaw(yaw[a], kind_a)
    grasp_xy = pa[:2] + ex.grasp_offset
    above_a = jnp.concatenate([grasp_xy, (pa[2] + ha[2] + 0.06)[None]])
    grasp = jnp.concatenate([grasp_xy, zg[None]])
    start_a = info["start_obj_pos"][a]
    OPEN, CLOSE = 1.0, -1.0

    def pick_place(prog, target_xy, surface_z, lift_only=False):
        prog.add(above_a, gyaw, OPEN, tol=0.012, max_steps=30)
        prog.add(above_a, gyaw, OPEN, tol=0.006, hold=1, max_steps=10)  # settle before descending
        prog.add(grasp, gyaw, OPEN, tol=0.005, max_steps=15)
        prog.add(grasp, gyaw, CLOSE, tol=1.0, hold=4, max_steps=4)
        if lift_only:
            prog.add(
                jnp.concatenate([pa[:2], (zg + 0.13)[None]]), cur_yaw, CLOSE, tol=0.01, max_steps=30
            )
            return prog
        carry_z = jnp.maximum(CARRY_Z, surface_z + hang + 0.08)
        prog.add(jnp.concatenate([pa[:2], carry_z[None]]), cur_yaw, CLOSE, tol=0.03, max_steps=20)
        txy = target_xy + ex.place_offset
        prog.add(jnp.concatenate([txy, carry_z[None]]), cur_yaw, CLOSE, tol=0.012, max_steps=30)
        place_z = surface_z + hang + 0.012
        prog.add(jnp.concatenate([txy, place_z[None]]), cur_yaw, CLOSE, tol=0.006, max_steps=20)
        prog.add(jnp.concatenate([txy, place_z[None]]), cur_yaw, OPEN, tol=1.0, hold=3, max_steps=3)
        prog.add(
            jnp.concatenate([txy, (place_z + 0.08)[None]]), cur_yaw, OPEN, tol=0.02, max_steps=12
        )
        return prog

    opening = env._drawer_opening(state.data)
    handle = jnp.array(S.DRAWER_HANDLE) - jnp.array([opening, 0.0, 0.0])
    hx0 = S.DRAWER_HANDLE[0]

    def drawer(prog, target_open):
        prog.add(handle + jnp.array([0.0, 0.0, 0.07]), 0.0, OPEN, tol=0.012, max_steps=30)
        prog.add(handle, 0.0, OPEN, tol=0.005, max_steps=15)
        prog.add(handle, 0.0, CLOSE, tol=1.0, hold=4, max_steps=4)
        prog.add(
            jnp.array([hx0 - target_open, handle[1], handle[2]]),
            0.0,
            CLOSE,
            tol=0.008,
            max_steps=30,
        )
        prog.add(
            jnp.array([hx0 - target_open, handle[1], handle[2]]),
            0.0,
            OPEN,
            tol=1.0,
            hold=3,
            max_steps=3,
        )
        prog.add(
            jnp.array([hx0 - target_open, handle[1], handle[2] + 0.1]),
            0.0,
            OPEN,
            tol=0.02,
            max_steps=12,
        )
        return prog

    progs = {}
    progs["lift"] = pick_place(_Program(), pa[:2], 0.0, lift_only=True).finish()
    plate_xy = state.data.mocap_pos[jnp.asarray(env.index.plate_mocap)][
        jnp.maximum(ep.plate, 0), :2
    ]
    progs["pick_place"] = pick_place(_Program(), plate_xy, 2 * S.PLATE_HALF[2]).finish()
    pb, hb = pos[b], ep.obj_half[b]
    progs["stack"] = pick_place(_Program(), pb[:2], pb[2] + hb[2]).finish()
    progs["open_drawer"] = drawer(_Program(), 0.145).finish()
    progs["close_drawer"] = drawer(_Program(), -0.004).finish()
    drawer_xy = jnp.array([S.DRAWER_FRONT_X + 0.005 - opening + 0.065, S.CABINET_CENTER[1]])
    dp = drawer(_Program(), 0.145)
    dp.rows = dp.rows[:6]
    progs["drawer_place"] = pick_place(dp, drawer_xy, S.DRAWER_BOTTOM_Z).finish()
    progs["shelf_top"] = pick_place(
        _Program(),
        jnp.array([(S.SHELF_HIGH["x"][0] + S.SHELF_HIGH["x"][1]) / 2, S.SHELF_Y]),
        S.SHELF_HIGH["top"],
    ).finish()
    progs["shelf_bottom"] = pick_place(
        _Program(),
        jnp.array([(S.SHELF_LOW["x"][0] + S.SHELF_LOW["x"][1]) / 2, S.SHELF_Y]),
        S.SHELF_LOW["top"],
    ).finish()
    for name, sign in (("push_left", 1.0), ("push_right", -1.0)):
        # Approach behind the block with closed fingers, then push at a steady pace while steering the
        # pad onto the block's *current* centre line (a push off-centre turns and deflects the block),
        # until the block has moved PUSH_DISTANCE; then back off upwards.
        w = jnp.maximum(ha[0], ha[1]) * 1.42  # half extent of a block turned by up to 45°
        push_z = start_a[2] - ha[2] + 0.03
        y0 = start_a[1] - sign * (w + 0.025)
        x0 = start_a[0] + ex.grasp_offset[0]
        moved = sign * (pa[1] - start_a[1]) >= PUSH_DISTANCE
        push_to = jnp.stack([pa[0] + ex.grasp_offset[0], tcp[1] + sign * PUSH_STEP, push_z])
        push_to = jnp.where(moved, tcp, push_to)
        prog = _Program()
        prog.add(jnp.array([x0, y0, push_z + 0.08]), 0.0, CLOSE, tol=0.01, max_steps=30)
        prog.add(jnp.array([x0, y0, push_z]), 0.0, CLOSE, tol=0.006, max_steps=15)
        prog.add(push_to, 0.0, CLOSE, tol=0.004, max_steps=40)
        prog.add(
            jnp.stack([pa[0], pa[1] - sign * (w + 0.04), push_z + 0.1]),
            0.0,
            OPEN,
            tol=0.02,
            max_steps=12,
        )
        progs[name] = prog.finish()
    bx, by = S.BUTTON_XY
    cap_top = 2 * S.BUTTON_BASE_HALF[2] + 2 * S.BUTTON_CAP_HALF[2]
    press_z = cap_top - 0.0115 + 0.026
    for name in ("light_on", "light_off"):
        prog = _Program()
        prog.add(jnp.array([bx, by, press_z + 0.06]), 0.0, CLOSE, tol=0.008, max_steps=30)
        prog.add(jnp.array([bx, by, press_z]), 0.0, CLOSE, tol=0.003, hold=1, max_steps=10)
        prog.add(jnp.array([bx, by, press_z + 0.08]), 0.0, CLOSE, tol=0.02, max_steps=12)
        progs[name] = prog.finish()
    away = start_a[:2] - pb[:2]
    near_xy = pb[:2] + 0.075 * away / (jnp.linalg.norm(away) + 1e-6)
    near_xy = jnp.clip(
        near_xy,
        jnp.array([S.WORK_X[0], S.WORK_Y[0]]) - 0.03,
        jnp.array([S.WORK_X[1], S.WORK_Y[1]]) + 0.03,
    )
    progs["move_near"] = pick_place(_Program(), near_xy, 0.0).finish()
    stacked = [jnp.stack([progs[n][i] for n in T.TASK_NAMES]) for i in range(6)]
    return tuple(x[ep.task] for x in stacked), tcp, q


def act(
    env: E.TabletopEnv, ex: ExpertState, state: E.State, config: ExpertConfig = ExpertConfig()
) -> tuple[jax.Array, ExpertState]:
    """The expert's (7,) action for one world and its updated state."""
    restart = state.info["step"] == 0
    phase = jnp.where(restart, 0, ex.phase)
    phase_steps = jnp.where(restart, 0, ex.phase_steps)
    (target, yaw_t, grip, tol, hold, max_steps), tcp, q = _programs(env, ex, state)
    # Advance through every phase that is already complete (at most one per step).
    err = jnp.linalg.norm(target[phase] - tcp)
    yaw_err = jnp.abs(E._wrap(yaw_t[phase] - q[3]))
    done = (((err < tol[phase]) & (yaw_err < 0.08)) & (phase_steps >= hold[phase])) | (
        phase_steps >= max_steps[phase]
    )
    phase = jnp.where(done, jnp.minimum(phase + 1, N_PHASES - 1), phase)
    phase_steps = jnp.where(done, 0, phase_steps + 1)
    delta = (target[phase] - tcp) / E.POS_SCALE * ex.gain
    # Saturate by the largest axis so the direction of motion is kept.
    delta = delta / jnp.maximum(1.0, jnp.max(jnp.abs(delta)))
    rot = jnp.stack([-q[5], -q[4], E._wrap(yaw_t[phase] - q[3])]) / E.ROT_SCALE
    rot = jnp.clip(rot, -1.0, 1.0)
    rng, k = jax.random.split(ex.rng)
    noise = config.action_noise * jax.random.normal(k, (6,))
    arm = jnp.clip(jnp.concatenate([delta, rot]) + noise, -1.0, 1.0)
    action = jnp.concatenate([arm, grip[phase][None]])
    return action, ex.replace(rng=rng, phase=phase, phase_steps=phase_steps)


def rollout(
    env: E.TabletopEnv,
    rng: jax.Array,
    task,
    variation,
    n_steps: int,
    config: ExpertConfig = ExpertConfig(),
    keep_obs: bool = True,
):
    """Runs the expert for ``n_steps`` from a fresh reset of one world (vmap for batches).

    Returns (first State, per-step dict of stacked arrays: ``obs`` (if keep_obs), ``action``,
    ``done``, ``success``, ``reward``, ``error``, and the final State).
    """
    k_env, k_ex = jax.random.split(rng)
    state0 = env.reset(k_env, task, variation)
    ex0 = init(k_ex, config)

    def body(carry, _):
        state, ex = carry
        action, ex = act(env, ex, state, config)
        nxt = env.step(state, action)
        out = {
            "action": action,
            "done": nxt.done,
            "success": nxt.info["success"],
            "reward": nxt.reward,
            "error": nxt.info["error"],
        }
        if keep_obs:
            out["obs"] = state.obs
        return (nxt, ex), out

    (final, _), traj = jax.lax.scan(body, (state0, ex0), None, length=n_steps)
    return state0, traj, final
