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
    wait       (a checkpoint, Transfer Cube) each seed rolled out twice, as it is and with the giving (right) arm's
               command held for --hold steps from the step the cube is lifted: how many steps later the receiving
               (left) arm's gripper command closes (--hold: it waits for the cube; 0: it closes on its own clock),
               and the transfer's success in each. The scripted demonstrator, on its clock, gives 0 (tested)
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
from train import (EVAL_SEED_OFFSET, CommandError, collect, load_checkpoint, mean_std, rollout_length,  # noqa: E402
                   task_dir, write_json)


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


def lockstep(policy, envs, obs, max_steps, act, done):
    """Roll `policy` out in `envs` from their first observations `obs` in lockstep, one batched query a step, as
    train.rollout does, for at most max_steps. act(i, t, action) -> the (14,) action sent to episode i at step t (a
    probe may record or alter it); an episode leaves the batch once done(i) after its step, or its env ends it."""
    policy.reset(batch_size=len(envs))
    live = list(range(len(envs)))
    for t in range(max_steps):
        actions = policy.select_action(np.stack([obs[i]["qpos"] for i in live]),
                                       {c: np.stack([obs[i]["images"][c] for i in live]) for c in policy.model.cfg.cameras})
        still = []
        for row, i in enumerate(live):
            obs[i], _, terminated, truncated, _ = envs[i].step(act(i, t, np.array(actions[row], dtype=float)))
            still.append(not (terminated or truncated or done(i)))
        if not all(still):
            policy.keep(still)
            live = [i for i, s in zip(live, still) if s]
        if not live:
            break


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

    def act(i, t, action):
        for side, _, _ in picks:
            grip = sim_aloha.GRIPPER_INDICES[sim_aloha.ARMS.index(side)]
            if side not in closed[i] and action[grip] < 0.5:
                closed[i][side] = iks[side].forward(action[grip - 6:grip])[0]
        return action
    lockstep(policy, envs, obs, max_steps, act, done=lambda i: len(closed[i]) == len(picks))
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


def handover_wait(policy, seeds, hold=40, episode_len=sim_aloha.HUMAN_EPISODE_LEN):
    """Transfer Cube, ensembled or as `policy` runs: {"shift": (mean, std) of how many steps later the left gripper
    command closes (goes below 0.5) with the right arm held, over the seeds whose held rollout lifted the cube and
    whose left closed in both rollouts, after the lift in the held one; "n": those seeds, "hold": hold, "closed":
    {"plain", "held"}: the share of rollouts whose left closed, "transfer": {"plain", "held"}: the share that
    transferred the cube}. Held: from the first step after the cube is lifted, the right arm is sent, for `hold`
    steps, the command it was sent at the lift; the policy itself runs on, unaware."""
    if hold < 1:
        raise CommandError(f"the wait probe's hold must be at least 1 step, got {hold}")
    cfg, (left_grip, right_grip) = policy.model.cfg, sim_aloha.GRIPPER_INDICES
    right = slice(left_grip + 1, right_grip + 1)  # the right arm's six joints and gripper
    runs = [(seed, held) for held in (False, True) for seed in seeds]
    envs = [sim_aloha.AlohaEnv("transfer_cube", cfg.cameras, cfg.image_size) for _ in runs]
    obs = [env.reset(seed=seed)[0] for env, (seed, _) in zip(envs, runs)]
    closed, lifted, sent = [None] * len(runs), [None] * len(runs), [None] * len(runs)

    def act(i, t, action):
        if runs[i][1] and lifted[i] is None and envs[i].reached["lift"]:
            lifted[i] = (t, sent[i][right].copy())  # the step, and the right arm's command at the lift
        if lifted[i] is not None and t < lifted[i][0] + hold:
            action[right] = lifted[i][1]
        if closed[i] is None and action[left_grip] < 0.5:
            closed[i] = t
        sent[i] = action
        return action
    lockstep(policy, envs, obs, episode_len, act, done=lambda i: envs[i].reached["transfer"])
    transferred = [env.reached["transfer"] for env in envs]
    for env in envs:
        env.close()
    n = len(seeds)
    held = [k for k in range(n) if lifted[n + k] is not None and closed[k] is not None  # lifted, then closed: the
            and closed[n + k] is not None and closed[n + k] >= lifted[n + k][0]]       # close could have waited
    shifts = [closed[n + k] - closed[k] for k in held]
    share = lambda xs: round(float(np.mean(xs)), 3)
    return {"hold": hold, "shift": [round(float(v), 1) for v in mean_std(shifts)] if shifts else None, "n": len(shifts),
            "closed": {"plain": share([c is not None for c in closed[:n]]), "held": share([c is not None for c in closed[n:]])},
            "transfer": {"plain": share(transferred[:n]), "held": share(transferred[n:])}}


