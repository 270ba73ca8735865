"""Collect scripted demonstrations, train InterACT or ACT, evaluate them, and run the paper's Table-1
experiment reduced to what a 2-core CPU does in under an hour.

    python train.py                  # main job: Transfer Cube, 50 demos, InterACT vs ACT, 50 rollouts each
    python train.py --smoke          # the same pipeline, tiny, in about a minute
    python train.py collect --task transfer_cube --episodes 50 --out runs/data/transfer_cube
    python train.py train --data runs/data/transfer_cube --policy interact --steps 3000 --out runs/interact
    python train.py eval --ckpt runs/interact/checkpoint.pt --episodes 50 [--temporal-ensemble | --chunk-exec]
    python train.py benchmark        # sim and model speed on this machine
    torchrun --nproc_per_node=2 train.py train ...   # DistributedDataParallel (gloo on CPU, nccl on GPU)

Read top to bottom: episode files, collect, data, train, eval, the main job, benchmark, arguments.
"""
import argparse
import glob
import json
import os
import sys
import time

import numpy as np
import torch

import sim_aloha
from interact import MODELS, InterACTConfig, Policy, atomic_save, policy_from_checkpoint

EVAL_SEED_OFFSET = 1_000_000  # evaluation seeds start here; demonstrations use seeds 0, 1, 2, ...


