"""A small, fast MuJoCo sim of a two-arm ALOHA-like robot with the InterACT paper's three sim tasks.

    env = AlohaEnv("transfer_cube", cameras=("top",), image_size=(480, 640), episode_len=400)
    obs, info = env.reset(seed=0)
    policy = scripted_policy(env)                      # a scripted demonstration for this episode
    obs, reward, terminated, truncated, info = env.step(policy(obs))

The scene is ACT's, built in code as an MJCF string (primitive geoms, no mesh files): two 6-DOF arms
with ViperX 300 link lengths, joint ranges and link masses, each with a parallel two-finger gripper,
face each other across a dark table (arm bases at x = -0.469 (left, arm1) and x = +0.469 (right, arm2),
y = 0.5; table top at z = 0; ACT's frame); cameras placed and aimed as ACT's (`top` sees the whole table
and both arms). Every link collides; no gravity compensation: position servos with the ViperX's
torque limits hold the arms. Physics step 0.002 s, 10 physics steps a control step (50 Hz). Rendering
has no shadows and no multisampling, so a small image costs about a millisecond.

Observation and action layout, as ACT's (left arm first):
    qpos, qvel (14,): per arm 6 joint angles (rad) + 1 gripper value, normalised 0 closed .. 1 open
                      from the finger position exactly as on the real ALOHA (normalize_gripper)
    action (14,):     per arm 6 joint-position targets + 1 normalised gripper target; targets outside
                      the joint limits (gripper: outside 0..1) are clipped to them

Scripted demonstrations (scripted_policy) follow end-effector waypoints with minimum-jerk timing,
through IK; every action they send moves each joint by at most 0.1 rad a step (SafetyFilter's limit).

Tasks (paper Sec. 4, Appendix A) and their subtasks, the columns of the paper's Table 1:
    transfer_cube:   right arm picks a 4 cm cube and hands it to the left arm in the air.
                     touch (right gripper touches the cube), lift (cube off the table, held by the
                     right gripper), transfer (cube held by BOTH left fingers, off the table, not
                     touched by the right gripper, for 10 consecutive control steps).
    peg_insertion:   right arm picks a peg, left arm a socket; the peg goes into the socket in the air.
                     grasp (each object held by its gripper, both off the table), contact (peg touches
                     the socket, both in the air), insert (peg touches the pin inside the socket, both
                     in the air).
    slot_insertion:  a 40 cm, 0.4 kg beam (too heavy for one gripper to hold level) is lifted by both
                     arms together and lowered into a 20 cm slot fixed on the table; the grippers hold
                     the beam 15 cm either side of its centre, so they come down beyond the slot's ends
                     (version 1's 50 cm rails took the fingers between them, and the 8 mm clearance
                     either side of the beam is a finger's thickness: off centre, a finger lands on a rail).
                     lift (beam held by both grippers, off the table, tilted less than 0.1 rad), insert
                     (beam inside the slot, between its rails, resting on the table, released by both).
A subtask counts once reached during the episode (as the paper reports); reward = subtasks reached.

Randomised object positions (uniform, from the reset seed; metres, table frame):
    cube   x [0.0, 0.2]   y [0.4, 0.6]                       (ACT's ranges)
    peg    x [0.1, 0.2]   y [0.4, 0.6]; socket x [-0.2, -0.1] y [0.4, 0.6]   (ACT's ranges)
    beam   x [-0.03, 0.03] y [0.42, 0.48]; slot x [-0.03, 0.03] y [0.60, 0.66]

AlohaHardware is the same reset/step interface for the real robot; what needs the robot is left to
implement (NotImplementedError says what), and the gripper conversion, loop timer and safety filter
are real and shared with the sim.

Imports only mujoco, numpy and the standard library.
"""
import collections
import os
import time

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # headless rendering; must be set before mujoco is imported

import mujoco
import numpy as np

TASKS = ("transfer_cube", "peg_insertion", "slot_insertion")
SUBTASKS = {"transfer_cube": ("touch", "lift", "transfer"),
            "peg_insertion": ("grasp", "contact", "insert"),
            "slot_insertion": ("lift", "insert")}
# Each task's version: raised when its scene, script or success check changes, so that demonstrations,
# checkpoints and experiment results of the old version are never mixed with the new (train.py keys
# its data and run directories, and every result, by it).
TASK_VERSIONS = {"transfer_cube": 1, "peg_insertion": 1, "slot_insertion": 2}
CAMERAS = ("top", "left_wrist", "right_wrist", "angle")

DT = 0.02  # control period (50 Hz)
PHYSICS_DT = 0.002  # do not raise with solref 0.01: grasps fail and the sim goes unstable at 0.004 s
SUBSTEPS = round(DT / PHYSICS_DT)
HOLD_STEPS = 10  # control steps the final "held" condition of transfer_cube must last

ARMS = ("left", "right")  # arm1, arm2
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
ARM_BASE_X = 0.469
ARM_BASE_Y = 0.5
# ViperX 300 joint ranges (rad), per arm; the gripper entry is the normalised 0..1
JOINT_LOWER = np.array([-np.pi, -1.85, -1.76, -np.pi, -1.87, -np.pi, 0.0] * 2)
JOINT_UPPER = np.array([np.pi, 1.26, 1.61, np.pi, 2.23, np.pi, 1.0] * 2)
GRIPPER_INDICES = (6, 13)

# Gripper fingers, in the real ALOHA's units: a finger position (m) that the robot reports and takes,
# normalised as (x - closed) / (open - closed). The sim's finger slide joints use the same positions:
# the inner faces of the pads meet at FINGER_TOUCH and are (x - FINGER_TOUCH) from the gripper's centre
# plane, so a 4 cm cube held reads about 0.60 (0.61 in ACT's scene). A "closed" target lies below
# FINGER_TOUCH: the actuator then squeezes whatever is between the fingers.
ALOHA_FINGER_OPEN, ALOHA_FINGER_CLOSED = 0.0580, 0.01844
FINGER_TOUCH = 0.0222
START_FINGER = 0.02239  # ACT's start pose: grippers nearly closed

# ViperX 300 link masses (kg), roughly the Interbotix model's; no gravity compensation
LINK_MASS = {"shoulder_link": 0.8, "upper_arm_link": 0.8, "upper_forearm_link": 0.32,
             "lower_forearm_link": 0.41, "wrist_link": 0.12, "gripper_link": 0.4, "finger": 0.02}
# Position servos, per joint in ARM_JOINTS order: kp (N m/rad), stiff enough to hold the arm against
# gravity within a few millimetres at the tool; light damping (N m s/rad), since a damper also resists
# the commanded motion; torque limits (N m) of the ViperX 300's Dynamixel servos (XM540: 10.6, two of
# them at the shoulder and elbow; XM430 at the wrist rotate); gearbox inertia as armature (kg m^2).
SERVO_KP = (800, 2000, 1000, 150, 300, 60)
SERVO_DAMPING = (5, 8, 5, 1, 1.5, 0.5)
SERVO_TORQUE = (10.6, 21, 21, 10.6, 10.6, 4.1)
SERVO_ARMATURE = 0.1
FINGER_KP, FINGER_DAMPING = 400, 60  # time constant 0.15 s: about 0.35 s from open to closed


# ----------------------------------------------------------------------------------------------------
# Shared with the hardware: gripper conversion, limits, loop timing


def normalize_gripper(position, open_pos=ALOHA_FINGER_OPEN, closed_pos=ALOHA_FINGER_CLOSED):
    """Finger position (m) -> normalised gripper value, 0 closed .. 1 open."""
    return (np.asarray(position, dtype=float) - closed_pos) / (open_pos - closed_pos)


