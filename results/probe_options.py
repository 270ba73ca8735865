"""The joint-token and visual-memory options of InterACT, measured at initialisation (results/README.md,
section 1): for each form of the joint tokens and each arm-decoder memory, the joint-identity ratio of
arm1's CLS outputs and actions (train.joint_permutation_ratio) and the right arm decoder's attention share
on the visual tokens (train.attention_shares), at the cpu preset, seed 0, on random qpos and images.
    python results/probe_options.py [OUT.json]"""
import json
import os
import sys

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import train  # noqa: E402
from interact import ACT, InterACT, InterACTConfig  # noqa: E402


def shared_linear(encoder, joint_scale):
    """The joint tokens as one shared Linear(1, D) for every joint, plus a learned per-joint embedding drawn
    at `joint_scale` (0.02: the model before; 1: unit scale): joint i's token is q_i * w + b + e_i."""
    d = encoder.joint_weight.shape[1]
    shared = nn.Linear(1, d)
    encoder.joint_weight.data[:] = shared.weight.data[:, 0]
    encoder.joint_bias.data[:] = shared.bias.data + torch.randn(encoder.joint_bias.shape) * joint_scale


def measure(samples=16):
    g = torch.Generator().manual_seed(1)
    cfg = InterACTConfig.preset("cpu")
    qpos, images = torch.randn(samples, 14, generator=g), torch.rand(samples, 1, 3, *cfg.image_size, generator=g)
    forms = {"shared Linear(1, D) + 0.02 joint embedding": 0.02, "shared Linear(1, D) + unit joint embedding": 1.0,
             "a linear map per joint": None}
    memories = {"4x5 map, CLS 7/7/5": dict(backbone_layers=4), "8x10 map (stride 16), CLS 7/7/5": dict(backbone_layers=3),
                "4x5 map, CLS 1/1/1": dict(backbone_layers=4, n_cls_arm=1, n_cls_visual=1)}
    out = {}
    for form, scale in forms.items():
        for memory, overrides in memories.items():
            torch.manual_seed(0)
            model = InterACT(InterACTConfig.preset("cpu", **overrides)).eval()
            if scale is not None:
                shared_linear(model.encoder, scale)
            ratios = train.joint_permutation_ratio(model, qpos, images)
            out[f"{form}; {memory}"] = {**ratios, "visual": train.attention_shares(model, qpos, images)["arm2"]["visual"]}
            print(f"{form}; {memory}: {out[f'{form}; {memory}']}", flush=True)
    torch.manual_seed(0)
    out["ACT"] = train.joint_permutation_ratio(ACT(cfg).eval(), qpos, images)
    print(f"ACT: {out['ACT']}")
    return out


if __name__ == "__main__":
    figures = measure()
    if len(sys.argv) > 1:
        train.write_json(sys.argv[1], figures)
