"""Does a policy grasp beside the object because it fails on unseen object positions, or because it does
not fit its own demonstrations there? (README, the main job's bf16 run.)
    python results/grasp_fit.py --task transfer_cube runs/act/checkpoint.pt runs/interact/checkpoint.pt
For each checkpoint and each arm that picks an object from the table (transfer cube: the right arm;
peg insertion: both), at the step where a demonstration's gripper command first closes (< 0.5): the
tool position that the policy's first action commands, given the demonstration's own observation there
(teacher forcing; the latent z = 0, as at run time), minus the tool position of the demonstration's own
action. Printed as the mean (the bias) and the median size, in mm, and each joint's mean error (rad)
beside the spread that the normalisation divides it by, over the training demonstrations
(--data, default the task's collected ones) and over 12 scripted demonstrations on the evaluation's
unseen seeds. First, of the training demonstrations themselves: how far the joints reached there lie
from the joints commanded (the servos' lag), and where the grasp's joints lie in their spread."""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sim_aloha  # noqa: E402
import train  # noqa: E402

SIDES = {task: tuple(side for side, *_ in picks) for task, picks in sim_aloha.PICKS.items()}  # the arms that pick


def closing_step(actions, grip):
    """The first step whose gripper command at index `grip` is below 0.5 (closing)."""
    return int(np.argmax(np.asarray(actions)[:, grip] < 0.5))


def unseen_demonstrations(task, episodes, image_size):
    """(qpos, top image, action, step) at each picking arm's closing step of scripted demonstrations on
    the evaluation's seeds: {side: [...]}."""
    env = sim_aloha.AlohaEnv(task, cameras=("top",), image_size=image_size, episode_len=400)
    found = {side: [] for side in SIDES[task]}
    for seed in range(train.EVAL_SEED_OFFSET, train.EVAL_SEED_OFFSET + episodes):
        obs, _ = env.reset(seed=seed)
        policy, steps = sim_aloha.scripted_policy(env), []
        for t in range(400):
            action = policy(obs)
            steps.append((obs["qpos"].copy(), obs["images"]["top"], action.copy(), t))
            if all(any(a[2][grip] < 0.5 for a in steps) for grip in grips(task)):
                break
            obs, *_ = env.step(action)
        for side, grip in zip(SIDES[task], grips(task)):
            found[side].append(steps[closing_step([s[2] for s in steps], grip)])
    env.close()
    return found


def tool(ik, action, grip):
    """The tool position (3,) that an action's six joint targets before index `grip` put that arm at."""
    return ik.forward(np.asarray(action[grip - 6:grip], dtype=np.float64))[0]


def grips(task):
    return [sim_aloha.GRIPPER_INDICES[("left", "right").index(side)] for side in SIDES[task]]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--task", default="transfer_cube", choices=sorted(SIDES))
    parser.add_argument("--data", help="the training demonstrations (default runs/data/<task>_v<N>)")
    parser.add_argument("--unseen", type=int, default=12, help="scripted demonstrations on unseen seeds")
    args = parser.parse_args()
    data = train.EpisodeData(args.data or os.path.join("runs", "data", train.task_dir(args.task)), ("top",))
    env = sim_aloha.AlohaEnv(args.task)
    iks = {side: sim_aloha.ArmIK(env, side) for side in SIDES[args.task]}
    unseen = unseen_demonstrations(args.task, args.unseen, data.image_size)
    seen = {}  # side -> (qpos, top image, action, step) at each training demonstration's closing step
    for side, grip in zip(SIDES[args.task], grips(args.task)):
        steps = [closing_step(actions, grip) for actions in data.actions]
        seen[side] = [(data.qpos[e][t], data.frame(e, "top", t), data.actions[e][t], t) for e, t in enumerate(steps)]
        # the demonstrations themselves: how closely the servos follow the commands there, and where the
        # grasp lies in the spread that the normalisation divides by
        lag = 1000 * np.mean([tool(iks[side], i[0], grip) - tool(iks[side], i[2], grip) for i in seen[side]], 0)
        grasp = np.mean([i[2][grip - 6:grip] for i in seen[side]], 0)
        mean, std = (data.stats[k][grip - 6:grip].astype(float) for k in ("action_mean", "action_std"))
        print(f"{side} arm, the training demonstrations at their closing step: tool of the joints reached minus "
              f"tool of the joints commanded, mean {lag.round(1).tolist()} mm; commanded joints minus their mean "
              f"over the demonstrations, in std: {((grasp - mean) / std).round(2).tolist()}")
    for path in args.checkpoints:
        policy = train.policy_from_checkpoint(train.load_checkpoint(path), mode="chunk")
        policy.model.eval()
        for side, grip in zip(SIDES[args.task], grips(args.task)):
            for label, items in (("training", seen[side]), ("unseen", unseen[side])):
                qpos = policy.normalize_qpos(torch.tensor(np.stack([i[0] for i in items]), dtype=torch.float32))
                images = policy.images_to_tensor({"top": np.stack([i[1] for i in items])}, len(items))
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=train.use_bf16("auto")):
                    chunks = policy.model(qpos, images)[0]  # (n, k, 14) normalised
                first = policy.unnormalize_actions(chunks[:, 0].float()).numpy()  # (n, 14)
                err = 1000 * np.array([tool(iks[side], a, grip) - tool(iks[side], i[2], grip)
                                       for a, i in zip(first, items)])  # (n, 3) mm
                joints = first[:, grip - 6:grip] - np.stack([i[2] for i in items])[:, grip - 6:grip]  # (n, 6) rad
                print(f"{path} {side} arm, {len(items)} {label} demonstrations, closing at steps "
                      f"{min(i[3] for i in items)}-{max(i[3] for i in items)}: commanded tool minus the "
                      f"demonstration's, x y z mean {err.mean(0).round(1).tolist()} mm, median size "
                      f"{np.median(np.abs(err), 0).round(1).tolist()} mm; per joint (waist to wrist rotation), "
                      f"mean {joints.mean(0).astype(float).round(3).tolist()} rad, the demonstrations' std of each "
                      f"{policy.action_std[grip - 6:grip].double().numpy().round(2).tolist()}")


if __name__ == "__main__":
    main()