def unnormalize_gripper(value, open_pos=ALOHA_FINGER_OPEN, closed_pos=ALOHA_FINGER_CLOSED):
    """Normalised gripper value -> finger position (m)."""
    return closed_pos + np.asarray(value, dtype=float) * (open_pos - closed_pos)


START_POSE = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, float(normalize_gripper(START_FINGER))] * 2)  # ACT's


ARM_INDICES = np.array([i for i in range(14) if i not in GRIPPER_INDICES])  # (12,) of the (14,) layout
GRIPPERS = np.array(GRIPPER_INDICES)  # (2,)


def split_action(action):
    """The (14,) layout -> (12,) arm joint values (left arm first) and (2,) gripper values."""
    action = np.asarray(action)
    return action[ARM_INDICES], action[GRIPPERS]


def join_qpos(joints, grippers):
    """(12,) arm joint values and (2,) gripper values -> the (14,) layout, per arm 6 joints + gripper."""
    out = np.empty(14)
    out[ARM_INDICES], out[GRIPPERS] = joints, grippers
    return out


ARM_START, _ = split_action(START_POSE)  # (12,)
ARM_LOWER, _ = split_action(JOINT_LOWER)
ARM_UPPER, _ = split_action(JOINT_UPPER)


def check_action(action):
    """A (14,) finite action, clipped to the joint limits (gripper to 0..1)."""
    action = np.asarray(action, dtype=float)
    if action.shape != (14,):
        raise ValueError(f"action must have shape (14,), got {action.shape}")
    if not np.isfinite(action).all():
        raise ValueError(f"action must be finite, got NaN or inf at indices {np.flatnonzero(~np.isfinite(action)).tolist()}")
    return np.minimum(np.maximum(action, JOINT_LOWER), JOINT_UPPER)  # np.clip's result, in a third of its time


class SafetyFilter:
    """Makes a target safe to send to the robot: refuses NaN and inf, clips to the joint limits, and
    limits how far each joint may move in one control step (rad; grippers in normalised units)."""

    def __init__(self, max_step=0.1, max_gripper_step=1.0):
        self.max_delta = np.array(([max_step] * 6 + [max_gripper_step]) * 2)

    def __call__(self, target, current):
        target, current = check_action(target), np.asarray(current, dtype=float)
        return np.clip(target, current - self.max_delta, current + self.max_delta)


class LoopTimer:
    """Keeps a control loop at `hz`: wait() sleeps until the next tick. If a step overran, it resyncs
    instead of rushing to catch up, and counts the overrun."""

    def __init__(self, hz=50.0, clock=time.monotonic, sleep=time.sleep):
        self.period, self.clock, self.sleep = 1.0 / hz, clock, sleep
        self.next_tick, self.overruns = None, 0

    def wait(self):
        now = self.clock()
        if self.next_tick is None:
            self.next_tick = now
        self.next_tick += self.period
        if self.next_tick > now:
            self.sleep(self.next_tick - now)
        else:
            self.overruns += 1
            self.next_tick = now


# ----------------------------------------------------------------------------------------------------
# The scene, as an MJCF string


def _look_at(pos, target, up=(0, 0, 1)):
    """xyaxes of a camera at pos looking at target (MuJoCo cameras look along their -z)."""
    forward = np.subtract(target, pos) / np.linalg.norm(np.subtract(target, pos))
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return " ".join(f"{v:.4f}" for v in (*right, *np.cross(right, forward)))


def _arm_xml(side):
    """One ViperX-300-like arm. Link offsets are the ViperX 300's (ACT's sim). Every link collides (MuJoCo skips
    a body's parent and child); the two fingers of a gripper are excluded from each other."""
    x, yaw = (-ARM_BASE_X, 0) if side == "left" else (ARM_BASE_X, np.pi)
    r, mass, damping = "3.14159", LINK_MASS, dict(zip(ARM_JOINTS, SERVO_DAMPING))
    wrist_cam = _look_at((0.05, 0, 0.16), (0.15, 0, 0), up=(1, 0, 0))  # ACT's: 10 cm behind, 16 cm above
    return f"""
    <body name="{side}/base" pos="{x} {ARM_BASE_Y} 0" euler="0 0 {yaw}" childclass="arm">
      <geom type="box" size=".07 .07 .01" pos="0 0 .01" class="motor"/>
      <body name="{side}/shoulder_link" pos="0 0 0.079">
        <joint name="{side}/waist" damping="{damping['waist']}" axis="0 0 1" range="-{r} {r}"/>
        <geom type="cylinder" size=".045 .03" mass="{mass['shoulder_link']}" class="motor"/>
        <body name="{side}/upper_arm_link" pos="0 0 0.048">
          <joint name="{side}/shoulder" damping="{damping['shoulder']}" axis="0 1 0" range="-1.85 1.26"/>
          <geom type="box" fromto="0 0 0.02 0.06 0 0.28" size=".03 .025" mass="{mass['upper_arm_link']}"/>
          <body name="{side}/upper_forearm_link" pos="0.06 0 0.3">
            <joint name="{side}/elbow" damping="{damping['elbow']}" axis="0 1 0" range="-1.76 1.61"/>
            <geom type="cylinder" fromto="0 -.03 0 0 .03 0" size=".03" class="motor"/>
            <geom type="box" fromto="0.03 0 0 0.2 0 0" size=".025 .02" mass="{mass['upper_forearm_link']}"/>
            <body name="{side}/lower_forearm_link" pos="0.2 0 0">
              <joint name="{side}/forearm_roll" damping="{damping['forearm_roll']}" axis="1 0 0" range="-{r} {r}"/>
              <geom type="box" fromto="0 0 0 0.09 0 0" size=".022 .018" mass="{mass['lower_forearm_link']}"/>
              <body name="{side}/wrist_link" pos="0.1 0 0">
                <joint name="{side}/wrist_angle" damping="{damping['wrist_angle']}" axis="0 1 0" range="-1.87 2.23"/>
                <geom type="cylinder" fromto="0 -.025 0 0 .025 0" size=".022" mass="{mass['wrist_link']}" class="motor"/>
                <body name="{side}/gripper_link" pos="0.07 0 0">
                  <joint name="{side}/wrist_rotate" damping="{damping['wrist_rotate']}" axis="1 0 0" range="-{r} {r}"/>
                  <geom type="box" pos=".05 0 0" size=".035 .05 .012" mass="{mass['gripper_link']}"/>
                  <site name="{side}/tool" pos="0.13 0 0" group="5"/>
                  <camera name="{side}_wrist" pos="0.05 0 0.16" xyaxes="{wrist_cam}" fovy="20"/>
                  <body name="{side}/finger_a">
                    <joint name="{side}/finger_a" type="slide" axis="0 1 0" ref="{FINGER_TOUCH}" range="{FINGER_TOUCH} {ALOHA_FINGER_OPEN}" class="finger"/>
                    <geom type="box" pos=".115 .004 0" size=".025 .004 .006" mass="{mass['finger']}" class="pad"/>
                  </body>
                  <body name="{side}/finger_b">
                    <joint name="{side}/finger_b" type="slide" axis="0 -1 0" ref="{FINGER_TOUCH}" range="{FINGER_TOUCH} {ALOHA_FINGER_OPEN}" class="finger"/>
                    <geom type="box" pos=".115 -.004 0" size=".025 .004 .006" mass="{mass['finger']}" class="pad"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _task_xml(task):
    """The task's objects. Free bodies are placed at reset; the slot is a fixed body moved at reset."""
    if task == "transfer_cube":
        return """
    <body name="cube" pos="0.1 0.5 0.02"><freejoint/>
      <geom name="cube" type="box" size=".02 .02 .02" mass="0.05" class="object" rgba=".9 .1 .1 1"/></body>"""
    if task == "peg_insertion":
        # socket: 8 cm long tube with a 2.8 cm square hole along x, open at +x, a pin inside at -x
        walls = "".join(
            f'<geom name="socket_{n}" type="box" pos="0 {y} {z}" size=".04 {sy} {sz}" class="object" rgba=".1 .3 .9 1"/>'
            for n, y, z, sy, sz in [("left", .017, 0, .003, .02), ("right", -.017, 0, .003, .02),
                                    ("top", 0, .017, .014, .003), ("bottom", 0, -.017, .014, .003)])
        return f"""
    <body name="peg" pos="0.15 0.5 0.01"><freejoint/>
      <geom name="peg" type="box" size=".06 .01 .01" mass="0.02" class="object" rgba=".9 .1 .1 1"/></body>
    <body name="socket" pos="-0.15 0.5 0.02"><freejoint/>{walls}
      <geom name="pin" type="box" pos="-0.03 0 0" size=".01 .008 .008" mass="0.005" class="object" rgba=".9 .9 .1 1"/></body>"""
    if task == "slot_insertion":
        return """
    <body name="beam" pos="0 0.45 0.015"><freejoint/>
      <geom name="beam" type="box" size=".2 .015 .015" mass="0.4" class="object" rgba=".9 .5 .1 1"/></body>
    <body name="slot" pos="0 0.63 0">
      <geom name="slot_rail_a" type="box" pos="0 .031 .02" size=".1 .008 .02" class="object" rgba=".3 .6 .3 1"/>
      <geom name="slot_rail_b" type="box" pos="0 -.031 .02" size=".1 .008 .02" class="object" rgba=".3 .6 .3 1"/></body>"""
    raise ValueError(f"unknown task {task!r}, expected one of {list(TASKS)}")


