"""Whether the LeRobot library opens, extends and normalises a dataset this project wrote, and how fast each
reader fetches a training item. Run it where the library is installed (lerobot 0.6 needs Python >= 3.12):

    python3.12 -m venv lerobot-venv && lerobot-venv/bin/pip install "lerobot[dataset]" av pyarrow
    lerobot-venv/bin/python tools/lerobot_check.py [--version v3.0] [--out DIR] [--json FILE]

1. recordings.LeRobotWriter writes a dataset of `--version`: 2 synthetic episodes of 24 and 25 frames, a
   24x32 camera. For lerobot 0.3, write it with the project's own Python first and give --written:

    python -c "import sys; sys.path.insert(0, 'tools'); import lerobot_check as c; c.write('v2.1', 'runs/v21')"
    lerobot03-venv/bin/python tools/lerobot_check.py --version v2.1 --out runs/v21 --written
2. v3.0 (lerobot 0.4 and later): LeRobotDataset.resume adds 2 episodes of 20 frames with LeRobot's own
   writer (add_frame, save_episode, finalize). v2.1 (lerobot 0.3): nothing is added.
3. LeRobotDataset opens the whole, and both readers read it back: every frame's state, LeRobot's against
   this project's EpisodeData, and (v2.1) its frames' mean absolute difference and the statistics LeRobot
   aggregates from episodes_stats.jsonl against this project's.
4. v3.0: LeRobot's QUANTILES normalisation (NormalizerProcessorStep) takes the dataset's statistics.
5. The time one item takes, each reader, over every frame (a random order, 3 passes, the median).
"""
import argparse
import json
import os
import shutil
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import recordings  # noqa: E402  (the repository's top, above this folder)


def synthetic_episodes(lengths=(24, 25), size=(24, 32)):
    """Frame t a gray level of 8 t with a bright square; random states and actions."""
    g = np.random.default_rng(0)
    out = []
    for t in lengths:
        frames = np.zeros((t, *size, 3), np.uint8) + (8 * np.arange(t, dtype=np.uint8))[:, None, None, None]
        frames[:, 4:12, 4:12] = 250
        out.append({"observations/qpos": g.normal(size=(t, 14)).astype(np.float32),
                    "action": g.normal(size=(t, 14)).astype(np.float32), "observations/images/top": frames})
    return out


def write(version, out):
    """The check's dataset: its synthetic episodes by recordings.LeRobotWriter, at `out` (replaced)."""
    shutil.rmtree(out, ignore_errors=True)
    writer = recordings.LeRobotWriter(out, "Do the task.", ["top"], (24, 32), version=version)
    for episode in synthetic_episodes():
        writer.add(episode)
    writer.close()


def item_ms(fetch, n, passes=3):
    """The median over `passes` of the mean time of fetch(i) over every i < n, in a random order."""
    order, times = np.random.default_rng(0).permutation(n), []
    for _ in range(passes):
        start = time.perf_counter()
        for i in order:
            fetch(int(i))
        times.append((time.perf_counter() - start) / n * 1000)
    return round(float(np.median(times)), 2)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", choices=recordings.VERSIONS, default="v3.0", help="the format written (default v3.0)")
    p.add_argument("--out", default=os.path.join("runs", "lerobot_check"), metavar="DIR", help="the dataset (replaced)")
    p.add_argument("--written", action="store_true",
                   help="--out already holds the dataset, written by this project's Python (lerobot 0.3's torchvision "
                        "decoder needs PyAV <= 13, whose wheels cannot encode AV1)")
    p.add_argument("--json", default=os.path.join("runs", "lerobot_check.json"), metavar="FILE", help="the report")
    args = p.parse_args(argv)
    import lerobot
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError:  # lerobot 0.3
        from lerobot.common.datasets.lerobot_dataset import LeRobotDataset

    episodes = synthetic_episodes()
    if not args.written:
        write(args.version, args.out)
    report = {"lerobot": lerobot.__version__, "python": sys.version.split()[0], "torch": torch.__version__,
              "version": args.version}

    if args.version == "v3.0":  # 2. LeRobot appends
        dataset = LeRobotDataset.resume("local/lerobot_check", root=args.out)
        for e in range(2):
            for t in range(20):
                dataset.add_frame({"observation.state": np.full(14, e, np.float32), "action": np.zeros(14, np.float32),
                                   "observation.images.top": episodes[0]["observations/images/top"][t],
                                   "next.done": np.array([t == 19]), "task": "Do the task."})
            dataset.save_episode()
        dataset.finalize()
    theirs = LeRobotDataset("local/lerobot_check", root=args.out, video_backend="pyav")  # torchcodec needs FFmpeg
    report["reopened_episodes"] = theirs.meta.total_episodes

    ours = recordings.EpisodeData(args.out, ("top",))  # 3. both read it back
    states = np.concatenate(ours.qpos)
    report["frames"] = len(states)
    report["states_equal"] = bool(all(np.array_equal(np.asarray(theirs[i]["observation.state"]), states[i])
                                      for i in range(len(states))))
    if args.version == "v2.1":
        items = [(e, t) for e in range(len(ours.lengths)) for t in range(int(ours.lengths[e]))]
        report["frames_mean_abs_difference"] = round(float(np.mean([np.abs(
            np.asarray(theirs[i]["observation.images.top"]).transpose(1, 2, 0) * 255 - ours.frame(items[i][0], "top", items[i][1])).mean()
            for i in range(len(items))])), 3)
        report["stats_equal"] = bool(np.allclose(np.asarray(theirs.meta.stats["observation.state"]["mean"]),
                                                 ours.stats["qpos_mean"], atol=1e-6))
    else:  # 4. QUANTILES normalisation
        from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
        from lerobot.processor import NormalizerProcessorStep, TransitionKey
        from lerobot.processor.converters import create_transition
        features = {"observation.state": PolicyFeature(FeatureType.STATE, (14,))}
        normalise = NormalizerProcessorStep.from_lerobot_dataset(
            theirs, features, {FeatureType.STATE: NormalizationMode.QUANTILES})
        out = normalise(create_transition(observation={"observation.state": torch.from_numpy(states[:4])}))
        report["quantiles_normalised"] = bool(torch.isfinite(out[TransitionKey.OBSERVATION]["observation.state"]).all())

    items = [(e, t) for e in range(len(ours.lengths)) for t in range(int(ours.lengths[e]))]  # 5. speed
    report["item_ms_this_project"] = item_ms(lambda i: ours[items[i]], len(items))
    report["item_ms_lerobot"] = item_ms(lambda i: theirs[i], len(items))
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(report, f, indent=1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
