"""Expert waypoint programs: :class:`Program`, :class:`ExpertContext` and the shared motions.

A task family's ``TaskDef.expert`` takes an :class:`ExpertContext` (the current scene as the
expert sees it) and returns a :class:`Program`: up to ``N_PHASES`` phases, each a TCP target
(recomputed every step from the *current* scene), a yaw, a gripper command, a position
tolerance, a minimum dwell and a time-out. ``experts.act`` runs the active task's program.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from falcon_jax.envs import scene as S
from falcon_jax.envs.success import SubtaskObjects

N_PHASES = 16
CARRY_Z = 0.23  # TCP height while carrying (objects then clear the shelf's high tier)
OPEN, CLOSE = 1.0, -1.0  # gripper commands


class Program:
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
        """(target (N_PHASES, 3), yaw, grip, tol, hold, max_steps (N_PHASES,) each)."""
        if not 0 < len(self.rows) <= N_PHASES:
            raise ValueError(f"an expert program needs 1..{N_PHASES} phases, got {len(self.rows)}")
        rows = list(self.rows)
        last = rows[-1]
        # Pad with a final "stay" phase that never ends.
        while len(rows) < N_PHASES:
            rows.append(
                (last[0], last[1], last[2], jnp.float32(0.0), jnp.int32(10**6), jnp.int32(10**6))
            )
        return tuple(jnp.stack([r[i] for r in rows]) for i in range(6))


@dataclasses.dataclass(frozen=True)
class ExpertContext(SubtaskObjects):
    """One world's scene as the expert programs read it: the ``success.SubtaskObjects`` and

    ex: the ``experts.ExpertState`` (per-episode waypoint offsets ``grasp_offset`` /
    ``place_offset``). yaw (N_OBJ,): object yaws. q (6,): gripper joints (x, y, z offsets, yaw,
    pitch, roll); cur_yaw = q[3]. zg: TCP height that grasps A; hang: TCP height above A's bottom
    while A is held; gyaw: the grasp yaw for A; grasp_xy / grasp / above_a: the grasp point (with
    the per-episode offset) and the point 6 cm above A. handle (3,): the drawer knob now.
    """

    ex: Any
    yaw: jax.Array
    q: jax.Array
    cur_yaw: jax.Array
    zg: jax.Array
    hang: jax.Array
    gyaw: jax.Array
    grasp_xy: jax.Array
    grasp: jax.Array
    above_a: jax.Array
    handle: jax.Array

    def pick_place(self, prog: Program, target_xy, surface_z, lift_only=False) -> Program:
        """Grasp A, carry it above ``target_xy`` and set it down on a surface at ``surface_z``
        (lift_only: grasp and lift 13 cm, nothing more)."""
        pa, zg, hang, gyaw, cur_yaw = self.pa, self.zg, self.hang, self.gyaw, self.cur_yaw
        prog.add(self.above_a, gyaw, OPEN, tol=0.012, max_steps=30)
        prog.add(self.above_a, gyaw, OPEN, tol=0.006, hold=1, max_steps=10)  # settle first
        prog.add(self.grasp, gyaw, OPEN, tol=0.005, max_steps=15)
        prog.add(self.grasp, gyaw, CLOSE, tol=1.0, hold=4, max_steps=4)
        if lift_only:
            prog.add(
                jnp.concatenate([pa[:2], (zg + 0.13)[None]]), cur_yaw, CLOSE, tol=0.01, max_steps=30
            )
            return prog
        carry_z = jnp.maximum(CARRY_Z, surface_z + hang + 0.08)
        prog.add(jnp.concatenate([pa[:2], carry_z[None]]), cur_yaw, CLOSE, tol=0.03, max_steps=20)
        txy = target_xy + self.ex.place_offset
        prog.add(jnp.concatenate([txy, carry_z[None]]), cur_yaw, CLOSE, tol=0.012, max_steps=30)
        place_z = surface_z + hang + 0.012
        prog.add(jnp.concatenate([txy, place_z[None]]), cur_yaw, CLOSE, tol=0.006, max_steps=20)
        prog.add(jnp.concatenate([txy, place_z[None]]), cur_yaw, OPEN, tol=1.0, hold=3, max_steps=3)
        prog.add(
            jnp.concatenate([txy, (place_z + 0.08)[None]]), cur_yaw, OPEN, tol=0.02, max_steps=12
        )
        return prog

    def drawer(self, prog: Program, target_open) -> Program:
        """Grasp the knob, move the drawer to ``target_open`` m out, release and back off."""
        handle = self.handle
        hx0 = S.DRAWER_HANDLE[0]
        prog.add(handle + jnp.array([0.0, 0.0, 0.07]), 0.0, OPEN, tol=0.012, max_steps=30)
        prog.add(handle, 0.0, OPEN, tol=0.005, max_steps=15)
        prog.add(handle, 0.0, CLOSE, tol=1.0, hold=4, max_steps=4)
        at_target = jnp.array([hx0 - target_open, handle[1], handle[2]])
        prog.add(at_target, 0.0, CLOSE, tol=0.008, max_steps=30)
        prog.add(at_target, 0.0, OPEN, tol=1.0, hold=3, max_steps=3)
        prog.add(
            jnp.array([hx0 - target_open, handle[1], handle[2] + 0.1]),
            0.0,
            OPEN,
            tol=0.02,
            max_steps=12,
        )
        return prog