def build_mjcf(task, image_size=(480, 640)):
    """The scene as ACT's (its assets/scene.xml): a dark 1.22 x 0.76 m table centred at (0, 0.6), black
    background, three directional lights, cameras placed and aimed as there."""
    h, w = image_size
    arm_actuators = "".join(
        f'<position name="{s}/{j}" joint="{s}/{j}" kp="{kp}" forcerange="-{f} {f}" ctrlrange="{lo} {hi}"/>'
        for s in ARMS for j, kp, f, lo, hi in zip(ARM_JOINTS, SERVO_KP, SERVO_TORQUE, JOINT_LOWER[:6], JOINT_UPPER[:6]))
    finger_actuators = "".join(
        f'<position name="{s}/{f}" joint="{s}/{f}" kp="{FINGER_KP}" ctrlrange="{ALOHA_FINGER_CLOSED} {ALOHA_FINGER_OPEN}"/>'
        for s in ARMS for f in ("finger_a", "finger_b"))
    table_centre = (0, 0.6, 0)
    lights = "".join(f'<light directional="true" pos="{x} {y} 1" dir="{-x} {0.6 - y} -1" castshadow="false" '
                     f'diffuse=".5 .5 .5" specular="0 0 0"/>' for x, y in ((0, 1.2), (-1, 0), (1, 0)))
    return f"""
<mujoco model="aloha_{task}">
  <compiler angle="radian"/>
  <option timestep="{PHYSICS_DT}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual><quality shadowsize="0" offsamples="0"/><headlight ambient=".25 .25 .25" diffuse="0 0 0" specular="0 0 0"/><global offwidth="{max(w, 640)}" offheight="{max(h, 480)}"/></visual>
  <default>
    <default class="arm">
      <joint armature="{SERVO_ARMATURE}"/>
      <geom condim="3" friction="0.5" rgba=".12 .12 .12 1"/>
      <default class="motor"><geom rgba=".3 .3 .32 1"/></default>
      <default class="finger"><joint damping="{FINGER_DAMPING}" armature="0.01"/></default>
      <default class="pad"><geom condim="4" friction="1.5 0.005 0.0001" solref="0.01 1" rgba=".5 .5 .5 1"/></default>
    </default>
    <default class="object"><geom condim="4" friction="1 0.005 0.0001" solref="0.01 1"/></default>
  </default>
  <worldbody>
    {lights}
    <geom name="table" type="box" pos="0 0.6 -0.02" size="0.61 0.38 0.02" rgba=".22 .22 .22 1"
          condim="4" friction="1 0.005 0.0001"/>
    <camera name="top" pos="0 0.6 0.8" xyaxes="1 0 0 0 1 0" fovy="78"/>
    <camera name="angle" pos="0 0 0.6" xyaxes="{_look_at((0, 0, 0.6), table_centre)}" fovy="78"/>
    {_arm_xml("left")}{_arm_xml("right")}{_task_xml(task)}
  </worldbody>
  <contact>
    <exclude body1="left/finger_a" body2="left/finger_b"/><exclude body1="right/finger_a" body2="right/finger_b"/>
  </contact>
  <actuator>{arm_actuators}{finger_actuators}</actuator>
</mujoco>"""


# ----------------------------------------------------------------------------------------------------
# The environment


def _geom_label(model, geom):
    """What a geom counts as in the subtask checks: a finger ("left/finger_a"), an object ("cube", "peg",
    "pin", "beam"), one of the parts of a multi-geom object ("socket", "slot"), "table", or ""."""
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or ""
    body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[geom]) or ""
    if "/finger" in body:
        return body
    if name.startswith(("socket_", "slot_")):
        return name.split("_")[0]
    return name