def fail(message):
    """A one-line error for the command line, no traceback."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


# ----------------------------------------------------------------------------------------------------
# Episode files. One .npz per episode with the array names of ACT's HDF5 layout:
#   observations/qpos (T, 14), observations/qvel (T, 14), observations/images/<cam> (T, H, W, 3) uint8,
#   action (T, 14), sim () bool. ACT/ALOHA .hdf5 episodes (real-robot recordings) are read too.


def write_episode(path, episode):
    """Written atomically, so a killed run leaves no partial file."""
    def savez(arrays, tmp):
        with open(tmp, "wb") as f:  # a file object: given a name, numpy would append ".npz" to it
            np.savez_compressed(f, **arrays)
    atomic_save(episode, path, save=savez)


def read_episode(path):
    if path.endswith(".hdf5"):
        try:
            import h5py
        except ImportError:
            fail(f"{path} is an HDF5 episode; reading it needs h5py (pip install h5py)")
        with h5py.File(path, "r") as f:
            episode = {"observations/qpos": f["observations/qpos"][()], "observations/qvel": f["observations/qvel"][()],
                       "action": f["action"][()], "sim": np.array(bool(f.attrs.get("sim", False)))}
            for cam in f["observations/images"]:
                episode[f"observations/images/{cam}"] = f[f"observations/images/{cam}"][()]
        return episode
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def episode_files(directory):
    return sorted(glob.glob(os.path.join(directory, "*.npz")) + glob.glob(os.path.join(directory, "*.hdf5")))


# ----------------------------------------------------------------------------------------------------
# collect: scripted demonstrations, successful ones only, each `episode_len` control steps long (ACT's 400)


def collect(task, episodes, out, cameras=("top",), image_size=(120, 160), noise=0.0, episode_len=400, quiet=False):
    os.makedirs(out, exist_ok=True)
    env = sim_aloha.AlohaEnv(task, cameras=cameras, image_size=image_size, episode_len=episode_len)
    have, seed, failures, start = len(episode_files(out)), 0, 0, time.time()
    for path in episode_files(out):  # cached episodes must be what this call would record
        length = len(read_episode(path)["action"])
        if length != episode_len:
            fail(f"{path} has {length} steps, expected episode_len={episode_len} (recorded by an older version?); "
                 f"delete {out} or choose another --out")
    while have < episodes:
        path = os.path.join(out, f"episode_{seed:06d}.npz")
        if os.path.exists(path):
            seed += 1
            continue
        obs, _ = env.reset(seed=seed)
        policy = sim_aloha.scripted_policy(env, noise=noise, seed=seed)
        frames = {"qpos": [], "qvel": [], "action": [], **{c: [] for c in cameras}}
        for _ in range(episode_len):  # a fixed length, as ACT: past success the script holds its final pose
            action = policy(obs)
            for key in ("qpos", "qvel"):
                frames[key].append(obs[key])
            for cam in cameras:
                frames[cam].append(obs["images"][cam])
            frames["action"].append(action)
            obs, _, _, _, info = env.step(action)  # the env steps on after success; info["success"] stays
        seed += 1
        if not info["success"]:
            failures += 1
            continue
        episode = {"observations/qpos": np.array(frames["qpos"], np.float32),
                   "observations/qvel": np.array(frames["qvel"], np.float32),
                   "action": np.array(frames["action"], np.float32), "sim": np.array(True)}
        episode.update({f"observations/images/{c}": np.array(frames[c], np.uint8) for c in cameras})
        write_episode(path, episode)
        have += 1
    env.close()
    if not quiet:
        print(f"collect: {have} episodes of {task} in {out} ({failures} failed scripted episodes dropped, "
              f"{time.time() - start:.0f} s)")


# ----------------------------------------------------------------------------------------------------
# Data: every item is an episode and a uniformly random start step, with the next k actions padded past
# the episode's end (ACT's sampling). Everything is held in memory.


class EpisodeData:
    def __init__(self, directory, cameras, chunk_size):
        files = episode_files(directory) if os.path.isdir(directory) else []
        if not files:
            fail(f"no episodes (*.npz or *.hdf5) in {directory!r}; run `python train.py collect` first")
        self.episodes = [read_episode(f) for f in files]
        for f, ep in zip(files, self.episodes):
            missing = [c for c in cameras if f"observations/images/{c}" not in ep]
            if missing:
                fail(f"{f} has no images for cameras {missing}")
        self.cameras, self.chunk_size = cameras, chunk_size
        self.image_size = self.episodes[0][f"observations/images/{cameras[0]}"].shape[1:3]
        qpos = np.concatenate([ep["observations/qpos"] for ep in self.episodes])
        action = np.concatenate([ep["action"] for ep in self.episodes])
        self.stats = {"qpos_mean": qpos.mean(0), "qpos_std": np.clip(qpos.std(0), 1e-2, None),
                      "action_mean": action.mean(0), "action_std": np.clip(action.std(0), 1e-2, None)}
        self.lengths = np.array([len(ep["action"]) for ep in self.episodes])

    def sample(self, batch_size, generator):
        """A batch: qpos (B, 14), images (B, n_cam, 3, H, W) in [0, 1], actions (B, k, 14), is_pad (B, k);
        qpos and actions not yet normalised."""
        k = self.chunk_size
        eps = torch.randint(len(self.episodes), (batch_size,), generator=generator).tolist()
        qpos, images, actions, is_pad = [], [], [], []
        for e in eps:
            ep, length = self.episodes[e], self.lengths[e]
            t = int(torch.randint(length, (1,), generator=generator))
            chunk = np.zeros((k, ep["action"].shape[1]), np.float32)
            n = min(k, length - t)
            chunk[:n] = ep["action"][t:t + n]
            qpos.append(ep["observations/qpos"][t])
            images.append(np.stack([ep[f"observations/images/{c}"][t] for c in self.cameras]))
            actions.append(chunk)
            is_pad.append(np.arange(k) >= n)
        images = torch.from_numpy(np.stack(images)).permute(0, 1, 4, 2, 3).float().div_(255)  # (B, n_cam, 3, H, W)
        return (torch.from_numpy(np.stack(qpos)), images, torch.from_numpy(np.stack(actions)),
                torch.from_numpy(np.stack(is_pad)))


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
    the cpu preset on this project's 2-core machine); elsewhere it can be slower than fp32."""
    if torch.cuda.is_available():
        return True
    try:
        with open("/proc/cpuinfo") as f:
            return "amx_bf16" in f.read()
    except OSError:
        return False


def step_seed(seed, rank, step):
    """Every step's randomness (batch, dropout, CVAE noise) is derived from (seed, rank, step), so an
    interrupted run resumes exactly and DDP ranks draw different batches."""
    return (seed * 1_000_003 + rank * 10_007 + step) % (2 ** 63)


