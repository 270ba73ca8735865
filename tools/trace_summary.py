"""Why a rollout fails, from a trace of its rollouts (results/README.md, the Peg and Slot Insertion entries):
    python train.py eval --ckpt CKPT --task peg_insertion --episodes 12 --trace TRACE.jsonl
    python tools/trace_summary.py TRACE.jsonl
    python tools/trace_summary.py --demos peg_insertion     # the same of 12 scripted demonstrations
    python tools/trace_summary.py --demos peg_insertion --demonstrator human   # of 12 human-like attempts
For each arm that picks an object from the table (peg and slot insertion: both; transfer cube: the right,
which picks the cube), over the trace's rollouts: in how many its fingers both held its object for 50+ steps; the
tool's distance from the scripted demonstrations' grasp point at the step its gripper command first closes
(< 0.5; the arm's pose as that step leaves it): its mean (a bias), median size and that step; how far the tool
came down over the 5 steps before it (the demonstrations' arm stands still to close); how the
tool's x and y there follow the object's across the rollouts (least-squares slope: 1 follows the object, 0
goes to the same place wherever it lies); how many steps its gripper command takes to close, from below 0.9 to
below 0.1 (the scripted demonstrations of every task: 11; a policy unsure of when to close spreads it out,
closing on the way); and, in the rollouts whose gripper never closes, how near the grasp point the tool ever came.
Then, for peg insertion, over the rollouts whose peg touched the socket, apart for those that inserted and
those that did not: where the peg's tip was at the first touch, from the socket's axis (the hole leaves it
4 mm either way); how far each object sat below its tool then (the demonstrations' grasp: the peg 10 mm,
the socket 15 mm) and how high the right tool was above the left (the script: -5 mm, so that the two
objects' axes meet); and how far each object's long axis had turned from the table's x axis by the end.
For slot insertion, over the rollouts that lifted the beam: where it first came down after the lift (on the
slot's rails or between them, where the rails leave it 8 mm either way in y) and how its x and y there follow
the slot's across the rollouts."""
import argparse
import collections
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim_aloha  # noqa: E402

TOUCH_FIELDS = ("tip_y", "tip_z", "peg_below", "socket_below", "tools_dz", "peg_turned", "socket_turned")  # mm, deg
# where the beam first comes down after the lift: from the slot's centre and its height (mm); the slot's and the
# beam's x, y (m); whether the rollout inserted it
LOWERED_FIELDS = ("dx", "dy", "z", "slot_x", "slot_y", "beam_x", "beam_y", "inserted")


def long_axis(quat):  # an object's body x axis in the world, from its (w, x, y, z) quaternion
    w, x, y, z = quat
    return np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])


def demonstration_trace(task, episodes, episode_len=None, kind="scripted"):
    """The demonstrations of `collect --demonstrator kind` (seeds 0, 1, ..., each attempt, kept or not: `collect`
    keeps the successful ones) as a trace: the steps `eval --trace` writes. episode_len: default, the kind's."""
    import train  # torch, for eval's step_trace
    env, steps = sim_aloha.AlohaEnv(task, cameras=()), []
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        policy = sim_aloha.demonstrator(env, kind, seed=seed)
        for t in range(1, (episode_len or sim_aloha.EPISODE_LEN[kind]) + 1):
            action = policy(obs)
            obs, _, terminated, truncated, info = env.step(action)
            steps.append(train.step_trace(env, seed, t, action, obs, info))
            if terminated or truncated:  # as a rollout ends
                break
    env.close()
    return steps


