"""How fast the sim, the models, the batched evaluation and the data loading are on this machine:

    python tools/benchmark.py [--parts sim model eval data lerobot] [--json runs/benchmark.json]

Printed and written as JSON. sim: control steps per second, physics only and with rendering; model: a
training step and a batch-1 query of each policy, per precision; eval: 50 batched ensembled rollouts;
data: a 6 GB synthetic recording, trained from with 0-2 loader processes (peak memory, ms per step);
lerobot: a 480x640 LeRobot dataset of 50 episodes, decoded at random places and trained from.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import torch

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
import sim_aloha  # noqa: E402
from interact import MODELS, InterACT, InterACTConfig, Policy  # noqa: E402
from recordings import EpisodeData, write_episode  # noqa: E402
from train import (BATCH_SIZE, RECIPES, MODES, CommandError, collect, evaluate, fast_bf16,  # noqa: E402
                   make_optimizer, write_json)


def median_ms(fn, repeats, warmup=2):
    """Median wall time of fn() in ms, after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(float(np.median(times)) * 1000, 1)


def benchmark_sim(steps=400, repeats=5, episodes=20):
    """Control steps per second (the median of `repeats` episodes of `steps` from reset), physics only and
    rendering; the wrapper's cost over MuJoCo's own mj_step on the same model and states; `episodes` scripted
    episodes of each task (success and time)."""
    import mujoco
    report = {}

    def rate(env, one_step):
        times = []
        for _ in range(repeats):
            env.reset(seed=0)
            t = time.perf_counter()
            for _ in range(steps):
                one_step()
            times.append(time.perf_counter() - t)
        return round(steps / float(np.median(times)))

    for cameras, size in [((), (120, 160)), (("top",), InterACTConfig.preset("cpu").image_size), (("top",), (480, 640))]:
        env = sim_aloha.AlohaEnv("transfer_cube", cameras=cameras, image_size=size)
        label = f"top camera {size[0]}x{size[1]}" if cameras else "physics only"
        report[label] = rate(env, lambda: env.step(sim_aloha.START_POSE))
        if not cameras:  # how much the wrapper adds over its 10 raw mj_step calls (reset leaves START_POSE's targets)
            report["raw mj_step x10"] = rate(env, lambda: mujoco.mj_step(env.model, env.data, nstep=sim_aloha.SUBSTEPS))
            report["step / raw"] = round(report["raw mj_step x10"] / report[label], 2)
        env.close()
    for label, value in report.items():
        print(f"sim {label:24s}: {value:7} " + ("" if label == "step / raw" else "control steps/s"))
    for task in sim_aloha.TASKS:  # scripted demonstrations: success rate and time, collect's seeds, 1 cm jitter
        env = sim_aloha.AlohaEnv(task, cameras=(), episode_len=400)
        t, successes = time.perf_counter(), 0
        for seed in range(episodes):
            obs, _ = env.reset(seed=seed)
            policy = sim_aloha.scripted_policy(env, noise=0.01, seed=seed)
            for _ in range(400):
                obs, _, _, _, info = env.step(policy(obs))
            successes += info["success"]
        ms = (time.perf_counter() - t) / episodes * 1000
        report[f"scripted {task}"] = {f"successes_of_{episodes}": int(successes), "ms_per_episode": round(ms)}
        print(f"scripted {task:15s}: {successes}/{episodes} seeds succeed, {ms:.0f} ms an episode of 400 steps (no camera)")
    return report