class AlohaEnv:
    """The gymnasium-shaped environment (reset/step), without depending on gymnasium."""

    def __init__(self, task, cameras=("top",), image_size=(480, 640), episode_len=400):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}, expected one of {list(TASKS)}")
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}, expected a subset of {list(CAMERAS)}")
        if len(image_size) != 2 or min(image_size) < 1:
            raise ValueError(f"image_size must be (H, W) with H, W >= 1, got {image_size}")
        if episode_len < 1:
            raise ValueError(f"episode_len must be >= 1, got {episode_len}")
        self.task, self.cameras, self.image_size, self.episode_len = task, tuple(cameras), tuple(image_size), episode_len
        self.subtask_names = SUBTASKS[task]
        self.max_reward = len(self.subtask_names)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(task, self.image_size))
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, *self.image_size) if self.cameras else None
        m = self.model
        jid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        aid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        self.arm_qadr = np.array([m.jnt_qposadr[jid(f"{s}/{j}")] for s in ARMS for j in ARM_JOINTS])  # (12,)
        self.arm_dadr = np.array([m.jnt_dofadr[jid(f"{s}/{j}")] for s in ARMS for j in ARM_JOINTS])
        fingers = [[f"{s}/finger_a", f"{s}/finger_b"] for s in ARMS]
        self.finger_qadr = np.array([[m.jnt_qposadr[jid(f)] for f in pair] for pair in fingers])  # (2 arms, 2)
        self.finger_dadr = np.array([[m.jnt_dofadr[jid(f)] for f in pair] for pair in fingers])
        self.arm_ctrl = np.array([aid(f"{s}/{j}") for s in ARMS for j in ARM_JOINTS])
        self.finger_ctrl = np.array([[aid(f) for f in pair] for pair in fingers])  # (2 arms, 2)
        # what each geom is, for the contact-based subtask checks
        self.geom_label = np.array([_geom_label(m, g) for g in range(m.ngeom)], dtype=object)
        bodies = {b: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in ("cube", "peg", "socket", "beam", "slot")}
        self.object_qadr = {b: m.jnt_qposadr[m.body_jntadr[i]] for b, i in bodies.items() if i >= 0 and b != "slot"}
        self.slot_body = bodies["slot"]  # -1 unless slot_insertion
        self.rng = np.random.default_rng()

    # -- reset, step, observe

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.arm_qadr] = ARM_START
        self.data.qpos[self.finger_qadr] = START_FINGER
        self.object_poses = self._place_objects()
        self._apply(START_POSE)
        mujoco.mj_forward(self.model, self.data)
        self.t = 0
        self.reached = {name: False for name in self.subtask_names}
        self.hold_count = 0
        return self._observe(), self._info()

    def _place_objects(self):
        """Sample the task's object positions (module docstring ranges) and put them there; {name: (x, y)}."""
        poses = TASK_OBJECTS[self.task](self.rng.uniform)
        for name, (x, y) in poses.items():
            if name == "slot":  # fixed to the table: move the body itself
                self.model.body_pos[self.slot_body, :2] = (x, y)
            else:
                adr = self.object_qadr[name]
                self.data.qpos[adr:adr + 2] = (x, y)
                self.data.qpos[adr + 3:adr + 7] = (1, 0, 0, 0)
        return poses

    def place(self, name, xy):
        """Put the free object `name` at table position xy (x, y), upright, keeping its height: a controlled
        change of one thing at t = 0 (train.py's probe). Returns the observation."""
        if name not in self.object_qadr:
            raise ValueError(f"unknown object {name!r}, expected one of {sorted(self.object_qadr)}")
        adr = self.object_qadr[name]
        self.data.qpos[adr:adr + 2] = xy
        self.data.qpos[adr + 3:adr + 7] = (1, 0, 0, 0)
        self.object_poses[name] = tuple(xy)
        mujoco.mj_forward(self.model, self.data)
        return self._observe()

    def object_pose(self, name):
        """Position (3,) and quaternion (4,) of a free object ("cube", "peg", "socket", "beam")."""
        adr = self.object_qadr[name]
        return self.data.qpos[adr:adr + 3], self.data.qpos[adr + 3:adr + 7]

    def _apply(self, action):
        joints, grippers = split_action(action)
        self.data.ctrl[self.arm_ctrl] = joints
        fingers = unnormalize_gripper(grippers)  # (2,) finger positions (m), ALOHA's
        self.data.ctrl[self.finger_ctrl] = fingers[:, None]

    def step(self, action):
        self._apply(check_action(action))
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.t += 1
        self._update_subtasks()
        obs, info = self._observe(), self._info()
        terminated = info["success"]
        truncated = self.t >= self.episode_len and not terminated
        return obs, float(sum(self.reached.values())), terminated, truncated, info

    def _observe(self):
        d = self.data
        finger, finger_vel = d.qpos[self.finger_qadr[:, 0]], d.qvel[self.finger_dadr[:, 0]]  # (2,): finger a of each arm
        qpos = join_qpos(d.qpos[self.arm_qadr], normalize_gripper(finger))
        qvel = join_qpos(d.qvel[self.arm_dadr], finger_vel / (ALOHA_FINGER_OPEN - ALOHA_FINGER_CLOSED))
        return {"qpos": qpos, "qvel": qvel, "images": self.render()}

    def render(self):
        images = {}
        for cam in self.cameras:
            self.renderer.update_scene(self.data, camera=cam)
            images[cam] = self.renderer.render()  # (H, W, 3) uint8, a new array
        return images

    def _info(self):
        return {"subtasks": dict(self.reached), "success": self.reached[self.subtask_names[-1]], "t": self.t}

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    # -- subtasks

    def contacts(self):
        """The set of frozenset({label_a, label_b}) of geoms in contact now."""
        pairs = self.geom_label[self.data.contact.geom[:self.data.ncon]].tolist()  # [[label, label], ...]
        return {frozenset(p) for p in pairs}

    def _update_subtasks(self):
        now = TASK_SUBTASKS[self.task](self, Contacts(self.contacts()))  # {subtask: holds at this step}
        for name, value in now.items():
            self.reached[name] = self.reached[name] or bool(value)
        # a later subtask implies the earlier ones were reached (e.g. contact without a "grasp" frame)
        names = self.subtask_names
        for i in range(len(names) - 1, 0, -1):
            if self.reached[names[i]]:
                self.reached[names[i - 1]] = True


class Contacts:
    """The geom pairs in contact at this step, and the predicates the subtask checks are written in."""

    def __init__(self, pairs):
        self.pairs = pairs

    def touching(self, a, b):
        return frozenset((a, b)) in self.pairs

    def touched_by(self, obj, side):  # either finger of that arm's gripper
        return self.touching(obj, f"{side}/finger_a") or self.touching(obj, f"{side}/finger_b")

    def held_by(self, obj, side):  # both fingers
        return self.touching(obj, f"{side}/finger_a") and self.touching(obj, f"{side}/finger_b")

    def on_table(self, obj):
        return self.touching(obj, "table")


# ----------------------------------------------------------------------------------------------------
# Scripted demonstrations: end-effector waypoints -> damped-least-squares IK -> joint targets


def _quat_from_mat(mat):
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat, dtype=float).reshape(9))
    return q


def _mat_from_quat(quat):
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=float))
    return mat.reshape(3, 3)


def _slerp(q0, q1, s):
    d = np.dot(q0, q1)
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


def _rot_y(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def gripper_orientation(side, pitch):
    """Gripper frame (x: approach, y: finger slide) for an arm facing the table centre, pitched down by
    `pitch` rad: 0 points horizontally at the other arm, pi/2 points straight down."""
    yaw = 0.0 if side == "left" else np.pi
    return _quat_from_mat(_rot_z(yaw) @ _rot_y(pitch))


class ArmIK:
    """Damped least squares on the tool site's Jacobian (mj_jacSite), on a scratch MjData."""

    def __init__(self, env, side, damping=0.05):
        m = env.model
        self.model, self.data, self.damping = m, mujoco.MjData(m), damping
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{side}/tool")
        arm = slice(0, 6) if side == "left" else slice(6, 12)
        self.qadr, self.dadr = env.arm_qadr[arm], env.arm_dadr[arm]
        self.lower, self.upper = ARM_LOWER[arm], ARM_UPPER[arm]

    def forward(self, q):
        """Tool position (3,) and orientation quaternion (4,) at joint angles q (6,)."""
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), _quat_from_mat(self.data.site_xmat[self.site])

    def solve(self, q, pos, quat, iters=30, tol=1e-5):
        q = np.array(q, dtype=float)
        jacp, jacr, err_rot = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv)), np.zeros(3)
        for _ in range(iters):
            site_pos, site_quat = self.forward(q)
            mujoco.mju_subQuat(err_rot, quat, site_quat)  # in the site frame
            err = np.concatenate([pos - site_pos, self.data.site_xmat[self.site].reshape(3, 3) @ err_rot])
            if np.linalg.norm(err) < tol:
                break
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, jacp, jacr, self.site)
            jac = np.vstack([jacp[:, self.dadr], jacr[:, self.dadr]])  # (6, 6)
            dq = jac.T @ np.linalg.solve(jac @ jac.T + self.damping ** 2 * np.eye(6), err)
            q = np.clip(q + dq, self.lower, self.upper)
        return q


def minimum_jerk(s):
    """Time scaling 0..1 -> 0..1 with zero velocity and acceleration at both ends (10s^3 - 15s^4 + 6s^5)."""
    return s ** 3 * (10 - 15 * s + 6 * s ** 2)


