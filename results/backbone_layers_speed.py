"""Training step (batch 8) and batch-50 forward pass of ACT and InterACT at the cpu preset, with the
backbone to layer4 (stride 32, the paper's) and to layer3 (stride 16, `backbone_layers=3`), in fp32 and
bf16 autocast; medians, ms. Run alone: `python results/backbone_layers_speed.py [out.json]`."""
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import train  # noqa: E402
from interact import ACT, InterACT, InterACTConfig  # noqa: E402


def measure(model_cls, layers, bf16):
    cfg = InterACTConfig.preset("cpu", backbone_layers=layers)
    torch.manual_seed(0)
    model = model_cls(cfg)
    optimizer = train.make_optimizer(model, cfg)
    qpos, images = torch.randn(8, 14), torch.rand(8, 1, 3, *cfg.image_size)
    actions, is_pad = torch.randn(8, cfg.chunk_size, 14), torch.zeros(8, cfg.chunk_size, dtype=torch.bool)

    def step():  # as train() runs it
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            _, losses = model(qpos, images, actions, is_pad)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        optimizer.step()

    model.train()
    train_ms = train.median_ms(step, 7)
    model.eval()
    qpos50, images50 = torch.randn(50, 14), torch.rand(50, 1, 3, *cfg.image_size)

    def forward50():  # an ensembled evaluation's query for 50 episodes
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            model(qpos50, images50)

    return {"train_step_ms": train_ms, "forward_b50_ms": train.median_ms(forward50, 3),
            "parameters_M": round(sum(p.numel() for p in model.parameters()) / 1e6, 2)}


if __name__ == "__main__":
    torch.set_num_threads(2)
    precisions = [False, True] if train.fast_bf16() else [False]  # bf16 only where it is faster (AMX)
    out = {}
    for bf16 in precisions:
        for layers in (4, 3):
            for model_cls in (ACT, InterACT):
                key = f"{model_cls.__name__} layers{layers} {'bf16' if bf16 else 'fp32'}"
                out[key] = measure(model_cls, layers, bf16)
                print(key, out[key], flush=True)
    if len(sys.argv) > 1:
        with open(sys.argv[1], "w") as f:
            json.dump(out, f, indent=1)