def summarize(trace):
    """{"episodes": n, "arms": {"left (socket)": {...}, ...}, "touched": {"inserted": rows, "not inserted": rows}}
    of a trace: its file's path, or its steps."""
    if isinstance(trace, (str, os.PathLike)):
        with open(trace) as f:
            trace = [json.loads(line) for line in f]
    if not trace:
        raise ValueError("no steps in the trace")
    episodes = collections.defaultdict(list)
    for step in trace:
        episodes[step["seed"]].append(step)
    task = next((t for t, picks in sim_aloha.PICKS.items() if picks[0][1] in step["objects"]), None)  # by its objects
    if task is None:
        raise ValueError(f"a trace of {' or '.join(sim_aloha.TASKS)} expected, its objects are {sorted(step['objects'])}")
    env = sim_aloha.AlohaEnv(task, cameras=())
    # arm, its object, its gripper's index in the action (its six joints precede it in qpos), the demonstrations'
    # grasp point on the object, from its centre
    arms = [(side, obj, sim_aloha.GRIPPER_INDICES[("left", "right").index(side)], point)
            for side, obj, point in sim_aloha.PICKS[task]]
    iks = {side: sim_aloha.ArmIK(env, side) for side, *_ in arms}
    tool = lambda step, side, grip: iks[side].forward(np.array(step["qpos"][grip - 6:grip]))[0]  # (3,) in the world
    target = lambda step, obj, point: np.array(step["objects"][obj][:3]) + point  # (3,): the grasp point, in the world
    summary = {"episodes": len(episodes), "arms": {}, "touched": {"inserted": [], "not inserted": []}, "lowered": []}
    for side, obj, grip, grasp_point in arms:
        arm = summary["arms"][f"{side} ({obj})"] = {"held": 0, "closes_at": [], "succeeded": [], "never_closed": [],
                                                     "descent_mm": [], "closing_steps": []}
        tools, targets = [], []
        for steps in episodes.values():
            both_fingers = [sum(f"{side}/finger" in c and obj in c for c in s["contacts"]) == 2 for s in steps]
            arm["held"] += sum(both_fingers) >= 50
            command = [s["action"][grip] for s in steps]
            below = lambda level: next((i for i, g in enumerate(command) if g < level), None)  # the first step under it
            at, shut = below(0.5), below(0.1)
            if shut is not None:
                arm["closing_steps"].append(shut - below(0.9))
            if at is not None:  # (a gripper that never closes has no reach to measure)
                closing = steps[at]
                tools.append(tool(closing, side, grip))
                if at >= 5:
                    arm["descent_mm"].append(1000 * (tool(steps[at - 5], side, grip)[2] - tools[-1][2]))
                targets.append(target(closing, obj, grasp_point))
                arm["closes_at"].append(closing["t"])
                arm["succeeded"].append(sim_aloha.SUBTASKS[task][-1] in steps[-1]["subtasks"])  # the rollout, at its end
            else:  # how near the grasp point its tool ever came: (distance, x, y, z) mm at the nearest step
                off = [tool(s, side, grip) - target(s, obj, grasp_point) for s in steps]
                nearest = 1000 * off[int(np.argmin(np.linalg.norm(off, axis=1)))]
                arm["never_closed"].append([float(np.linalg.norm(nearest)), *nearest.tolist()])
        if len(tools) >= 2:
            tools, targets = np.array(tools), np.array(targets)
            err = (tools - targets) * 1000  # (closed episodes, 3) mm
            arm.update(error_mm=err, mean_mm=err.mean(0), median_mm=np.median(np.abs(err), 0), max_mm=np.abs(err).max(0),
                       slopes=[float(np.polyfit(targets[:, i], tools[:, i], 1)[0]) for i in (0, 1)])
    if task == "peg_insertion":
        peg_half_length = env.model.geom_size[sim_aloha.mujoco.mj_name2id(env.model, sim_aloha.mujoco.mjtObj.mjOBJ_GEOM, "peg")][0]
        for steps in episodes.values():
            touch = next((s for s in steps if "contact" in s["subtasks"]), None)
            if touch is None:
                continue
            peg, socket = (np.array(touch["objects"][name]) for name in ("peg", "socket"))
            tip = peg[:3] - peg_half_length * long_axis(peg[3:]) - socket[:3]  # the peg's inner end, from the socket's centre
            left, right = (tool(touch, side, grip) for side, _, grip, _ in arms)
            tilts = [np.degrees(np.arccos(min(1.0, abs(long_axis(steps[-1]["objects"][n][3:])[0])))) for n in ("peg", "socket")]
            row = [1000 * tip[1], 1000 * tip[2], 1000 * (right[2] - peg[2]), 1000 * (left[2] - socket[2]),
                   1000 * (right[2] - left[2]), *tilts]
            summary["touched"]["inserted" if "insert" in steps[-1]["subtasks"] else "not inserted"].append(row)
    if task == "slot_insertion":
        for steps in episodes.values():
            lifted = next((i for i, s in enumerate(steps) if "lift" in s["subtasks"]), None)
            if lifted is None:
                continue
            down = next((s for s in steps[lifted:] if {"beam | slot", "beam | table"} & set(s["contacts"])), None)
            if down is None:  # still held at the end
                continue
            beam, slot = (np.array(down["objects"][name][:3]) for name in ("beam", "slot"))
            summary["lowered"].append([*(1000 * (beam[:2] - slot[:2])), 1000 * beam[2], *slot[:2], *beam[:2],
                                       "insert" in steps[-1]["subtasks"]])
    env.close()
    return summary