def build_config(preset, cameras, image_size, no_cls=False, no_cross_segment=False, no_sync=False, **overrides):
    return InterACTConfig.preset(preset, cameras=tuple(cameras), image_size=tuple(image_size),
                                 cls_to_decoder=not no_cls, cross_segment=not no_cross_segment, sync_block=not no_sync,
                                 **overrides)


def load_checkpoint(path):
    """torch.load(weights_only=True) with a one-line error for a missing, corrupt or foreign file."""
    if not os.path.isfile(path):
        fail(f"checkpoint {path!r} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, pickled objects, ...
        fail(f"cannot read checkpoint {path!r}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    missing = {"config", "policy", "model"} - set(ckpt) if isinstance(ckpt, dict) else {"a dict"}
    if missing:
        fail(f"{path!r} is not a checkpoint of this project (missing {sorted(missing)})")
    return ckpt


def train(data, policy_name, out, steps, preset="cpu", seed=0, cameras=("top",), batch_size=None, lr=None,
          no_cls=False, no_cross_segment=False, no_sync=False, resume=False, save_every=500, log_every=100,
          device="auto", bf16=False, overrides=None):
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    device = pick_device(device)
    if world > 1:
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(device)
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if policy_name not in MODELS:
        fail(f"unknown policy {policy_name!r}, expected one of {sorted(MODELS)}")
    cfg_probe = InterACTConfig.preset(preset)  # validates the preset name before loading data
    dataset = EpisodeData(data, tuple(cameras), (overrides or {}).get("chunk_size", cfg_probe.chunk_size))
    cfg = build_config(preset, cameras, dataset.image_size, no_cls, no_cross_segment, no_sync,
                       **(overrides or {}))
    if lr is not None:
        cfg.lr = cfg.lr_backbone = lr
    batch_size = batch_size or cfg.batch_size
    os.makedirs(out, exist_ok=True)
    ckpt_path = os.path.join(out, "checkpoint.pt")

    torch.manual_seed(seed)
    policy = Policy(MODELS[policy_name](cfg), dataset.stats).to(device)
    backbone = [p for n, p in policy.model.named_parameters() if "backbone" in n]
    others = [p for n, p in policy.model.named_parameters() if "backbone" not in n]
    # fused: one kernel for all parameters (4x faster than the per-parameter loop on a CPU, same maths)
    optimizer = torch.optim.AdamW([{"params": others, "lr": cfg.lr}, {"params": backbone, "lr": cfg.lr_backbone}],
                                  weight_decay=cfg.weight_decay, fused=True)
    start = 0
    if resume and os.path.exists(ckpt_path):
        ckpt = load_checkpoint(ckpt_path)
        if ckpt["config"] != cfg.to_dict() or ckpt["policy"] != policy_name:
            fail(f"{ckpt_path} was trained with another configuration; use another --out or drop --resume")
        policy.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start = ckpt["step"]
    model = policy.model
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)

    def save(step):
        if rank == 0:  # the plain module's state_dict, never the DDP wrapper's
            atomic_save({"config": cfg.to_dict(), "policy": policy_name, "model": policy.state_dict(),
                         "optimizer": optimizer.state_dict(), "step": step, "seed": seed,
                         "stats": {k: getattr(policy, k).cpu() for k in dataset.stats},
                         "rng": {"seed": seed, "derived_from": "seed, rank, step"}}, ckpt_path)  # see step_seed

    log = open(os.path.join(out, "log.jsonl"), "a") if rank == 0 else None
    model.train()
    t0, n_params = time.time(), sum(p.numel() for p in policy.model.parameters())
    if rank == 0:
        print(f"train {policy_name}: {n_params / 1e6:.1f}M parameters, {len(dataset.episodes)} episodes, "
              f"images {tuple(dataset.image_size)}, steps {start}..{steps}, batch {batch_size} x {world}, {device}")
    for step in range(start, steps):
        torch.manual_seed(step_seed(seed, rank, step))
        generator = torch.Generator().manual_seed(step_seed(seed, rank, step))
        qpos, images, actions, is_pad = dataset.sample(batch_size, generator)
        qpos = policy.normalize_qpos(qpos.to(device))
        actions = policy.normalize_actions(actions.to(device))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            _, losses = model(qpos, images.to(device), actions, is_pad.to(device))
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(policy.model.parameters(), 10.0)
        optimizer.step()
        done = step + 1
        if rank == 0 and (done % log_every == 0 or done == steps):
            ms = (time.time() - t0) * 1000 / (done - start)
            values = {k: round(v.item(), 5) for k, v in losses.items()}
            print(f"step {done:6d}  loss {values['loss']:.4f}  l1 {values['l1']:.4f}  kl {values['kl']:.4f}  "
                  f"{ms:.0f} ms/step  ETA {ms * (steps - done) / 60000:.1f} min", flush=True)
            log.write(json.dumps({"step": done, **values, "ms_per_step": round(ms, 1)}) + "\n")
            log.flush()
        if done % save_every == 0 or done == steps:
            save(done)
    if start >= steps:
        save(steps)
    if log:
        log.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return ckpt_path


# ----------------------------------------------------------------------------------------------------
# eval: rollouts on seeds never used for demonstrations; the success rate of each subtask (Table 1).
# The episodes run as a batch of environments stepped in lockstep, one batched forward pass per step.


def rollout(policy, envs, seeds, episode_len, record_actions=False, video_episodes=0, on_end=None):
    """Roll `policy` out in `envs` (one per seed) in lockstep until every episode ended (success or
    episode_len steps); finished episodes leave the batch. Returns one record per episode: its seed,
    the subtasks it reached, its length, (record_actions) its actions, and (video_episodes) the first
    camera's frames of the first `video_episodes` episodes."""
    cam = policy.model.cfg.cameras[0]
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]
    records = [{"seed": seed, "subtasks": None, "steps": 0, **({"actions": []} if record_actions else {})}
               for seed in seeds]
    video = [[o["images"][cam]] for o in obs[:video_episodes]]
    policy.reset(batch_size=len(envs))
    live = list(range(len(envs)))  # the episodes still running, in batch order
    for t in range(episode_len):
        qpos = np.stack([obs[i]["qpos"] for i in live])  # (B_live, 14)
        images = {c: np.stack([obs[i]["images"][c] for i in live]) for c in policy.model.cfg.cameras}
        actions = policy.select_action(qpos, images)  # (B_live, 14)
        still = []
        for row, i in enumerate(live):
            obs[i], _, terminated, truncated, info = envs[i].step(actions[row])
            if record_actions:
                records[i]["actions"].append(actions[row])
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