PROBES = ("joints", "attention", "readback", "follow", "wait")


def probe(ckpt=None, task="transfer_cube", data=None, rollouts=8, json_path=None, frames_every=20, probes=PROBES, hold=40):
    """Run the probes (see above) of `probes` on a checkpoint, or on both policies untrained at the cpu preset
    (those that need no rollouts); print them and write them to `json_path`. `data`: the task's demonstrations
    (default: the main job's, collected if missing), whose frames the joints, attention and readback probes use."""
    if unknown := set(probes) - set(PROBES):
        raise CommandError(f"unknown probe(s) {sorted(unknown)}, expected some of {', '.join(PROBES)}")
    frame_probes = {"joints", "attention", "readback"} & set(probes)
    if ckpt is None and not frame_probes:
        raise CommandError(f"the probes {', '.join(probes)} roll a trained policy out: give --ckpt")
    if not frame_probes and not ({"follow"} & set(probes) and task in sim_aloha.PICKS
                                 or "wait" in probes and task == "transfer_cube"):
        raise CommandError(f"the probes {', '.join(probes)} have nothing to measure on {task}: follow needs a task "
                           f"whose arms pick objects ({', '.join(sim_aloha.PICKS)}), wait Transfer Cube's handover")
    policies, made = {}, None
    if ckpt is not None:
        c = load_checkpoint(ckpt)
        policies[c["policy"]], made = load_policy(c), c.get("demonstrations")
    report = {"checkpoint": ckpt, "task": task}
    if frame_probes:
        data = data or os.path.join("runs", "data", task_dir(task))
        if ckpt is None:
            collect(task, 50, data, image_size=InterACTConfig.preset("cpu").image_size, quiet=True)  # cached
        dataset = EpisodeData(data, ("top",))
        if ckpt is None:
            for name in ("act", "interact"):
                torch.manual_seed(0)
                policies[name] = Policy(MODELS[name](InterACTConfig.preset("cpu")), dataset.stats)
        dataset.image_size = next(iter(policies.values())).model.cfg.image_size
        items = [(e, t) for e in range(len(dataset)) for t in range(0, int(dataset.lengths[e]), frames_every)]
        qpos_raw, images, _, _ = collate_items([dataset[item] for item in items])
        episode = np.array([e for e, _ in items])
        report.update(data=data, frames=len(items))
    seeds = [EVAL_SEED_OFFSET + i for i in range(rollouts)]
    for name, policy in policies.items():
        model, r = policy.model.eval(), {}
        if frame_probes:
            qpos = policy.normalize_qpos(qpos_raw)
            some = np.linspace(0, len(items) - 1, 64).astype(int)  # frames from every episode: the batch's "other
            # frame" (half the batch away) is of another episode
            if "joints" in probes:
                r["joints"] = joint_permutation_ratio(model, qpos[some], images[some])
            if isinstance(model, InterACT) and "attention" in probes:
                r["attention"] = attention_shares(model, qpos[some], images[some])
            if isinstance(model, InterACT) and "readback" in probes:
                r["readback"] = own_state_readback(model, qpos, images, episode)
        if ckpt is not None and task in sim_aloha.PICKS and rollouts and "follow" in probes:
            r["follow"] = object_following(policy, task, seeds)
        if ckpt is not None and task == "transfer_cube" and rollouts and "wait" in probes:
            r["wait"] = handover_wait(policy, seeds, hold, rollout_length(made, task))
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
    p.add_argument("--rollouts", type=int, default=8, help="seeds of the follow probe (4 rollouts each) and of the "
                   "wait probe (2 each)")
    p.add_argument("--probes", nargs="+", choices=PROBES, default=list(PROBES), help="which probes (default: all)")
    p.add_argument("--hold", type=int, default=40, help="the wait probe's steps of the right arm held (default 40)")
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    try:
        probe(args.ckpt, args.task, args.data, args.rollouts, args.json, probes=args.probes, hold=args.hold)
    except CommandError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
