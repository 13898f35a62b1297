"""The tabletop scene: one procedurally built MuJoCo model holding every object of the suite.

Every task runs in the same model, so one vmapped batch can mix tasks: a task decides which
object slots are *active* (placed on the table) and where; inactive ones are parked out of view,
behind the side camera. Per-episode appearance (colours, object scale, table texture, camera pose)
lives in the environment state, not in the model, so the model is shared by the whole batch.

World frame: table top at z = 0, x points away from the side camera (towards the furniture),
y to the left as seen by that camera, z up. Units: metres, radians, kilograms.

Collision groups (contype / conaffinity bits) keep MJX's all-pairs collision cheap:
  OBJ (1)    free objects: collide with objects, fingers and surfaces.
  FINGER (2) gripper fingers: collide with objects, surfaces and the button cap.
  SURF (4)   static or articulated supports (table, shelf tiers, drawer, pedestal, button base):
             collide with objects and fingers, never with each other.
  BUTTON (8) the button cap: fingers only.
Geom groups: 0 visible + colliding, 1 collision only (hidden from cameras), 2 visual only.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

OBJ, FINGER, SURF, BUTTON = 1, 2, 4, 8
GROUP_BOTH, GROUP_COLLISION, GROUP_VISUAL = 0, 1, 2

# --- layout (metres) -----------------------------------------------------------------------------
TABLE_X = (-0.32, 0.42)
TABLE_Y = (-0.50, 0.50)
TABLE_THICKNESS = 0.04
FLOOR_Z = -0.75

# Free workspace where task objects and targets are placed (in front of the furniture).
WORK_X = (-0.16, 0.08)
WORK_Y = (-0.24, 0.24)
# Object and target centres never lie at x > DRAWER_KEEPOUT[0] and y > DRAWER_KEEPOUT[1]: the open
# drawer, its knob and an open gripper's fingers around an object there would overlap.
DRAWER_KEEPOUT = (-0.07, 0.12)
# Support-height axis: a pedestal under A; for pushes a slab along the push (centre offset along
# the push direction), so the block stays raised while it moves.
PEDESTAL_HALF = (0.032, 0.032)
PUSH_SLAB_HALF = (0.05, 0.125)
PUSH_SLAB_OFFSET = 0.075

GRIPPER_HOME = (-0.05, 0.0, 0.22)
# Reach of the end effector (TCP) in world coordinates; the position servos are clipped to it.
EE_LOW = (-0.30, -0.42, 0.005)
EE_HIGH = (0.40, 0.42, 0.40)
ROT_LIMIT = (0.6, 0.6, 3.2)  # |roll|, |pitch|, |yaw| limits of the wrist (rad)
FINGER_MAX = 0.045  # each finger's travel: opening = 2 * q, up to 9 cm
# The finger joints' limits lie this far outside the servo's target range, so an open or empty
# closed gripper rests on its servo, not on a limit constraint (fewer rows for the solver).
FINGER_LIMIT_MARGIN = 0.004
FINGER_SPEED = 0.12  # m/s of each finger's servo target (full close in ~0.4 s)
# Grip force limit of each finger (N). Contacts are soft at 20 ms steps (~600 N/m against a 60 g
# block), so the fingers sink into what they hold by force / stiffness: ~5 mm a side on a 4 cm
# block at 3 N (~9 mm before, when the 500 N/m servo spring gave ~5 N), ~2 mm on a can; 2 fingers
# × 3 N × friction 1.6 still hold ten times an 80 g can's weight.
FINGER_FORCE = 3.0

# Drawer cabinet (back left); the drawer slides out towards -x.
CABINET_CENTER = (0.29, 0.31)
CABINET_HALF = (0.10, 0.13, 0.065)
DRAWER_FRONT_X = 0.185  # x of the cabinet's front face
DRAWER_TRAVEL = 0.16
DRAWER_SLIDE = dict(damping=8.0, armature=0.5, frictionloss=0.3)  # the drawer joint's dynamics
DRAWER_BOTTOM_Z = 0.02  # top of the drawer's bottom board
DRAWER_INNER_HALF = (0.085, 0.10)  # interior half extent (x, y)
DRAWER_HANDLE = (0.158, 0.31, 0.085)  # knob centre, drawer closed
DRAWER_HANDLE_HALF = (0.015, 0.03, 0.008)

# Two-level stepped shelf (back right): a low tier in front of a high tier.
SHELF_Y = -0.31
SHELF_HALF_Y = 0.12
SHELF_LOW = dict(x=(0.14, 0.26), top=0.05)
SHELF_HIGH = dict(x=(0.26, 0.38), top=0.13)

# Button (front left) that toggles the lamp sitting on the cabinet.
BUTTON_XY = (-0.20, 0.36)
BUTTON_BASE_HALF = (0.04, 0.04, 0.012)
BUTTON_CAP_HALF = (0.022, 0.022, 0.008)
BUTTON_TRAVEL = 0.012
BUTTON_SPRING = dict(stiffness=300.0, damping=3.0, armature=0.05)  # pushes the cap back up
BUTTON_PRESSED = 0.007  # depression that counts as a press
LAMP_POS = (0.31, 0.31, 0.13 + 0.03)
LAMP_RADIUS = 0.028

# Object slots. Sizes are half extents at scale 1; per-episode scale multiplies them.
N_BLOCKS = 4
N_CANS = 2
BLOCK_HALF = 0.02  # 4 cm cubes (the paper's regular block size)
CAN_RADIUS = 0.026
CAN_HALF_HEIGHT = 0.05  # 10 cm tall cans
CAN_CORE_HALF = 0.021  # square collision core inside the rounded can
N_PLATES = 2
PLATE_HALF = (0.055, 0.055, 0.002)  # cloth / plate targets: visual only
# Inactive slots wait at x = PARK_X - PARK_SPACING * i, behind the side camera, floating PARK_Z
# above the table plane with their gravity compensated (per world, see TabletopEnv._model): they
# touch nothing, so they add no contacts to the solver and cannot be disturbed.
PARK_X = -1.2
PARK_SPACING = 0.3
PARK_Z = 0.15
PARK_X_MIN = -3.8

# Cameras. The side camera looks at the workspace from the front-right, like CALVIN's static one.
SIDE_CAM_POS = (-0.62, -0.34, 0.62)
SIDE_CAM_TARGET = (0.07, 0.02, 0.02)
SIDE_CAM_FOVY = 50.0
WRIST_CAM_POS = (-0.075, 0.0, 0.09)  # in the gripper frame
WRIST_CAM_TARGET = (0.0, 0.0, -0.02)
WRIST_CAM_FOVY = 75.0

# Physics.
SIM_DT = 0.02
CONTROL_DT = 0.1  # 10 Hz control, 5 physics sub-steps

# Nouns of the object shapes. "brick" (a long block) and "bottle" (a slim tall can) are the unseen
# shapes: same slots as blocks / cans with other proportions, so the physics model stays the same.
OBJECT_KINDS = ("block", "can", "brick", "bottle")


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Ids and addresses into the compiled model (plain Python ints / numpy arrays)."""

    model: mujoco.MjModel
    # free objects: blocks 0..3, cans 0..1
    obj_body: np.ndarray  # (N_OBJ,)
    obj_qpos: np.ndarray  # (N_OBJ,) qpos address of each free joint
    obj_qvel: np.ndarray  # (N_OBJ,)
    obj_geom: np.ndarray  # (N_OBJ,) the object's collision geom
    obj_visual_geom: np.ndarray  # (N_OBJ,) the geom the cameras see (== obj_geom except cans)
    obj_kind: np.ndarray  # (N_OBJ,) 0 box slot (block / brick), 1 can slot (can / bottle)
    plate_mocap: np.ndarray  # (N_PLATES,)
    plate_geom: np.ndarray
    pedestal_mocap: int
    pedestal_geom: int
    gripper_qpos: np.ndarray  # (6,) x, y, z, yaw, pitch, roll
    finger_qpos: np.ndarray  # (2,)
    finger_geom: np.ndarray  # (2,)
    drawer_qpos: int
    button_qpos: int
    lamp_geom: int
    table_geom: int
    table_collider: int
    tcp_site: int
    side_cam: int
    wrist_cam: int

    @property
    def n_obj(self) -> int:
        return len(self.obj_body)


