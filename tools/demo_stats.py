"""How the demonstrations' arms depend on each other, scripted against human-like (sim_aloha.py): the statistics
and the picture of the README's "Demonstrations" table.

    python tools/demo_stats.py --episodes 50 --out results/demonstrations.json   # ~2 min on 2 cores

For each task, on `episodes` successful demonstrations of each kind (no images are rendered):
  gripper_events  each arm's gripper closing and opening (its action crossing 0.5): the mean and the std
                  across episodes of the step it happens at (the scripted ones: 0, a fixed clock)
  triggered       for each move of the human-like demonstrator that waits on an event: the R^2 of the step it
                  starts at on the step its trigger was seen at, against the R^2 on the acting arm's own clock
                  (the step that arm was ready for the move)
  probe           a small classifier of "this arm's gripper changes within the next 10 steps", trained on the
                  joint values of 80% of the episodes, scored on the rest (ROC AUC): from this arm's 7 values
                  alone, against from both arms' 14. In the scripted demonstrations an arm's own joints tell the
                  clock, so the other arm adds nothing; where an arm waits for the other, it should
and, with matplotlib, a picture (the JSON's path with .png) of the gripper timelines of 8 demonstrations of
each kind, a panel per task and kind.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim_aloha  # noqa: E402  (the repository's top, above this folder)

HORIZON = 10  # "changes within the next 10 steps"


def demonstrations(task, kind, episodes):
    """`episodes` successful demonstrations: [{"qpos": (T, 14), "action": (T, 14), "events", "ready", "started"}]."""
    env = sim_aloha.AlohaEnv(task, cameras=(), episode_len=sim_aloha.EPISODE_LEN[kind])
    out, seed = [], 0
    while len(out) < episodes:
        obs, _ = env.reset(seed=seed)
        policy = sim_aloha.demonstrator(env, kind, seed=seed)
        qpos, actions = [], []
        for _ in range(env.episode_len):
            action = policy(obs)
            qpos.append(obs["qpos"])
            actions.append(action)
            obs, _, _, _, info = env.step(action)
        if info["success"]:
            log = {k: getattr(policy, k, {}) for k in ("events", "ready", "started")}
            out.append({"qpos": np.array(qpos), "action": np.array(actions), **log})
        seed += 1
    env.close()
    return out, seed


def gripper_events(demos):
    """{arm: {"close": [mean, std], "open": [mean, std]}}: the first step the gripper action falls below 0.5
    (close), and the first after that it rises above it again (open), over the episodes that have them."""
    out = {}
    for arm, index in zip(sim_aloha.ARMS, sim_aloha.GRIPPER_INDICES):
        steps = {"close": [], "open": []}
        for d in demos:
            g = d["action"][:, index]
            closed = np.flatnonzero(g < 0.5)
            if len(closed):
                steps["close"].append(closed[0])
                opened = np.flatnonzero(g[closed[0]:] > 0.5)
                if len(opened):
                    steps["open"].append(closed[0] + opened[0])
        out[arm] = {k: [round(float(np.mean(v)), 1), round(float(np.std(v)), 1), len(v)] for k, v in steps.items() if v}
    return out


def r_squared(x, y):
    """R^2 of the least-squares line of y on x (0 where x does not vary)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.std() == 0 or y.std() == 0:
        return 0.0
    return float(np.corrcoef(x, y)[0, 1] ** 2)


def triggered(demos, task):
    """{move: {"trigger", "r2_on_trigger", "r2_on_own_clock", "episodes"}} for the human-like plan's waiting moves."""
    env = sim_aloha.AlohaEnv(task, cameras=())
    env.reset(seed=0)
    plan = sim_aloha.HumanDemonstrator(env, 0).plan
    env.close()
    out = {}
    for side in sim_aloha.ARMS:
        for move in getattr(plan, side):
            if move.after is None or f"{side} {move.name}" in out:
                continue
            rows = [(d["events"][move.after], d["ready"][side][move.name], d["started"][side][move.name])
                    for d in demos if move.name in d["started"][side]]
            trigger, ready, start = np.array(rows).T
            out[f"{side} {move.name}"] = {"trigger": move.after, "r2_on_trigger": round(r_squared(trigger, start), 3),
                                          "r2_on_own_clock": round(r_squared(ready, start), 3), "episodes": len(rows)}
    return out


