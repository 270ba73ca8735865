"""Collect scripted demonstrations, train InterACT or ACT, evaluate them, run the main job (the paper's Table 1 on
Transfer Cube: the experiment's two seed-0 cells of it, 1-2 hours on a 2-core CPU) and the full experiment (Table
1 on three tasks, Table 2's ablations, Figure 2).

    python train.py                  # main job: Transfer Cube, 50 demos, InterACT vs ACT, both execution modes
    python train.py --smoke          # the same pipeline, tiny, in under a minute
    python train.py collect --task transfer_cube --episodes 50 --out runs/data/tc [--format lerobot]
    python train.py train --data runs/data/tc --variant interact --out runs/interact [--recipe paper]
    python train.py eval --ckpt runs/interact/checkpoint.pt --episodes 50 [--mode chunk]
    python train.py experiment [--tasks ...] [--variants ...] [--seeds ...] [--recipe ...] [--results results]
    torchrun --nproc_per_node=2 train.py train ...   # DistributedDataParallel (gloo on CPU, nccl on GPU)

Read top to bottom: collect, recipes and train, eval, the main job, the experiment and its tables, arguments.
Episode files and the training dataset are recordings.py's; the probes and the benchmark are in tools/.
Functions raise CommandError on bad input (recordings.py its DatasetError); only main() turns them into an
exit status.
"""
import argparse
import contextlib
import glob
import io
import json
import math
import os
import sys
import time

import numpy as np
import torch

import recordings
import sim_aloha
from recordings import (DatasetError, EpisodeData, batches, episode_files, first_line, open_episode, step_seed,
                        write_episode)
from interact import (MODELS, InterACT, InterACTConfig, MultiArmDecoder, Policy, atomic_save,
                      load_policy, load_torchvision_resnet18, record_attention)

HERE = os.path.dirname(os.path.abspath(__file__))  # the repository's top: results/ is beside train.py
EVAL_SEED_OFFSET = 1_000_000  # evaluation seeds start here; demonstrations use seeds 0, 1, 2, ...
MODES = ("ensemble", "chunk")  # execution modes: Policy(mode=...), eval, the main job, the experiment
CPU_STEPS = 5000  # training steps at the cpu preset: the main job's and each cell's of the committed experiment
MODE_LABELS = {"ensemble": "temporal ensembling (the paper's)", "chunk": "open-loop chunks"}


class CommandError(Exception):
    """Bad input from the user (a flag, a file, a checkpoint). The message is one line naming the value
    and what was expected; `main` prints it as `error: ...` and exits with status 2, and code that
    imports these functions gets the exception."""


# ----------------------------------------------------------------------------------------------------
# collect: demonstrations, scripted or human-like (sim_aloha.py), successful ones only, each a fixed number of
# control steps long (ACT's 400 scripted; 500 human-like, as ACT's human insertion demonstrations)


def demonstration(env, seed, demonstrator="scripted"):
    """A demonstration on `seed` by `demonstrator` ("scripted" or "human", sim_aloha.demonstrator),
    `env.episode_len` control steps (ACT's fixed length: past success the demonstrator holds its final pose), as
    {name: array} in ACT's layout; None if it did not succeed."""
    obs, _ = env.reset(seed=seed)
    policy = sim_aloha.demonstrator(env, demonstrator, seed=seed)
    frames = {"qpos": [], "qvel": [], "action": [], **{c: [] for c in env.cameras}}
    for _ in range(env.episode_len):
        action = policy(obs)
        for key in ("qpos", "qvel"):
            frames[key].append(obs[key])
        for cam in env.cameras:
            frames[cam].append(obs["images"][cam])
        frames["action"].append(action)
        obs, _, _, _, info = env.step(action)  # the env steps on after success; info["success"] stays
    if not info["success"]:
        return None
    return {"observations/qpos": np.array(frames["qpos"], np.float32),
            "observations/qvel": np.array(frames["qvel"], np.float32),
            "action": np.array(frames["action"], np.float32), "sim": np.array(True),
            **{f"observations/images/{c}": np.array(frames[c], np.uint8) for c in env.cameras}}


TASK_DESCRIPTIONS = {"transfer_cube": "Pick up the cube with the right arm and transfer it to the left arm.",
                     "peg_insertion": "Insert the peg into the socket.",
                     "slot_insertion": "Lift the beam with both arms and put it into the slot."}


def demonstration_length(demonstrator):
    """The control steps of `demonstrator`'s episodes, and of the rollouts of policies trained on them."""
    if demonstrator not in sim_aloha.EPISODE_LEN:
        raise CommandError(f"demonstrator must be one of {sorted(sim_aloha.EPISODE_LEN)}, got {demonstrator!r}")
    return sim_aloha.EPISODE_LEN[demonstrator]


def collect(task, episodes, out, cameras=("top",), image_size=(120, 160), demonstrator="scripted", episode_len=None,
            quiet=False, format="episodes"):
    """Record `episodes` successful demonstrations of `task` by `demonstrator` into `out`, failed ones dropped,
    each `episode_len` steps (default: sim_aloha.EPISODE_LEN's). "episodes": a directory an episode (write_episode); those
    already there are kept and counted, if they are what this call would record: `out`/collect.json names the
    task, and every other setting is checked against it (or, without it, against the first episode's arrays).
    "lerobot": a LeRobot v3.0 dataset (recordings.py), written whole."""
    if format not in ("episodes", "lerobot"):
        raise CommandError(f"format must be episodes or lerobot, got {format!r}")
    demonstrators_len = demonstration_length(demonstrator)  # (it checks the name, whatever episode_len is)
    episode_len = episode_len or demonstrators_len
    start, failures = time.time(), 0
    env = sim_aloha.AlohaEnv(task, cameras=cameras, image_size=image_size, episode_len=episode_len)
    if format == "lerobot":
        if os.path.exists(out) and os.listdir(out):
            raise CommandError(f"{out} is not empty; a LeRobot dataset is written whole into a new directory")
        writer, seed = recordings.LeRobotWriter(out, TASK_DESCRIPTIONS[task], list(cameras), image_size), 0
        while len(writer.episodes) < episodes:
            episode = demonstration(env, seed, demonstrator)
            seed += 1
            if episode is None:
                failures += 1
            else:
                writer.add(episode)
        writer.close()
        have = len(writer.episodes)
    else:
        os.makedirs(out, exist_ok=True)
        settings = {"task": task, "cameras": sorted(cameras), "image_size": list(image_size), "episode_len": episode_len,
                    "demonstrator": demonstrator}
        cached, recorded = episode_files(out), read_manifest(out) or settings
        if recorded is settings and cached:  # recorded before collect.json was written: what its first episode's arrays tell
            first = open_episode(cached[0])
            images = sorted(n for n in first.names() if n.startswith("observations/images/"))
            recorded = {**settings, "cameras": [n.split("/")[-1] for n in images], "episode_len": first.shape("action")[0],
                        "image_size": list(first.shape(images[0])[1:3]) if images else None}
        differ = {k: recorded.get(k) for k in settings if recorded.get(k) != settings[k]}
        if differ:
            raise CommandError(f"{out} holds episodes recorded with {differ}, this call asks for "
                               f"{({k: settings[k] for k in differ})}; choose another --out or delete {out}")
        write_json(os.path.join(out, "collect.json"), settings)
        have, seed = len(cached), 0
        while have < episodes:
            path = os.path.join(out, f"episode_{seed:06d}")
            if not os.path.exists(path):
                episode = demonstration(env, seed, demonstrator)
                if episode is None:
                    failures += 1
                else:
                    write_episode(path, episode)
                    have += 1
            seed += 1
    env.close()
    if not quiet:
        print(f"collect: {have} {demonstrator} episodes of {task} in {out} ({failures} failed ones dropped, "
              f"{time.time() - start:.0f} s)")


# ----------------------------------------------------------------------------------------------------
# train


def pick_device(name):
    if name != "auto":
        return torch.device(name)
    if torch.cuda.is_available():
        return torch.device("cuda")
    if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def fast_bf16():
    """Whether bfloat16 autocast is a real speed-up here: CUDA, or a CPU with AMX-BF16 (about 1.2-1.5x at
    the cpu preset on such a 2-core machine); elsewhere it is slower than fp32 (2-2.5x measured on an
    AVX-512 CPU without AMX)."""
    if torch.cuda.is_available():
        return True
    try:
        with open("/proc/cpuinfo") as f:
            return "amx_bf16" in f.read()
    except OSError:
        return False


def use_bf16(precision):
    """--precision: "fp32", "bf16", or "auto" (bf16 where it is a speed-up, see fast_bf16)."""
    if precision not in ("auto", "fp32", "bf16"):
        raise CommandError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    return precision == "bf16" or (precision == "auto" and fast_bf16())


def build_config(preset, cameras, image_size, **overrides):
    return InterACTConfig.preset(preset, cameras=tuple(cameras), image_size=tuple(image_size), **overrides)


# How a model is trained (a recipe); interact.py's config (a preset) says what it is, own-joint dropout included.
# AdamW as ACT (batch 8, weight decay 1e-4) at the recipe's learning rate and schedule, whatever the preset:
# "cpu" (the default) trains a backbone from scratch at 1e-4 with a cosine decay to 0 at the last step (so the
# step count is part of the recipe; measured in results/README.md); "paper" is the paper's (Appendix C), a
# constant 1e-5, which is for an ImageNet-pretrained backbone (--backbone-weights). The experiment's result
# files live under results/<recipe>/ and say their recipe and config, so a committed cell keeps its meaning.
BATCH_SIZE, WEIGHT_DECAY = 8, 1e-4
RECIPES = {"cpu": {"lr": 1e-4, "lr_schedule": "cosine"}, "paper": {"lr": 1e-5, "lr_schedule": "constant"}}


def make_optimizer(model, lr):
    """AdamW (ACT's) over every parameter. fused: one kernel for all of them, 4x faster than the per-parameter
    loop on a CPU, the same maths."""
    return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=WEIGHT_DECAY, fused=True)


def set_learning_rate(optimizer, lr, schedule, step, steps):
    """The learning rate at `step` (0-based) of a `steps`-step run: `lr` ("constant") or, "cosine", `lr` times
    half a cosine from 1 at step 0 towards 0 at the last step. A cosine run resumed with more `steps` than it
    began with goes on along the longer run's curve: its rate jumps back up."""
    factor = 0.5 * (1 + math.cos(math.pi * step / steps)) if schedule == "cosine" else 1.0
    for group in optimizer.param_groups:
        group["lr"] = lr * factor