def evaluate(ckpt_path, episodes=50, task="transfer_cube", mode="ensemble", chunk_steps=None, episode_len=400,
             out=None, save_frames=None, video=None, batch=50, device="cpu", quiet=False, record_actions=False):
    """`episodes` rollouts on seeds EVAL_SEED_OFFSET + 0, 1, ..., `batch` at a time. Returns (and writes to
    `out`) the success rate of each subtask and every episode's seed and subtasks. `save_frames`: a PNG of
    the first rollout every 25 steps; `video`: an animated PNG of the first 4 rollouts, in real time."""
    if episodes < 1 or batch < 1 or episode_len < 1:
        fail(f"episodes, batch and episode_len must be >= 1, got {episodes}, {batch}, {episode_len}")
    ckpt = load_checkpoint(ckpt_path)
    try:
        policy = policy_from_checkpoint(ckpt, mode=mode, chunk_steps=chunk_steps).to(device)
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        fail(f"checkpoint {ckpt_path!r} does not match this code: {type(e).__name__}: {str(e).splitlines()[0]}")
    cfg = policy.model.cfg
    envs = [sim_aloha.AlohaEnv(task, cameras=cfg.cameras, image_size=cfg.image_size, episode_len=episode_len)
            for _ in range(min(batch, episodes))]
    names, final = envs[0].subtask_names, envs[0].subtask_names[-1]
    records, ended, start = [], [], time.time()
    for first in range(0, episodes, len(envs)):
        seeds = [EVAL_SEED_OFFSET + i for i in range(first, min(first + len(envs), episodes))]

        def progress(record):  # a line as each episode ends: done/total, running success, ETA
            ended.append(record)
            elapsed = time.time() - start
            fraction = (first + len(seeds) * record["steps"] / episode_len) / episodes  # of the lockstep work
            if not quiet:
                print(f"eval {len(ended)}/{episodes} done, {final} {100 * sum(r['subtasks'][final] for r in ended) / len(ended):.0f}%, "
                      f"{elapsed:.0f} s, ETA {elapsed / fraction - elapsed:.0f} s", flush=True)

        n_video = (4 if video else 1 if save_frames else 0) if first == 0 else 0
        wave, frames = rollout(policy, envs[:len(seeds)], seeds, episode_len, record_actions, n_video, progress)
        records += wave
        if first == 0:
            videos = frames
    for env in envs:
        env.close()
    if save_frames:
        write_png(save_frames, frame_grid(videos[0][::25]))
    if video:  # every 2nd control step at 25 frames/s: real time
        write_apng(video, [np.concatenate(step, 1) for step in zip(*videos)][::2], fps=25)
    results = {"checkpoint": ckpt_path, "task": task, "episodes": episodes, "mode": mode,
               "seeds": [EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + episodes - 1],
               "success": {n: 100.0 * sum(r["subtasks"][n] for r in records) / episodes for n in names},
               "seconds": round(time.time() - start, 1),
               "per_episode": [{k: v for k, v in r.items() if k != "actions"} for r in records]}
    if out:
        with open(out, "w") as f:
            json.dump(results, f, indent=2)
    if not quiet:
        print(f"eval {ckpt_path} on {task}, {episodes} episodes, {mode}: " +
              "  ".join(f"{k} {v:.0f}%" for k, v in results["success"].items()) + f" ({results['seconds']:.0f} s)")
    if record_actions:
        results["actions"] = [np.array(r["actions"]) for r in records]  # (T, 14) each; not in the JSON
    return results


