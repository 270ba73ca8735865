"""Before/after timing of the training step, inference and policy latency (README, "Model"):
    python results/speed_before_after.py OLD_CHECKOUT LABEL [--unfused]; python results/speed_before_after.py . new
imports the interact.py in the folder given and prints {LABEL: figures}; AdamW is the fused one that
train.py uses, or with --unfused the per-parameter loop that train.py used before 2026-12-14."""
import sys, time, json
sys.path.insert(0, sys.argv[1])
import numpy as np, torch
import interact as I
torch.set_num_threads(2)
fused = "--unfused" not in sys.argv[3:]
def med(fn, n, warm=2):
    for _ in range(warm): fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter(); fn(); ts.append(time.perf_counter() - t)
    return round(float(np.median(ts)) * 1000, 1)
out = {}
for name in ("interact", "act"):
    cfg = I.InterACTConfig.preset("cpu")
    torch.manual_seed(0)
    model = I.MODELS[name](cfg)
    bb = [p for n, p in model.named_parameters() if "backbone" in n]; ot = [p for n, p in model.named_parameters() if "backbone" not in n]
    opt = torch.optim.AdamW([{"params": ot, "lr": cfg.lr}, {"params": bb, "lr": cfg.lr_backbone}], weight_decay=cfg.weight_decay, fused=fused)
    b = 8
    batch = (torch.randn(b, 14), torch.rand(b, 1, 3, 120, 160), torch.randn(b, 50, 14), torch.zeros(b, 50, dtype=torch.bool))
    def fb():
        _, l = model(*batch); opt.zero_grad(set_to_none=True); l["loss"].backward()
    def step():
        fb(); torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0); opt.step()
    model.train()
    r = {"train_step_ms": med(step, 9), "forward_backward_ms": med(fb, 7)}
    r["optimizer_and_clip_ms"] = round(r["train_step_ms"] - r["forward_backward_ms"], 1)
    model.eval()
    with torch.no_grad():
        r["inference_b1_ms"] = med(lambda: model(batch[0][:1], batch[1][:1]), 30)
        r["inference_b50_ms"] = med(lambda: model(batch[0][:1].expand(50, -1), batch[1][:1].expand(50, -1, -1, -1, -1)), 3)
    pol = I.Policy(model, mode="ensemble").eval(); pol.reset()
    img, q = {"top": np.zeros((120, 160, 3), np.uint8)}, np.zeros(14, np.float32)
    r["policy_step_ms_ensemble"] = round(med(lambda: [pol.select_action(q, img) for _ in range(50)], 3, 1) / 50, 2)
    out[name] = r
print(json.dumps({sys.argv[2]: out}))
