"""Training step (batch 8) and batch-50 forward pass of ACT and InterACT at the cpu preset, with the
backbone to layer4 (stride 32, the paper's) and to layer3 (stride 16, `backbone_layers=3`), in fp32 and
bf16 autocast; medians, ms, measured by train.benchmark_model. Run alone:
`python results/backbone_layers_speed.py [out.json]`."""
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import train  # noqa: E402


def measure(policy, layers, precision):
    r = train.benchmark_model([precision], policies=[policy], overrides={"backbone_layers": layers}, latency=False)[policy]
    return {"train_step_ms": r[f"train_step_ms_{precision}"], "forward_b50_ms": r[f"inference_b50_ms_{precision}"],
            "parameters_M": r["parameters_cpu_M"]}


if __name__ == "__main__":
    torch.set_num_threads(2)
    precisions = ["fp32", "bf16"] if train.fast_bf16() else ["fp32"]  # bf16 only where it is faster (AMX)
    out = {}
    for precision in precisions:
        for layers in (4, 3):
            for policy, label in (("act", "ACT"), ("interact", "InterACT")):
                key = f"{label} layers{layers} {precision}"
                out[key] = measure(policy, layers, precision)
                print(key, out[key], flush=True)
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            json.dump(out, f, indent=1)
