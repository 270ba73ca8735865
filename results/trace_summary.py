"""Why a Peg Insertion or Transfer Cube rollout fails (README, "On Peg Insertion, InterACT's right arm misses
the peg", "At 10000 steps the insertion is what fails", and the main job's bf16 run):
    python train.py eval --ckpt CKPT --task peg_insertion --episodes 12 --trace TRACE.jsonl
    python results/trace_summary.py TRACE.jsonl
For each arm that picks an object from the table (peg insertion: both; transfer cube: the right, which
picks the cube) over the trace's rollouts: in how many its fingers both held its object for 50+ steps; the
tool's distance from the scripted demonstrations' grasp point at the step its gripper command first
closes (< 0.5; the arm's pose as that step leaves it), its mean (a bias) and median size, and that step; and how the tool's x and y there follow the object's across the
rollouts (least-squares slope: 1 follows the object, 0 goes to the same place wherever it lies).
Then, for peg insertion, the insertion, over the rollouts whose peg touched the socket, apart for those that inserted and those
that did not: where the peg's tip was at the first touch, from the socket's axis (the hole leaves it 4 mm
either way); how far each object sat below its tool then (the demonstrations' grasp: the peg 10 mm, the
socket 15 mm) and how high the right tool was above the left (the script: -5 mm, so that the two
objects' axes meet); and how far each object's long axis had turned from the table's x axis by the end."""
import collections
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim_aloha  # noqa: E402

episodes = collections.defaultdict(list)
for line in open(sys.argv[1]):
    step = json.loads(line)
    episodes[step["seed"]].append(step)
task = next((t for t, obj in (("transfer_cube", "cube"), ("peg_insertion", "peg")) if obj in step["objects"]), None)
if task is None:
    sys.exit(f"{sys.argv[1]}: a trace of transfer_cube or peg_insertion expected, its objects are {sorted(step['objects'])}")
# arm, its object, its gripper's index in the action (its six joints precede it in qpos), the demonstrations'
# grasp point on the object, from its centre
ARMS = [(side, obj, sim_aloha.GRIPPER_INDICES[("left", "right").index(side)], point)
        for side, obj, point in sim_aloha.PICKS[task]]


def long_axis(quat):  # an object's body x axis in the world, from its (w, x, y, z) quaternion
    w, x, y, z = quat
    return np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])


env = sim_aloha.AlohaEnv(task)
iks = {side: sim_aloha.ArmIK(env, side) for side, *_ in ARMS}


def tool(step, side, grip):  # the arm's tool position (3,) in the world, from the step's qpos
    return iks[side].forward(np.array(step["qpos"][grip - 6:grip]))[0]


for side, obj, grip, grasp_point in ARMS:
    held, closes_at, tools, targets = 0, [], [], []
    for steps in episodes.values():
        both_fingers = [sum(f"{side}/finger" in c and obj in c for c in s["contacts"]) == 2 for s in steps]
        held += sum(both_fingers) >= 50
        closing = next((s for s in steps if s["action"][grip] < 0.5), None)
        if closing is not None:  # (a gripper that never closes has no reach to measure)
            tools.append(tool(closing, side, grip))
            targets.append(np.array(closing["objects"][obj][:3]) + grasp_point)
            closes_at.append(closing["t"])
    line = f"{side} ({obj}): held {held}/{len(episodes)}; closed in {len(closes_at)}"
    if len(closes_at) >= 2:
        tools, targets = np.array(tools), np.array(targets)
        err = np.abs(tools - targets) * 1000  # (closed episodes, 3) mm
        slopes = [round(float(np.polyfit(targets[:, i], tools[:, i], 1)[0]), 2) for i in (0, 1)]
        line += (f"; x y z error at closing, mean mm {((tools - targets).mean(0) * 1000).round(0).tolist()}"
                 f"; |x| |y| |z| error at closing, median mm {np.median(err, 0).round(0).tolist()}, max "
                 f"{err.max(0).round(0).tolist()}; closes at steps {min(closes_at)}-{max(closes_at)}; slope x, y {slopes}")
    print(line)

if task != "peg_insertion":
    sys.exit()
peg_half_length = env.model.geom_size[sim_aloha.mujoco.mj_name2id(env.model, sim_aloha.mujoco.mjtObj.mjOBJ_GEOM, "peg")][0]
groups = {True: [], False: []}  # inserted or not: per rollout (tip y, tip z, peg below, socket below, tools dz, tilts at end)
for steps in episodes.values():
    touch = next((s for s in steps if "contact" in s["subtasks"]), None)
    if touch is None:
        continue
    peg, socket = (np.array(touch["objects"][name]) for name in ("peg", "socket"))
    tip = peg[:3] - peg_half_length * long_axis(peg[3:]) - socket[:3]  # the peg's inner end, from the socket's centre
    tools_at_touch = {side: tool(touch, side, grip) for side, _, grip, _ in ARMS}
    tilts = [np.degrees(np.arccos(min(1.0, abs(long_axis(steps[-1]["objects"][name][3:])[0])))) for name in ("peg", "socket")]
    groups["insert" in steps[-1]["subtasks"]].append(
        [1000 * tip[1], 1000 * tip[2], 1000 * (tools_at_touch["right"][2] - peg[2]),
         1000 * (tools_at_touch["left"][2] - socket[2]), 1000 * (tools_at_touch["right"][2] - tools_at_touch["left"][2]), *tilts])
for inserted, rows in groups.items():
    if rows:
        rows = np.array(rows)
        med = np.median(rows, 0).round(0)
        print(f"{'inserted' if inserted else 'touched, not inserted'}: {len(rows)}/{len(episodes)}; peg tip off the socket's "
              f"axis at first touch, median y {med[0]:.0f}, z {med[1]:.0f} mm (z {rows[:, 1].min():.0f} to {rows[:, 1].max():.0f}); "
              f"below their tools, peg {med[2]:.0f}, socket {med[3]:.0f} mm; right tool above left {med[4]:.0f} mm; "
              f"turned at the end, peg {med[5]:.0f}, socket {med[6]:.0f} deg")