def load_checkpoint(path):
    """torch.load(weights_only=True) with a one-line error for a missing, corrupt or foreign file; its "config"
    read as this version's (fields added since take their defaults; an unknown one is an error)."""
    if not os.path.isfile(path):
        raise CommandError(f"checkpoint {path!r} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, pickled objects, ...
        raise CommandError(f"cannot read checkpoint {path!r}: {type(e).__name__}: {first_line(e)}") from e
    missing = {"config", "policy", "model"} - set(ckpt) if isinstance(ckpt, dict) else {"a dict"}
    if missing:
        raise CommandError(f"{path!r} is not a checkpoint of this project (missing {sorted(missing)})")
    try:
        ckpt["config"] = InterACTConfig.from_dict(ckpt["config"]).to_dict()  # a model this version builds
    except ValueError as e:
        raise CommandError(f"{path!r}: {first_line(e)}") from e
    return ckpt


def read_manifest(directory):
    """The settings collect recorded `directory`'s episodes with (its collect.json), or None without one."""
    manifest = os.path.join(directory, "collect.json")
    if not os.path.isfile(manifest):
        return None
    with open(manifest) as f:  # one written before demonstrators had names is the script's
        return {"demonstrator": "scripted", **json.load(f)}


def demonstrations_of(data):
    """{"task", "demonstrator", "episode_len"} of a directory that collect wrote, else None: recordings of a
    real robot or of another program name no sim task. A checkpoint keeps it, for eval."""
    made = read_manifest(data)
    return None if made is None else {k: made[k] for k in ("task", "demonstrator", "episode_len")}


def train(data, *, policy_name="interact", out="runs/train", steps=CPU_STEPS, preset="cpu", seed=0, cameras=("top",),
          batch_size=None, lr=None, recipe="cpu", resume=False,
          save_every=500, log_every=100, device="auto", precision="auto", overrides=None, image_size=None, workers=0,
          backbone_weights=None, overwrite=False):
    """Train `policy_name` on the episodes in `data`; writes <out>/checkpoint.pt and <out>/log.jsonl and
    returns the checkpoint's path. `recipe`: a name of RECIPES; `lr`, `batch_size`: over the recipe's;
    `overrides`: InterACTConfig fields over the preset's. `image_size`
    (H, W): frames are resized to it on load (default: as recorded); it is stored in the checkpoint and
    Policy resizes camera frames to it at run time. `workers`: loader processes reading frames ahead.
    `backbone_weights`: a torchvision ResNet18 state-dict file loaded into the backbone before step 0. A
    checkpoint already in `out` is continued (`resume`) or replaced (`overwrite`), else it is an error."""
    bf16 = use_bf16(precision)
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    device = pick_device(device)
    if world > 1:
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(device)
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if policy_name not in MODELS:
        raise CommandError(f"unknown policy {policy_name!r}, expected one of {sorted(MODELS)}")
    for name, value in (("steps", steps), ("save_every", save_every), ("log_every", log_every)):
        if not isinstance(value, int) or value < 1:
            raise CommandError(f"{name} must be a whole number >= 1, got {value!r}")
    if batch_size is not None and batch_size < 1:
        raise CommandError(f"batch_size must be >= 1, got {batch_size}")
    if lr is not None and not (math.isfinite(lr) and lr > 0):
        raise CommandError(f"lr must be a finite number > 0, got {lr}")
    if not isinstance(workers, int) or workers < 0:
        raise CommandError(f"workers must be a whole number >= 0, got {workers!r}")
    if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
        raise CommandError(f"image_size must be (H, W) with H, W >= 1, got {image_size}")
    if backbone_weights is not None and not os.path.isfile(backbone_weights):
        raise CommandError(f"backbone weights {backbone_weights!r} do not exist")
    if recipe not in RECIPES:
        raise CommandError(f"unknown recipe {recipe!r}, expected one of {sorted(RECIPES)}")
    training = {"recipe": recipe, "lr": lr or RECIPES[recipe]["lr"], "lr_schedule": RECIPES[recipe]["lr_schedule"],
                "batch_size": batch_size or BATCH_SIZE, "weight_decay": WEIGHT_DECAY}
    dataset = EpisodeData(data, tuple(cameras), image_size=image_size)
    demonstrations = demonstrations_of(data)
    try:  # built once, at the training image size
        cfg = build_config(preset, cameras, dataset.image_size, **(overrides or {}))
    except (ValueError, TypeError) as e:
        raise CommandError(str(e)) from e
    batch_size = training["batch_size"]
    dataset.chunk_size = cfg.chunk_size  # the targets' length, known once the config is
    ckpt_path = os.path.join(out, "checkpoint.pt")
    if os.path.exists(ckpt_path) and not (resume or overwrite):
        held = load_checkpoint(ckpt_path)
        raise CommandError(f"{ckpt_path} already holds a checkpoint ({held['step']} steps of {held['policy']}); "
                           f"--resume continues it, --overwrite replaces it")
    if overwrite and os.path.exists(os.path.join(out, "log.jsonl")):
        os.remove(os.path.join(out, "log.jsonl"))  # the log is of the run that replaces it
    os.makedirs(out, exist_ok=True)

    torch.manual_seed(seed)
    policy = Policy(MODELS[policy_name](cfg), dataset.stats).to(device)
    if backbone_weights is not None and not (resume and os.path.exists(ckpt_path)):
        try:
            load_torchvision_resnet18(policy.model.visual.backbone, backbone_weights)
        except Exception as e:  # not a state dict, or not a ResNet18's
            raise CommandError(f"cannot load backbone weights {backbone_weights!r}: {type(e).__name__}: {first_line(e)}") from e
    optimizer = make_optimizer(policy.model, training["lr"])
    start = 0
    if resume and os.path.exists(ckpt_path):
        ckpt = load_checkpoint(ckpt_path)
        if ckpt["config"] != cfg.to_dict() or ckpt["policy"] != policy_name or ckpt.get("training") != training:
            raise CommandError(f"{ckpt_path} was trained with another configuration; use another --out or drop --resume")
        policy.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start = ckpt["step"]
        if start > steps:
            raise CommandError(f"{ckpt_path} has been trained {start} steps, more than the {steps} asked for; "
                               f"use another --out or ask for at least {start}")
    model = policy.model
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)

    def save(step):
        if rank == 0:  # the plain module's state_dict, never the DDP wrapper's
            atomic_save({"config": cfg.to_dict(), "training": training, "policy": policy_name, "model": policy.state_dict(),
                         "demonstrations": demonstrations,  # the sim task it learnt, or None (eval reads it)
                         "optimizer": optimizer.state_dict(), "step": step, "seed": seed,
                         "stats": {k: getattr(policy, k).cpu() for k in dataset.stats},
                         "rng": {"seed": seed, "derived_from": "seed, rank, step"}}, ckpt_path)  # see step_seed

    log = open(os.path.join(out, "log.jsonl"), "a") if rank == 0 else None
    model.train()
    t0, n_params = time.time(), sum(p.numel() for p in policy.model.parameters())
    if rank == 0:
        print(f"train {policy_name}: {n_params / 1e6:.1f}M parameters, {len(dataset.episodes)} episodes, "
              f"images {tuple(dataset.image_size)} (recorded {tuple(dataset.recorded_size)}), steps {start}..{steps}, "
              f"batch {batch_size} x {world}, {device}, {workers} loader workers")
    loader = batches(dataset, batch_size, seed, rank, start, steps, workers)
    for step in range(start, steps):
        torch.manual_seed(step_seed(seed, rank, step))  # dropout and CVAE noise; the batch has its own generator
        qpos, images, actions, is_pad = next(loader)
        qpos = policy.normalize_qpos(qpos.to(device))
        actions = policy.normalize_actions(actions.to(device))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            _, losses = model(qpos, images.to(device), actions, is_pad.to(device))
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(policy.model.parameters(), 10.0)
        set_learning_rate(optimizer, training["lr"], training["lr_schedule"], step, steps)
        optimizer.step()
        done = step + 1
        if rank == 0 and (done % log_every == 0 or done == steps):
            ms = (time.time() - t0) * 1000 / (done - start)
            values = {**{k: round(v.item(), 5) for k, v in losses.items()}, "lr": optimizer.param_groups[0]["lr"]}
            print(f"step {done:6d}  loss {values['loss']:.4f}  l1 {values['l1']:.4f}  kl {values['kl']:.4f}  "
                  f"{ms:.0f} ms/step  ETA {ms * (steps - done) / 60000:.1f} min", flush=True)
            log.write(json.dumps({"step": done, **values, "ms_per_step": round(ms, 1)}) + "\n")
            log.flush()
        if done % save_every == 0 or done == steps:
            save(done)
    if start == steps:
        save(steps)
    if log:
        log.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return ckpt_path


# ----------------------------------------------------------------------------------------------------
# eval: rollouts on seeds never used for demonstrations; the success rate of each subtask (Table 1).
# The episodes run as a batch of environments stepped in lockstep, one batched forward pass per step.


def step_trace(env, seed, t, action, obs, info):
    """What one step of one rollout did, for `eval --trace` (why did it fail?): the action, the robot's
    qpos after it, every object's pose (x, y, z, qw, qx, qy, qz), the labelled geoms in contact, and the
    subtasks reached so far."""
    poses = {name: np.concatenate(env.object_pose(name)) for name in env.object_qadr}
    if env.slot_body >= 0:  # fixed to the table, not a free body
        poses["slot"] = np.concatenate([env.model.body_pos[env.slot_body], env.model.body_quat[env.slot_body]])
    return {"seed": seed, "t": t, "action": np.round(action, 4).tolist(), "qpos": np.round(obs["qpos"], 4).tolist(),
            "objects": {name: np.round(p, 4).tolist() for name, p in poses.items()},
            "contacts": sorted(" | ".join(sorted(pair)) for pair in env.contacts() if "" not in pair),
            "subtasks": [name for name, reached in info["subtasks"].items() if reached]}


