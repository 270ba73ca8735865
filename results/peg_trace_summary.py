"""Why a Peg Insertion rollout fails (README, "On Peg Insertion, InterACT's right arm misses the peg"):
    python train.py eval --ckpt CKPT --task peg_insertion --episodes 12 --trace TRACE.jsonl
    python results/peg_trace_summary.py TRACE.jsonl
For each arm over the trace's rollouts: in how many its fingers both held its object for 50+ steps; the
tool's distance from the scripted demonstrations' grasp point at the step its gripper command first
closes (< 0.5; the arm's pose as that step leaves it), and that step; and how the tool's x and y there follow the object's across the
rollouts (least-squares slope: 1 follows the object, 0 goes to the same place wherever it lies)."""
import collections
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim_aloha  # noqa: E402

# arm, its object, its gripper's index in the action (its six joints precede it in qpos)
ARMS = tuple(zip(("left", "right"), ("socket", "peg"), sim_aloha.GRIPPER_INDICES))

env = sim_aloha.AlohaEnv("peg_insertion")
episodes = collections.defaultdict(list)
for line in open(sys.argv[1]):
    step = json.loads(line)
    episodes[step["seed"]].append(step)
for side, obj, grip in ARMS:
    grasp_point = sim_aloha.PEG_GRASP_POINTS[obj]  # the demonstrations'
    ik, held, closes_at, tools, targets = sim_aloha.ArmIK(env, side), 0, [], [], []
    for steps in episodes.values():
        both_fingers = [sum(f"{side}/finger" in c and obj in c for c in s["contacts"]) == 2 for s in steps]
        held += sum(both_fingers) >= 50
        closing = next((s for s in steps if s["action"][grip] < 0.5), None)
        if closing is not None:  # (a gripper that never closes has no reach to measure)
            tools.append(ik.forward(np.array(closing["qpos"][grip - 6:grip]))[0])
            targets.append(np.array(closing["objects"][obj][:3]) + grasp_point)
            closes_at.append(closing["t"])
    line = f"{side} ({obj}): held {held}/{len(episodes)}; closed in {len(closes_at)}"
    if len(closes_at) >= 2:
        tools, targets = np.array(tools), np.array(targets)
        err = np.abs(tools - targets) * 1000  # (closed episodes, 3) mm
        slopes = [round(float(np.polyfit(targets[:, i], tools[:, i], 1)[0]), 2) for i in (0, 1)]
        line += (f"; |x| |y| |z| error at closing, median mm {np.median(err, 0).round(0).tolist()}, max "
                 f"{err.max(0).round(0).tolist()}; closes at steps {min(closes_at)}-{max(closes_at)}; slope x, y {slopes}")
    print(line)