def frame_grid(frames, cols=4):
    """Frames (H, W, 3) tiled row by row, `cols` to a row, blank-padded."""
    frames = frames + [np.zeros_like(frames[0])] * (-len(frames) % cols)
    return np.concatenate([np.concatenate(frames[i:i + cols], 1) for i in range(0, len(frames), cols)], 0)


def _png_chunk(tag, data):
    import struct
    import zlib
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def _png_header(h, w):
    import struct
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))


def _png_pixels(image):  # (H, W, 3) uint8 -> zlib-compressed scanlines, each with filter byte 0
    import zlib
    return zlib.compress(b"".join(b"\x00" + row.tobytes() for row in np.ascontiguousarray(image)))


def write_png(path, image):
    """A (H, W, 3) uint8 array as PNG, with the standard library (zlib) only."""
    png = _png_header(*image.shape[:2]) + _png_chunk(b"IDAT", _png_pixels(image)) + _png_chunk(b"IEND", b"")
    atomic_save(png, path, save=_write_bytes)


def write_apng(path, frames, fps=25):
    """Frames (H, W, 3) uint8 as an animated PNG (browsers play it, looping), standard library only."""
    import struct
    h, w = frames[0].shape[:2]
    parts, seq = [_png_header(h, w), _png_chunk(b"acTL", struct.pack(">II", len(frames), 0))], 0
    for i, frame in enumerate(frames):
        # fcTL: sequence, size, offset, delay 1/fps s, dispose none, blend source
        parts.append(_png_chunk(b"fcTL", struct.pack(">IIIIIHHBB", seq, w, h, 0, 0, 1, fps, 0, 0)))
        seq += 1
        if i == 0:
            parts.append(_png_chunk(b"IDAT", _png_pixels(frame)))  # the first frame is also the still image
        else:
            parts.append(_png_chunk(b"fdAT", struct.pack(">I", seq) + _png_pixels(frame)))
            seq += 1
    parts.append(_png_chunk(b"IEND", b""))
    atomic_save(b"".join(parts), path, save=_write_bytes)


def _write_bytes(data, path):
    with open(path, "wb") as f:
        f.write(data)


# ----------------------------------------------------------------------------------------------------
# The main job: the reduced Table-1 experiment on Transfer Cube