def benchmark_model(precisions, policies=("interact", "act"), overrides=None, latency=True):
    """Per policy at the cpu preset (with `overrides`: InterACTConfig fields over it), batch 8, 120x160: the
    training step as train() runs it, its parts, the backbone's forward + backward alone (the physical
    reference), inference, and (latency) the Policy's batch-1 step in each mode, eager and compiled."""
    report = {}
    for name in policies:
        cfg = InterACTConfig.preset("cpu", **(overrides or {}))
        torch.manual_seed(0)
        model = Policy(MODELS[name](cfg)).model
        optimizer = make_optimizer(model, RECIPES["cpu"]["lr"])
        r = report[name] = {"parameters_paper_M": round(sum(p.numel() for p in MODELS[name](InterACTConfig()).parameters()) / 1e6, 1),
                            "parameters_cpu_M": round(sum(p.numel() for p in model.parameters()) / 1e6, 2)}
        b, (h, w), k = BATCH_SIZE, cfg.image_size, cfg.chunk_size
        batch = (torch.randn(b, 14), torch.rand(b, 1, 3, h, w), torch.randn(b, k, 14), torch.zeros(b, k, dtype=torch.bool))
        images = batch[1].flatten(0, 1).contiguous(memory_format=torch.channels_last)
        for precision in precisions:
            bf16 = precision == "bf16"

            def forward_backward():
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    _, losses = model(*batch)
                optimizer.zero_grad(set_to_none=True)
                losses["loss"].backward()

            def step():
                forward_backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
                optimizer.step()

            def backbone():
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    out = model.visual.backbone(images)
                out.float().sum().backward()

            model.train()
            r[f"train_step_ms_{precision}"] = median_ms(step, 7)
            r[f"forward_backward_ms_{precision}"] = median_ms(forward_backward, 5)
            r[f"backbone_forward_backward_ms_{precision}"] = median_ms(backbone, 5)
            model.eval()
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                r[f"inference_b1_ms_{precision}"] = median_ms(lambda: model(batch[0][:1], batch[1][:1]), 20)
                r[f"inference_b50_ms_{precision}"] = median_ms(
                    lambda: model(batch[0][:1].expand(50, -1), batch[1][:1].expand(50, -1, -1, -1, -1)), 3)
        if "fp32" in precisions:
            r["optimizer_step_ms"] = round(r["train_step_ms_fp32"] - r["forward_backward_ms_fp32"], 1)  # + clipping
        if latency:  # what a 50 Hz robot waits for each control step, batch 1, fp32
            image, qpos = {"top": np.zeros((h, w, 3), np.uint8)}, np.zeros(14, np.float32)
            for mode, compiled in [(mode, False) for mode in MODES] + [("ensemble", True)]:
                policy = Policy(model, mode=mode, compile=compiled).eval()
                policy.reset()
                start = time.time()
                policy.select_action(qpos, image)  # compiles, if compiled
                if compiled:
                    r["compile_s"] = round(time.time() - start, 1)
                r[f"policy_step_ms_{mode}{'_compiled' if compiled else ''}"] = round(
                    median_ms(lambda: [policy.select_action(qpos, image) for _ in range(50)], 3, warmup=1) / 50, 2)
        print(f"{name:8s} {r['parameters_paper_M']}M parameters (paper config), {r['parameters_cpu_M']}M (cpu preset); "
              + "; ".join(f"{key} {value}" for key, value in r.items() if key.endswith(("ms", "_fp32", "_bf16", "chunk", "ensemble", "compiled", "_s"))))
    return report


def benchmark_eval(episodes=50):
    """Rollouts of a fresh (untrained) cpu-preset InterACT: every episode runs its full 400 steps, the
    slowest case; a trained policy ends its successful episodes early."""
    report, tmp = {}, os.path.join("runs", "benchmark")
    os.makedirs(tmp, exist_ok=True)
    cfg = InterACTConfig.preset("cpu")
    torch.manual_seed(0)
    ckpt = {"config": cfg.to_dict(), "policy": "interact", "model": Policy(InterACT(cfg)).state_dict()}
    torch.save(ckpt, os.path.join(tmp, "untrained.pt"))
    for mode in MODES:
        r = evaluate(os.path.join(tmp, "untrained.pt"), episodes, mode=mode, quiet=True, precision="fp32")
        report[f"{episodes}_rollouts_400_steps_{mode}_s"] = r["seconds"]
        print(f"eval {episodes} rollouts of 400 steps, {mode}, batch 50: {r['seconds']:.0f} s")
    return report