class WaypointPolicy:
    """Follows per-arm end-effector waypoints [(t, pos, quat, gripper)] with minimum-jerk timing between
    them. The first move, from the start pose to the first waypoint, is planned in joint space (to IK's
    solution there): a Cartesian path from the start pose would take the wrist through its singularity
    (forearm roll and wrist rotate aligned) and flip it. Later moves are straight Cartesian lines (slerp
    for orientation) through IK warm-started at the previous step's solution."""

    def __init__(self, env, waypoints):
        self.waypoints = waypoints
        self.ik = {side: ArmIK(env, side) for side in ARMS}
        start = {"left": ARM_START[:6], "right": ARM_START[6:]}
        self.first = {side: self.ik[side].solve(start[side], *waypoints[side][1][1:3], iters=300) for side in ARMS}
        self.q = dict(start)
        self.start = start
        self.t = 0

    def target(self, side, t):
        """Tool position, orientation and gripper value at control step t, by minimum-jerk interpolation."""
        wps = self.waypoints[side]
        t = min(max(t, wps[0][0]), wps[-1][0])
        for (t0, p0, q0, g0), (t1, p1, q1, g1) in zip(wps, wps[1:]):
            if t0 <= t <= t1:
                s = minimum_jerk((t - t0) / max(t1 - t0, 1))
                return p0 + s * (p1 - p0), _slerp(q0, q1, s), g0 + s * (g1 - g0)
        return wps[-1][1:]

    def __call__(self, obs=None):
        self.t += 1
        action = []
        for side in ARMS:
            pos, quat, grip = self.target(side, self.t)
            t0, t1 = self.waypoints[side][0][0], self.waypoints[side][1][0]
            if self.t <= t1:  # first move: joint space
                s = minimum_jerk((self.t - t0) / max(t1 - t0, 1))
                self.q[side] = self.start[side] + s * (self.first[side] - self.start[side])
            else:
                self.q[side] = self.ik[side].solve(self.q[side], pos, quat)
            action += [*self.q[side], grip]
        return np.array(action)


def scripted_policy(env, noise=0.0, seed=None):
    """The scripted demonstration for env's current episode (call after env.reset). `noise` (m) jitters
    the free-space waypoints (meeting points, approach heights) so demonstrations vary."""
    rng = np.random.default_rng(seed)
    jitter = lambda: rng.normal(0, noise, 3) if noise > 0 else np.zeros(3)
    ik = {side: ArmIK(env, side) for side in ARMS}
    home = {side: ik[side].forward(ARM_START[:6]) for side in ARMS}
    poses = Poses(start={side: _wp(0, home[side][0], home[side][1], 1) for side in ARMS},
                  down={side: gripper_orientation(side, np.pi / 2) for side in ARMS},
                  level={side: gripper_orientation(side, 0.0) for side in ARMS})
    objects = {name: np.array([x, y]) for name, (x, y) in env.object_poses.items()}
    left, right = TASK_WAYPOINTS[env.task](objects, poses, jitter)
    return WaypointPolicy(env, {"left": left, "right": right})


Poses = collections.namedtuple("Poses", "start down level")  # per arm: start waypoint, gripper down / level


def _wp(t, pos, quat, grip):
    """A waypoint: at control step t, tool at pos (3,) with orientation quat (4,), gripper 0..1."""
    return t, np.asarray(pos, dtype=float), quat, float(grip)


def _xyz(xy, z):
    return np.array([xy[0], xy[1], z])


# ----------------------------------------------------------------------------------------------------
# The tasks: for each, where its objects start, its subtasks (Table 1's columns), its scripted waypoints


def transfer_cube_objects(u):
    return {"cube": (u(0.0, 0.2), u(0.4, 0.6))}  # ACT's ranges


def transfer_cube_subtasks(env, c):
    """touch: the right gripper touches the cube; lift: the cube in the air, touched by the right
    gripper; transfer: held by both left fingers, in the air, not touched by the right, HOLD_STEPS steps."""
    in_air = not c.on_table("cube") and env.object_pose("cube")[0][2] > 0.04
    handed_over = in_air and c.held_by("cube", "left") and not c.touched_by("cube", "right")
    env.hold_count = env.hold_count + 1 if handed_over else 0
    return {"touch": c.touched_by("cube", "right"), "lift": in_air and c.touched_by("cube", "right"),
            "transfer": env.hold_count >= HOLD_STEPS}


CUBE_GRASP_POINT = (0, 0, 0.015)  # where the right tool closes on the cube, from the cube's centre


def transfer_cube_waypoints(obj, p, jitter):
    """The right arm picks the cube from above and lifts it to a meeting point; the left comes in level
    from -x, closes under the right's finger tips; the right lets go and moves up."""
    cube = _xyz(obj["cube"], 0.02)
    meet = np.array([0.0, 0.5, 0.22]) + jitter()
    above = cube + [0, 0, 0.12] + jitter()
    grasp = cube + CUBE_GRASP_POINT  # finger tips 5 mm above the cube's centre: the top half
    down, level = p.down["right"], p.level["left"]
    right = [p.start["right"], _wp(50, above, down, 1), _wp(90, grasp, down, 1), _wp(110, grasp, down, 0),
             _wp(170, meet + [0, 0, 0.015], down, 0), _wp(235, meet + [0, 0, 0.015], down, 0),
             _wp(255, meet + [0, 0, 0.015], down, 1), _wp(320, meet + [0, 0, 0.12], down, 1)]
    left_grasp = meet + [0.012, 0, -0.009]  # the left pads under the right's finger tips
    left = [p.start["left"], _wp(130, meet + [-0.12, 0, -0.009], level, 1), _wp(190, left_grasp, level, 1),
            _wp(215, left_grasp, level, 0), _wp(260, left_grasp, level, 0),
            _wp(310, left_grasp + [-0.05, 0, 0.03], level, 0)]
    return left, right


def peg_insertion_objects(u):
    return {"peg": (u(0.1, 0.2), u(0.4, 0.6)), "socket": (u(-0.2, -0.1), u(0.4, 0.6))}  # ACT's ranges


def peg_insertion_subtasks(env, c):
    """grasp: each object held by its gripper, both in the air; contact: the peg touches the socket in
    the air; insert: the peg touches the pin inside the socket, in the air."""
    in_air = not c.on_table("peg") and not c.on_table("socket")
    return {"grasp": in_air and c.held_by("peg", "right") and c.held_by("socket", "left"),
            "contact": in_air and (c.touching("peg", "socket") or c.touching("peg", "pin")),
            "insert": in_air and c.touching("peg", "pin")}


# where each arm's tool closes on its object, from the object's centre (m): the left grasps the socket's
# back half from above, the right the peg's outer end
PEG_GRASP_POINTS = {"socket": (-0.025, 0, 0.015), "peg": (0.035, 0, 0.01)}
# and on the beam, 15 cm either side of its centre
BEAM_GRASP_POINTS = {"left": (-0.15, 0, 0.012), "right": (0.15, 0, 0.012)}
# the arms that pick an object from the table in a task's demonstrations: (arm, object, grasp point), for
# the analysis scripts in results/
PICKS = {"transfer_cube": (("right", "cube", CUBE_GRASP_POINT),),
         "peg_insertion": (("left", "socket", PEG_GRASP_POINTS["socket"]), ("right", "peg", PEG_GRASP_POINTS["peg"])),
         "slot_insertion": tuple((side, "beam", point) for side, point in BEAM_GRASP_POINTS.items())}


def peg_insertion_waypoints(obj, p, jitter):
    """Each arm picks its object from above and lifts it; the right pushes the peg into the socket."""
    peg, socket = _xyz(obj["peg"], 0.01), _xyz(obj["socket"], 0.02)
    socket_air = np.array([-0.10, 0.5, 0.20]) + jitter()
    grasp_socket, grasp_peg = (np.array(PEG_GRASP_POINTS[name]) for name in ("socket", "peg"))
    down_l, down_r = p.down["left"], p.down["right"]
    left = [p.start["left"], _wp(50, socket + grasp_socket + [0, 0, 0.1], down_l, 1),
            _wp(90, socket + grasp_socket, down_l, 1), _wp(110, socket + grasp_socket, down_l, 0),
            _wp(170, socket_air + grasp_socket, down_l, 0)]
    peg_out = socket_air + [0.11, 0, 0]  # peg tip 1 cm outside the socket's opening
    peg_in = socket_air + [0.035, 0, 0]  # peg tip 5 mm past the pin's face
    right = [p.start["right"], _wp(50, peg + grasp_peg + [0, 0, 0.1], down_r, 1), _wp(90, peg + grasp_peg, down_r, 1),
             _wp(110, peg + grasp_peg, down_r, 0), _wp(170, peg_out + grasp_peg, down_r, 0),
             _wp(190, peg_out + grasp_peg, down_r, 0), _wp(260, peg_in + grasp_peg, down_r, 0)]
    return left, right