def rollout(policy, envs, seeds, episode_len, record_actions=False, video_episodes=0, on_end=None, attention=None,
            trace=None):
    """Roll `policy` out in `envs` (one per seed) in lockstep until every episode ended (success or
    episode_len steps); finished episodes leave the batch. Returns one record per episode: its seed,
    the subtasks it reached and the step each was first reached at, its length, (record_actions) its
    actions; and (video_episodes) the first camera's frames of the first `video_episodes` episodes.
    `attention`: a dict to fill, {episode's index: [{"t": step, arm: {group: mass}}, ...]}, with each arm
    decoder's attention mass on each memory group at every step the model is queried (Figure 2; InterACT only). `trace`: a list to
    append every step of every episode to (step_trace)."""
    cam = policy.model.cfg.cameras[0]
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]
    records = [{"seed": seed, "subtasks": None, "reached_at": {}, "steps": 0,
                **({"actions": []} if record_actions else {})} for seed in seeds]
    video = [[o["images"][cam]] for o in obs[:video_episodes]]
    policy.reset(batch_size=len(envs))
    live = list(range(len(envs)))  # the episodes still running, in batch order
    recording = record_attention(policy.model) if attention is not None else contextlib.nullcontext({})
    with recording as rec:
        for t in range(episode_len):
            qpos = np.stack([obs[i]["qpos"] for i in live])  # (B_live, 14)
            images = {c: np.stack([obs[i]["images"][c] for i in live]) for c in policy.model.cfg.cameras}
            rec.clear()
            actions = policy.select_action(qpos, images)  # (B_live, 14)
            if rec:  # (B_live, layers, k) per group: each live episode's mean over layers and queries
                means = {arm: {g: m.mean((1, 2)).tolist() for g, m in groups.items()} for arm, groups in rec.items()}
                for row, i in enumerate(live):
                    attention.setdefault(i, []).append({"t": t, **{arm: {g: round(v[row], 5) for g, v in groups.items()}
                                                                   for arm, groups in means.items()}})
            still = []
            for row, i in enumerate(live):
                obs[i], _, terminated, truncated, info = envs[i].step(actions[row])
                for name, reached in info["subtasks"].items():
                    if reached:
                        records[i]["reached_at"].setdefault(name, t + 1)
                if record_actions:
                    records[i]["actions"].append(actions[row])
                if trace is not None:
                    trace.append(step_trace(envs[i], records[i]["seed"], t + 1, actions[row], obs[i], info))
                if terminated or truncated:
                    records[i].update(subtasks=info["subtasks"], steps=t + 1)
                    if on_end:
                        on_end(records[i])
                still.append(not (terminated or truncated))
            for i, frames in enumerate(video):
                frames.append(obs[i]["images"][cam])  # an ended episode keeps its last frame
            if not all(still):
                policy.keep(still)
                live = [i for i, s in zip(live, still) if s]
            if not live:
                break
    return records, video


def rollout_length(made, task):
    """The steps of a rollout on `task` of a checkpoint whose demonstrations are `made` (its "demonstrations", None
    for recordings): theirs on their own task, else the scripted demonstrations' length."""
    return made["episode_len"] if made is not None and made["task"] == task else sim_aloha.EPISODE_LEN["scripted"]


def evaluate(ckpt_path, episodes=50, task=None, mode="ensemble", chunk_steps=None, episode_len=None, m=0.01,
             out=None, save_frames=None, attention=None, trace=None, batch=50, device="auto",
             precision="auto", quiet=False, record_actions=False, compile=False, phases=False, other_task=False):
    """`episodes` rollouts on seeds EVAL_SEED_OFFSET + 0, 1, ..., `batch` at a time. Returns (and writes to
    `out`) the success rate of each subtask and every episode's seed and subtasks. `task`: by default the one
    the checkpoint's demonstrations are of (one trained on recordings needs it); another one only with
    `other_task`. `episode_len`: by default the demonstrations' (400 scripted, 500 human). `save_frames`: a PNG of
    the first rollout every 25 steps; `attention`: a JSON file (and a PNG beside it, with matplotlib) of the first rollout's decoder
    attention on each memory group at every query, with the steps each subtask was reached (Figure 2's
    illustration), and every rollout's mean attention in each phase of the task (attention_phases);
    `phases`: return that across-episode summary as results["attention_phases"] (InterACT only);
    `trace`: a JSON-lines file of every step of every rollout (step_trace), written as each batch ends.
    `compile`: the policy's queries through torch.compile (Policy's compile=True; the first query compiles)."""
    ckpt = load_checkpoint(ckpt_path)
    made = ckpt.get("demonstrations")  # None: trained on recordings, or before checkpoints named their task
    if task is None and made is None:
        raise CommandError(f"{ckpt_path} names no sim task (it was trained on recordings); give --task, one of "
                           f"{', '.join(sim_aloha.TASKS)}")
    task = task or made["task"]
    if task not in sim_aloha.TASKS:
        raise CommandError(f"unknown task {task!r}, expected one of {', '.join(sim_aloha.TASKS)}")
    if made is not None and task != made["task"] and not other_task:
        raise CommandError(f"{ckpt_path} learnt {made['task']} from its demonstrations; evaluating it on {task} "
                           f"needs --other-task")
    if episode_len is None:
        episode_len = rollout_length(made, task)
    if episodes < 1 or batch < 1 or episode_len < 1:
        raise CommandError(f"episodes, batch and episode_len must be >= 1, got {episodes}, {batch}, {episode_len}")
    try:
        policy = load_policy(ckpt, mode=mode, m=m, chunk_steps=chunk_steps, compile=compile).to(pick_device(device))
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        raise CommandError(f"checkpoint {ckpt_path!r} does not match this code: {type(e).__name__}: {first_line(e)}") from e
    if attention and not isinstance(policy.model, InterACT):
        raise CommandError(f"--attention needs an InterACT checkpoint (the multi-arm decoder), {ckpt_path!r} is "
                           f"{type(policy.model).__name__}")
    cfg = policy.model.cfg
    envs = [sim_aloha.AlohaEnv(task, cameras=cfg.cameras, image_size=cfg.image_size, episode_len=episode_len)
            for _ in range(min(batch, episodes))]
    names, final = envs[0].subtask_names, envs[0].subtask_names[-1]
    records, ended, start, per_phase = [], [], time.time(), []
    if trace:
        open(trace, "w").close()  # emptied: each batch appends its episodes
    for first in range(0, episodes, len(envs)):
        seeds = [EVAL_SEED_OFFSET + i for i in range(first, min(first + len(envs), episodes))]

        def progress(record):  # a line as each episode ends: done/total, running success, ETA
            ended.append(record)
            elapsed = time.time() - start
            fraction = (first + len(seeds) * record["steps"] / episode_len) / episodes  # of the lockstep work
            if not quiet:
                print(f"eval {len(ended)}/{episodes} done, {final} {100 * sum(r['subtasks'][final] for r in ended) / len(ended):.0f}%, "
                      f"{elapsed:.0f} s, ETA {elapsed / fraction - elapsed:.0f} s", flush=True)

        n_video = 1 if save_frames and first == 0 else 0
        phases = phases and isinstance(policy.model, InterACT)
        attention_steps = {} if attention or phases else None
        traced = [] if trace else None
        with torch.autocast(policy.qpos_mean.device.type, dtype=torch.bfloat16, enabled=use_bf16(precision)):
            wave, frames = rollout(policy, envs[:len(seeds)], seeds, episode_len, record_actions, n_video, progress,
                                   attention_steps, traced)
        if attention_steps is not None:
            per_phase += [attention_phases(attention_steps[i], r, names) for i, r in enumerate(wave)]
            if first == 0:
                first_steps = attention_steps[0]
        if trace:
            with open(trace, "a") as f:
                f.writelines(json.dumps(step) + "\n" for step in sorted(traced, key=lambda s: (s["seed"], s["t"])))
        records += wave
        if first == 0:
            videos = frames
    for env in envs:
        env.close()
    if save_frames:
        write_png(save_frames, frame_grid(videos[0][::25]))
    results = {"checkpoint": ckpt_path, "task": task, "episodes": episodes, "mode": mode,
               "seeds": [EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + episodes - 1],
               "success": {n: 100.0 * sum(r["subtasks"][n] for r in records) / episodes for n in names},
               "seconds": round(time.time() - start, 1),
               "per_episode": [{k: v for k, v in r.items() if k != "actions"} for r in records]}
    if per_phase:
        results["attention_phases"] = summarize_phases(per_phase)
        if attention:
            write_attention(attention, first_steps, records[0], task, mode, results["attention_phases"])
    if out:
        write_json(out, results)
    if not quiet:
        print(f"eval {ckpt_path} on {task}, {episodes} episodes, {mode}: " +
              "  ".join(f"{k} {v:.0f}%" for k, v in results["success"].items()) + f" ({results['seconds']:.0f} s)")
    if record_actions:
        results["actions"] = [np.array(r["actions"]) for r in records]  # (T, 14) each; not in the JSON
    return results


def pyplot(what):
    """matplotlib.pyplot (optional dependency, headless), or None after a note that `what` needs it."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"note: {what} needs matplotlib (pip install matplotlib)", file=sys.stderr)
        return None
    return plt


def attention_phases(steps, record, subtasks):
    """One rollout's attention (rollout's per-step records) averaged within the phases of its task:
    {phase: {arm: {group: mean mass}}}. Phase k, "to <subtask k>", runs from the step subtask k - 1 was reached
    (0 for the first) to the step subtask k was (or the episode's end), so that episodes of different timing
    align; a phase the episode never entered is absent."""
    out, start = {}, 0
    for name in subtasks:
        end = record["reached_at"].get(name)
        inside = [s for s in steps if start <= s["t"] < (end if end is not None else math.inf)]
        if inside:
            out[f"to {name}"] = {arm: {g: float(np.mean([s[arm][g] for s in inside])) for g in inside[0][arm]}
                                 for arm in ("arm1", "arm2")}
        if end is None:
            break
        start = end
    return out


def summarize_phases(per_episode):
    """[attention_phases of each rollout] -> {phase: {arm: {group: [mean, std, rollouts]}}} over the rollouts
    that entered the phase."""
    out = {}
    for phase in dict.fromkeys(p for e in per_episode for p in e):  # in the task's order
        entered = [e[phase] for e in per_episode if phase in e]
        out[phase] = {arm: {g: [*(round(float(v), 4) for v in mean_std([e[arm][g] for e in entered])), len(entered)]
                            for g in entered[0][arm]} for arm in ("arm1", "arm2")}
    return out


def write_attention(path, steps, record, task, mode, phases):
    """Figure 2: JSON of one rollout's attention per memory group at every query, with the step each subtask
    was reached, and `phases` (summarize_phases over every rollout); with matplotlib, a plot of the first
    rollout's mass on the CLS tokens."""
    data = {"task": task, "mode": mode, "seed": record["seed"], "reached_at": record["reached_at"], "steps": steps,
            "phases": phases}
    write_json(path, data)
    plt = pyplot(f"{path} written; its plot")
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(7, 2.8))
    t = [s["t"] for s in steps]
    for arm, label in (("arm1", "arm1 (left) decoder"), ("arm2", "arm2 (right) decoder")):
        ax.plot(t, [s[arm].get("other_cls", 0) + s[arm].get("visual_cls", 0) for s in steps], label=label)
    for name, step in record["reached_at"].items():
        ax.axvline(step, color="red", alpha=0.4, lw=1)
        ax.text(step, ax.get_ylim()[1], f" {name}", color="red", fontsize=8, va="top")
    ax.set_xlabel("control step")
    ax.set_ylabel("attention on CLS tokens")
    ax.set_title(f"{task}, seed {record['seed']}: decoder cross-attention mass on CLS tokens (mean of layers, queries)",
                 fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.splitext(path)[0] + ".png", dpi=110)
    plt.close(fig)


def frame_grid(frames, cols=4):
    """Frames (H, W, 3) tiled row by row, `cols` to a row, blank-padded."""
    frames = frames + [np.zeros_like(frames[0])] * (-len(frames) % cols)
    return np.concatenate([np.concatenate(frames[i:i + cols], 1) for i in range(0, len(frames), cols)], 0)