def report(summary):
    """The summary as lines of text."""
    n, lines = summary["episodes"], []
    for name, arm in summary["arms"].items():
        line = f"{name}: held {arm['held']}/{n}; closed in {len(arm['closes_at'])}"
        if "slopes" in arm:
            line += (f"; x y z error at closing, mean mm {arm['mean_mm'].round(0).tolist()}; |x| |y| |z| error at closing, "
                     f"median mm {arm['median_mm'].round(0).tolist()}, max {arm['max_mm'].round(0).tolist()}; closes at "
                     f"steps {min(arm['closes_at'])}-{max(arm['closes_at'])}, having come down a median "
                     f"{np.median(arm['descent_mm']):.1f} mm in the 5 steps before; slope x, y "
                     f"{np.round(arm['slopes'], 2).tolist()}")
        if arm["closing_steps"]:
            line += (f"; its command closes from 0.9 to 0.1 in a median {np.median(arm['closing_steps']):.0f} steps "
                     f"({min(arm['closing_steps'])}-{max(arm['closing_steps'])})")
        if arm["never_closed"]:
            line += (f"; never closed in {len(arm['never_closed'])}, its tool at its nearest to the grasp point "
                     f"(mm: distance; x, y, z): {np.round(arm['never_closed']).astype(int).tolist()}")
        lines.append(line)
    for group, rows in summary["touched"].items():
        if rows:
            rows = np.array(rows)
            med = dict(zip(TOUCH_FIELDS, np.median(rows, 0).round(0)))
            lines.append(f"{group if group == 'inserted' else 'touched, ' + group}: {len(rows)}/{n}; peg tip off the "
                         f"socket's axis at first touch, median y {med['tip_y']:.0f}, z {med['tip_z']:.0f} mm (z "
                         f"{rows[:, 1].min():.0f} to {rows[:, 1].max():.0f}); below their tools, peg {med['peg_below']:.0f}, "
                         f"socket {med['socket_below']:.0f} mm; right tool above left {med['tools_dz']:.0f} mm; turned at "
                         f"the end, peg {med['peg_turned']:.0f}, socket {med['socket_turned']:.0f} deg")
    if len(summary["lowered"]) >= 2:
        col = dict(zip(LOWERED_FIELDS, np.array(summary["lowered"]).T))
        on_rails = col["z"] > 40  # the beam's centre: 15 mm on the table, 55 on the rails' tops
        slopes = [np.polyfit(col[f"slot_{a}"], col[f"beam_{a}"], 1)[0] for a in "xy"]
        dx, dy = np.abs(col["dx"]), np.abs(col["dy"])
        lines.append(f"lowered after the lift: {len(dx)}/{n}, onto the rails in {on_rails.sum()}, between them in "
                     f"{(~on_rails).sum()} (inserted {int(col['inserted'][~on_rails].sum())}); the beam from the slot's "
                     f"centre there, median |x| |y| {np.median(dx):.0f} {np.median(dy):.0f} mm (max {dx.max():.0f} "
                     f"{dy.max():.0f}; the gap between the rails leaves 8 in y); slope of its x, y on the slot's "
                     f"{np.round(slopes, 2).tolist()}")
    return lines


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Why rollouts fail, from a trace (eval --trace) or of the demonstrations.")
    parser.add_argument("trace", nargs="?", help="a trace file (.jsonl) that eval --trace wrote")
    parser.add_argument("--demos", choices=sim_aloha.TASKS, metavar="TASK",
                        help=f"instead, the demonstrations of TASK ({', '.join(sim_aloha.TASKS)}), seeds 0, 1, ...")
    parser.add_argument("--demonstrator", choices=sim_aloha.DEMONSTRATORS, default="scripted",
                        help="with --demos: which demonstrator's (default scripted)")
    parser.add_argument("--episodes", type=int, default=12, help="how many demonstrations (default 12)")
    args = parser.parse_args()
    if (args.trace is None) == (args.demos is None):
        parser.error("give a trace file or --demos TASK, one of them")
    if args.demonstrator != "scripted" and args.demos is None:
        parser.error(f"--demonstrator {args.demonstrator} chooses the demonstrations of --demos TASK; a trace is read as it is")
    if args.episodes < 1:
        parser.error(f"--episodes {args.episodes}: at least 1 expected")
    source = args.trace or f"--demos {args.demos}"  # what an error names
    try:
        print("\n".join(report(summarize(args.trace or demonstration_trace(args.demos, args.episodes,
                                                                            kind=args.demonstrator)))))
    except OSError as e:
        sys.exit(f"error: {e}")
    except ValueError as e:  # json's, or not a trace of these tasks
        sys.exit(f"error: {source}: {e}")
    except KeyError as e:  # a step without a field that eval --trace writes
        sys.exit(f"error: {source}: a step without its {e} field, not a trace that eval --trace wrote")