def slot_insertion_objects(u):
    return {"beam": (u(-0.03, 0.03), u(0.42, 0.48)), "slot": (u(-0.03, 0.03), u(0.60, 0.66))}


def slot_insertion_subtasks(env, c):
    """lift: the beam held by both grippers, in the air, tilted less than 0.1 rad; insert: the beam
    between the slot's rails, resting on the table, released by both."""
    pos, quat = env.object_pose("beam")
    tilt = np.arccos(np.clip(1 - 2 * (quat[1] ** 2 + quat[2] ** 2), -1, 1))  # angle of body z from world z
    slot = env.model.body_pos[env.slot_body]
    released = not any(c.touched_by("beam", s) for s in ARMS)
    return {"lift": (not c.on_table("beam") and c.held_by("beam", "left") and c.held_by("beam", "right")
                     and tilt < 0.1 and pos[2] > 0.04),
            "insert": (released and c.on_table("beam") and abs(pos[1] - slot[1]) < 0.02
                       and abs(pos[0] - slot[0]) < 0.05 and pos[2] < 0.02 and tilt < 0.1)}


def slot_insertion_waypoints(obj, p, jitter):
    """Both arms grasp the beam 15 cm either side of its centre, lift it together, carry it over the
    slot, lower it in, let go and move up."""
    beam, slot = _xyz(obj["beam"], 0.015), _xyz(obj["slot"], 0.015)
    lift_z = 0.15 + jitter()[2]
    plans = {}
    for side, point in BEAM_GRASP_POINTS.items():
        dx, grasp, down = point[0], beam + point, p.down[side]
        over_slot = _xyz(slot[:2] + [dx, 0], lift_z)
        into_slot = slot + [dx, 0, 0.015]
        plans[side] = [p.start[side], _wp(50, grasp + [0, 0, 0.1], down, 1), _wp(90, grasp, down, 1),
                       _wp(110, grasp, down, 0), _wp(160, _xyz(grasp[:2], lift_z), down, 0),
                       _wp(220, over_slot, down, 0), _wp(270, into_slot, down, 0), _wp(290, into_slot, down, 1),
                       _wp(330, into_slot + [0, 0, 0.1], down, 1)]
    return plans["left"], plans["right"]


TASK_OBJECTS = {"transfer_cube": transfer_cube_objects, "peg_insertion": peg_insertion_objects,
                "slot_insertion": slot_insertion_objects}
TASK_SUBTASKS = {"transfer_cube": transfer_cube_subtasks, "peg_insertion": peg_insertion_subtasks,
                 "slot_insertion": slot_insertion_subtasks}
TASK_WAYPOINTS = {"transfer_cube": transfer_cube_waypoints, "peg_insertion": peg_insertion_waypoints,
                  "slot_insertion": slot_insertion_waypoints}


# ----------------------------------------------------------------------------------------------------
# Human-like demonstrations: what a person teleoperating ALOHA does that a script on a clock does not.
# Drawn per episode and arm from the episode's seed: each move's duration scaled (about 0.6x to 1.6x), a start
# delay, pauses, via-points off the straight line, overshoot-and-correct on some approaches, a slow tremor of a
# few mm, grasp points varied within what works. And coordination by watching: a move that waits on an event
# starts once the event is seen in the sim state, after a human reaction delay, never at a clock time.

HUMAN_EPISODE_LEN = 500  # control steps (10 s), as ACT's human insertion demonstrations; fits the slowest draw
REACTION_STEPS = (5, 25)  # a person's reaction to what they see (0.1-0.5 s)
PACE = (0.75, 1.3)  # an arm's pace in an episode, times each move's own factor MOVE_PACE: 0.6x to 1.6x in all
MOVE_PACE = (0.8, 1.25)
START_DELAY, PAUSE_STEPS, PAUSE_CHANCE, OVERSHOOT_CHANCE = (0, 40), (5, 40), 0.15, 0.3


class Move(collections.namedtuple("Move", "name target steps grip free after together track",
                                  defaults=(True, None, False, False))):
    """One move of one arm: to `target` (pos, quat), or to what a function of the demonstrator gives when the move
    starts, over `steps` control steps at 1x pace, the gripper ending at `grip`. `free`: in free space, so a
    via-point, an overshoot or a pause may be added. `after`: the event (a name of the plan's events) to be seen
    before the move starts. `together`: both arms make it at once (carrying the beam): both at the episode's
    shared pace, both starting at the same reaction to the same event. `track`: the target function is read
    again at every step (the person keeps lining up with what they see)."""


Plan = collections.namedtuple("Plan", "left right events")  # each arm's [Move], {event: f(demonstrator) -> bool}


def _log_uniform(rng, low_high):
    return float(np.exp(rng.uniform(*np.log(low_high))))


