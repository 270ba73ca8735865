"""What a model reads, untrained (the cpu preset, both policies) or trained (a checkpoint):

    python tools/probe.py [--ckpt runs/interact/checkpoint.pt] [--task peg_insertion] [--json P.json]

Printed and written as JSON; the notebook, results/README.md, gives the figures before and after each change.
    joints     permuting one arm's six joint values moves that arm's CLS outputs and actions by this fraction of
               what another frame's six values move them by (1: the joints are told apart; 0: only their set counts)
    attention  each arm decoder's attention share per memory group (record_attention), on demonstration frames
    readback   R^2 of a ridge regression from the other arm's CLS tokens to an arm's own joint values, on held-out
               episodes: how much of an arm's own state reaches its decoder past own-joint dropout
    follow     (a checkpoint) the task's objects moved 2 cm along x, then along y, at t = 0, nothing else changed:
               d(tool) / d(object) of each picking arm's commanded tool position where its gripper command first
               closes (1: the arm goes where the object is; 0: to the same place wherever it lies)
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim_aloha  # noqa: E402
from interact import MODELS, InterACT, InterACTConfig, Policy, load_policy, record_attention  # noqa: E402
from recordings import EpisodeData, collate_items  # noqa: E402
from train import (EVAL_SEED_OFFSET, CommandError, collect, load_checkpoint, mean_std, task_dir,  # noqa: E402
                   write_json)


def joint_permutation_ratio(model, qpos, images):
    """qpos (B, A) normalised, images (B, n_cam, 3, H, W) -> {"actions": r, "cls_arm1": r (InterACT)}: arm1's
    outputs moved by permuting its six joint values (each takes the next one's), over those moved by the six
    values of the frame half the batch away."""
    j = model.cfg.arm_dim - 1  # six joints, the gripper left alone
    permuted, other = qpos.clone(), qpos.clone()
    permuted[:, :j] = qpos[:, :j].roll(1, 1)
    other[:, :j] = qpos[:, :j].roll(len(qpos) // 2, 0)
    outputs = {"actions": lambda q: model(q, images)[0][..., :model.cfg.arm_dim]}
    if isinstance(model, InterACT):
        visual = model.visual(images)
        outputs["cls_arm1"] = lambda q: model.encoder(q, *visual)["cls_arm1"][0]
    ratios = {}
    with torch.no_grad():
        for name, f in outputs.items():
            base = f(qpos)
            ratios[name] = round(((f(permuted) - base).norm() / (f(other) - base).norm()).item(), 3)
    return ratios


def attention_shares(model, qpos, images):
    """{arm: {group: share}}: each arm decoder's cross-attention mass per memory group, over every layer, query
    and frame."""
    with torch.no_grad(), record_attention(model) as rec:
        model(qpos, images)
    return {arm: {g: round(m.float().mean().item(), 3) for g, m in groups.items()} for arm, groups in rec.items()}


def ridge_r2(x_train, y_train, x_test, y_test, alpha=1.0):
    """R^2 (mean over y's columns) on the test rows of a ridge regression fitted on standardised train rows."""
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    a, b = (x_train - mean) / std, (x_test - mean) / std
    w = np.linalg.solve(a.T @ a + alpha * len(a) * np.eye(a.shape[1]), a.T @ (y_train - y_train.mean(0)))
    pred = b @ w + y_train.mean(0)
    return float(np.mean(1 - ((y_test - pred) ** 2).sum(0) / ((y_test - y_test.mean(0)) ** 2).sum(0).clip(1e-9)))


def own_state_readback(model, qpos, images, episode):
    """{arm: R^2} of predicting each arm's own normalised joint values from the OTHER arm's encoded CLS tokens,
    fitted on frames of even-numbered episodes, tested on the odd ones (`episode` (B,) each frame's); and
    {"<arm> hidden": R^2} the same with that arm hidden as own-joint dropout hides it in training: what of its
    state still reaches its decoder when its own joint tokens are withheld (the image's part only, if the
    dropout leaves no bypass)."""
    train, test, j, out = episode % 2 == 0, episode % 2 == 1, model.cfg.arm_dim, {}
    with torch.no_grad():
        visual = model.visual(images)
        plain = model.encoder(qpos, *visual)
        hidden = [model.encoder(qpos, *visual, torch.arange(2).expand(len(qpos), 2) == a) for a in range(2)]  # arm a hidden
    for a, (arm, other, own) in enumerate((("arm1", "cls_arm2", slice(0, j)), ("arm2", "cls_arm1", slice(j, 2 * j)))):
        for name, enc in ((arm, plain), (f"{arm} hidden", hidden[a])):
            x, y = enc[other][0].flatten(1).float().numpy(), qpos[:, own].numpy()
            out[name] = round(ridge_r2(x[train], y[train], x[test], y[test]), 3)
    return out


def object_following(policy, task, seeds, shift=0.02, max_steps=250):
    """{arm: {"x": (mean, std), "y": (mean, std), "n": seeds}}: per seed, (tool at +shift - tool at -shift) /
    (2 shift) along each axis, for each arm that picks an object in `task` (sim_aloha.PICKS), all its objects
    moved together; ensembled rollouts, each stopped once every picking arm's gripper command closed."""
    if task not in sim_aloha.PICKS:
        raise CommandError(f"the follow probe needs a task whose arms pick objects ({sorted(sim_aloha.PICKS)}), got {task!r}")
    picks, cfg = sim_aloha.PICKS[task], policy.model.cfg
    moves = [(axis, sign) for axis in (0, 1) for sign in (-1, 1)]
    runs = [(seed, axis, sign) for seed in seeds for axis, sign in moves]
    envs = [sim_aloha.AlohaEnv(task, cfg.cameras, cfg.image_size) for _ in runs]
    iks = {side: sim_aloha.ArmIK(envs[0], side) for side, _, _ in picks}
    obs, closed = [], [{} for _ in runs]  # closed[run][side]: the commanded tool position where it first closed
    for env, (seed, axis, sign) in zip(envs, runs):
        env.reset(seed=seed)
        for _, obj, _ in picks:
            xy = np.array(env.object_poses[obj], dtype=float)
            xy[axis] += sign * shift
            o = env.place(obj, xy)
        obs.append(o)
    policy.reset(batch_size=len(runs))
    live = list(range(len(runs)))
    for t in range(max_steps):
        actions = policy.select_action(np.stack([obs[i]["qpos"] for i in live]),
                                       {c: np.stack([obs[i]["images"][c] for i in live]) for c in cfg.cameras})
        still = []
        for row, i in enumerate(live):
            for side, _, _ in picks:
                grip = sim_aloha.GRIPPER_INDICES[sim_aloha.ARMS.index(side)]
                if side not in closed[i] and actions[row][grip] < 0.5:
                    closed[i][side] = iks[side].forward(actions[row][grip - 6:grip])[0]
            obs[i] = envs[i].step(actions[row])[0]
            still.append(len(closed[i]) < len(picks))
        if not all(still):
            policy.keep(still)
            live = [i for i, s in zip(live, still) if s]
        if not live:
            break
    for env in envs:
        env.close()
    out = {}
    for side, obj, _ in picks:
        slopes = {}
        for axis, name in ((0, "x"), (1, "y")):
            per_seed = []
            for n in range(len(seeds)):
                lo, hi = (closed[runs.index((seeds[n], axis, sign))].get(side) for sign in (-1, 1))
                if lo is not None and hi is not None:
                    per_seed.append((hi[axis] - lo[axis]) / (2 * shift))
            slopes[name] = [round(float(v), 2) for v in mean_std(per_seed)] if per_seed else None
            slopes["n"] = len(per_seed)
        out[f"{side} ({obj})"] = slopes
    return out


def probe(ckpt=None, task="transfer_cube", data=None, rollouts=8, json_path=None, frames_every=20):
    """Run the probes (see above) on a checkpoint, or on both policies untrained at the cpu preset; print
    them and write them to `json_path`. `data`: the task's demonstrations (default: the main job's, collected
    if missing), whose frames the joints, attention and readback probes use."""
    data = data or os.path.join("runs", "data", task_dir(task))
    if ckpt is None:
        collect(task, 50, data, image_size=InterACTConfig.preset("cpu").image_size, quiet=True)  # cached
    dataset = EpisodeData(data, ("top",))
    if ckpt is not None:
        c = load_checkpoint(ckpt)
        policies = {c["policy"]: load_policy(c)}
    else:
        policies = {}
        for name in ("act", "interact"):
            torch.manual_seed(0)
            policies[name] = Policy(MODELS[name](InterACTConfig.preset("cpu")), dataset.stats)
    dataset.image_size = next(iter(policies.values())).model.cfg.image_size
    items = [(e, t) for e in range(len(dataset)) for t in range(0, int(dataset.lengths[e]), frames_every)]
    qpos_raw, images, _, _ = collate_items([dataset[item] for item in items])
    episode = np.array([e for e, _ in items])
    report = {"checkpoint": ckpt, "task": task, "data": data, "frames": len(items)}
    for name, policy in policies.items():
        model = policy.model.eval()
        qpos = policy.normalize_qpos(qpos_raw)
        some = np.linspace(0, len(items) - 1, 64).astype(int)  # frames from every episode: the batch's "other
        # frame" (half the batch away) is of another episode
        r = {"joints": joint_permutation_ratio(model, qpos[some], images[some])}
        if isinstance(model, InterACT):
            r["attention"] = attention_shares(model, qpos[some], images[some])
            r["readback"] = own_state_readback(model, qpos, images, episode)
        if ckpt is not None and task in sim_aloha.PICKS and rollouts:
            r["follow"] = object_following(policy, task, [EVAL_SEED_OFFSET + i for i in range(rollouts)])
        report[name] = r
        print(f"{name}: " + json.dumps(r))
    if json_path:
        write_json(json_path, report)
    return report


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", help="a checkpoint.pt (default: both policies untrained at the cpu preset)")
    p.add_argument("--task", choices=sim_aloha.TASKS, default="transfer_cube", help="sim task, and its demonstrations")
    p.add_argument("--data", help="demonstrations whose frames are probed (default: runs/data/<task>, collected if missing)")
    p.add_argument("--rollouts", type=int, default=8, help="seeds of the follow probe, 4 rollouts each")
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    try:
        probe(args.ckpt, args.task, args.data, args.rollouts, args.json)
    except CommandError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