def probe(demos, seed=0):
    """{arm: {"own": AUC, "both": AUC}}: a 2-layer classifier of a gripper change within HORIZON steps, trained on
    80% of the episodes, scored on the other 20%."""
    n_train = int(0.8 * len(demos))
    out = {}
    for a, (arm, index) in enumerate(zip(sim_aloha.ARMS, sim_aloha.GRIPPER_INDICES)):
        def samples(ds):
            x, y = [], []
            for d in ds:
                g = d["action"][:, index]
                change = np.abs(np.diff(g)) > 1e-3  # (T-1,): the gripper target moves at this step
                soon = np.array([change[t:t + HORIZON].any() for t in range(len(g) - 1)])
                x.append(d["qpos"][:-1])
                y.append(soon)
            return np.concatenate(x), np.concatenate(y)

        (x_train, y_train), (x_test, y_test) = samples(demos[:n_train]), samples(demos[n_train:])
        mean, std = x_train.mean(0), x_train.std(0) + 1e-3
        own = slice(7 * a, 7 * a + 7)
        out[arm] = {name: round(auc(fit((x_train[:, cols] - mean[cols]) / std[cols], y_train, seed),
                                    (x_test[:, cols] - mean[cols]) / std[cols], y_test), 3)
                    for name, cols in (("own", own), ("both", slice(0, 14)))}
    return out


def fit(x, y, seed, steps=1500):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
                              torch.nn.ReLU(), torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    x, y = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(0, len(x), (512,), generator=g)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x[i])[:, 0], y[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net


def auc(net, x, y):
    """ROC AUC: the chance that a positive sample scores above a negative one (ties count half)."""
    with torch.no_grad():
        score = net(torch.tensor(x, dtype=torch.float32))[:, 0].numpy()
    pos, neg = score[y], score[~y]
    if not len(pos) or not len(neg):
        return float("nan")
    ranks = np.argsort(np.argsort(np.concatenate([pos, neg]))) + 1  # ties are rare in float scores
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def picture(timelines, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"note: the picture {path} needs matplotlib (pip install matplotlib)", file=sys.stderr)
        return
    tasks = list(timelines)
    fig, axes = plt.subplots(len(tasks), 2, figsize=(10, 2.2 * len(tasks)), squeeze=False, sharex=True)
    for row, task in zip(axes, tasks):
        for ax, kind in zip(row, ("scripted", "human")):
            for e, action in enumerate(timelines[task][kind]):
                for a, (arm, index) in enumerate(zip(sim_aloha.ARMS, sim_aloha.GRIPPER_INDICES)):
                    ax.plot(action[:, index] * 0.8 + 2 * a + (e % 8) * 0.02, color=f"C{a}", lw=0.8, alpha=0.7,
                            label=f"{arm} gripper" if e == 0 else None)
            ax.set_yticks([0.4, 2.4])
            ax.set_yticklabels(["left", "right"])
            ax.set_title(f"{task}: {kind}", fontsize=9)
        row[0].set_ylabel("gripper (open up)")
    for ax in axes[-1]:
        ax.set_xlabel("control step")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=50, help="successful demonstrations of each kind per task")
    p.add_argument("--tasks", nargs="+", choices=sim_aloha.TASKS, default=list(sim_aloha.TASKS))
    p.add_argument("--out", metavar="PATH", default="results/demonstrations.json", help="the JSON file to write")
    args = p.parse_args(argv)
    if args.episodes < 5:
        p.error(f"--episodes must be at least 5 (the probe holds out a fifth), got {args.episodes}")
    torch.set_num_threads(min(2, torch.get_num_threads()))
    result, timelines = {"command": "python tools/demo_stats.py " + " ".join(argv or sys.argv[1:]),
                         "episodes": args.episodes, "horizon": HORIZON, "tasks": {}}, {}
    for task in args.tasks:
        result["tasks"][task], timelines[task] = {}, {}
        for kind in ("scripted", "human"):
            demos, attempts = demonstrations(task, kind, args.episodes)
            row = {"success_of_attempts": round(len(demos) / attempts, 3),
                   "gripper_events": gripper_events(demos), "probe": probe(demos)}
            if kind == "human":  # the step the slowest demonstration began its last move at, of HUMAN_EPISODE_LEN
                row["last_move_started"] = max(max(max(v.values()) for v in d["started"].values()) for d in demos)
                row["triggered"] = triggered(demos, task)
            result["tasks"][task][kind] = row
            timelines[task][kind] = [d["action"] for d in demos[:8]]
            print(task, kind, json.dumps(row), flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    picture(timelines, os.path.splitext(args.out)[0] + ".png")
    return result


if __name__ == "__main__":
    main()