class HumanDemonstrator:
    """A human-like demonstration of env's current episode (call after env.reset): call it with each observation
    for the (14,) joint targets, as the scripted policy. `seed` draws every variation: the plan from one stream,
    each arm's pace, pauses and reactions from its own, so that delaying one arm changes nothing the other draws.
    After the episode, `events` holds the step each event was first seen at, and per arm `ready` the step it was
    ready for each named move (its previous one done) and `started` the step the move began at."""

    def __init__(self, env, seed):
        self.env, self.t, self.obs = env, 0, None
        r = np.random.default_rng([seed, 0])
        self.rng = {side: np.random.default_rng([seed, 1 + i]) for i, side in enumerate(ARMS)}
        self.rng["both"] = np.random.default_rng([seed, 3])  # the draws of moves made together
        self.ik = {side: ArmIK(env, side) for side in ARMS}
        start = {"left": ARM_START[:6], "right": ARM_START[6:]}
        home = {side: self.ik[side].forward(start[side]) for side in ARMS}
        poses = Poses(start={side: _wp(0, *home[side], 1) for side in ARMS},
                      down={side: gripper_orientation(side, np.pi / 2) for side in ARMS},
                      level={side: gripper_orientation(side, 0.0) for side in ARMS})
        objects = {name: np.array(xy) for name, xy in env.object_poses.items()}
        self.plan = HUMAN_PLANS[env.task](objects, poses, r)
        self.events, self.reaction, self.previous = {}, {}, {}
        self.ready, self.started = {side: {} for side in ARMS}, {side: {} for side in ARMS}
        self.shared_pace = _log_uniform(r, PACE)
        self.arm = {side: {"pace": _log_uniform(self.rng[side], PACE), "q": start[side].copy(), "pos": home[side][0],
                           "quat": home[side][1], "grip": 1.0, "next": 0, "move": None,
                           "wait": int(self.rng[side].integers(START_DELAY[0], START_DELAY[1] + 1)),
                           # a slow tremor: per axis two sines of 0.5-1 mm at 0.2-0.8 Hz
                           "tremor": (r.uniform(0.0005, 0.001, (2, 3)), r.uniform(0.2, 0.8, (2, 3)) * 2 * np.pi * DT,
                                      r.uniform(0, 2 * np.pi, (2, 3)))} for side in ARMS}

    # -- what the person sees
    def grip(self, side):  # the observed gripper opening, 0 closed .. 1 open
        return self.obs["qpos"][GRIPPER_INDICES[ARMS.index(side)]]

    def contacts(self):
        return Contacts(self.env.contacts())

    def still(self, name):  # the object moved less than 0.5 mm in the last step
        now = self.env.object_pose(name)[0]
        return np.linalg.norm(now - self.previous.get(name, now + 1)) < 0.0005

    def done(self, side, move):  # the arm has finished its move `move`
        arm, plan = self.arm[side], getattr(self.plan, side)
        names = [m.name for m in plan[:arm["next"]]]
        return move in names and (arm["move"] is None or arm["move"]["move"].name != move)

    def tool(self, side):  # the tool point in the sim now (3,)
        return self.env.data.site_xpos[self.ik[side].site].copy()

    # -- moving
    def start_next(self, side):
        """Begin the arm's next move: after a pause (sometimes, in free space) or, if it waits on an event, once
        the event was seen and the reaction delay has passed."""
        arm, plan = self.arm[side], getattr(self.plan, side)
        if arm["next"] >= len(plan):
            return
        move = plan[arm["next"]]
        r = self.rng["both" if move.together else side]
        self.ready[side].setdefault(move.name, self.t)
        if move.after is not None:
            if move.after not in self.events:
                return  # still watching for it
            if move.after not in self.reaction:  # drawn once: arms that move together react together
                self.reaction[move.after] = int(r.integers(REACTION_STEPS[0], REACTION_STEPS[1] + 1))
            delay = self.reaction[move.after]
            if self.t < self.events[move.after] + delay:
                return
        elif move.free and arm["next"] > 0 and arm.get("hesitated") != arm["next"]:
            arm["hesitated"] = arm["next"]
            if r.random() < PAUSE_CHANCE:
                arm["wait"] = int(r.integers(PAUSE_STEPS[0], PAUSE_STEPS[1] + 1))
                return
        pos, quat = move.target(self) if callable(move.target) else move.target
        pos = np.asarray(pos, dtype=float)
        pace = self.shared_pace if move.together else arm["pace"] * _log_uniform(r, MOVE_PACE)
        path, bump, goal, then = pos - arm["pos"], np.zeros(3), pos, None
        if move.free and np.linalg.norm(path) > 0.03:
            across = np.cross(path, r.normal(size=3))
            bump = across / np.linalg.norm(across) * r.uniform(0.005, 0.03)  # through a via-point off the line
            if r.random() < OVERSHOOT_CHANCE:  # 1-2 cm past the target, then back
                goal, then = pos + path / np.linalg.norm(path) * r.uniform(0.01, 0.02), pos
        arm["move"] = {"move": move, "from": (arm["pos"], arm["quat"], arm["grip"]), "to": (goal, quat, move.grip),
                       "steps": max(round(move.steps * pace), 5), "s": 0.0, "bump": bump, "then": then,
                       "joint_space": arm["next"] == 0, "q0": arm["q"].copy()}
        if arm["next"] == 0:  # the first move, from the start pose, in joint space (WaypointPolicy says why)
            arm["move"]["q1"] = self.ik[side].solve(arm["q"], goal, quat, iters=300)
        self.started[side][move.name] = self.t
        arm["next"] += 1

    def step_arm(self, side):
        """The arm's joint targets and gripper for this step (7 values)."""
        arm = self.arm[side]
        if arm["wait"] > 0:
            arm["wait"] -= 1
        elif arm["move"] is None:
            self.start_next(side)
        m = arm["move"]
        tremor = sum(a * np.sin(w * self.t + p) for a, w, p in zip(*arm["tremor"]))  # (3,)
        if m is None or arm["wait"] > 0:  # holding still (but for the tremor)
            q = self.ik[side].solve(arm["q"], arm["pos"] + tremor, arm["quat"])
        else:
            if m["move"].track:
                m["to"] = (np.asarray(m["move"].target(self)[0], dtype=float), *m["to"][1:])
            ds = 1.0 / m["steps"]
            for _ in range(6):  # a person slows down rather than jerk a joint past 0.1 rad a step
                s = min(m["s"] + ds, 1.0)
                (p0, o0, g0), (p1, o1, g1), e = m["from"], m["to"], minimum_jerk(s)
                pos, quat = p0 + e * (p1 - p0) + np.sin(np.pi * s) * m["bump"], _slerp(o0, o1, e)
                if m["joint_space"]:
                    q = m["q0"] + e * (m["q1"] - m["q0"])
                    pos, quat = self.ik[side].forward(q)
                else:
                    q = self.ik[side].solve(arm["q"], pos + tremor, quat)
                if np.abs(q - arm["q"]).max() <= 0.09:
                    break
                ds /= 2
            m["s"] = s
            arm.update(pos=pos, quat=quat, grip=g0 + e * (g1 - g0))
            if s >= 1.0:
                arm["move"] = None
                if m["then"] is not None:  # correct the overshoot: back to the target in 10-20 steps
                    arm["move"] = {**m, "from": (pos, quat, arm["grip"]), "to": (m["then"], quat, arm["grip"]),
                                   "steps": int(self.rng[side].integers(10, 21)), "s": 0.0, "bump": np.zeros(3),
                                   "then": None}
        arm["q"] = arm["q"] + np.clip(q - arm["q"], -0.1, 0.1)  # an IK jump is never sent (the safety filter's bound)
        return [*arm["q"], arm["grip"]]

    def __call__(self, obs):
        self.obs, self.t = obs, self.t + 1
        for name, happened in self.plan.events.items():
            if name not in self.events and happened(self):
                self.events[name] = self.t
        action = self.step_arm("left") + self.step_arm("right")
        self.previous = {name: self.env.object_pose(name)[0].copy() for name in self.env.object_qadr}
        return np.array(action)


def _r(rng, half):  # a uniform draw in [-half, half] for each of len(half) values
    return rng.uniform(-1, 1, len(half)) * np.asarray(half)


def transfer_cube_human(obj, p, rng):
    """The right picks the cube and brings it to a meeting point; the left, waiting beside it, comes in and closes
    once the cube is there and still; the right opens once the left holds the cube, and moves away."""
    cube = _xyz(obj["cube"], 0.02)
    meet = np.array([0.0, 0.5, 0.22]) + _r(rng, (0.03, 0.03, 0.02))
    grasp = cube + CUBE_GRASP_POINT + _r(rng, (0.004, 0.004, 0.002))
    down, level = p.down["right"], p.level["left"]
    right = [Move("above", (grasp + [0, 0, 0.105], down), 50, 1), Move("descend", (grasp, down), 40, 1, free=False),
             Move("close", (grasp, down), 20, 0, free=False), Move("to_meet", (meet + [0, 0, 0.015], down), 60, 0),
             Move("open", (meet + [0, 0, 0.015], down), 20, 1, free=False, after="left_closed"),
             Move("away", (meet + [0, 0, 0.12], down), 65, 1)]
    side_grasp = np.array([0.012, 0, -0.009]) + _r(rng, (0.004, 0.003, 0.002))  # the left pads under the right's tips
    left = [Move("beside", (meet + [-0.12, 0, -0.009], level), 80, 1),  # there early, to wait and watch
            Move("in", lambda d: (d.env.object_pose("cube")[0] + side_grasp, level), 40, 1, free=False,
                 after="cube_at_meet"),
            Move("close", lambda d: (d.arm["left"]["pos"], level), 25, 0, free=False),
            Move("hold", lambda d: (d.arm["left"]["pos"], level), 40, 0, free=False),
            Move("back", lambda d: (d.arm["left"]["pos"] + [-0.05, 0, 0.03], level), 50, 0)]
    events = {"cube_at_meet": lambda d: d.done("right", "to_meet") and d.still("cube"),
              "left_closed": lambda d: d.contacts().held_by("cube", "left") and d.grip("left") < 0.75}
    return Plan(left, right, events)