def _look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera quaternion looking from pos to target (camera looks along its -z, y up)."""
    pos, target, up = (np.asarray(v, np.float64) for v in (pos, target, up))
    back = pos - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    rot = np.stack([right, cam_up, back], axis=1)  # columns: camera x, y, z in world
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(-1))
    return quat


def _box(
    body,
    name,
    half,
    pos=(0, 0, 0),
    rgba=(0.5, 0.5, 0.5, 1),
    contype=0,
    conaffinity=0,
    group=GROUP_BOTH,
    **kw,
):
    return body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(half),
        pos=list(pos),
        rgba=list(rgba),
        contype=contype,
        conaffinity=conaffinity,
        group=group,
        **kw,
    )


def _limited_slide(body, name, axis, lo, hi, **dynamics):
    """A slide joint along ``axis`` held to [lo, hi] metres; ``dynamics``: damping, armature, ..."""
    return body.add_joint(
        name=name,
        type=mujoco.mjtJoint.mjJNT_SLIDE,
        axis=list(axis),
        range=[lo, hi],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        **dynamics,
    )


def _visual(body, name, gtype, size, pos=(0, 0, 0), rgba=(0.5, 0.5, 0.5, 1), **kw):
    return body.add_geom(
        name=name,
        type=gtype,
        size=list(size),
        pos=list(pos),
        rgba=list(rgba),
        contype=0,
        conaffinity=0,
        group=GROUP_VISUAL,
        **kw,
    )


def build_spec() -> mujoco.MjSpec:
    """Builds the scene as an MjSpec (see the module docstring for the layout)."""
    spec = mujoco.MjSpec()
    spec.modelname = "falcon_tabletop"
    opt = spec.option
    opt.timestep = SIM_DT
    # No step may call LAPACK: under vmap, XLA:CPU runs batched Cholesky factorisations on the
    # intra-op pool from inside the step's while loops and deadlocks on small (2-core) machines.
    # Hence: sparse inertia (MJX factorises it in pure JAX), the CG solver (no Hessian) and Euler
    # without implicit damping (MJX's implicit-damping update of the sparse inertia disagrees with
    # MuJoCo 4's sparse layout and couples unrelated dofs). Damping is therefore explicit, and the
    # servo gains below keep k·dt²/m and c·dt/m well inside the explicit stability region.
    opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    opt.solver = mujoco.mjtSolver.mjSOL_CG
    opt.iterations = 16
    opt.ls_iterations = 8
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    # mjx.ray indexes material colours, so the model needs at least one material.
    spec.add_material(name="default")
    # Bound MJX's dense contact arrays: cull far pairs, keep the deepest contacts.
    spec.add_numeric(name="max_geom_pairs", data=[20])
    spec.add_numeric(name="max_contact_points", data=[48])

    world = spec.worldbody
    # Collision: an infinite plane at the table top. (A huge box instead would make every pair
    # box-box, but MJX's box-box test misses contacts against a box that much larger than the
    # object.)
    world.add_geom(
        name="table_collider",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0, 0, 1],
        contype=SURF,
        conaffinity=0,
        group=GROUP_COLLISION,
        friction=[1.0, 0.01, 0.001],
    )
    tx, ty = TABLE_X, TABLE_Y
    _box(
        world,
        "table_top",
        ((tx[1] - tx[0]) / 2, (ty[1] - ty[0]) / 2, TABLE_THICKNESS / 2),
        ((tx[0] + tx[1]) / 2, (ty[0] + ty[1]) / 2, -TABLE_THICKNESS / 2),
        (0.62, 0.47, 0.32, 1),
        group=GROUP_VISUAL,
    )
    for i, (lx, ly) in enumerate(
        [
            (tx[0] + 0.04, ty[0] + 0.04),
            (tx[0] + 0.04, ty[1] - 0.04),
            (tx[1] - 0.04, ty[0] + 0.04),
            (tx[1] - 0.04, ty[1] - 0.04),
        ]
    ):
        leg_h = (-TABLE_THICKNESS - FLOOR_Z) / 2
        _box(
            world,
            f"table_leg{i}",
            (0.025, 0.025, leg_h),
            (lx, ly, FLOOR_Z + leg_h),
            (0.35, 0.27, 0.2, 1),
            group=GROUP_VISUAL,
        )
    _visual(
        world,
        "floor",
        mujoco.mjtGeom.mjGEOM_PLANE,
        (0, 0, 1),
        (0, 0, FLOOR_Z),
        (0.45, 0.45, 0.48, 1),
    )
    _visual(
        world,
        "back_wall",
        mujoco.mjtGeom.mjGEOM_BOX,
        (0.02, 2.0, 1.2),
        (1.2, 0, 0.2),
        (0.78, 0.80, 0.83, 1),
    )

    # --- drawer cabinet (visual housing) + drawer (slide joint) + lamp ---------------------------
    cx, cy = CABINET_CENTER
    hx, hy, hz = CABINET_HALF
    _box(world, "cabinet", (hx, hy, hz), (cx, cy, hz), (0.86, 0.84, 0.78, 1), group=GROUP_VISUAL)
    _visual(
        world,
        "lamp_base",
        mujoco.mjtGeom.mjGEOM_BOX,
        (0.03, 0.03, 0.008),
        (LAMP_POS[0], LAMP_POS[1], 2 * hz + 0.008),
        (0.25, 0.25, 0.25, 1),
    )
    _visual(
        world,
        "lamp",
        mujoco.mjtGeom.mjGEOM_SPHERE,
        (LAMP_RADIUS, 0, 0),
        LAMP_POS,
        (0.5, 0.5, 0.45, 1),
    )
    drawer = world.add_body(name="drawer", pos=[0, 0, 0])
    _limited_slide(drawer, "drawer_slide", (1, 0, 0), -DRAWER_TRAVEL, 0.0, **DRAWER_SLIDE)
    dcol = (0.55, 0.38, 0.24, 1)
    ix, iy = DRAWER_INNER_HALF
    inner_cx = DRAWER_FRONT_X + 0.005 + ix
    _box(
        drawer,
        "drawer_bottom",
        (ix, iy, 0.006),
        (inner_cx, cy, DRAWER_BOTTOM_Z - 0.006),
        dcol,
        contype=SURF,
        mass=0.4,
    )
    _box(
        drawer,
        "drawer_front",
        (0.0075, iy + 0.02, 0.048),
        (DRAWER_FRONT_X - 0.0025, cy, 0.062),
        (0.48, 0.32, 0.2, 1),
        contype=SURF,
        mass=0.2,
    )
    for side, sy in (("l", cy + iy + 0.004), ("r", cy - iy - 0.004)):
        _box(
            drawer,
            f"drawer_side_{side}",
            (ix, 0.004, 0.025),
            (inner_cx, sy, 0.04),
            dcol,
            group=GROUP_VISUAL,
        )
    _box(
        drawer,
        "drawer_back",
        (0.004, iy, 0.025),
        (inner_cx + ix + 0.004, cy, 0.04),
        dcol,
        group=GROUP_VISUAL,
    )
    _box(
        drawer,
        "drawer_handle",
        DRAWER_HANDLE_HALF,
        DRAWER_HANDLE,
        (0.2, 0.2, 0.22, 1),
        contype=SURF,
        mass=0.05,
        friction=[1.5, 0.01, 0.001],
    )
    for side, sy in (("l", 0.02), ("r", -0.02)):
        _box(
            drawer,
            f"drawer_stem_{side}",
            (0.012, 0.005, 0.006),
            (DRAWER_FRONT_X - 0.02, DRAWER_HANDLE[1] + sy, DRAWER_HANDLE[2]),
            (0.2, 0.2, 0.22, 1),
            group=GROUP_VISUAL,
        )

    # --- stepped shelf ----------------------------------------------------------------------------
    scol = (0.93, 0.93, 0.95, 1)
    for name, tier in (("shelf_low", SHELF_LOW), ("shelf_high", SHELF_HIGH)):
        x0, x1 = tier["x"]
        top = tier["top"]
        _box(
            world,
            name,
            ((x1 - x0) / 2, SHELF_HALF_Y, top / 2),
            ((x0 + x1) / 2, SHELF_Y, top / 2),
            scol if name == "shelf_low" else (0.82, 0.84, 0.9, 1),
            contype=SURF,
        )

    # --- button ----------------------------------------------------------------------------------
    bx, by = BUTTON_XY
    _box(
        world,
        "button_base",
        BUTTON_BASE_HALF,
        (bx, by, BUTTON_BASE_HALF[2]),
        (0.2, 0.2, 0.2, 1),
        contype=SURF,
    )
    button = world.add_body(name="button", pos=[bx, by, 2 * BUTTON_BASE_HALF[2]])
    _limited_slide(button, "button_press", (0, 0, 1), -BUTTON_TRAVEL, 0.0, **BUTTON_SPRING)
    _box(
        button,
        "button_cap",
        BUTTON_CAP_HALF,
        (0, 0, BUTTON_CAP_HALF[2]),
        (0.85, 0.1, 0.1, 1),
        contype=BUTTON,
        mass=0.02,
    )

    # --- targets and pedestal (mocap: placed per episode) ------------------------------------------
    for i in range(N_PLATES):
        plate = world.add_body(name=f"plate{i}", mocap=True, pos=[PARK_X, 0.3 + 0.3 * i, 0])
        _visual(
            plate, f"plate{i}_geom", mujoco.mjtGeom.mjGEOM_BOX, PLATE_HALF, (0, 0, PLATE_HALF[2])
        )
    pedestal = world.add_body(name="pedestal", mocap=True, pos=[PARK_X, -0.4, 0.015])
    _box(
        pedestal,
        "pedestal_geom",
        (0.03, 0.03, 0.015),
        (0, 0, 0),
        (0.35, 0.35, 0.38, 1),
        contype=SURF,
    )

    # --- free objects -----------------------------------------------------------------------------
    obj_aff = OBJ | FINGER | SURF
    for i in range(N_BLOCKS):
        b = world.add_body(name=f"block{i}", pos=[PARK_X - PARK_SPACING * i, 0, BLOCK_HALF])
        b.add_freejoint(name=f"block{i}_free")
        _box(
            b,
            f"block{i}_geom",
            (BLOCK_HALF,) * 3,
            rgba=(0.8, 0.1, 0.1, 1),
            contype=OBJ,
            conaffinity=obj_aff,
            mass=0.06,
            friction=[1.0, 0.01, 0.001],
        )
    for i in range(N_CANS):
        c = world.add_body(
            name=f"can{i}", pos=[PARK_X - PARK_SPACING * (N_BLOCKS + i), 0, CAN_HALF_HEIGHT]
        )
        c.add_freejoint(name=f"can{i}_free")
        # Cylinders do not collide with boxes in MJX: a square core collides, a capsule is seen.
        _box(
            c,
            f"can{i}_geom",
            (CAN_CORE_HALF, CAN_CORE_HALF, CAN_HALF_HEIGHT),
            contype=OBJ,
            conaffinity=obj_aff,
            group=GROUP_COLLISION,
            mass=0.08,
            friction=[1.0, 0.01, 0.001],
        )
        _visual(
            c,
            f"can{i}_visual",
            mujoco.mjtGeom.mjGEOM_CAPSULE,
            (CAN_RADIUS, CAN_HALF_HEIGHT - CAN_RADIUS, 0),
            rgba=(0.8, 0.1, 0.1, 1),
        )

    # --- floating 6-DoF parallel gripper -------------------------------------------------------------
    # Three slides and a yaw-pitch-roll gimbal about the tool centre point (TCP), so the joint vector
    # *is* the end-effector pose: R = Rz(yaw) Ry(pitch) Rx(roll), identity = fingers pointing down.
    base = world.add_body(name="gripper_base", pos=list(GRIPPER_HOME))
    hand = base.add_body(name="hand", gravcomp=1.0)
    # Servo damping lives in the joints, stiffness in the actuators.
    for name, axis in (("ee_x", (1, 0, 0)), ("ee_y", (0, 1, 0)), ("ee_z", (0, 0, 1))):
        hand.add_joint(
            name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(axis), armature=0.5, damping=60.0
        )
    for name, axis in (("ee_yaw", (0, 0, 1)), ("ee_pitch", (0, 1, 0)), ("ee_roll", (1, 0, 0))):
        hand.add_joint(
            name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis), armature=0.02, damping=0.6
        )
    gcol = (0.18, 0.19, 0.22, 1)
    _box(hand, "palm", (0.016, 0.058, 0.01), (0, 0, 0.036), gcol, group=GROUP_VISUAL, mass=0.4)
    hand.add_geom(
        name="wrist",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=[0.018, 0.03, 0],
        pos=[0, 0, 0.078],
        rgba=[0.3, 0.31, 0.35, 1],
        contype=0,
        conaffinity=0,
        group=GROUP_VISUAL,
        mass=0.1,
    )
    hand.add_site(name="tcp", pos=[0, 0, 0], size=[0.005, 0, 0])
    hand.add_camera(
        name="wrist",
        pos=list(WRIST_CAM_POS),
        quat=list(_look_at_quat(WRIST_CAM_POS, WRIST_CAM_TARGET, up=(1.0, 0.0, 0.0))),
        fovy=WRIST_CAM_FOVY,
    )
    for side, sign in (("left", 1.0), ("right", -1.0)):
        f = hand.add_body(name=f"finger_{side}", gravcomp=1.0)
        _limited_slide(
            f,
            f"finger_{side}_slide",
            (0, sign, 0),
            -FINGER_LIMIT_MARGIN,
            FINGER_MAX + FINGER_LIMIT_MARGIN,
            armature=0.2,
            damping=12.0,
        )
        _box(
            f,
            f"finger_{side}_geom",
            (0.014, 0.005, 0.026),
            (0, sign * 0.005, 0.0),
            (0.7, 0.72, 0.75, 1),
            contype=FINGER,
            conaffinity=OBJ | SURF | BUTTON,
            mass=0.03,
            friction=[1.6, 0.02, 0.002],
            condim=3,
        )
        _box(
            f,
            f"finger_{side}_link",
            (0.014, 0.005, 0.005),
            (0, sign * 0.005, 0.031),
            gcol,
            group=GROUP_VISUAL,
            mass=0.01,
        )

    # Position servos: stiff translation/rotation tracking, force-limited fingers.
    def servo(name, joint, kp, kv, lo, hi, force=None):
        a = spec.add_actuator(name=name, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        a.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        a.gainprm[0] = kp
        a.biasprm[0], a.biasprm[1], a.biasprm[2] = 0.0, -kp, -kv
        a.ctrlrange = [lo, hi]
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        if force is not None:
            a.forcerange = [-force, force]
            a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    for i, name in enumerate(("ee_x", "ee_y", "ee_z")):
        servo(
            f"act_{name}",
            name,
            1000.0,
            0.0,
            EE_LOW[i] - GRIPPER_HOME[i],
            EE_HIGH[i] - GRIPPER_HOME[i],
        )
    for name, lim in (
        ("ee_yaw", ROT_LIMIT[2]),
        ("ee_pitch", ROT_LIMIT[1]),
        ("ee_roll", ROT_LIMIT[0]),
    ):
        servo(f"act_{name}", name, 30.0, 0.0, -lim, lim)
    for side in ("left", "right"):
        servo(
            f"act_finger_{side}",
            f"finger_{side}_slide",
            500.0,
            0.0,
            0.0,
            FINGER_MAX,
            force=FINGER_FORCE,
        )

    spec.worldbody.add_camera(
        name="side",
        pos=list(SIDE_CAM_POS),
        quat=list(_look_at_quat(SIDE_CAM_POS, SIDE_CAM_TARGET)),
        fovy=SIDE_CAM_FOVY,
    )
    spec.worldbody.add_light(
        name="sun", pos=[0.2, -0.6, 1.8], dir=[-0.15, 0.3, -1.0], castshadow=False
    )
    return spec


@functools.lru_cache(maxsize=1)
def build() -> SceneIndex:
    """Compiles the scene once per process and returns the model with its index tables."""
    spec = build_spec()
    m = spec.compile()

    def jq(name):
        return int(m.jnt_qposadr[m.joint(name).id])

    def jv(name):
        return int(m.jnt_dofadr[m.joint(name).id])

    obj_names = [f"block{i}" for i in range(N_BLOCKS)] + [f"can{i}" for i in range(N_CANS)]
    obj_kind = [0] * N_BLOCKS + [1] * N_CANS
    obj_geom = [m.geom(f"{n}_geom").id for n in obj_names]
    obj_vis = [
        m.geom(f"{n}_visual").id if n.startswith("can") else m.geom(f"{n}_geom").id
        for n in obj_names
    ]
    return SceneIndex(
        model=m,
        obj_body=np.array([m.body(n).id for n in obj_names]),
        obj_qpos=np.array([jq(f"{n}_free") for n in obj_names]),
        obj_qvel=np.array([jv(f"{n}_free") for n in obj_names]),
        obj_geom=np.array(obj_geom),
        obj_visual_geom=np.array(obj_vis),
        obj_kind=np.array(obj_kind),
        plate_mocap=np.array([m.body_mocapid[m.body(f"plate{i}").id] for i in range(N_PLATES)]),
        plate_geom=np.array([m.geom(f"plate{i}_geom").id for i in range(N_PLATES)]),
        pedestal_mocap=int(m.body_mocapid[m.body("pedestal").id]),
        pedestal_geom=m.geom("pedestal_geom").id,
        gripper_qpos=np.array(
            [jq(n) for n in ("ee_x", "ee_y", "ee_z", "ee_yaw", "ee_pitch", "ee_roll")]
        ),
        finger_qpos=np.array([jq("finger_left_slide"), jq("finger_right_slide")]),
        finger_geom=np.array([m.geom("finger_left_geom").id, m.geom("finger_right_geom").id]),
        drawer_qpos=jq("drawer_slide"),
        button_qpos=jq("button_press"),
        lamp_geom=m.geom("lamp").id,
        table_geom=m.geom("table_top").id,
        table_collider=m.geom("table_collider").id,
        tcp_site=m.site("tcp").id,
        side_cam=m.camera("side").id,
        wrist_cam=m.camera("wrist").id,
    )