SMOKE_SIZES = dict(d_model=32, n_heads=2, dim_feedforward=64, chunk_size=10, encoder_blocks=1, decoder_layers=2,
                   sync_after=1, n_cls_arm=2, n_cls_visual=2, act_encoder_layers=1, act_decoder_layers=1,
                   cvae_encoder_layers=1)  # --smoke: every structural piece, at toy sizes


def main_job(out="runs", smoke=False, seed=0, steps=None, episodes=None, eval_episodes=None, bf16=False,
             modes=("ensemble", "chunk")):
    start = time.time()
    task = "transfer_cube"
    if smoke:  # the same pipeline at toy sizes: checks that everything connects, learns nothing
        n_demos, steps, n_eval, episode_len = 2, steps or 4, eval_episodes or 2, 60
        overrides = SMOKE_SIZES
        image_size, data_dir = (48, 64), os.path.join(out, "data", f"{task}_smoke")
    else:
        n_demos, steps, n_eval, episode_len = episodes or 50, steps or 5000, eval_episodes or 50, 400
        overrides, image_size = {}, InterACTConfig.preset("cpu").image_size
        data_dir = os.path.join(out, "data", task)
    collect(task, n_demos, data_dir, image_size=image_size)  # cached: existing episodes are kept
    results = {}
    for name in ("act", "interact"):
        run_dir = os.path.join(out, f"{name}_smoke" if smoke else name)
        ckpt = train(data_dir, name, run_dir, steps, seed=seed, save_every=500, log_every=max(1, min(100, steps // 4)),
                     bf16=bf16, overrides=overrides)
        # both execution modes on the same seeds: temporal ensembling (the paper's) and open-loop chunks
        results[name] = {mode: evaluate(ckpt, n_eval, task, mode=mode, episode_len=episode_len,
                                        out=os.path.join(run_dir, f"eval_{mode}.json"),
                                        save_frames=os.path.join(run_dir, f"rollout_{mode}.png"),
                                        video=os.path.join(run_dir, f"rollout_{mode}.apng"))
                         for mode in modes}
    names = sim_aloha.SUBTASKS[task]
    print(f"\nTransfer Cube, {n_demos} scripted demos, {steps} steps{' (bf16)' if bf16 else ''}, {n_eval} rollouts, "
          f"seed {seed}: success (%)")
    print(f"{'':30s}" + "".join(f"{n:>10s}" for n in names))
    for mode, label in (("ensemble", "temporal ensemble"), ("chunk", "open-loop chunks")):
        for policy_label, name in (("ACT", "act"), ("InterACT", "interact")) if mode in modes else ():
            print(f"{policy_label + ', ' + label:30s}" + "".join(f"{results[name][mode]['success'][n]:10.0f}" for n in names))
    table = {"task": task, "demos": n_demos, "steps": steps, "seed": seed, "bf16": bf16, "results": results,
             "minutes": round((time.time() - start) / 60, 1)}
    path = os.path.join(out, "table1_smoke.json" if smoke else "table1.json")
    with open(path, "w") as f:
        json.dump(table, f, indent=2)
    print(f"\nresults: {path}; checkpoints and rollout frames: {out}/act*/ and {out}/interact*/; "
          f"{table['minutes']} min in all")
    return table


# ----------------------------------------------------------------------------------------------------
# benchmark: sim and model speed on this machine


def benchmark(steps=400):
    torch.set_num_threads(os.cpu_count() or 1)
    cpu_size = InterACTConfig.preset("cpu").image_size
    for cameras, size in [((), None), (("top",), cpu_size), (("top",), (480, 640))]:
        env = sim_aloha.AlohaEnv("transfer_cube", cameras=cameras, image_size=size or (480, 640))
        env.reset(seed=0)
        action = sim_aloha.START_POSE
        t = time.perf_counter()
        for _ in range(steps):
            env.step(action)
        dt = time.perf_counter() - t
        label = f"top camera {size[0]}x{size[1]}" if cameras else "physics only"
        print(f"sim {label:24s}: {steps / dt:7.0f} control steps/s")
        if not cameras:  # how much the wrapper adds over MuJoCo's own mj_step
            import mujoco
            t = time.perf_counter()
            for _ in range(steps):
                mujoco.mj_step(env.model, env.data, nstep=sim_aloha.SUBSTEPS)
            raw = time.perf_counter() - t
            print(f"sim {'raw mj_step x10':24s}: {steps / raw:7.0f} control steps/s (wrapper adds {100 * (dt / raw - 1):.0f}%)")
        env.close()
    for task in sim_aloha.TASKS:  # scripted demonstrations: success rate and time, collect's seeds and noise
        env = sim_aloha.AlohaEnv(task, cameras=(), episode_len=400)
        t, successes = time.perf_counter(), 0
        for seed in range(20):
            obs, _ = env.reset(seed=seed)
            policy = sim_aloha.scripted_policy(env, noise=0.01, seed=seed)
            for _ in range(400):
                obs, _, terminated, truncated, info = env.step(policy(obs))
                if terminated or truncated:
                    break
            successes += info["success"]
        print(f"scripted {task:15s}: {successes}/20 seeds succeed, {(time.perf_counter() - t) / 20 * 1000:.0f} ms "
              f"an episode (no camera)")
    for name in ("interact", "act"):
        print(f"{name:8s} paper config: {sum(p.numel() for p in MODELS[name](InterACTConfig()).parameters()) / 1e6:.1f}M "
              f"parameters; cpu preset: {sum(p.numel() for p in MODELS[name](InterACTConfig.preset('cpu')).parameters()) / 1e6:.1f}M")
    for name in ("interact", "act"):
        cfg = InterACTConfig.preset("cpu")
        model = MODELS[name](cfg)
        b, (h, w) = cfg.batch_size, cfg.image_size
        batch = (torch.randn(b, 14), torch.rand(b, 1, 3, h, w), torch.randn(b, cfg.chunk_size, 14),
                 torch.zeros(b, cfg.chunk_size, dtype=torch.bool))
        opt = torch.optim.AdamW(model.parameters(), cfg.lr)
        times = []
        for _ in range(7):
            t = time.perf_counter()
            _, losses = model(*batch)
            opt.zero_grad()
            losses["loss"].backward()
            opt.step()
            times.append(time.perf_counter() - t)
        model.eval()
        with torch.no_grad():
            t = time.perf_counter()
            for _ in range(10):
                model(batch[0][:1], batch[1][:1])
            infer = (time.perf_counter() - t) / 10
        print(f"{name:8s} cpu preset: forward+backward+AdamW batch {b} at {h}x{w}: {np.median(times[2:]) * 1000:.0f} ms; "
              f"inference batch 1: {infer * 1000:.1f} ms")


# ----------------------------------------------------------------------------------------------------
# Arguments


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs", help="where data, checkpoints and results go (default: runs/)")
    p.add_argument("--smoke", action="store_true", help="run the main job tiny, in about a minute")
    p.add_argument("--seed", type=int, default=0, help="training seed of the main job")
    p.add_argument("--steps", type=int, help="training steps of the main job, per policy (default 5000; smoke 4)")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                   help="main job's training precision; auto: bfloat16 autocast where the CPU has AMX-BF16 or on CUDA")
    sub = p.add_subparsers(dest="command")

    c = sub.add_parser("collect", help="scripted demonstrations, successful ones only, one .npz per episode")
    c.add_argument("--task", required=True, help=f"one of {', '.join(sim_aloha.TASKS)}")
    c.add_argument("--episodes", type=int, default=50, help="how many successful episodes to keep")
    c.add_argument("--out", required=True, help="directory for the episode files")
    c.add_argument("--cameras", nargs="+", default=["top"], help=f"cameras to record, of {', '.join(sim_aloha.CAMERAS)}")
    c.add_argument("--image-size", nargs=2, type=int, default=list(InterACTConfig.preset("cpu").image_size),
                   metavar=("H", "W"), help="recorded image size (default: the cpu preset's)")
    c.add_argument("--noise", type=float, default=0.0,
                   help="std (m) of the scripted waypoint jitter; default 0: only object poses vary, as in ACT")

    t = sub.add_parser("train", help="train a policy on a directory of episodes")
    t.add_argument("--data", required=True, help="directory of .npz (or ACT .hdf5) episodes")
    t.add_argument("--policy", choices=sorted(MODELS), default="interact", help="InterACT or the ACT baseline")
    t.add_argument("--no-cls", action="store_true", help="Table 2 ablation: no CLS tokens to the decoder")
    t.add_argument("--no-cross-segment", action="store_true", help="Table 2 ablation: no cross-segment encoder")
    t.add_argument("--no-sync", action="store_true", help="Table 2 ablation: no synchronization block")
    t.add_argument("--preset", choices=["cpu", "paper"], default="cpu", help="model size (interact.py presets)")
    t.add_argument("--steps", type=int, default=3000, help="total optimiser steps")
    t.add_argument("--seed", type=int, default=0, help="seed of initialisation, batches and noise")
    t.add_argument("--batch-size", type=int, help="per process (default: the preset's, 8)")
    t.add_argument("--lr", type=float, help="learning rate of every parameter (default: the preset's)")
    t.add_argument("--cameras", nargs="+", default=["top"], help="cameras the policy sees")
    t.add_argument("--out", default="runs/train", help="directory for checkpoint.pt and log.jsonl")
    t.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    t.add_argument("--save-every", type=int, default=500, help="checkpoint every N steps (and at the end)")
    t.add_argument("--log-every", type=int, default=100, help="progress line every N steps")
    t.add_argument("--device", default="auto", help="auto (cuda, then mps, then cpu), cpu, cuda, mps")
    t.add_argument("--bf16", action="store_true", help="bfloat16 autocast")

    e = sub.add_parser("eval", help="roll a checkpoint out in the sim; success rate of each subtask")
    e.add_argument("--ckpt", required=True, help="a checkpoint.pt written by train")
    e.add_argument("--episodes", type=int, default=50, help="rollouts, on seeds never used for demonstrations")
    e.add_argument("--task", choices=sim_aloha.TASKS, default="transfer_cube", help="sim task")
    mode = e.add_mutually_exclusive_group()
    mode.add_argument("--temporal-ensemble", action="store_true", help="query every step, ensemble (default)")
    mode.add_argument("--chunk-exec", action="store_true", help="execute each chunk open loop, then query again")
    e.add_argument("--chunk-steps", type=int, help="with --chunk-exec: actions executed per chunk (default: all)")
    e.add_argument("--episode-len", type=int, default=400, help="control steps per rollout")
    e.add_argument("--json", help="write the results here (default: eval.json beside the checkpoint)")
    e.add_argument("--frames", help="write a PNG of the first rollout's frames here")
    e.add_argument("--video", help="write the first 4 rollouts here as an animated PNG (a browser plays it)")
    e.add_argument("--batch", type=int, default=50, help="episodes rolled out together, one forward pass a step")
    e.add_argument("--device", default="cpu", help="cpu or cuda")

    sub.add_parser("benchmark", help="sim steps per second and model step times on this machine")
    args = p.parse_args(argv)
    if getattr(args, "task", None) not in (None, *sim_aloha.TASKS):
        fail(f"unknown task {args.task!r}, expected one of {', '.join(sim_aloha.TASKS)}")
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.command == "collect":
        collect(args.task, args.episodes, args.out, tuple(args.cameras), tuple(args.image_size), args.noise)
    elif args.command == "train":
        train(args.data, args.policy, args.out, args.steps, args.preset, args.seed, args.cameras, args.batch_size,
              args.lr, args.no_cls, args.no_cross_segment, args.no_sync, args.resume, args.save_every,
              args.log_every, args.device, args.bf16)
    elif args.command == "eval":
        mode = "chunk" if args.chunk_exec else "ensemble"
        evaluate(args.ckpt, args.episodes, args.task, mode, args.chunk_steps, args.episode_len,
                 out=args.json or os.path.join(os.path.dirname(args.ckpt), "eval.json"), save_frames=args.frames,
                 video=args.video, batch=args.batch, device=args.device)
    elif args.command == "benchmark":
        benchmark()
    else:
        bf16 = args.precision == "bf16" or (args.precision == "auto" and fast_bf16())
        main_job(args.out, args.smoke, args.seed, args.steps, bf16=bf16)


if __name__ == "__main__":
    main()