def peg_insertion_human(obj, p, rng):
    """Each arm picks its object; the left presents the socket; the right, waiting outside it, lines the peg up
    with the socket where it sees it, once it is presented and still, and pushes it in."""
    peg, socket = _xyz(obj["peg"], 0.01), _xyz(obj["socket"], 0.02)
    present = np.array([-0.10, 0.5, 0.21]) + _r(rng, (0.02, 0.03, 0.01))  # the socket's centre, held up
    grasp_socket = np.array(PEG_GRASP_POINTS["socket"]) + _r(rng, (0.004, 0.003, 0.002))
    grasp_peg = np.array(PEG_GRASP_POINTS["peg"]) + _r(rng, (0.008, 0.003, 0.002))
    down_l, down_r = p.down["left"], p.down["right"]
    left = [Move("above", (socket + grasp_socket + [0, 0, 0.1], down_l), 50, 1),
            Move("descend", (socket + grasp_socket, down_l), 40, 1, free=False),
            Move("close", (socket + grasp_socket, down_l), 20, 0, free=False),
            Move("present", (present + grasp_socket, down_l), 70, 0)]

    def lined_up(d, depth):
        """The tool where the peg's centre would be `depth` m out along the socket's axis from its centre, the peg's
        inner end on that axis: both objects as they hang in their grippers, tilted a little."""
        (peg_pos, peg_quat), (socket_pos, socket_quat) = d.env.object_pose("peg"), d.env.object_pose("socket")
        tip = peg_pos + _mat_from_quat(peg_quat) @ [-0.06, 0, 0]  # the peg's inner end (it is 12 cm long)
        want = socket_pos + _mat_from_quat(socket_quat) @ [depth - 0.06, 0, 0]
        return d.tool("right") + want - tip, down_r

    right = [Move("above", (peg + grasp_peg + [0, 0, 0.1], down_r), 50, 1),
             Move("descend", (peg + grasp_peg, down_r), 40, 1, free=False),
             Move("close", (peg + grasp_peg, down_r), 20, 0, free=False),
             Move("outside", (present + [0.13, 0, 0] + grasp_peg, down_r), 45, 0),  # to wait for the socket
             Move("line_up", lambda d: lined_up(d, 0.11), 25, 0, free=False, after="socket_presented", track=True),
             Move("insert", lambda d: lined_up(d, 0.035), 70, 0, free=False)]
    events = {"socket_presented": lambda d: d.done("left", "present") and d.still("socket")
              and not d.contacts().on_table("socket")}
    return Plan(left, right, events)


def slot_insertion_human(obj, p, rng):
    """Each arm grasps its end of the beam; the lift starts once both hold it; together they carry it over the
    slot, each end where the slot is; the lowering starts once both are there; then both let go."""
    beam, slot = _xyz(obj["beam"], 0.015), _xyz(obj["slot"], 0.015)
    lift_z = 0.15 + rng.uniform(-0.02, 0.02)
    plans = {}
    for side, point in BEAM_GRASP_POINTS.items():
        grasp, down = beam + point + _r(rng, (0.015, 0.003, 0.002)), p.down[side]

        def over_slot(d, side=side):  # this end over the slot: the tool as far from the beam's centre as now
            offset = d.tool(side) - d.env.object_pose("beam")[0]
            return _xyz(slot[:2] + offset[:2], lift_z), p.down[side]

        into = lambda d, side=side: (d.arm[side]["pos"] - [0, 0, lift_z - 0.03], p.down[side])
        plans[side] = [Move("above", (grasp + [0, 0, 0.1], down), 45, 1),
                       Move("descend", (grasp, down), 35, 1, free=False),
                       Move("close", (grasp, down), 20, 0, free=False),
                       Move("lift", (_xyz(grasp[:2], lift_z), down), 40, 0, free=False, after="both_closed", together=True),
                       Move("carry", over_slot, 50, 0, free=False, together=True),
                       Move("lower", into, 45, 0, free=False, after="both_over_slot", together=True),
                       Move("open", lambda d, side=side: (d.arm[side]["pos"], p.down[side]), 20, 1, free=False),
                       Move("up", lambda d, side=side: (d.arm[side]["pos"] + [0, 0, 0.1], p.down[side]), 30, 1)]
    events = {"both_closed": lambda d: all(d.contacts().held_by("beam", s) and d.grip(s) < 0.75 for s in ARMS),
              "both_over_slot": lambda d: all(d.done(s, "carry") for s in ARMS) and d.still("beam")}
    return Plan(plans["left"], plans["right"], events)


HUMAN_PLANS = {"transfer_cube": transfer_cube_human, "peg_insertion": peg_insertion_human,
               "slot_insertion": slot_insertion_human}
DEMONSTRATORS = ("scripted", "human")
EPISODE_LEN = {"scripted": 400, "human": HUMAN_EPISODE_LEN}  # control steps of each one's episodes (scripted: ACT's)


def demonstrator(env, kind="scripted", seed=None):
    """The demonstration policy for env's current episode: "scripted" (scripted_policy: waypoints on a fixed clock)
    or "human" (HumanDemonstrator: human-like timing, paths and coordination by watching)."""
    if kind == "scripted":
        return scripted_policy(env, seed=seed)
    if kind == "human":
        return HumanDemonstrator(env, seed)
    raise ValueError(f"demonstrator must be one of {DEMONSTRATORS}, got {kind!r}")


# ----------------------------------------------------------------------------------------------------
# The real robot


class AlohaHardware:
    """The real ALOHA with AlohaEnv's interface. The methods that need the robot raise
    NotImplementedError saying what to implement; everything else (safety filter, gripper conversion,
    50 Hz timing, observation layout) is real. Rewards and subtasks are not observable on hardware."""

    def __init__(self, cameras=("top",), episode_len=400, safety=None, timer=None):
        self.cameras, self.episode_len = tuple(cameras), episode_len
        self.safety = safety or SafetyFilter()
        self.timer = timer or LoopTimer(1 / DT)

    # -- to implement on the robot

    def read_joints(self):
        """Return (12,) arm joint angles (rad, left arm first, ARM_JOINTS order) and (2,) finger positions
        (m) of the left and right grippers, e.g. from the Dynamixel bus via the Interbotix SDK."""
        raise NotImplementedError("AlohaHardware.read_joints: read the 12 arm joint angles and 2 gripper finger positions from the robot")

    def read_velocities(self):
        """Return (14,) joint velocities in the qvel layout."""
        raise NotImplementedError("AlohaHardware.read_velocities: read the joint velocities from the robot")

    def read_images(self):
        """Return {camera: (H, W, 3) uint8 RGB} for self.cameras."""
        raise NotImplementedError("AlohaHardware.read_images: grab one RGB frame from each camera in self.cameras")

    def send_command(self, joints, finger_positions):
        """Send (12,) joint targets (rad) and (2,) finger position targets (m) to the robot."""
        raise NotImplementedError("AlohaHardware.send_command: write the 12 joint targets and 2 finger targets to the robot")

    # -- the interface, shared with the sim

    def observe(self):
        joints, fingers = self.read_joints()
        qpos = join_qpos(joints, normalize_gripper(fingers))
        return {"qpos": qpos, "qvel": np.asarray(self.read_velocities(), dtype=float), "images": self.read_images()}

    def command(self, action):
        safe = self.safety(action, self.last_command)
        joints, grippers = split_action(safe)
        self.send_command(joints, unnormalize_gripper(grippers))
        self.last_command = safe
        return safe

    def reset(self, seed=None):
        """Moves to the start pose within the safety filter's step limit, then observes."""
        self.t = 0
        self.last_command = self.observe()["qpos"]
        while not np.allclose(self.command(START_POSE), START_POSE):
            self.timer.wait()
        return self.observe(), {"subtasks": {}, "success": False, "t": 0}

    def step(self, action):
        self.command(action)
        self.timer.wait()
        self.t += 1
        return self.observe(), 0.0, False, self.t >= self.episode_len, {"subtasks": {}, "success": False, "t": self.t}