def write_png(path, image):
    """A (H, W, 3) uint8 image as a PNG file, by matplotlib (optional: a note, and no file, without it)."""
    plt = pyplot(f"the picture {path}")
    if plt is not None:
        buf = io.BytesIO()
        plt.imsave(buf, image, format="png")
        atomic_save(buf.getvalue(), path, save=_write_bytes)


def _write_bytes(data, path):
    with open(path, "wb") as f:
        f.write(data)


def write_json(path, obj):
    """obj as indented JSON, written atomically (a crash leaves the old file or none, never half of one)."""
    atomic_save(json.dumps(obj, indent=1).encode(), path, save=_write_bytes)


# ----------------------------------------------------------------------------------------------------
# The main job: the reduced Table-1 experiment on Transfer Cube


def main_job(out="runs", smoke=False, precision="auto", device="auto"):
    """The main job: Table 1's Transfer Cube cells of seed 0, ACT and InterACT, run by `experiment` into
    <out>/results (so it resumes, and its cells are the committed ones' when those are copied there), then
    printed with both execution modes. smoke: the same at the "tiny" preset, which learns nothing."""
    start, task = time.time(), "transfer_cube"
    results = os.path.join(out, "results_smoke" if smoke else "results")
    experiment(tasks=(task,), variants=("act", "interact"), seeds=(0,), results=results, out=out, smoke=smoke,
               precision=precision, device=device, **(dict(steps=4, demos=2, eval_episodes=2) if smoke else {}))
    cells = {v: read_result(result_path(results, "cpu", task, v, 0)) for v in ("act", "interact")}
    r = cells["act"]
    print(f"\nTransfer Cube, {r['demos']} scripted demos, {r['steps']} steps ({r['precision']}), {r['eval_episodes']} "
          f"rollouts, seed 0: success (%)")
    names = sim_aloha.SUBTASKS[task]
    print(f"{'':30s}" + "".join(f"{n:>10s}" for n in names))
    for mode, label in (("ensemble", "temporal ensemble"), ("chunk", "open-loop chunks")):
        for policy_label, v in (("ACT", "act"), ("InterACT", "interact")):
            print(f"{policy_label + ', ' + label:30s}" + "".join(f"{cells[v]['success'][mode][n]:10.0f}" for n in names))
    minutes = sum(c["train_minutes"] + c["eval_minutes"] for c in cells.values())
    print(f"\nresult files, tables: {results}/; checkpoints: {out}/experiment{'_smoke' if smoke else ''}/; the two cells "
          f"took {minutes:.1f} min to train and evaluate (this run {(time.time() - start) / 60:.1f} min)")
    return cells


# ----------------------------------------------------------------------------------------------------
# experiment: the paper's Table 1 and Table 2 at reduced scale, one cell (task, variant, seed) at a time.
# Each cell's result is a small JSON file; cells with a result are skipped, so a killed run, or one
# continued on another machine from committed result files, picks up where it stopped.


VARIANTS = {  # name: (policy, InterACTConfig fields over the preset): Table 1's rows, Table 2's, InterACT without
    # the CVAE, and InterACT without its own-joint dropout (results/README.md)
    "act": ("act", {}), "interact": ("interact", {}),
    "no_cls": ("interact", {"cls_to_decoder": False}), "no_cross_segment": ("interact", {"cross_segment": False}),
    "no_sync": ("interact", {"sync_block": False}),
    "no_cvae": ("interact", {"use_cvae": False}),
    "no_joint_dropout": ("interact", {"own_joint_dropout": 0.0}),
    # the own-joint dropout grid on Slot Insertion (results/README.md): its control, the rate the preset had before
    # the grid; against it a weaker rate (the preset's since), an arm hidden from its own decoder only, and one CLS
    # token a segment (the official code's), these two at the control's rate
    "strong_joint_dropout": ("interact", {"own_joint_dropout": 0.5}),
    "decoder_joint_dropout": ("interact", {"own_joint_dropout": 0.5, "own_joint_dropout_scope": "own_decoder"}),
    "one_cls": ("interact", {"n_cls_arm": 1, "n_cls_visual": 1, "own_joint_dropout": 0.5}),
}
# the grid's rows, its control first; "interact" is the weaker rate, 0.2, which the grid adopted
GRID = ("strong_joint_dropout", "no_joint_dropout", "interact", "decoder_joint_dropout", "one_cls")
TABLE1 = ("act", "interact", "strong_joint_dropout")  # its rows: the grid's control beside the model it adopted
TABLE2 = ("interact", "no_cls", "no_cross_segment", "no_sync", "no_cvae", "no_joint_dropout")  # its rows
VARIANT_LABELS = {"act": "ACT", "interact": "InterACT", "no_cls": "InterACT (no CLS tokens)",
                  "no_cross_segment": "InterACT (no CS encoder)", "no_sync": "InterACT (no sync block)",
                  "no_cvae": "InterACT (no CVAE, L1 only)", "no_joint_dropout": "InterACT (no own-joint dropout)",
                  "strong_joint_dropout": "InterACT (own-joint dropout 0.5)",
                  "decoder_joint_dropout": "InterACT (0.5, an arm hidden from its own decoder only)",
                  "one_cls": "InterACT (0.5, 1 CLS token a segment)"}


def variant_model(variant, preset="cpu"):
    """(policy name, config dict) of the model that `variant` trains: `preset` with the variant's fields (VARIANTS)."""
    policy, overrides = VARIANTS[variant]
    return policy, InterACTConfig.preset(preset, **overrides).to_dict()


def grid_label(variant):
    """VARIANT_LABELS' name, and for the full model the rate it has, which the grid sets against the others."""
    rate = InterACTConfig.preset("cpu").own_joint_dropout
    return VARIANT_LABELS[variant] + (f" (own-joint dropout {rate:g}, the preset's)" if variant == "interact" else "")


# The paper's figures (human demonstrations, 480x640, GPU; 3 seeds x 50 episodes), for comparison
PAPER_TABLE1 = {"act": {"transfer_cube": (82, 60, 50), "peg_insertion": (76, 66, 20), "slot_insertion": (96, 88)},
                "interact": {"transfer_cube": (98, 88, 82), "peg_insertion": (88, 78, 44), "slot_insertion": (100, 100)}}
PAPER_TABLE2 = {"no_cls": {"transfer_cube": (98, 84, 84), "peg_insertion": (70, 68, 22), "slot_insertion": (100, 86)},
                "no_cross_segment": {"transfer_cube": (80, 72, 72), "peg_insertion": (84, 80, 24), "slot_insertion": (100, 98)},
                "no_sync": {"transfer_cube": (74, 54, 54), "peg_insertion": (90, 86, 30), "slot_insertion": (100, 100)},
                "interact": {"transfer_cube": (98, 88, 84), "peg_insertion": (88, 78, 44), "slot_insertion": (100, 100)}}


def task_dir(task, smoke=False, demonstrator="scripted"):
    """A task's data and run directories are named by the task, its sim version and the demonstrator, so that a
    changed scene or script never trains on, or trains on from, what the old one recorded, nor one regime on
    the other's demonstrations."""
    return (f"{task}_v{sim_aloha.TASK_VERSIONS[task]}" + ("_human" if demonstrator == "human" else "")
            + ("_smoke" if smoke else ""))


def result_path(results, recipe, task, variant, seed, demonstrator="scripted"):
    """Scripted cells in <results>/<recipe>/<task>/<variant>/, human-like ones in <results>/<recipe>/human/..."""
    regime = ("human",) if demonstrator == "human" else ()
    return os.path.join(results, recipe, *regime, task, variant, f"seed{seed}.json")


def read_result(path):
    with open(path) as f:
        # results written before versions, precision and demonstrators were recorded: sim version 1, trained in
        # fp32 (on CPUs without AMX; their step times say so), on scripted demonstrations
        return {"sim_version": 1, "precision": "fp32", "demonstrator": "scripted", **json.load(f)}


def recorded_config(r):
    """The model config a result file records; one from before own_joint_dropout_scope existed records no scope,
    read as None (it hid an arm from its decoder and its CLS tokens, not from the CVAE's qpos token)."""
    return {"own_joint_dropout_scope": None, **r["config"]}


def scope_moot(config):
    """Whether own_joint_dropout_scope does not matter to the model `config` trained: where no arm is hidden
    (own-joint dropout 0), it does not matter from what it would be hidden."""
    return not config.get("own_joint_dropout")


# InterACTConfig fields that ACT's model does not read: a cell of ACT is not told apart by them (finished)
ACT_IGNORES = ("encoder_blocks", "n_cls_arm", "n_cls_visual", "decoder_layers", "sync_after", "sync_layers",
               "cls_to_decoder", "cross_segment", "sync_block", "own_joint_dropout", "own_joint_dropout_scope")


def finished(path, wanted, redo=False, model=None):
    """Whether the result file at `path` exists and was made with the `wanted` settings (steps, demos,
    rollouts, preset, recipe, precision, sim version) and, given `model` (policy name, config dict), trained that
    model: a result of the same variant name but another setting (a preset changed since) is not this cell's. One
    made with others is an error naming the field, unless `redo`: then it is redone and replaced, its checkpoint,
    if still there and not past `steps`, trained on from where it stopped (2000 steps extended to 5000); of another
    sim version there is none (task_dir). A file that records no config is taken as of this model."""
    if not os.path.exists(path):
        return False
    r = read_result(path)
    differ = {k: r.get(k) for k, v in wanted.items() if r.get(k) != v}
    if model is not None and "config" in r:
        policy, config = model
        made = recorded_config(r)
        ignored = set(ACT_IGNORES) if policy == "act" else set()
        if scope_moot(made) or scope_moot(config):  # where only one hides an arm their rates differ: name the rate alone
            ignored.add("own_joint_dropout_scope")
        fields = [k for k in config if k not in ignored and json.dumps(made.get(k)) != json.dumps(config[k])]
        if fields:
            differ["config"] = {k: made.get(k) for k in fields}
            wanted = {**wanted, "config": {k: config[k] for k in fields}}
    if differ and not redo:
        hint = f"--precision {differ['precision']} matches it, " if "precision" in differ else ""
        raise CommandError(f"{path} was made with {differ}, this run asks for {({k: wanted[k] for k in differ})}; "
                           f"{hint}--redo replaces it, or give another --results")
    if differ:
        print(f"{path}: made with {differ}, this run asks for {({k: wanted[k] for k in differ})}: redone")
    return not differ