def tree_rss_mb(pid):
    """Resident memory (MiB) of a process and all its descendants, from /proc (Linux). Pages shared
    after fork (torch's libraries) count once per process, so this overstates the total."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                total += next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(c) for c in f.read().split()]
        except (OSError, StopIteration):
            pass  # ended meanwhile
    return total / 1024


def benchmark_data(gigabytes=6.0, steps=40, directory=os.path.join("runs", "benchmark_data"), length=400):
    """Training at 120x160 from a synthetic recording of four 480x640 cameras several times larger than
    the trainer's memory: peak resident memory (trainer and loader processes together) and ms per step,
    with --workers 0 and 2. The dataset is written to `directory` (about `gigabytes` GB) and deleted after."""
    cams = ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")
    n_episodes = max(1, round(gigabytes * 1e9 / (length * len(cams) * 480 * 640 * 3)))
    shutil.rmtree(directory, ignore_errors=True)
    os.makedirs(directory)
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (480 + length, 640, 3), dtype=np.uint8)  # each step a shifted window of it
    start = time.time()
    for e in range(n_episodes):
        frames = np.stack([base[t:t + 480] for t in range(length)])  # (T, 480, 640, 3)
        write_episode(os.path.join(directory, f"episode_{e:06d}"), {
            "observations/qpos": rng.normal(size=(length, 14)), "action": rng.normal(size=(length, 14)),
            **{f"observations/images/{c}": frames for c in cams}})
    size_gb = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(directory) for f in fs) / 1e9
    print(f"data: {n_episodes} episodes x {length} steps x 4 cameras 480x640 = {size_gb:.1f} GB written in {time.time() - start:.0f} s")
    results = {"dataset_gb": round(size_gb, 2), "episodes": n_episodes, "cameras": len(cams), "recorded": [480, 640],
               "trained_at": [120, 160], "policy": "act", "steps": steps}
    for workers in (0, 2):
        peak, ms = peak_training(directory, os.path.join(directory, f"train_w{workers}"), cams, steps, workers)
        results[f"workers_{workers}"] = {"peak_rss_mb": round(peak), "ms_per_step": round(ms)}
        print(f"data: --workers {workers}: peak resident memory {peak:.0f} MiB (trainer + loaders), {ms:.0f} ms/step "
              f"(ACT, 4 cameras at 120x160, batch 8)")
    shutil.rmtree(directory)
    return results


def peak_training(data, out, cameras, steps, workers, preset="cpu"):
    """`train` ACT (the `preset`) on `data` at 120x160 in a subprocess: its peak resident memory (MiB, with its
    loader processes) and ms per step past the first logged step."""
    cmd = [sys.executable, os.path.join(REPO, "train.py"), "train", "--data", data, "--variant", "act", "--cameras", *cameras,
           "--preset", preset,
           "--image-size", "120", "160", "--steps", str(steps), "--log-every", "10", "--save-every", str(steps),
           "--workers", str(workers), "--out", out, "--overwrite"]
    proc, peak = subprocess.Popen(cmd, stdout=subprocess.DEVNULL), 0.0
    while proc.poll() is None:
        peak = max(peak, tree_rss_mb(proc.pid))
        time.sleep(0.2)
    if proc.returncode:
        raise CommandError(f"benchmark training failed (exit {proc.returncode}): {' '.join(cmd)}")
    log = [json.loads(line) for line in open(os.path.join(out, "log.jsonl"))]
    first, last = log[0], log[-1]  # per-step average from the first logged step on, past the warm-up
    return peak, (last["ms_per_step"] * last["step"] - first["ms_per_step"] * first["step"]) / (last["step"] - first["step"])


def benchmark_lerobot(directory=os.path.join("runs", "benchmark_lerobot"), steps=40, reads=200):
    """A LeRobot v3.0 dataset of the hub's ALOHA sim size (50 Transfer Cube episodes of 400 frames, 480x640
    top camera; collected there once, kept): frames decoded per second at random (episode, step) places,
    resized to 120x160 as training reads them, and training's peak resident memory and ms per step."""
    if not os.path.isdir(directory):
        collect("transfer_cube", 50, directory, image_size=(480, 640), format="lerobot")
    data = EpisodeData(directory, ("top",), image_size=(120, 160))
    g = torch.Generator().manual_seed(0)
    items = data.sample_items(reads, g)
    start = time.time()
    for item in items:
        data[item]
    rate = reads / (time.time() - start)
    size_mb = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(directory) for f in fs) / 1e6
    peak, ms = peak_training(directory, os.path.join("runs", "benchmark_lerobot_train"), ("top",), steps, 0)
    print(f"lerobot: {len(data.episodes)} episodes, {sum(data.lengths)} frames at 480x640, {size_mb:.0f} MB: "
          f"{rate:.0f} frames/s decoded at random places (one a training item); training ACT at 120x160: peak "
          f"resident memory {peak:.0f} MiB, {ms:.0f} ms/step ({8 * 1000 / ms:.0f} frames/s used)")
    return {"episodes": len(data.episodes), "frames": int(sum(data.lengths)), "dataset_mb": round(size_mb),
            "frames_per_s_decoded": round(rate, 1), "peak_rss_mb": round(peak), "ms_per_step": round(ms),
            "frames_per_s_trained": round(8 * 1000 / ms, 1)}


def benchmark(parts=("sim", "model", "eval"), json_path=os.path.join("runs", "benchmark.json")):
    """Sim, model, evaluation (and, asked for, data loading) speed on this machine; printed and written
    to `json_path`."""
    torch.set_num_threads(os.cpu_count() or 1)
    precisions = ("fp32", "bf16") if fast_bf16() else ("fp32",)
    report = {"machine": {"cores": os.cpu_count(), "torch": torch.__version__, "amx_bf16": fast_bf16()}}
    if "sim" in parts:
        report["sim"] = benchmark_sim()
    if "model" in parts:
        report["model"] = benchmark_model(precisions)
    if "eval" in parts:
        report["eval"] = benchmark_eval()
    if "data" in parts:
        report["data"] = benchmark_data()
    if "lerobot" in parts:
        report["lerobot"] = benchmark_lerobot()
    os.makedirs(os.path.dirname(json_path) or ".", exist_ok=True)
    write_json(json_path, report)
    print(f"benchmark: {json_path}")
    return report


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", nargs="+", choices=["sim", "model", "eval", "data", "lerobot"], default=["sim", "model", "eval"],
                   help="what to measure (default: sim model eval; data writes and deletes a 6 GB synthetic recording; "
                        "lerobot collects a 480x640 LeRobot dataset of 50 episodes once, into runs/benchmark_lerobot)")
    p.add_argument("--json", default=os.path.join("runs", "benchmark.json"), help="where the figures go")
    args = p.parse_args(argv)
    try:
        benchmark(args.parts, args.json)
    except CommandError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