def experiment(tasks=sim_aloha.TASKS, variants=tuple(VARIANTS), seeds=(0,), steps=CPU_STEPS, recipe="cpu",
               results=os.path.join("runs", "results"), out="runs", demos=50, eval_episodes=50, smoke=False,
               precision="auto", device="auto", redo=False, demonstrator="scripted"):
    """Train and evaluate every missing cell of `recipe` on `demonstrator`'s demonstrations (the regime), then
    write the tables from all result files. Rollouts last as long as the regime's demonstrations."""
    unknown = [v for v in variants if v not in VARIANTS] + [t for t in tasks if t not in sim_aloha.TASKS]
    if unknown:
        raise CommandError(f"unknown tasks or variants {unknown}; tasks: {list(sim_aloha.TASKS)}, "
                           f"variants: {list(VARIANTS)}")
    if recipe not in RECIPES:
        raise CommandError(f"unknown recipe {recipe!r}, expected one of {sorted(RECIPES)}")
    episode_len = demonstration_length(demonstrator)  # (checked also in a smoke run, which shortens it)
    preset, episode_len = ("tiny", 60) if smoke else ("cpu", episode_len)
    cells = [(t, v, s) for t in tasks for v in variants for s in seeds]
    wanted = {"steps": steps, "demos": demos, "eval_episodes": eval_episodes, "preset": preset, "recipe": recipe,
              "precision": "bf16" if use_bf16(precision) else "fp32",  # a task's cells in one precision
              "demonstrator": demonstrator}
    todo = [c for c in cells if not finished(result_path(results, recipe, *c, demonstrator),
                                             {**wanted, "sim_version": sim_aloha.TASK_VERSIONS[c[0]]}, redo,
                                             variant_model(c[1], preset))]
    print(f"experiment: {len(cells)} cells, {len(cells) - len(todo)} already have a result in {results}/{recipe}/")
    for n, (task, variant, seed) in enumerate(todo):
        start = time.time()
        data = os.path.join(out, "data", task_dir(task, smoke, demonstrator))
        collect(task, demos, data, image_size=InterACTConfig.preset(preset).image_size, demonstrator=demonstrator,
                quiet=True)  # cached
        policy_name, overrides = VARIANTS[variant]
        run_dir = os.path.join(out, "experiment_smoke" if smoke else "experiment", recipe,
                               task_dir(task, demonstrator=demonstrator), variant, f"seed{seed}")
        ckpt = os.path.join(run_dir, "checkpoint.pt")
        begun = load_checkpoint(ckpt)["step"] if os.path.exists(ckpt) else 0  # a killed or shorter run's
        print(f"cell {n + 1}/{len(todo)}: {recipe} {task} {variant} seed {seed}, steps {begun}..{steps}", flush=True)
        ckpt = train(data, policy_name=policy_name, out=run_dir, steps=steps, preset=preset, seed=seed, resume=True,
                     log_every=max(1, steps // 10), device=device, precision=precision, recipe=recipe, overrides=overrides)
        trained, made = time.time(), load_checkpoint(ckpt)
        evals = {mode: evaluate(ckpt, eval_episodes, task, mode=mode, episode_len=episode_len, device=device,
                                precision=precision, quiet=True, phases=mode == "ensemble") for mode in MODES}
        result = {"task": task, "sim_version": sim_aloha.TASK_VERSIONS[task], "recipe": recipe, "variant": variant,
                  "seed": seed, "demonstrator": demonstrator, "steps": steps, "trained_from_step": begun,
                  "demos": demos, "preset": preset, "precision": wanted["precision"],
                  "eval_episodes": eval_episodes, "eval_seeds": evals["ensemble"]["seeds"],
                  "success": {mode: evals[mode]["success"] for mode in MODES},
                  "per_episode": {mode: evals[mode]["per_episode"] for mode in MODES},
                  **({"attention_phases": evals["ensemble"]["attention_phases"]}  # Figure 2, across episodes
                     if "attention_phases" in evals["ensemble"] else {}),
                  "train_minutes": round((trained - start) / 60, 1),  # of steps trained_from_step..steps
                  "eval_minutes": round((time.time() - trained) / 60, 1),
                  "config": made["config"], "training": made["training"]}  # the model, how it was trained
        path = result_path(results, recipe, task, variant, seed, demonstrator)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        write_json(path, result)
        print(f"  {path}: " + "; ".join(f"{mode} " + " ".join(f"{k} {v:.0f}" for k, v in result["success"][mode].items())
                                        for mode in MODES) + f" ({(time.time() - start) / 60:.1f} min)", flush=True)
    return write_tables(results)


def load_results(results, demonstrator="scripted"):
    """{(recipe, task, variant): [result, ...]} from every result file of the regime `demonstrator` (result_path)."""
    cells = {}
    paths = [p for recipe in RECIPES for p in glob.glob(result_path(results, recipe, "*", "*", "*", demonstrator))]
    for path in sorted(paths):
        r = read_result(path)
        if r["demonstrator"] != demonstrator:
            raise CommandError(f"{path} holds a cell of {r['demonstrator']} demonstrations, in the {demonstrator} ones' place")
        cells.setdefault((r["recipe"], r["task"], r["variant"]), []).append(r)
    return cells


def mean_std(values):
    """Mean and sample standard deviation (0 for a single seed)."""
    values = np.asarray(values, dtype=float)
    return values.mean(), values.std(ddof=1) if len(values) > 1 else 0.0


def table_markdown(cells, rows, paper, mode, tasks):
    """One Markdown table of one recipe's cells {(task, variant): runs}: a row per variant (ours as mean ± std
    over seeds, with the seeds' count and precision, then the paper's figures), the subtask columns of each task."""
    header = "| | " + " | ".join(f"{t} {s}" for t in tasks for s in sim_aloha.SUBTASKS[t]) + " |"
    lines = [header, "|---" * (1 + sum(len(sim_aloha.SUBTASKS[t]) for t in tasks)) + "|"]
    for variant in rows:
        ours, theirs = [], []
        for task in tasks:
            runs = cells.get((task, variant), [])
            precision = "/".join(sorted({r["precision"] for r in runs}))
            for i, sub in enumerate(sim_aloha.SUBTASKS[task]):
                if runs:
                    m, s = mean_std([r["success"][mode][sub] for r in runs])
                    ours.append(f"{m:.0f} ± {s:.0f} ({len(runs)}, {precision})" if len(runs) > 1 else
                                f"{m:.0f} (1, {precision})")
                else:
                    ours.append("–")
                theirs.append(str(paper[variant][task][i]) if variant in paper else "–")
        lines.append(f"| {VARIANT_LABELS[variant]}, ours | " + " | ".join(ours) + " |")
        if variant in paper:
            lines.append(f"| {VARIANT_LABELS[variant]}, paper | " + " | ".join(theirs) + " |")
    return "\n".join(lines)


def against_full(full, other, sub):
    """One subtask (ensembled) of a variant's runs against the full model's: their means, the spread (the larger of
    the two std over seeds and one cell's binomial std over n rollouts, 100 sqrt(p (1 - p) / n), as two seeds may
    agree by chance) and the verdict: "below" or "above" the full model by more than the spread, or "within the spread"."""
    n = min(r["eval_episodes"] for r in full + other)
    (m0, s0), (m1, s1) = (mean_std([r["success"]["ensemble"][sub] for r in runs]) for runs in (full, other))
    p = (m0 + m1) / 200
    spread = max(s0, s1, 100 * (p * (1 - p) / n) ** 0.5)
    return m0, m1, spread, "below" if m0 - m1 > spread else "above" if m1 - m0 > spread else "within the spread"


def trained_apart(full, other, variant, full_variant="interact"):
    """The InterACTConfig fields, beyond those in which `variant` and `full_variant` are declared to differ
    (VARIANTS), in which the full model's runs and a variant's (or the runs of either among themselves) were trained
    differently: Table 2 and the grid compare a variant with the full model only where there are none. A result
    file from before own_joint_dropout_scope existed records no scope: it hid an arm from its decoder and its CLS
    tokens, not from the CVAE's qpos token. The scope is compared among the runs that hide an arm (scope_moot).
    Runs that record no config are taken as alike."""
    (_, a), (_, b) = VARIANTS[full_variant], VARIANTS[variant]
    declared = {k for k in {**a, **b} if k not in a or k not in b or a[k] != b[k]}
    settings = [recorded_config(r) for r in full + other if "config" in r]

    def values(k):
        return {json.dumps(s.get(k)) for s in settings if k != "own_joint_dropout_scope" or not scope_moot(s)}
    return sorted(k for k in {k for s in settings for k in s} - declared if len(values(k)) > 1)


def ablation_verdicts(cells, tasks, rows=TABLE2, full_name="the full model", label=VARIANT_LABELS.get):
    """Table 2's claim per ablation, task and subtask (ensembled; every subtask, as a last one near 0 cannot show a
    loss): below the full model, rows[0] (the grid's: its control), by more than the spread (against_full; 2 seeds
    of each needed)."""
    lines = [f"\n### Below {full_name} by more than the spread? (each subtask, temporal ensembling; the spread: "
             "the larger of the cells' std over seeds and one cell's binomial std over its rollouts)\n"]
    for variant, task in ((v, t) for v in rows[1:] for t in tasks if cells.get((t, v))):
        full, ablated = (cells.get((task, v), []) for v in (rows[0], variant))
        if apart := trained_apart(full, ablated, variant, rows[0]):  # said first: more seeds would not make them comparable
            lines.append(f"- {label(variant)}, {task}: not compared, its cells and {full_name}'s were trained "
                         f"apart in {', '.join(apart)}: rerun the older")
            continue
        if min(len(full), len(ablated)) < 2:
            lines.append(f"- {label(variant)}, {task}: {len(ablated)} seed(s) against {len(full)}: needs 2 seeds of each")
            continue
        verdicts = []
        for sub in sim_aloha.SUBTASKS[task]:
            m0, m1, spread, verdict = against_full(full, ablated, sub)
            verdicts.append(f"{sub} {m1:.0f} against {m0:.0f}, spread {spread:.0f}: {verdict}")
        lines.append(f"- {label(variant)}, {task}: " + "; ".join(verdicts))
    return lines + [""]


# Table 1's subtasks at which the two arms work together: the grid's rule adopts by their mean
COORDINATION = (("transfer_cube", "transfer"), ("peg_insertion", "contact"), ("peg_insertion", "insert"),
                ("slot_insertion", "insert"))


SEED_AGREEMENT = 20  # points: a cell whose two seeds differ by more on a subtask gets a third (README, Results)


def needs_third_seed(runs, subtasks):
    """Whether `runs` are two seeds that differ by more than SEED_AGREEMENT points on one of `subtasks` (ensembled)."""
    return len(runs) == 2 and any(abs(runs[0]["success"]["ensemble"][s] - runs[1]["success"]["ensemble"][s])
                                  > SEED_AGREEMENT for s in subtasks)


def grid_decision(cells, rows=GRID):
    """The grid's rule, fixed before its cells ran. Stage 1, Slot Insertion: of the variants of the control (rows[0],
    the preset's setting when the grid began) not ruled out, the two with the best insert rate go on to stage 2, the
    other tasks (one ruled out there gives its place to the next). Ruled out: a COORDINATION subtask (ensembled, 2
    seeds of each) below the control's by more than the spread (against_full); stage 1 waits while a variant has 2
    seeds on a task where the control has fewer, as it cannot yet be ruled out there. Of the control and the two,
    adopt the one with the best mean over the COORDINATION subtasks, each task's taken once its seeds agree
    (needs_third_seed): one recipe for all three tasks. Lines for grid.md, ending with the decision or what it still
    waits for."""
    lines = ["\n### The rule: the best mean over Table 1's coordination subtasks ("
             + ", ".join(f"{t} {s}" for t, s in COORDINATION) + "; temporal ensembling), none below the control's by more "
             f"than the spread, a task's 2 seeds more than {SEED_AGREEMENT} points apart given a third first; stage 2 takes "
             "stage 1's two best on slot_insertion insert\n"]
    control = rows[0]
    runs = lambda t, v: cells.get((t, v), [])  # a cell's result files, one a seed
    ensembled = lambda t, v, sub: mean_std([r["success"]["ensemble"][sub] for r in runs(t, v)])[0]
    third = lambda t, v: needs_third_seed(runs(t, v), [s for task, s in COORDINATION if task == t])
    slot = {v: ensembled("slot_insertion", v, "insert") for v in rows if len(runs("slot_insertion", v)) >= 2}
    tasks = list(dict.fromkeys(t for t, _ in COORDINATION))
    # per variant: the tasks on which its cells and the control's were trained apart (trained_apart), and so not compared
    unlike = {v: {} for v in rows}
    for v, t in ((v, t) for v in rows for t in tasks if runs(t, v)):
        if fields := trained_apart(runs(t, control), runs(t, v), v, control):
            unlike[v][t] = fields
    alike = lambda t, v: v != control and t not in unlike[v]  # a variant that may be set against the control on task t
    below, values = {}, {}  # per variant: the subtasks ruled out on; its COORDINATION means, once all are measured
    for v in rows:
        below[v] = [f"{t} {s}" for t, s in COORDINATION
                    if alike(t, v) and min(len(runs(t, v)), len(runs(t, control))) >= 2
                    and against_full(runs(t, control), runs(t, v), s)[3] == "below"]
        if all(len(runs(t, v)) >= 2 and not third(t, v) for t, _ in COORDINATION):
            values[v] = [ensembled(t, v, s) for t, s in COORDINATION]
    score = {v: float(np.mean(m)) for v, m in values.items()}
    stage1 = list(rows[1:])
    # per variant: the tasks where it has 2 seeds and the control fewer, so that it cannot yet be ruled out there
    unmatched = {v: [t for t in tasks if alike(t, v) and len(runs(t, v)) >= 2 and len(runs(t, control)) < 2]
                 for v in rows}
    chosen = None
    if all(v in slot and "slot_insertion" not in unlike[v] and not unmatched[v] for v in stage1):
        chosen = sorted((v for v in stage1 if not below[v]), key=slot.get, reverse=True)[:2]
    for v in rows:
        what = [f"slot_insertion insert {slot[v]:.0f}" if v in slot else "slot_insertion: needs 2 seeds"]
        if unlike[v]:
            what.append("trained apart from the control, so not compared, on " + ", ".join(
                f"{t} ({', '.join(f)})" for t, f in unlike[v].items()))
        if unmatched[v]:
            what.append("not yet compared on " + ", ".join(unmatched[v]) + ", where the control has fewer than 2 seeds")
        if below[v]:
            what.append(f"ruled out, {', '.join(below[v])} below the control's")
        elif chosen is not None and v in stage1 and v not in chosen:
            what.append("left at stage 1")
        if v in values:
            what.append(", ".join(f"{m:.0f}" for m in values[v]) + f": mean {score[v]:.1f}")
        elif not below[v] and (v == control or (chosen and v in chosen)):
            few = dict.fromkeys(t for t, _ in COORDINATION if len(runs(t, v)) < 2 and t != "slot_insertion")  # said first
            apart = dict.fromkeys(t for t, _ in COORDINATION if third(t, v))
            if few:
                what.append("needs 2 seeds on " + ", ".join(few))
            if apart:
                what.append(f"needs a third seed on {', '.join(apart)} (2 seeds more than {SEED_AGREEMENT} points apart)")
        lines.append(f"- {grid_label(v)}: " + "; ".join(what))
    finalists = [control] + (chosen or [])
    if unlike_control := [v for v in (stage1 if chosen is None else finalists) if unlike[v]]:
        lines.append("\nNot decided: " + ", ".join(grid_label(v) for v in unlike_control) + " and the control were "
                     "trained apart; rerun the older cells.")
    elif waiting := [t for t in tasks if any(t in unmatched[v] for v in stage1)]:
        lines.append(f"\nNot decided: the control needs 2 seeds on {', '.join(waiting)} to be set against the "
                     "variants there.")
    elif chosen is None:
        lines.append("\nNot decided: stage 1 is not complete.")
    elif not all(v in score for v in finalists):
        lines.append("\nNot decided: stage 2 needs more seeds of "
                     + ", ".join(grid_label(v) for v in finalists if v not in score) + " (the lines above say where).")
    else:
        best = max(finalists, key=score.get)
        if best == control:
            lines.append(f"\nKept by the rule: {grid_label(control)}, the control (mean {score[control]:.1f}).")
        else:
            lines.append(f"\nAdopted by the rule: {grid_label(best)} (mean {score[best]:.1f}).")
    return lines + [""]


def claim_lines(regimes, recipe="cpu"):
    """The paper's claim, InterACT >= ACT on the mean of every COORDINATION subtask (ensembled), in each regime of
    `regimes` ({demonstrator: {(recipe, task, variant): runs}}): a table of both policies' mean ± std over seeds in
    both regimes beside the paper's human-data figures, a verdict per regime (against_full gives the spread), and how
    far ACT falls from its scripted scores on human-like demonstrations, which tells whether the regime is the paper's."""
    runs = lambda d, t, v: regimes.get(d, {}).get((recipe, t, v), [])
    ensembled = lambda d, t, v, sub: mean_std([r["success"]["ensemble"][sub] for r in runs(d, t, v)])
    def cell(d, t, v, sub):
        if not runs(d, t, v):
            return "–"
        m, s = ensembled(d, t, v, sub)
        return f"{m:.0f} ± {s:.0f} ({len(runs(d, t, v))})" if len(runs(d, t, v)) > 1 else f"{m:.0f} (1)"
    def verdict(d, t, sub):  # InterACT's mean against ACT's; then the gap against the spread, once it can be judged
        act, interact = runs(d, t, "act"), runs(d, t, "interact")
        if not act or not interact:
            return "–"
        holds = "≥" if ensembled(d, t, "interact", sub)[0] >= ensembled(d, t, "act", sub)[0] else "below"
        if min(len(act), len(interact)) < 2:
            return f"{holds} (1 seed: no spread)"
        if any(needs_third_seed(rs, [sub]) for rs in (act, interact)):
            return f"{holds} (a third seed due: 2 more than {SEED_AGREEMENT} apart)"
        if against_full(act, interact, sub)[3] != "within the spread":  # InterACT above or below ACT beyond it
            return f"{holds}, by more than the spread"
        return f"{holds}, within the spread"
    head = ["task subtask"] + [f"{REGIME_NAMES[d]}: {v}" for d in sim_aloha.DEMONSTRATORS for v in ("ACT", "InterACT", "InterACT ≥ ACT?")]
    lines = ["\n## The paper's claim in both regimes: InterACT ≥ ACT on every coordination subtask\n",
             f"Temporal ensembling, recipe `{recipe}`: mean ± std over training seeds (their count); the verdict sets "
             "InterACT's mean against ACT's, and where each has 2 seeds or more, the gap against the spread (the larger of "
             "the cells' std over seeds and one cell's binomial std over its rollouts). The paper's figures are on "
             "human demonstrations.\n",
             "| " + " | ".join(head) + " | paper: ACT / InterACT |", "|---" * (len(head) + 1) + "|"]
    for t, sub in COORDINATION:
        i = sim_aloha.SUBTASKS[t].index(sub)
        row = [f"{t} {sub}"] + [x for d in sim_aloha.DEMONSTRATORS
                                for x in (cell(d, t, "act", sub), cell(d, t, "interact", sub), verdict(d, t, sub))]
        lines.append("| " + " | ".join(row) + f" | {PAPER_TABLE1['act'][t][i]} / {PAPER_TABLE1['interact'][t][i]} |")
    lines.append("")
    for d in sim_aloha.DEMONSTRATORS:
        verdicts = [verdict(d, t, sub) for t, sub in COORDINATION]
        which = lambda keep: ", ".join(f"{t} {sub}" for (t, sub), v in zip(COORDINATION, verdicts) if keep(v))
        pending = which(lambda v: v == "–" or "(" in v)  # no cell, or seeds too few to judge
        wait = (f"{pending} still need{'s' if ', ' not in pending else ''} 2 seeds of each policy (3 where two are "
                f"more than {SEED_AGREEMENT} apart)")
        if below := which(lambda v: v.startswith("below") and "(" not in v):  # one subtask judged below fails the claim
            answer = f"the claim fails: InterACT is below ACT on {below}" + (f" (not decided yet: {wait})" if pending else "")
        elif pending:
            answer = f"not decided yet: {wait}"
        else:
            answer = "the claim holds"
        lines.append(f"- {REGIME_NAMES[d].capitalize()} demonstrations: {answer}.")
    falls = [f"{t} {sub} {ensembled('scripted', t, 'act', sub)[0]:.0f} -> {ensembled('human', t, 'act', sub)[0]:.0f}"
             for t in sim_aloha.TASKS for sub in sim_aloha.SUBTASKS[t] if runs("scripted", t, "act") and runs("human", t, "act")]
    if falls:
        lines.append("- ACT from scripted to human-like demonstrations, every subtask measured in both (the paper's "
                     "human-data ACT: " + "; ".join(f"{t} " + "/".join(map(str, PAPER_TABLE1["act"][t])) for t in sim_aloha.TASKS)
                     + "): " + "; ".join(falls) + ".")
    return lines + [""]


def joint_dropout_setting(config):
    """How a cell's InterACT hid an arm's joint values in training (its config's own-joint dropout), in words."""
    rate, scope = config.get("own_joint_dropout", 0.0), config.get("own_joint_dropout_scope")
    if not rate:
        return "no own-joint dropout"
    where = {None: "from its decoder and its CLS tokens, not yet from the CVAE's qpos token (trained before "
                   "own_joint_dropout_scope existed)",
             "everywhere": "from its decoder, its CLS tokens and the CVAE's qpos token",
             "own_decoder": "from its own decoder and the CVAE's qpos token only"}[scope]
    return f"own-joint dropout {rate:g}, an arm hidden {where}"


def full_model_setting(cells, full="interact"):
    """A line naming the own-joint dropout of the full model's cells (variant `full`) in {(task, variant): runs},
    the tasks of each setting, or None where no cell records its config."""
    tasks = {}
    for (task, variant), runs in cells.items():
        for r in runs:
            if variant == full and "config" in r:
                tasks.setdefault(joint_dropout_setting(r["config"]), {})[task] = None
    if not tasks:
        return None
    return ("InterACT, the full model, in these cells: "
            + "; ".join(f"{setting} ({', '.join(ts)})" for setting, ts in tasks.items()) + ".\n")


REGIME_NAMES = {"scripted": "scripted", "human": "human-like"}
REGIMES = {"scripted": "sim_aloha.scripted_policy: waypoints on a fixed clock",  # what each regime's demonstrator is
           "human": "sim_aloha.HumanDemonstrator: coordination by watching"}


def write_tables(results):
    """<results>/table1.md, table2.md and grid.md (and table1.png, table2.png with matplotlib; table1_human.png
    for the human-like regime) from the result files: a section per regime and recipe, Table 1 ACT against
    InterACT, Table 2 InterACT against its ablations, the grid InterACT against its own-joint dropout variants."""
    regimes = {d: load_results(results, d) for d in sim_aloha.DEMONSTRATORS}
    everything = [key for cells in regimes.values() for key in cells]
    tasks = [t for t in sim_aloha.TASKS if any(key[1] == t for key in everything)] or list(sim_aloha.TASKS)
    shown = os.path.relpath(results, HERE) if os.path.abspath(results).startswith(HERE + os.sep) else results
    intro = ("Success (%) of each subtask: mean ± sample std over training seeds, then (seeds, precision); "
             "rollouts on unseen seeds. Ours: demonstrations in sim_aloha.py, scripted or human-like (a section each), "
             "120x160 images, a CPU; the paper's: human demonstrations, 480x640, 3 seeds x 50 rollouts. Sim versions: "
             + ", ".join(f"{t} v{sim_aloha.TASK_VERSIONS[t]}" for t in tasks) + ".\n")
    paths = {}
    for name, rows, paper, title, against in (  # against: whom the variants are set against, and their labels
            ("table1", TABLE1, PAPER_TABLE1, "Table 1: ACT vs InterACT", None),
            ("table2", TABLE2, PAPER_TABLE2, "Table 2: ablations of InterACT", ("the full model", VARIANT_LABELS.get)),
            ("grid", GRID, {}, "The own-joint dropout grid: InterACT's recipe against its variants",
             ("the control", grid_label))):
        body = [f"# {title} (built by `python train.py experiment` from {shown}/<recipe>/[human/]<task>/<variant>/"
                "seed*.json)\n", intro]
        if name == "table1":
            body += claim_lines(regimes)
        for (demonstrator, cells), recipe in ((c, r) for c in regimes.items() for r in RECIPES):
            mine = {(t, v): runs for (rc, t, v), runs in cells.items() if rc == recipe}
            # Table 2 and the grid: a section where a variant of theirs ran, not Table 1's cells alone
            if not any(v in rows and (name == "table1" or v not in TABLE1) for _, v in mine):
                continue
            kinds = sorted({(r["steps"], r["demos"], r["eval_episodes"]) for runs in mine.values() for r in runs})
            body.append(f"\n## {REGIME_NAMES[demonstrator].capitalize()} demonstrations ({REGIMES[demonstrator]}), "
                        f"recipe `{recipe}` ({RECIPES[recipe]}; steps, demos, rollouts: " + ", ".join("/".join(map(str, k)) for k in kinds) + ")\n")
            if setting := full_model_setting(mine):
                body.append(setting)
            for mode in MODES:
                body += [f"\n### {MODE_LABELS[mode]}\n", table_markdown(mine, rows, paper, mode, tasks), ""]
            if against:
                body += ablation_verdicts(mine, tasks, rows, *against)
            if name == "grid":
                body += grid_decision(mine)
        paths[name] = os.path.join(results, f"{name}.md")
        os.makedirs(results, exist_ok=True)
        atomic_save("\n".join(body).encode(), paths[name], save=_write_bytes)
    cells = regimes["scripted"]
    plot_success(cells, tasks, os.path.join(results, "table1.png"), ("act", "interact"), PAPER_TABLE1)
    plot_success(cells, [t for t in tasks if any(k[0] == "cpu" and k[1] == t and k[2] in TABLE2[1:] for k in cells)],
                 os.path.join(results, "table2.png"), TABLE2, PAPER_TABLE2)
    if regimes["human"]:
        plot_success(regimes["human"], tasks, os.path.join(results, "table1_human.png"), ("act", "interact"), PAPER_TABLE1,
                     demonstrator="human")
    for demonstrator, name in (("scripted", "figure2"), ("human", "figure2_human")):
        if figure2 := write_figure2(regimes[demonstrator], tasks, results, name=name, demonstrator=demonstrator):
            paths[name] = figure2
    return paths


def write_figure2(cells, tasks, results, recipe="cpu", name="figure2", demonstrator="scripted"):
    """Figure 2 across episodes, from the attention_phases of the InterACT cells of `recipe` on one regime's
    demonstrations: <results>/<name>.md, each arm decoder's share on the CLS tokens (the other arm's and the visual
    ones) in each phase, mean over seeds of the per-seed means, ± the mean within-seed std across rollouts; and,
    with matplotlib, <name>.png with every memory group. Returns the table's path, or None without such cells."""
    rows, figure = [], {}
    for task in tasks:
        runs = [r for r in cells.get((recipe, task, "interact"), []) if "attention_phases" in r]
        if not runs:
            continue
        phases = list(dict.fromkeys(p for r in runs for p in r["attention_phases"]))
        figure[task] = (runs, phases)
        for phase in phases:
            line = []
            for arm in ("arm1", "arm2"):
                stats = [r["attention_phases"][phase][arm] for r in runs if phase in r["attention_phases"]]
                cls = [st["other_cls"][0] + st["visual_cls"][0] for st in stats]
                spread = np.mean([np.hypot(st["other_cls"][1], st["visual_cls"][1]) for st in stats])
                line.append(f"{np.mean(cls):.2f} ± {spread:.2f}")
            n = sum(r["attention_phases"][phase]["arm1"]["visual"][2] for r in runs if phase in r["attention_phases"])
            rows.append(f"| {task} | {phase} | {line[0]} | {line[1]} | {len(runs)} / {n} |")
    if not rows:
        return None
    path = os.path.join(results, f"{name}.md")
    body = ["# Figure 2 across episodes (built by `python train.py experiment` from the InterACT cells' attention_phases), "
            f"{REGIME_NAMES[demonstrator]} demonstrations\n",
            f"Each arm decoder's cross-attention share on the CLS tokens (the other arm's and the visual ones), recipe "
            f"`{recipe}`, temporal ensembling: within each phase of each rollout the mean over steps, layers and "
            "queries; then the mean over the rollouts of a seed, and over seeds. ± is the spread across rollouts "
            "(within a seed, averaged over seeds). A phase runs from one subtask reached to the next.\n",
            "| task | phase | arm1 (left) decoder | arm2 (right) decoder | seeds / rollouts |", "|---|---|---|---|---|", *rows, ""]
    atomic_save("\n".join(body).encode(), path, save=_write_bytes)
    plt = pyplot(f"{path} written; {name}.png")
    if plt is not None:
        fig, axes = plt.subplots(len(figure), 2, figsize=(9, 2.8 * len(figure)), squeeze=False)
        for (task, (runs, phases)), row in zip(figure.items(), axes):
            for ax, arm in zip(row, ("arm1", "arm2")):
                # the groups in arm1's memory order, each its colour in every panel, whatever order a dict has
                for colour, group in enumerate(("latent", *MultiArmDecoder.ARM_MEMORY["arm1"].values())):
                    if group not in runs[0]["attention_phases"][phases[0]][arm]:
                        continue
                    values = [[r["attention_phases"][p][arm][group] for r in runs if p in r["attention_phases"]]
                              for p in phases]  # per phase: [mean, std, n] of each seed
                    ax.errorbar(range(len(phases)), [np.mean([v[0] for v in vs]) for vs in values], color=f"C{colour}",
                                yerr=[np.mean([v[1] for v in vs]) for vs in values], marker="o", capsize=3, label=group)
                ax.set_xticks(range(len(phases)))
                ax.set_xticklabels(phases, fontsize=8)
                ax.set_ylim(0, 1)
                ax.set_title(f"{task}: {arm} ({'left' if arm == 'arm1' else 'right'}) decoder", fontsize=9)
            row[0].set_ylabel("attention share")
        axes[0][1].legend(fontsize=7)
        fig.suptitle(f"{REGIME_NAMES[demonstrator]} demonstrations", fontsize=10)
        fig.tight_layout()
        fig.savefig(os.path.join(results, f"{name}.png"), dpi=100)
        plt.close(fig)
    return path


def plot_success(cells, tasks, path, variants, paper, recipe="cpu", demonstrator="scripted"):
    """A table as bars: per task and subtask, each variant on `recipe` (mean, the seeds' spread as error bars
    and each seed as a dot), the paper's figure as a hatched bar beside it; temporal ensembling."""
    plt = pyplot(f"the tables are written; the plot {path}")
    variants = [v for v in variants if v in paper or any(key[0] == recipe and key[2] == v for key in cells)]
    if plt is None or not variants or not tasks:
        return
    width = 0.8 / (2 * len(variants))  # ours and the paper's bar, for each variant
    fig, axes = plt.subplots(1, len(tasks), figsize=((2 + len(variants)) * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        subs = np.arange(len(sim_aloha.SUBTASKS[task]))
        for j, variant in enumerate(variants):
            runs, color = cells.get((recipe, task, variant), []), f"C{j}"
            x = subs - 0.4 + (2 * j + 0.5) * width
            if runs:
                values = np.array([[r["success"]["ensemble"][s] for s in sim_aloha.SUBTASKS[task]] for r in runs])
                ax.bar(x, values.mean(0), width, yerr=values.std(0, ddof=1) if len(runs) > 1 else None,
                       color=color, label=f"{VARIANT_LABELS[variant]}, ours (dots: seeds)")
                ax.plot(np.repeat(x[None], len(runs), 0).ravel(), values.ravel(), "k.", markersize=3)
            if variant in paper:
                ax.bar(x + width, paper[variant][task], width, color=color, alpha=0.35, hatch="//",
                       label=f"{VARIANT_LABELS[variant]}, paper")
        ax.set_xticks(subs)
        ax.set_xticklabels(sim_aloha.SUBTASKS[task])
        ax.set_ylim(0, 105)
        ax.set_title(task.replace("_", " "), fontsize=10)
    axes[0][0].set_ylabel("success (%), temporal ensembling")
    legend = {label: handle for ax in axes[0] for handle, label in zip(*ax.get_legend_handles_labels())}
    fig.suptitle(f"{REGIME_NAMES[demonstrator]} demonstrations", fontsize=10)
    fig.tight_layout()
    fig.legend(legend.values(), legend.keys(), loc="upper center", bbox_to_anchor=(0.5, 0.02), fontsize=8,
               ncol=4 if len(variants) < 3 else 2, frameon=False)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


# ----------------------------------------------------------------------------------------------------
# Arguments


def positive_int(text):
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text}")
    return value


def non_negative_int(text):
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text}")
    return value


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (`error: ...`, exit status 2) instead of usage + error."""

    def error(self, message):
        print(f"error: {self.prog}: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


PRECISION_HELP = "auto (default): bfloat16 autocast where it is faster (CUDA, a CPU with AMX-BF16)"
DEVICE_HELP = "auto (default: cuda, then mps, then cpu), cpu, cuda, mps"


def add_precision(parser):
    parser.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto", help=PRECISION_HELP)


def add_device(parser):
    parser.add_argument("--device", default="auto", help=DEVICE_HELP)


def parse_args(argv):
    """The main job's flags come before any command; each command has its own. A main-job flag given
    with a command is refused (argparse would silently let the command's default win)."""
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    main_flags = p.add_argument_group("main job (no command)")
    main_flags.add_argument("--out", dest="main_out", metavar="DIR", help="where data, checkpoints and results go (default: runs/)")
    main_flags.add_argument("--smoke", dest="main_smoke", action="store_true", default=None,
                            help="run the main job tiny, in about a minute")
    main_flags.add_argument("--precision", dest="main_precision", choices=["auto", "fp32", "bf16"], help=PRECISION_HELP)
    main_flags.add_argument("--device", dest="main_device", help=DEVICE_HELP)
    sub = p.add_subparsers(dest="command")

    c = sub.add_parser("collect", help="demonstrations, successful ones only: scripted (400 control steps each) or "
                                       "human-like (500)")
    c.add_argument("--task", required=True, help=f"one of {', '.join(sim_aloha.TASKS)}")
    c.add_argument("--episodes", type=positive_int, default=50, help="how many successful episodes to keep")
    c.add_argument("--demonstrator", choices=sim_aloha.DEMONSTRATORS, default="scripted",
                   help="scripted (default: waypoints on a fixed clock) or human (human-like timing, paths and "
                        "coordination by watching the other arm)")
    c.add_argument("--out", required=True, metavar="DIR", help="directory for the episode files")
    c.add_argument("--cameras", nargs="+", default=["top"], choices=sim_aloha.CAMERAS, help="cameras to record")
    c.add_argument("--image-size", nargs=2, type=positive_int, default=list(InterACTConfig.preset("cpu").image_size),
                   metavar=("H", "W"), help="recorded image size (default: the cpu preset's)")
    c.add_argument("--format", choices=["episodes", "lerobot"], default="episodes",
                   help="episodes: a directory of .npy arrays per episode (default); lerobot: a LeRobot v3.0 dataset")

    t = sub.add_parser("train", help="train a policy on a directory of episodes")
    t.add_argument("--data", required=True, metavar="DIR", help="directory of episodes: collect's episode directories, ACT/ALOHA .hdf5 "
                                                 "files, or a LeRobot dataset (v2.1, v3.0)")
    t.add_argument("--variant", choices=list(VARIANTS), default="interact",
                   help="interact (default), act (the baseline), or an ablation: " + ", ".join(list(VARIANTS)[2:]))
    t.add_argument("--recipe", choices=sorted(RECIPES), default="cpu",
                   help="how to train: cpu (default: lr 1e-4, cosine decay, for a backbone from scratch) or paper "
                        "(the paper's constant 1e-5, for an ImageNet backbone given by --backbone-weights)")
    t.add_argument("--preset", choices=["cpu", "paper", "tiny"], default="cpu",
                   help="the model (interact.py presets): cpu (default, the committed results' model), paper, tiny")
    t.add_argument("--steps", type=positive_int, default=CPU_STEPS,
                   help=f"total optimiser steps (default {CPU_STEPS}, the main job's; the cosine rate ends at the last)")
    t.add_argument("--seed", type=int, default=0, help="seed of initialisation, batches and noise")
    t.add_argument("--batch-size", type=positive_int, help=f"per process (default {BATCH_SIZE})")
    t.add_argument("--cameras", nargs="+", default=["top"], help="cameras the policy sees, by name (e.g. cam_high cam_left_wrist)")
    t.add_argument("--image-size", nargs=2, type=positive_int, metavar=("H", "W"),
                   help="resize frames to H W on load, e.g. 120 160 for 480x640 recordings (default: as recorded)")
    t.add_argument("--workers", type=non_negative_int, default=0, help="loader processes reading frames ahead (0: in the trainer)")
    t.add_argument("--backbone-weights", metavar="FILE", help="a torchvision ResNet18 state-dict file (e.g. ImageNet) to start the backbone from")
    t.add_argument("--out", default="runs/train", metavar="DIR", help="directory for checkpoint.pt and log.jsonl")
    t.add_argument("--save-every", type=positive_int, default=500, help="steps between checkpoints (default 500)")
    t.add_argument("--log-every", type=positive_int, default=100, help="steps between log lines (default 100)")
    resume = t.add_mutually_exclusive_group()
    resume.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    resume.add_argument("--overwrite", action="store_true", help="replace a checkpoint already in --out (else an error)")
    add_precision(t)
    add_device(t)

    e = sub.add_parser("eval", help="roll a checkpoint out in the sim; success of each subtask")
    e.add_argument("--ckpt", required=True, metavar="FILE", help="a checkpoint.pt written by train")
    e.add_argument("--episodes", type=positive_int, default=50, help="rollouts, on seeds never used for demonstrations")
    e.add_argument("--task", choices=sim_aloha.TASKS,
                   help="sim task (default: the one the checkpoint's demonstrations are of; needed for recordings)")
    e.add_argument("--other-task", action="store_true",
                   help="evaluate on --task although the checkpoint learnt another task")
    e.add_argument("--mode", choices=MODES, default="ensemble",
                   help="ensemble: query every step, temporal ensembling (default, the paper's); chunk: execute each "
                        "chunk open loop, then query again")
    e.add_argument("--json", metavar="FILE", help="write the results here (default: eval.json beside the checkpoint)")
    e.add_argument("--frames", metavar="FILE", help="write a PNG of the first rollout's frames here")
    e.add_argument("--attention", metavar="FILE", help="write the decoders' attention per memory group here, the first rollout's at "
                                       "every query and every rollout's mean per phase (JSON; a PNG beside it with "
                                       "matplotlib): Figure 2")
    e.add_argument("--trace", metavar="FILE", help="write every step of every rollout here, one JSON object a line: the action, "
                                   "qpos, object poses, contacts and subtasks reached (why did a rollout fail?)")
    e.add_argument("--compile", action="store_true",
                   help="run the policy through torch.compile (needs a C++ compiler), for a robot's batch-1 latency: "
                        "the first query compiles, 10-35 s; a batched eval pads ended episodes and is slower")
    add_precision(e)
    add_device(e)

    x = sub.add_parser("experiment", help="Table 1 and Table 2 at reduced scale, cell by cell, resumable")
    x.add_argument("--tasks", nargs="+", choices=sim_aloha.TASKS, default=list(sim_aloha.TASKS), help="sim tasks")
    x.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=["act", "interact"],
                   help="act, interact (Table 1, the default); Table 2's ablations no_cls, no_cross_segment, no_sync, "
                        "no_cvae; the own-joint dropout grid: strong_joint_dropout (0.5, its control), "
                        "no_joint_dropout, decoder_joint_dropout (0.5, from its own decoder only), one_cls (0.5, "
                        "1 CLS token a segment); interact is its weaker rate, 0.2")
    x.add_argument("--recipe", choices=sorted(RECIPES), default="cpu", help="how the cells are trained (default cpu)")
    x.add_argument("--demonstrator", choices=sim_aloha.DEMONSTRATORS, default="scripted",
                   help="the regime: the cells train on scripted (default) or human-like demonstrations")
    x.add_argument("--seeds", nargs="+", type=int, default=[0], help="training seeds (the paper: 3)")
    x.add_argument("--steps", type=positive_int, help=f"training steps per cell (default {CPU_STEPS}, the committed "
                                                      "results' own, so that a plain run continues them; smoke 4)")
    x.add_argument("--results", metavar="DIR", help="result files and tables (default: <out>/results; smoke: <out>/results_smoke); "
                                     "the committed ones are in results/")
    x.add_argument("--redo", action="store_true", help="replace a result made with other settings (else an error)")
    x.add_argument("--out", default="runs", metavar="DIR", help="demonstrations and checkpoints (default: runs/)")
    x.add_argument("--smoke", action="store_true", help="every cell at toy size (tiny preset, 2 demos, 2 rollouts)")
    x.add_argument("--tables-only", action="store_true", help="only rebuild the tables from the result files")
    add_precision(x)
    add_device(x)
    args = p.parse_args(argv)
    if getattr(args, "task", None) not in (None, *sim_aloha.TASKS):
        p.error(f"unknown task {args.task!r}, expected one of {', '.join(sim_aloha.TASKS)}")
    given = [f"--{name[5:]}" for name, value in vars(args).items() if name.startswith("main_") and value is not None]
    if args.command and given:
        p.error(f"{', '.join(given)} before the command {args.command!r} would be ignored; "
                f"put {'it' if len(given) == 1 else 'them'} after {args.command!r}")
    return args


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:
        if args.command == "collect":
            collect(args.task, args.episodes, args.out, tuple(args.cameras), tuple(args.image_size), args.demonstrator,
                    format=args.format)
        elif args.command == "train":
            policy_name, overrides = VARIANTS[args.variant]
            train(args.data, policy_name=policy_name, out=args.out, steps=args.steps, preset=args.preset,
                  seed=args.seed, cameras=args.cameras, batch_size=args.batch_size, resume=args.resume,
                  device=args.device, precision=args.precision, image_size=args.image_size, workers=args.workers,
                  backbone_weights=args.backbone_weights, recipe=args.recipe, overwrite=args.overwrite,
                  save_every=args.save_every, log_every=args.log_every, overrides=overrides)
        elif args.command == "eval":
            evaluate(args.ckpt, args.episodes, args.task, args.mode, other_task=args.other_task,
                     out=args.json or os.path.join(os.path.dirname(args.ckpt), "eval.json"), save_frames=args.frames,
                     attention=args.attention, trace=args.trace, precision=args.precision, compile=args.compile,
                     device=args.device)
        elif args.command == "experiment":
            small = args.smoke
            results = args.results or os.path.join(args.out, "results_smoke" if small else "results")
            if args.tables_only:
                paths = write_tables(results)
            else:
                paths = experiment(args.tasks, args.variants, args.seeds, args.steps or (4 if small else CPU_STEPS),
                                   args.recipe, results, args.out, 2 if small else 50, 2 if small else 50, small,
                                   args.precision, args.device, args.redo, args.demonstrator)
            print("tables: " + ", ".join(paths.values()))
        else:
            main_job(args.main_out or "runs", bool(args.main_smoke), args.main_precision or "auto",
                     args.main_device or "auto")
    except (CommandError, DatasetError, OSError) as e:  # OSError: a full disk, a read-only directory, ...
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
