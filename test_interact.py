"""The test suite: model (interact.py), sim (sim_aloha.py), pipeline (train.py).

Every test asserts a property that could be false; all are deterministic on a CPU.
"""
import dataclasses
import errno
import functools
import glob
import importlib.util
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

import recordings
import sim_aloha
import train as train_py
from interact import (ACT, Attention, ChunkExecutor, InterACT, InterACTConfig, Policy, ResNet18,
                      TemporalEnsembler, kl_divergence, load_policy, load_torchvision_resnet18,
                      atomic_save, resize_images, save_policy)
from sim_aloha import (TASKS, AlohaEnv, AlohaHardware, HumanDemonstrator, LoopTimer, SafetyFilter, normalize_gripper,
                       scripted_policy, unnormalize_gripper)


def tool(name):  # a script of tools/, imported as a module
    spec = importlib.util.spec_from_file_location(name, os.path.join(train_py.HERE, "tools", f"{name}.py"))
    spec.loader.exec_module(module := importlib.util.module_from_spec(spec))
    return module


probe_py = tool("probe")  # the probes of what a model reads
trace_summary_py = tool("trace_summary")  # why a rollout fails
mujoco = sim_aloha.mujoco  # imported by sim_aloha, after it set MUJOCO_GL for headless rendering

torch.set_num_threads(2)


def tiny_model(model_cls=InterACT, b=2, **overrides):
    """A tiny model (seed 0, in training mode), its config and a batch of b samples for it: qpos, images,
    actions, is_pad (the first sample's second half padding). The tiny preset is the smallest config that keeps
    every structural feature (several blocks, sync in the middle)."""
    cfg = InterACTConfig.preset("tiny", **overrides)
    g = torch.Generator().manual_seed(0)
    qpos = torch.randn(b, cfg.state_dim, generator=g)
    images = torch.rand(b, len(cfg.cameras), 3, *cfg.image_size, generator=g)
    actions = torch.randn(b, cfg.chunk_size, cfg.state_dim, generator=g)
    is_pad = torch.zeros(b, cfg.chunk_size, dtype=torch.bool)
    is_pad[0, cfg.chunk_size // 2:] = True
    torch.manual_seed(0)
    return model_cls(cfg), cfg, (qpos, images, actions, is_pad)


# ---------------------------------------------------------------------------------------------------
# interact.py: configuration and shapes
def test_paper_defaults_are_appendix_c():
    cfg = InterACTConfig()
    assert (cfg.d_model, cfg.n_heads, cfg.dim_feedforward, cfg.dropout, cfg.chunk_size) == (512, 8, 3200, 0.1, 50)
    assert (cfg.encoder_blocks, cfg.decoder_layers, cfg.sync_layers, cfg.n_cls_arm, cfg.n_cls_visual) == (3, 4, 1, 7, 5)
    assert (cfg.latent_dim, cfg.kl_weight, cfg.state_dim, cfg.cameras) == (32, 10.0, 14, ("top",))
    assert (train_py.RECIPES["paper"]["lr"], train_py.BATCH_SIZE, train_py.WEIGHT_DECAY) == (1e-5, 8, 1e-4)  # and ACT's
    # ACT as published: 4 encoder layers, and one live decoder layer (its code builds 7; only the first reaches the head)
    assert (cfg.act_encoder_layers, cfg.act_decoder_layers) == (4, 1)
    assert cfg.cls_to_decoder and cfg.cross_segment and cfg.sync_block and InterACTConfig.preset("paper") == cfg
    pytest.raises(ValueError, InterACTConfig.preset, "gpu").match("unknown preset 'gpu'")


@pytest.mark.parametrize("field, value, message", [
    ("dropout", 1.0, r"dropout must be a fraction in \[0, 1\), got 1.0"),
    ("dropout", -0.1, r"dropout must be a fraction in \[0, 1\), got -0.1"),
    ("sync_after", 0, r"sync_after must be in 1..decoder_layers=2, got 0"),
    ("sync_after", 3, r"sync_after must be in 1..decoder_layers=2, got 3"),
])
def test_config_refuses_values_that_would_break_the_model(field, value, message):
    with pytest.raises(ValueError, match=message):
        InterACTConfig.preset("tiny", **{field: value})
    assert InterACTConfig.preset("tiny", **{field: {"dropout": 0.99, "sync_after": 2}[field]})  # the edge is accepted


@pytest.mark.parametrize("preset", ["paper", "cpu"])
@pytest.mark.parametrize("model_cls", [InterACT, ACT])
def test_output_shapes(preset, model_cls):
    torch.manual_seed(0)
    for cameras, b in [(("top",), 1), (("top", "left_wrist"), 3)]:
        model = model_cls(InterACTConfig.preset(preset, cameras=cameras)).eval()
        with torch.no_grad():  # images of any size the backbone accepts
            a_hat, losses = model(torch.randn(b, 14), torch.rand(b, len(cameras), 3, 64, 96))
        assert a_hat.shape == (b, model.cfg.chunk_size, 14) and losses == {}
    tokens, pos = model.visual(torch.rand(2, 2, 3, 120, 160))  # the cpu preset's images: a 4x5 map a camera
    assert tokens.shape == pos.shape == (2, 2 * 4 * 5, model.cfg.d_model)


# ---------------------------------------------------------------------------------------------------
# Information flow between arms (Sec. 3, Table 2 ablations)
def arm_outputs_change(change_arm, **ablations):
    """Does changing one arm's joints change the OTHER arm's predicted actions? (The image reaches both.)"""
    model, cfg, (qpos, images, _, _) = tiny_model(**ablations)
    j = cfg.arm_dim
    own, other = (slice(0, j), slice(j, 2 * j)) if change_arm == 1 else (slice(j, 2 * j), slice(0, j))
    moved = qpos.clone()
    moved[:, own] += 1.0
    with torch.no_grad():
        base = model.eval()(qpos, images)[0]  # (B, k, A)
        change, flipped = (base - model(moved, images)[0]).abs(), (base - model(qpos, images.flip(-1))[0]).abs()
    assert change[..., own].max() > 1e-4  # its own arm does react
    assert flipped[..., own].max() > 1e-5 and flipped[..., other].max() > 1e-5  # the image reaches both arms
    return change[..., other].max().item() > 1e-5


ABLATIONS_OFF = dict(cls_to_decoder=False, cross_segment=False, sync_block=False)


@pytest.mark.parametrize("on", [(), ("cls_to_decoder",), ("cross_segment",), ("sync_block",), tuple(ABLATIONS_OFF)])
@pytest.mark.parametrize("change_arm", [1, 2])
def test_each_switch_alone_connects_the_arms_none_leaves_them_apart_and_both_see_the_image(on, change_arm):
    assert arm_outputs_change(change_arm, **{**ABLATIONS_OFF, **dict.fromkeys(on, True)}) == bool(on)


def test_segment_wise_layer_does_not_mix_segments():
    """Without cross-segment layers the arm1 segment's encoder output ignores arm2's joints."""
    model, cfg, (qpos, images, _, _) = tiny_model(cross_segment=False)
    visual, pos = model.eval().visual(images)
    with torch.no_grad():
        e1, e2 = model.encoder(qpos, visual, pos), model.encoder(qpos + (torch.arange(14) >= cfg.arm_dim), visual, pos)
    assert torch.equal(e1["arm1"][0], e2["arm1"][0]) and torch.equal(e1["cls_arm1"][0], e2["cls_arm1"][0])
    assert not torch.equal(e1["arm2"][0], e2["arm2"][0])


# ---------------------------------------------------------------------------------------------------
# Training signal
@pytest.mark.parametrize("model_cls, ablation", [(ACT, {}), (InterACT, {}), (InterACT, {"cls_to_decoder": False}),
                                                 (InterACT, {"cross_segment": False}), (InterACT, {"sync_block": False})])
@pytest.mark.parametrize("use_cvae", [True, False])
def test_every_parameter_gets_gradient(model_cls, use_cvae, ablation):  # Table 2's ablations leave none dead either
    model, _, data = tiny_model(model_cls, dropout=0.0, use_cvae=use_cvae, **ablation)
    model(*data)[1]["loss"].backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not dead, f"parameters without gradient: {dead}"
    if model_cls is InterACT:
        assert {"encoder.cls_tokens.arm1", "encoder.cls_tokens.visual"} <= {n for n, _ in model.named_parameters()}


@pytest.mark.parametrize("ablations, groups", [
    ({}, {"latent", "own_joints", "other_cls", "visual_cls", "visual"}),
    ({"cls_to_decoder": False}, {"latent", "own_joints", "visual"}),
    ({"use_cvae": False}, {"own_joints", "other_cls", "visual_cls", "visual"}),
])
def test_record_attention_groups_sum_to_one_and_change_nothing(ablations, groups):
    from interact import record_attention
    model, cfg, (qpos, images, _, _) = tiny_model(b=3, dropout=0.0, **ablations)
    plain, _ = model.eval()(qpos, images)
    with record_attention(model) as rec:
        recorded, _ = model(qpos, images)
    torch.testing.assert_close(recorded, plain, rtol=1e-5, atol=1e-6)  # recording does not change outputs
    for arm in ("arm1", "arm2"):
        total = sum(rec[arm].values())  # (B, layers, k)
        assert set(rec[arm]) == groups and total.shape == (3, cfg.decoder_layers, cfg.chunk_size)
        torch.testing.assert_close(total, torch.ones_like(total))
        assert all(0 <= v.min() and v.max() <= 1 for v in rec[arm].values())
    if "other_cls" in groups:  # the OTHER arm's CLS tokens: scaling arm2's moves arm1's mass on them
        with record_attention(model) as rec2:
            model.encoder.cls_tokens["arm2"].data.mul_(50)
            model(qpos, images)
        assert not torch.allclose(rec2["arm1"]["other_cls"], rec["arm1"]["other_cls"])
    assert model.decoder.recording is None  # off after the block
    pytest.raises(ValueError, record_attention(ACT(cfg)).__enter__).match("needs an InterACT model")


@pytest.mark.parametrize("use_cvae", [False, True])
def test_own_joint_dropout_cuts_a_hidden_arms_state_off_from_every_output(use_cvae):
    model, cfg, (qpos, images, actions, is_pad) = tiny_model(b=64, dropout=0.0, use_cvae=use_cvae, own_joint_dropout=0.5)
    moved = qpos.clone()
    moved[:, :cfg.arm_dim] += 1.0  # arm1's joints

    def outputs(q, p=0.5, training=True, scope="everywhere"):  # both arms' chunks, the same draw of hidden arms
        model.cfg = model.decoder.cfg = dataclasses.replace(cfg, own_joint_dropout=p, own_joint_dropout_scope=scope)
        model.train(training)
        torch.manual_seed(1)
        with torch.no_grad():  # with the action chunk where training: the CVAE encoder reads qpos then
            return model(q, images, *((actions, is_pad) if training else ()))[0]

    torch.manual_seed(1)
    hidden = model.hidden_arms(64, "cpu")  # (B, 2): the samples' hidden arms, as outputs() draws them
    assert 16 < hidden[:, 0].sum() < 48
    change = (outputs(qpos) - outputs(moved)).abs().amax(1)  # (B, A)
    # arm1's joints reach neither decoder: not through the CLS tokens, nor (with the CVAE) through the latent
    assert change[hidden[:, 0]].max() == 0
    assert change[~hidden[:, 0]].amax(-1).min() > 1e-6
    assert (outputs(qpos, training=False) - outputs(moved, training=False)).abs().amax((1, 2)).min() > 1e-6
    assert torch.equal(outputs(qpos, p=1.0), outputs(torch.zeros_like(qpos), p=1.0))  # p = 1: no joint reaches
    # hidden from its own decoder only: where arm2 is seen, arm2's actions follow arm1 (through the CLS tokens)
    near = (outputs(qpos, scope="own_decoder") - outputs(moved, scope="own_decoder")).abs().amax(1)  # (B, A)
    j = cfg.arm_dim
    assert near[hidden[:, 0] & ~hidden[:, 1], j:].amax(-1).min() > 1e-6
    model.cfg = model.decoder.cfg = dataclasses.replace(cfg, own_joint_dropout=0.0)
    with torch.no_grad():  # p = 0, no action chunk (so z = 0 in training too): as at inference
        assert torch.equal(model.train()(qpos, images)[0], model.eval()(qpos, images)[0])
    with pytest.raises(ValueError, match=r"own_joint_dropout must be a fraction in \[0, 1\], got 1.5"):
        InterACTConfig.preset("tiny", own_joint_dropout=1.5)
    with pytest.raises(ValueError, match=r"own_joint_dropout_scope must be 'everywhere' or 'own_decoder', got 'cls'"):
        InterACTConfig.preset("tiny", own_joint_dropout_scope="cls")


def test_sinusoid_2d_tells_every_position_apart():
    from interact import sinusoid_2d
    pos = sinusoid_2d(4, 5, 8).view(4, 5, 8)  # channels: row (sin f0, cos f0, sin f1, cos f1), then column
    f1, (i, j) = 10000.0 ** (-2 / 4), np.ogrid[0:4, 0:5]
    y, x = np.broadcast_arrays(i / 3 * 2 * math.pi * 10, j / 4 * 2 * math.pi * 10)  # linspace(0, 2 pi, n), x10
    want = [np.sin(y), np.cos(y), np.sin(y * f1), np.cos(y * f1), np.sin(x), np.cos(x), np.sin(x * f1), np.cos(x * f1)]
    np.testing.assert_allclose(pos.numpy(), np.stack(want, -1), atol=1e-4)
    flat = sinusoid_2d(4, 5, 128)  # the cpu preset's map and width
    distances = torch.cdist(flat, flat) + torch.eye(20) * 99
    assert distances.min() > 0.5  # no two of the 20 positions share an encoding


def test_attention_equals_torch_multihead_attention():
    # the same weights in nn.MultiheadAttention and our Attention give the same outputs and weights
    torch.manual_seed(0)
    ref = torch.nn.MultiheadAttention(32, 4, batch_first=True).eval()
    ours = Attention(32, 4, dropout=0.1).eval()
    ours.load_state_dict(ref.state_dict())
    q, kv = torch.randn(3, 5, 32), torch.randn(3, 9, 32)
    mask = torch.zeros(3, 9, dtype=torch.bool)
    mask[1, 6:] = True  # the last three keys of item 1 are padding
    out_ref, w_ref = ref(q, kv, kv, key_padding_mask=mask, need_weights=True)
    out, w = ours(q, kv, kv, key_padding_mask=mask, need_weights=True)
    torch.testing.assert_close(out, out_ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(w, w_ref, atol=1e-6, rtol=1e-5)
    assert w[1, :, 6:].abs().max() == 0 and ours(q, kv, kv)[1] is None


def test_the_loss_is_masked_l1_plus_beta_times_the_closed_form_kl_or_l1_alone_without_cvae():
    mu, logvar = torch.tensor([[1.0, 2.0]]), torch.tensor([[0.0, math.log(4.0)]])
    # KL = 1/2 sum(sigma^2 + mu^2 - 1 - log sigma^2) = 1/2 [(1 + 1 - 1 - 0) + (4 + 4 - 1 - log 4)]
    expected = 0.5 * ((1 + 1 - 1) + (4 + 4 - 1 - math.log(4.0)))
    assert kl_divergence(mu, logvar).item() == pytest.approx(expected, rel=1e-6)
    assert kl_divergence(torch.zeros(3, 5), torch.zeros(3, 5)).item() == 0.0
    model, cfg, (qpos, images, actions, is_pad) = tiny_model(dropout=0.0)
    torch.manual_seed(1)
    a_hat, losses = model(qpos, images, actions, is_pad)
    torch.manual_seed(1)
    _, padding_moved = model(qpos, images, actions + 100.0 * is_pad[..., None], is_pad)  # only the padded steps
    assert padding_moved["l1"].item() == pytest.approx(losses["l1"].item(), rel=1e-6)
    assert padding_moved["kl"].item() == pytest.approx(losses["kl"].item(), rel=1e-6)  # CVAE masks them too
    by_hand = (a_hat - actions).abs()[~is_pad].mean()  # mean over valid (step, dim) entries only
    assert losses["l1"].item() == pytest.approx(by_hand.item(), rel=1e-5)
    assert losses["loss"].item() == pytest.approx(losses["l1"].item() + cfg.kl_weight * losses["kl"].item(), rel=1e-5)
    model, _, (qpos, images, actions, is_pad) = tiny_model(dropout=0.0, use_cvae=False)
    assert model.cvae_encoder is None and not any("latent" in n for n, _ in model.named_parameters())
    a_hat, losses = model(qpos, images, actions, is_pad)
    assert losses["kl"].item() == 0 and torch.equal(losses["loss"], losses["l1"])
    torch.testing.assert_close(model.eval()(qpos, images)[0], model(qpos, images, actions, is_pad)[0])  # no noise


@pytest.mark.parametrize("model_cls", [InterACT, ACT])
def test_one_batch_overfits(model_cls):
    model, _, data = tiny_model(model_cls, dropout=0.0, image_size=(32, 32))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    first = None
    for step in range(300):  # stops as soon as the loss is 10x down
        loss = model(*data)[1]["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first or loss.item()
        if loss.item() < first / 10:
            break
    assert loss.item() < first / 10, (first, loss.item())


# ---------------------------------------------------------------------------------------------------
# Run time: ensembling, chunk execution, policy, checkpoints
def test_temporal_ensembling_matches_hand_computation_and_a_step_without_a_chunk_is_refused():
    ens = TemporalEnsembler(chunk_size=3, m=0.5)
    # chunks (B=1, k=3, A=1) predicted at t = 0..3: c0 = (1, 2, 3), c1 = (10, 20, 30), ..., c3 = (1000, 2000, 3000)
    c0, c1, c2, c3 = (torch.tensor([1.0, 2.0, 3.0]).view(1, 3, 1) * 10 ** t for t in range(4))
    w0, w1, w2 = 1.0, math.exp(-0.5), math.exp(-1.0)  # i = 0 is the oldest prediction
    step = lambda chunk: ens.add(chunk) or ens.next()  # one query, one action
    assert step(c0).item() == pytest.approx(1.0)
    assert step(c1).item() == pytest.approx((w0 * 2 + w1 * 10) / (w0 + w1))
    assert step(c2).item() == pytest.approx((w0 * 3 + w1 * 20 + w2 * 100) / (w0 + w1 + w2))
    # at t = 3, c0 no longer covers the step: c1[2], c2[1], c3[0] with c1 the oldest
    assert step(c3).item() == pytest.approx((w0 * 30 + w1 * 200 + w2 * 1000) / (w0 + w1 + w2))
    ens.reset()
    assert step(c3).item() == pytest.approx(1000.0)
    pytest.raises(RuntimeError, TemporalEnsembler(4).next).match("add one first")
    ex = ChunkExecutor(4, steps=1)
    ex.add(torch.zeros(1, 4, 2))
    ex.next()
    pytest.raises(RuntimeError, ex.next).match("add a new one first")
    pytest.raises(ValueError, ex.add, torch.zeros(1, 3, 2)).match(r"chunk must be \(n=1, k=4, A\), got \(1, 3, 2\)")
    pytest.raises(ValueError, ChunkExecutor, 4, 5).match("steps must be in 1..chunk_size=4, got 5")


@pytest.mark.parametrize("executor", [lambda: TemporalEnsembler(5, m=0.1), lambda: ChunkExecutor(5, steps=3)])
def test_executors_per_batch_element_equal_batch_of_one(executor):
    chunks = torch.randn(12, 3, 5, 2, generator=torch.Generator().manual_seed(0))  # (T, B=3, k=5, A=2): one a step
    batched, alone = executor(), [executor() for _ in range(3)]
    batched.reset(batch_size=3)

    def step(ex, chunks, rows=None):  # query where needed, then act
        rows = ex.needs_chunk() if rows is None else rows
        if rows.any():
            ex.add(chunks[rows], rows)
        return ex.next()

    got = torch.stack([step(batched, chunks[t]) for t in range(12)])  # (T, B, A)
    want = torch.stack([torch.stack([step(ex, chunks[t, b:b + 1])[0] for t in range(12)]) for b, ex in enumerate(alone)], 1)
    torch.testing.assert_close(got, want)
    batched.keep(torch.tensor([True, False, True]))  # dropping an episode leaves the others as they were
    torch.testing.assert_close(step(batched, chunks[0, [0, 2]]),
                               torch.cat([step(alone[0], chunks[0, :1]), step(alone[2], chunks[0, 2:])]))


def make_policy(mode, cfg=None, model_cls=InterACT, **kw):
    cfg = cfg or InterACTConfig.preset("tiny")
    torch.manual_seed(0)
    stats = {"qpos_mean": np.full(14, 0.5), "qpos_std": np.full(14, 2.0),
             "action_mean": np.arange(14.0), "action_std": np.full(14, 3.0)}
    return Policy(model_cls(cfg), stats, mode=mode, **kw)


def test_policy_unnormalizes_executes_chunks_and_ensembles():
    policy = make_policy("chunk", chunk_steps=3)
    cfg = policy.model.cfg
    qpos = np.linspace(-1, 1, 14)
    image = (np.arange(48 * 64 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)  # the config's image size
    # the expected chunk, computed by hand from the model's normalised output
    with torch.no_grad():
        q = (torch.tensor(qpos, dtype=torch.float32) - 0.5) / 2.0
        img = torch.tensor(image).permute(2, 0, 1)[None, None].float() / 255
        raw, _ = policy.model.eval()(q[None], img)
    expected = raw[0].numpy() * 3.0 + np.arange(14.0)  # (k, 14)
    got = [policy.select_action(qpos, {"top": image}) for _ in range(4)]
    np.testing.assert_allclose(np.stack(got[:3]), expected[:3], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[3], expected[0], rtol=1e-5, atol=1e-5)  # re-queried after 3 steps
    assert got[0].shape == (14,) and cfg.chunk_size == 8
    ensemble = make_policy("ensemble")
    first = ensemble.select_action(qpos, {"top": image})
    np.testing.assert_allclose(first, expected[0], rtol=1e-5, atol=1e-5)  # the first step: the first action alone
    ensemble.select_action(qpos, {"top": image})
    ensemble.reset()
    np.testing.assert_allclose(ensemble.select_action(qpos, {"top": image}), first, rtol=1e-6)  # reset forgets chunks
    clipped = Policy(InterACT(cfg), {"qpos_mean": np.zeros(14), "qpos_std": np.zeros(14),
                                     "action_mean": np.zeros(14), "action_std": np.full(14, 1e-5)})
    assert torch.all(clipped.qpos_std == 1e-2) and torch.all(clipped.action_std == 1e-2)


@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated")  # torch's own, on importing its compiler
def test_compiled_policy_gives_the_eager_actions_after_episodes_end():
    torch.manual_seed(0)
    model = ACT(InterACTConfig.preset("tiny")).eval()
    rng = np.random.default_rng(0)
    steps = [(rng.normal(size=(b, 14)).astype(np.float32), {"top": rng.integers(0, 256, (b, 48, 64, 3), dtype=np.uint8)})
             for b in (3, 3, 3, 2, 2, 2, 2, 2, 2, 2)]  # the middle episode ends after step 3
    eager, compiled = (Policy(model, mode="chunk", chunk_steps=4, compile=c) for c in (False, True))
    assert list(compiled.state_dict()) == list(eager.state_dict())  # the model is not held twice
    # the Policy's part of the compiled path (padding to one batch size); compiling takes minutes (benchmark.py's)
    graph, sizes = model.forward, []
    compiled.compiled = lambda qpos, images: sizes.append(len(qpos)) or graph(qpos, images)
    actions = {}
    for policy in (eager, compiled):
        policy.reset(batch_size=3)
        actions[policy] = []
        for t, (qpos, images) in enumerate(steps):
            if t == 3:
                policy.keep(np.array([True, False, True]))  # 2 live rows: the compiled query pads to 3
            actions[policy].append(policy.select_action(qpos, images))
    for a, b in zip(actions[eager], actions[compiled]):
        np.testing.assert_allclose(b, a, atol=1e-5, rtol=0)
    assert not np.allclose(actions[eager][3][0], actions[eager][3][1])  # rows differ: padding was cut off
    assert sizes and set(sizes) == {3}  # one batch size: no second graph compiled


@pytest.mark.parametrize("model_cls", [InterACT, ACT])
def test_save_load_roundtrip_weights_only(tmp_path, model_cls):
    torch.manual_seed(0)
    policy = make_policy("ensemble", InterACTConfig.preset("tiny", cameras=("top", "angle")), model_cls=model_cls).eval()
    save_policy(tmp_path / "policy.pt", policy)
    ckpt = torch.load(tmp_path / "policy.pt", weights_only=True)  # no pickled objects inside
    assert ckpt["config"]["cameras"] == ("top", "angle") and ckpt["policy"] in ("interact", "act")
    loaded = load_policy(tmp_path / "policy.pt")
    assert type(loaded.model) is model_cls and loaded.model.cfg == policy.model.cfg
    qpos = np.linspace(0, 1, 14)
    images = {"top": np.full((64, 64, 3), 7, np.uint8), "angle": np.full((64, 64, 3), 200, np.uint8)}
    np.testing.assert_array_equal(policy.select_action(qpos, images), loaded.select_action(qpos, images))
    assert not list(tmp_path.glob("*.tmp*"))


def test_joint_tokens_tell_the_joints_apart():
    # permuting arm1's joint values moves its CLS summary (all arm2's decoder sees of it) and its actions by a good
    # part of what new values do; with one shared Linear(1, D) and small joint embeddings the ratios were 0.02-0.05
    cfg = InterACTConfig.preset("cpu")
    g = torch.Generator().manual_seed(1)
    qpos, images = torch.randn(16, 14, generator=g), torch.rand(16, 1, 3, *cfg.image_size, generator=g)
    torch.manual_seed(0)
    ratios = probe_py.joint_permutation_ratio(InterACT(cfg).eval(), qpos, images)
    assert ratios["cls_arm1"] >= 0.3 and ratios["actions"] >= 0.3, ratios
    torch.manual_seed(0)
    assert probe_py.joint_permutation_ratio(ACT(cfg).eval(), qpos, images)["actions"] >= 0.3


# ---------------------------------------------------------------------------------------------------
# Bad input
def test_bad_inputs_raise_naming_the_shape():
    model, _, (qpos, images, actions, is_pad) = tiny_model()
    policy = Policy(model.eval())
    frame = np.zeros((64, 64, 3), np.uint8)
    for call, message in [
        (lambda: model(qpos[:, :12], images), r"qpos must be \(B, 14\), got \(2, 12\)"),
        (lambda: model(qpos, images[:, 0]), r"images must be .*got \(2, 3, 48, 64\)"),
        (lambda: model(qpos, torch.rand(2, 1, 4, 64, 64)), r"images must be .*got \(2, 1, 4, 64, 64\)"),
        (lambda: model(qpos.index_fill(1, torch.tensor([3]), float("nan")), images), "qpos contains NaN"),
        (lambda: model(qpos, images.index_fill(0, torch.tensor([1]), float("nan"))), "images contains NaN"),
        (lambda: model(qpos, images, actions[:, :7], is_pad), r"actions must be .*got \(2, 7, 14\)"),
        (lambda: policy.select_action(np.zeros(13), {"top": frame}), r"qpos must be \(14,\) or \(B, 14\), got \(13,\)"),
        (lambda: policy.select_action(np.zeros(14), {"left_wrist": frame}), r"images lacks cameras \['top'\]"),
        (lambda: InterACTConfig.from_dict({"d_model": 32, "colour": "red"}), "unknown config fields"),
    ]:
        pytest.raises(ValueError, call).match(message)


# ---------------------------------------------------------------------------------------------------
# sim_aloha.py
@pytest.fixture(scope="module")
def envs():
    made = {task: AlohaEnv(task, cameras=(), episode_len=400) for task in TASKS}
    yield made
    for env in made.values():
        env.close()


def run_episode(env, make_policy, seed, action_hook=None):
    """One episode; make_policy(env) is called after reset and returns obs -> action."""
    obs, info = env.reset(seed=seed)
    policy = make_policy(env)
    for t in range(env.episode_len):
        action = policy(obs)
        if action_hook:
            action = action_hook(t, action, info)
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info, reward


def test_reset_is_deterministic_randomises_within_ranges_and_starts_at_acts_pose():
    env = AlohaEnv("peg_insertion", cameras=("top",), image_size=(48, 64))
    runs = [(env.reset(seed=3)[0], env.step(sim_aloha.START_POSE)[0]) for _ in range(2)]  # reset, one step; twice
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a["qpos"], b["qpos"])
        np.testing.assert_array_equal(a["images"]["top"], b["images"]["top"])
    assert runs[0][0]["images"]["top"].shape == (48, 64, 3) and runs[0][0]["images"]["top"].dtype == np.uint8
    poses = set()
    for seed in range(10):
        env.reset(seed=seed)
        peg, socket = env.object_poses["peg"], env.object_poses["socket"]
        assert 0.1 <= peg[0] <= 0.2 and 0.4 <= peg[1] <= 0.6 and -0.2 <= socket[0] <= -0.1 and 0.4 <= socket[1] <= 0.6
        np.testing.assert_allclose(env.data.qpos[env.object_qadr["peg"]:][:2], peg)  # the sim really put it there
        poses.add(tuple(np.round(peg, 6)))
    assert len(poses) == 10
    env.close()
    env = AlohaEnv("transfer_cube", cameras=())  # without cameras
    obs, info = env.reset(seed=0)
    assert obs["images"] == {} and obs["qpos"].shape == (14,) and obs["qvel"].shape == (14,)
    np.testing.assert_allclose(obs["qpos"], sim_aloha.START_POSE, atol=1e-9)  # grippers nearly closed, 0.10
    assert info["subtasks"] == {"touch": False, "lift": False, "transfer": False} and env.max_reward == 3


@pytest.mark.parametrize("task", TASKS)
def test_scripted_policy_succeeds_on_10_seeds_unchanged_by_the_safety_filter_and_holding_still_does_not(envs, task):
    env, successes, safety, previous = envs[task], 0, SafetyFilter(), [sim_aloha.START_POSE]  # 0.1 rad a 20 ms step

    def unchanged_by_the_filter(t, action, info):
        np.testing.assert_allclose(safety(action, previous[0]), action, atol=1e-12, err_msg=f"{task} step {t}")
        previous[0] = action
        return action

    for seed in range(10):
        previous[0] = sim_aloha.START_POSE
        info, reward = run_episode(env, lambda e, s=seed: scripted_policy(e, noise=0.01, seed=s), seed=1000 + seed,
                                   action_hook=unchanged_by_the_filter)
        successes += info["success"]
        assert not info["success"] or (all(info["subtasks"].values()) and reward == env.max_reward)
    assert successes >= 9, f"{task}: {successes}/10"
    info, reward = run_episode(env, lambda env: (lambda obs: sim_aloha.START_POSE), seed=0)  # holding still
    assert not any(info["subtasks"].values()) and reward == 0


def human_episode(env, seed, hook=None):
    """A human-like demonstration of HUMAN_EPISODE_LEN steps: its actions (T, 14), last info and demonstrator;
    hook(t, demonstrator) runs before each step."""
    obs, info = env.reset(seed=seed)
    demo, actions = HumanDemonstrator(env, seed), []
    for t in range(sim_aloha.HUMAN_EPISODE_LEN):
        if hook:
            hook(t, demo)
        actions.append(demo(obs))
        obs, _, _, _, info = env.step(actions[-1])
    return np.array(actions), info, demo


@pytest.mark.parametrize("task", TASKS)
def test_human_demonstrator_succeeds_fits_its_length_passes_the_safety_filter_and_repeats_per_seed(task):
    env, safety, successes, starts = AlohaEnv(task, cameras=(), episode_len=sim_aloha.HUMAN_EPISODE_LEN), SafetyFilter(), 0, []
    for seed in range(10):
        actions, info, demo = human_episode(env, seed)
        successes += info["success"]
        previous = np.vstack([sim_aloha.START_POSE, actions[:-1]])
        np.testing.assert_allclose([safety(a, p) for a, p in zip(actions, previous)], actions, atol=1e-12)
        last = max(max(v.values()) for v in demo.started.values())
        assert last < sim_aloha.HUMAN_EPISODE_LEN - 50, f"{task} seed {seed}: its last move began at step {last}"
        starts.append(demo.started["left"][demo.plan.left[0].name])
    assert successes >= 7, f"{task}: {successes}/10"  # collection keeps the successful ones: 70% keeps it cheap
    assert len(set(starts)) > 5  # each arm's start delay differs from episode to episode
    again, _, _ = human_episode(env, 9)
    np.testing.assert_array_equal(again, actions)  # the same seed, the same demonstration
    assert not np.array_equal(human_episode(env, 8)[0], actions)
    env.close()


def test_human_handover_waits_for_what_it_sees_not_for_the_clock():
    """Transfer Cube: a pause forced into the giving (right) arm delays the receiving arm's close by that pause
    (its own reaction delay is the same draw), and the giver opens only after the receiver has closed."""
    env, pause, shifted = AlohaEnv("transfer_cube", cameras=(), episode_len=sim_aloha.HUMAN_EPISODE_LEN), 40, 0
    close = lambda actions: int(np.argmax(actions[:, 6] < 0.5))  # the left gripper's action crosses 0.5
    for seed in range(6):
        base, _, demo = human_episode(env, seed)
        late, info, late_demo = human_episode(env, seed, lambda t, d: t == 60 and d.arm["right"].update(
            wait=d.arm["right"]["wait"] + pause))
        assert info["success"] and late_demo.events["left_closed"] < np.argmax(
            (late[:, 13] > 0.5) & (np.arange(len(late)) > late_demo.started["right"]["open"] - 1))
        if late_demo.ready["left"]["in"] < demo.events["cube_at_meet"]:  # the left was there first, watching
            assert abs(close(late) - close(base) - pause) <= 3, (seed, close(base), close(late))
            shifted += 1
    assert shifted >= 4
    scripted = [run_episode(env, lambda e: (lambda obs, p=scripted_policy(e): p(obs)), seed=s)[0] for s in range(2)]
    assert all(info["success"] for info in scripted)
    env.close()


def test_slot_beam_is_too_heavy_for_one_arm_to_lift_level(envs):
    env, tilts = envs["slot_insertion"], []

    def left_arm_lets_go(t, action, info):  # the left gripper never closes: the right arm lifts its end alone
        adr, c = env.object_qadr["beam"], env.contacts()
        w, x, y, z = env.data.qpos[adr + 3:adr + 7]
        held = {frozenset(("beam", "right/finger_a")), frozenset(("beam", "right/finger_b"))} <= c
        resting = frozenset(("beam", "table")) in c or frozenset(("beam", "slot")) in c
        if held and not resting and env.data.qpos[adr + 2] > 0.06:  # in the air above the rails (0.055): how level?
            tilts.append(np.arccos(np.clip(1 - 2 * (x * x + y * y), -1, 1)))
        return np.concatenate([action[:6], [1.0], action[7:]])

    info, _ = run_episode(env, scripted_policy, seed=0, action_hook=left_arm_lets_go)
    assert tilts and min(tilts) > 0.1  # raised, but never level
    assert not info["subtasks"]["lift"] and not info["subtasks"]["insert"]


def test_hardware_stub_keeps_the_period_says_what_to_implement_and_filters_commands():
    now, sleeps = [100.0], []  # the loop timer, on a fake clock
    timer = LoopTimer(hz=50, clock=lambda: now[0], sleep=lambda s: (sleeps.append(s), now.__setitem__(0, now[0] + s)))
    timer.wait()  # first tick: 20 ms after start
    now[0] += 0.005  # 5 ms of work
    timer.wait()
    assert sleeps == pytest.approx([0.02, 0.015])
    now[0] += 0.05  # a 50 ms overrun: resync, do not sleep
    timer.wait()
    assert timer.overruns == 1 and len(sleeps) == 2
    pytest.raises(NotImplementedError, AlohaHardware().reset).match("read the 12 arm joint angles")

    robot = AlohaHardware(safety=SafetyFilter(max_step=0.5), timer=LoopTimer(clock=lambda: 0.0, sleep=lambda s: None))
    robot.sent = []  # a fake robot's four calls: its joints are where it was last sent
    robot.send_command = lambda joints, fingers: robot.sent.append((joints.copy(), fingers.copy()))
    robot.read_joints = lambda: robot.sent[-1] if robot.sent else (np.zeros(12), np.full(2, 0.0580))
    robot.read_velocities, robot.read_images = lambda: np.zeros(14), lambda: {"top": np.zeros((4, 4, 3), np.uint8)}
    np.testing.assert_allclose(robot.reset()[0]["qpos"], sim_aloha.START_POSE)  # moved there in steps of <= 0.5 rad
    assert len(robot.sent) == 3  # the elbow's 1.16 rad takes three steps
    robot.step(np.array([0.0, -0.96, 1.16, 0, -0.3, 0, 0.0] * 2))  # close both grippers
    np.testing.assert_allclose(robot.sent[-1][1], [0.01844, 0.01844])  # normalised 0 -> ALOHA closed
    pytest.raises(ValueError, robot.step, np.zeros(13)).match("action must have shape")


def test_sim_bad_inputs_clipping_and_the_safety_filter(envs):
    env = envs["transfer_cube"]
    env.reset(seed=0)
    pytest.raises(ValueError, env.step, np.zeros(12)).match(r"action must have shape \(14,\), got \(12,\)")
    pytest.raises(ValueError, env.step, np.full(14, np.inf)).match("NaN or inf")
    pytest.raises(ValueError, AlohaEnv, "fold_laundry").match("unknown task 'fold_laundry', expected one of")
    pytest.raises(ValueError, AlohaEnv, "transfer_cube", cameras=("ceiling",)).match("unknown cameras")
    action = sim_aloha.START_POSE.copy()
    action[1], action[6] = 10.0, -3.0  # shoulder far past 1.26; gripper below 0
    env.step(action)
    assert env.data.ctrl[env.arm_ctrl[1]] == pytest.approx(1.26)
    assert env.data.ctrl[env.finger_ctrl[0, 0]] == pytest.approx(sim_aloha.ALOHA_FINGER_CLOSED)
    f = SafetyFilter(max_step=0.1, max_gripper_step=0.5)
    current = np.zeros(14)
    target = np.array([0.05, -0.3, 5.0, 0.0, 0.0, 0.0, 1.0, -4.0, 0.0, 0.0, 0.0, 0.0, 0.0, -2.0])
    expected = np.array([0.05, -0.1, 0.1, 0.0, 0.0, 0.0, 0.5, -0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(f(target, current), expected)
    # joint limits first: elbow upper limit 1.61 even when the step limit would allow more
    current = np.array([0, 0, 1.58, 0, 0, 0, 0.5] * 2)
    assert f(np.array([0, 0, 3.0, 0, 0, 0, 0.5] * 2), current)[2] == pytest.approx(1.61)
    with pytest.raises(ValueError, match="NaN or inf at indices \\[3\\]"):
        f(np.array([0, 0, 0, np.nan, 0, 0, 0] + [0] * 7), current)


def test_sim_gripper_reads_as_aloha(envs):
    # ALOHA: open 0.0580, closed 0.01844 -> (x - 0.01844) / 0.03956
    assert (normalize_gripper(0.0580), normalize_gripper(0.01844), normalize_gripper(0.03822)) == pytest.approx((1, 0, 0.5))
    assert unnormalize_gripper(0.25) == pytest.approx(0.01844 + 0.25 * 0.03956)
    np.testing.assert_allclose(normalize_gripper(unnormalize_gripper(np.linspace(0, 1, 5))), np.linspace(0, 1, 5))
    env = envs["transfer_cube"]
    env.reset(seed=0)
    m, d = env.model, env.data
    pads = [np.flatnonzero(m.geom_bodyid == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"left/{f}"))[0] for f in ("finger_a", "finger_b")]
    for position in (sim_aloha.FINGER_TOUCH, 0.03, 0.045, sim_aloha.ALOHA_FINGER_OPEN):
        d.qpos[env.finger_qadr[0]] = position
        mujoco.mj_forward(m, d)
        gap = np.linalg.norm(d.geom_xpos[pads[0]] - d.geom_xpos[pads[1]]) - 2 * m.geom_size[pads[0]][1]
        assert gap == pytest.approx(2 * (position - sim_aloha.FINGER_TOUCH), abs=1e-9)  # pads meet at FINGER_TOUCH
        assert env._observe()["qpos"][6] == pytest.approx((position - 0.01844) / (0.0580 - 0.01844))  # ALOHA's formula
    obs, _ = env.reset(seed=0)  # start pose 0.10 as ACT's; the 4 cm cube held by the right gripper about 0.60 (ACT 0.61)
    assert obs["qpos"][6] == pytest.approx(0.10, abs=0.002)
    policy = scripted_policy(env)
    for _ in range(130):
        obs, *_ = env.step(policy(obs))
    assert 0.57 < obs["qpos"][13] < 0.63


# ---------------------------------------------------------------------------------------------------
# train.py
@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("demos"))
    train_py.collect("transfer_cube", 2, out, image_size=(48, 64), episode_len=400, quiet=True)
    return out


def cli_error(argv, capsys):
    """train.py's main(argv) must exit 2 with one line on stderr and no traceback; returns the line."""
    with pytest.raises(SystemExit) as exc:
        train_py.main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_the_probes_readback_regression_has_known_answers_and_the_probe_runs_on_a_checkpoint(tmp_path, demo_dir, capsys):
    g = np.random.default_rng(0)
    x = g.normal(size=(400, 20))
    y = x[:, :3] @ g.normal(size=(3, 2))  # a linear function of x: R^2 near 1
    assert probe_py.ridge_r2(x[:200], y[:200], x[200:], y[200:], alpha=1e-4) > 0.99
    noise = g.normal(size=(400, 2))  # unrelated to x: R^2 near 0 or below
    assert probe_py.ridge_r2(x[:200], noise[:200], x[200:], noise[200:]) < 0.05
    ckpt = train_py.train(demo_dir, policy_name="interact", out=str(tmp_path / "i"), steps=1, preset="tiny", log_every=1)
    probe_py.main(["--ckpt", ckpt, "--data", demo_dir, "--rollouts", "1", "--json", str(tmp_path / "p.json")])
    report = json.load(open(tmp_path / "p.json"))["interact"]
    assert set(report) == {"joints", "attention", "readback", "follow", "wait"}
    assert report["wait"]["hold"] == 40 and set(report["wait"]["transfer"]) == {"plain", "held"}
    assert set(report["attention"]["arm2"]) == {"latent", "other_cls", "own_joints", "visual_cls", "visual"}
    assert abs(sum(report["attention"]["arm1"].values()) - 1) < 0.01
    assert report["follow"]["right (cube)"]["n"] <= 1 and "interact: {" in capsys.readouterr().out


class ScriptedPolicies:
    """The scripted demonstrator behind the batched Policy interface (reset, select_action, keep), one per run of
    `seeds`, in the wait probe's order (every seed plain, then every seed held): an arm on a clock, which never
    looks. `seen[run]` is every qpos the run observed."""

    def __init__(self, seeds):
        self.seeds = list(seeds) * 2
        self.model = type("Model", (), {"cfg": InterACTConfig.preset("tiny")})()
        self.model.cfg.cameras = ()  # the probe's envs render nothing

    def reset(self, batch_size):
        assert batch_size == len(self.seeds)
        self.live, self.seen, self.clocks = list(range(batch_size)), [[] for _ in self.seeds], []
        for seed in self.seeds:  # each clock made on its own env, on the seed's scene
            env = AlohaEnv("transfer_cube", cameras=())
            env.reset(seed=seed)
            self.clocks.append(sim_aloha.scripted_policy(env))

    def select_action(self, qpos, images):
        for row, run in enumerate(self.live):
            self.seen[run].append(qpos[row].copy())
        return np.stack([self.clocks[run]() for run in self.live])

    def keep(self, still):
        self.live = [run for run, s in zip(self.live, still) if s]


def test_the_wait_probe_holds_the_giving_arm_from_the_lift_and_finds_a_clock_keeps_its_time():
    seeds, hold = [1000000, 1000001], 40
    clocks = ScriptedPolicies(seeds)
    r = probe_py.handover_wait(clocks, seeds, hold=hold, episode_len=400)
    assert r["shift"] == [0.0, 0.0] and r["n"] == 2 and r["hold"] == hold  # a clock closes the left on time
    assert r["closed"] == {"plain": 1.0, "held": 1.0} and r["transfer"]["plain"] == 1.0
    right = slice(7, 13)  # the right arm's six joints
    for k in range(len(seeds)):
        plain, held = np.array(clocks.seen[k]), np.array(clocks.seen[len(seeds) + k])
        t = min(len(plain), len(held))
        apart = np.abs(plain[:t] - held[:t]).max(1) > 1e-6
        lift = int(np.argmax(apart))  # the same seed and commands until the hold begins
        assert 50 < lift < 250, lift
        moved = lambda qs: np.abs(qs[lift + hold, right] - qs[lift + 5, right]).max()  # rad, past the settling
        assert moved(held) < 0.05 and moved(plain) > 0.3  # it stays where it was sent, where the clock moved it
    with pytest.raises(train_py.CommandError, match="hold must be at least 1 step, got 0"):
        probe_py.handover_wait(clocks, seeds, hold=0)
    with pytest.raises(train_py.CommandError, match="nothing to measure on peg_insertion: .* wait Transfer Cube's"):
        probe_py.probe("never_read.pt", "peg_insertion", probes=["wait"])


def test_collected_episodes_succeed_and_round_trip_as_act_folders_and_as_acts_hdf5(tmp_path, demo_dir):
    files = recordings.episode_files(demo_dir)
    ep = recordings.read_episode(files[0])
    assert len(files) == 2 and set(ep) == {"observations/qpos", "observations/qvel", "observations/images/top", "action", "sim"}
    t = len(ep["action"])
    assert ep["observations/qpos"].shape == (t, 14) and ep["observations/images/top"].shape == (t, 48, 64, 3)
    assert ep["observations/images/top"].dtype == np.uint8 and bool(ep["sim"])
    env = AlohaEnv("transfer_cube", cameras=())  # replaying the actions from the seed succeeds: only successes are kept
    env.reset(seed=int(os.path.basename(files[0])[8:14]))
    assert [env.step(a) for a in ep["action"]][-1][-1]["success"]
    path = str(tmp_path / "copy")
    recordings.write_episode(path, ep)
    assert os.path.isfile(os.path.join(path, "observations", "images", "top.npy"))  # ACT's tree, as folders
    back = recordings.read_episode(path)
    assert set(back) == set(ep) and all(np.array_equal(back[k], ep[k]) and back[k].dtype == ep[k].dtype for k in ep)
    lazy = recordings.open_episode(path)
    np.testing.assert_array_equal(lazy.read("observations/images/top", 7, 9), ep["observations/images/top"][7:9])
    h5py = pytest.importorskip("h5py")  # optional dependency
    with h5py.File(tmp_path / "episode_0.hdf5", "w") as f:  # ACT's own layout
        f.attrs["sim"] = True
        for k in ("observations/qpos", "observations/qvel", "observations/images/top", "action"):
            f.create_dataset(k, data=ep[k])
    back = recordings.read_episode(str(tmp_path / "episode_0.hdf5"))
    assert set(back) == set(ep) and all(np.array_equal(back[k], ep[k]) for k in ep)


def test_train_cli_recipe_and_neither_train_nor_collect_silently_replaces_what_out_holds(tmp_path, demo_dir, capsys):
    out = str(tmp_path / "o")
    common = ["train", "--data", demo_dir, "--preset", "tiny", "--steps", "1", "--out", out]
    train_py.main(common + ["--recipe", "cpu", "--variant", "act"])
    ckpt = os.path.join(out, "checkpoint.pt")
    ckpt_dict = train_py.load_checkpoint(ckpt)
    assert (ckpt_dict["training"]["lr"], ckpt_dict["training"]["lr_schedule"]) == (1e-4, "cosine")
    assert ckpt_dict["config"] == train_py.build_config("tiny", ["top"], (48, 64)).to_dict()  # the preset's, as it is
    kept = open(ckpt, "rb").read()
    err = cli_error(common, capsys)  # another policy into the same directory, without --overwrite
    assert "already holds a checkpoint (1 steps of act); --resume continues it, --overwrite" in err
    assert open(ckpt, "rb").read() == kept
    train_py.main(common + ["--overwrite", "--recipe", "paper"])
    replaced = train_py.load_checkpoint(ckpt)
    assert replaced["policy"] == "interact" and (replaced["training"]["lr"], replaced["training"]["lr_schedule"]) == (
        1e-5, "constant")
    assert len(open(os.path.join(out, "log.jsonl")).readlines()) == 1  # the log is the new run's alone
    out = str(tmp_path / "d")  # collect: another task or size
    train_py.collect("transfer_cube", 1, out, image_size=(24, 32), episode_len=300, quiet=True)
    for argv, field in ((["--task", "peg_insertion"], "'task': 'transfer_cube'"),
                        (["--task", "transfer_cube", "--image-size", "48", "64"], "'image_size': [24, 32]")):
        err = cli_error(["collect", *argv, "--episodes", "1", "--out", out], capsys)
        assert field in err and "choose another --out" in err
    assert len(recordings.episode_files(out)) == 1
    os.remove(os.path.join(out, "collect.json"))  # an older collect's directory: its episodes' arrays are checked
    with pytest.raises(train_py.CommandError, match=r"'episode_len': 300\}, this call asks for \{'episode_len': 400"):
        train_py.collect("transfer_cube", 1, out, image_size=(24, 32), episode_len=400, quiet=True)


def test_no_partial_file_after_a_crash(tmp_path, monkeypatch):
    real_save, saved = np.save, []

    def crash_midway(file, value):  # the process is killed while writing the second array
        if saved:
            raise KeyboardInterrupt
        saved.append(file)
        real_save(file, value)

    monkeypatch.setattr(np, "save", crash_midway)
    episode = str(tmp_path / "episode_000000")
    with pytest.raises(KeyboardInterrupt):
        recordings.write_episode(episode, {"action": np.zeros((3, 14)), "observations/qpos": np.zeros((3, 14))})
    assert recordings.episode_files(str(tmp_path)) == []  # the half-written episode is not an episode
    monkeypatch.undo()
    recordings.write_episode(episode, {"action": np.zeros((3, 14))})  # a retry replaces it
    assert recordings.episode_files(str(tmp_path)) == [episode]
    shutil.rmtree(episode)
    ckpt = tmp_path / "checkpoint.pt"  # a checkpoint being overwritten: the old one survives a crash intact
    atomic_save({"step": 1}, ckpt)

    def torch_save_crash(obj, f):
        open(f, "wb").write(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", torch_save_crash)
    with pytest.raises(KeyboardInterrupt):
        atomic_save({"step": 2}, ckpt)
    monkeypatch.undo()
    assert torch.load(ckpt, weights_only=True) == {"step": 1} and os.listdir(tmp_path) == ["checkpoint.pt"]


def test_a_failed_write_is_one_line_naming_the_path_and_the_checkpoint_before_it_stays(tmp_path, demo_dir, capsys,
                                                                                        monkeypatch):
    out = str(tmp_path / "run")
    common = ["train", "--data", demo_dir, "--preset", "tiny", "--out", out]
    train_py.main(common + ["--steps", "1"])
    ckpt = os.path.join(out, "checkpoint.pt")
    before = open(ckpt, "rb").read()
    real_save = torch.save
    for error in (RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 4096 vs 0"),  # a full disk
                  OSError(errno.ENOSPC, "No space left on device"), PermissionError(errno.EACCES, "Permission denied")):
        def failing_save(obj, f, error=error):  # half a file, then the file system's error
            open(f, "wb").write(b"half")
            raise error
        monkeypatch.setattr(torch, "save", failing_save)
        err = cli_error(common + ["--steps", "2", "--resume"], capsys)
        cause = error.strerror if isinstance(error, OSError) else "unexpected pos 4096"
        assert err.startswith(f"error: cannot write {ckpt}: ") and cause in err, err
        assert open(ckpt, "rb").read() == before and sorted(os.listdir(out)) == ["checkpoint.pt", "log.jsonl"]
    monkeypatch.setattr(torch, "save", real_save)
    assert train_py.load_checkpoint(ckpt)["step"] == 1
    train_py.main(common + ["--steps", "2", "--resume"])  # and it resumes once the disk has room
    assert train_py.load_checkpoint(ckpt)["step"] == 2
    blocked = tmp_path / "a_file"
    blocked.write_text("")
    err = cli_error(["train", "--data", demo_dir, "--preset", "tiny", "--steps", "1", "--out", str(blocked / "run")], capsys)
    assert str(blocked) in err and "Not a directory" in err


def test_the_benchmark_times_the_sim_and_a_training_subprocess(tmp_path, demo_dir):
    benchmark = tool("benchmark")
    sim = benchmark.benchmark_sim(steps=3, repeats=1, episodes=1)
    assert all(sim[k] > 0 for k in ("physics only", "top camera 120x160", "raw mj_step x10")), sim
    assert sim["scripted transfer_cube"]["successes_of_1"] == 1  # the demonstration of seed 0 succeeds
    peak, ms = benchmark.peak_training(demo_dir, str(tmp_path / "t"), ("top",), 11, 0, preset="tiny")  # train.py's CLI
    assert peak > 100 and ms > 0 and len(open(tmp_path / "t" / "log.jsonl").readlines()) == 2


def test_eval_runs_the_task_the_checkpoint_learnt_and_refuses_another_unless_told(tmp_path, demo_dir, capsys):
    ckpt = train_py.train(demo_dir, policy_name="act", out=str(tmp_path / "tc"), steps=1, preset="tiny")
    made = torch.load(ckpt, weights_only=True)
    assert made["demonstrations"] == {"task": "transfer_cube", "demonstrator": "scripted", "episode_len": 400}
    peg = dict(made, demonstrations={"task": "peg_insertion", "demonstrator": "human", "episode_len": 7})
    torch.save(peg, tmp_path / "peg.pt")  # as if trained on 7-step human-like Peg demonstrations
    train_py.main(["eval", "--ckpt", str(tmp_path / "peg.pt"), "--episodes", "1", "--json", str(tmp_path / "e.json"),
                   "--frames", str(tmp_path / "f.png")])
    result = json.load(open(tmp_path / "e.json"))  # no --task: Peg, for the demonstrations' length
    assert set(result["success"]) == {"grasp", "contact", "insert"} and result["per_episode"][0]["steps"] == 7
    if importlib.util.find_spec("matplotlib"):  # the first rollout's frames every 25 steps, 4 to a row: 1 and 3 blank
        import matplotlib.pyplot as plt
        frames = plt.imread(tmp_path / "f.png")
        assert frames.shape[:2] == (48, 4 * 64) and frames[:, :64].std() > 0 and frames[:, 64:, :3].max() == 0
    err = cli_error(["eval", "--ckpt", str(tmp_path / "peg.pt"), "--task", "transfer_cube"], capsys)
    assert "learnt peg_insertion from its demonstrations; evaluating it on transfer_cube needs --other-task" in err
    other = train_py.evaluate(str(tmp_path / "peg.pt"), 1, "transfer_cube", episode_len=3, other_task=True, quiet=True)
    assert set(other["success"]) == {"touch", "lift", "transfer"}
    recordings_dir = tmp_path / "recordings"  # episodes that no collect.json describes, as a robot's
    shutil.copytree(demo_dir, recordings_dir, ignore=shutil.ignore_patterns("collect.json"))
    real = train_py.train(str(recordings_dir), policy_name="act", out=str(tmp_path / "real"), steps=1, preset="tiny")
    assert torch.load(real, weights_only=True)["demonstrations"] is None
    assert "names no sim task (it was trained on recordings); give --task" in cli_error(["eval", "--ckpt", real], capsys)
    assert train_py.evaluate(real, 1, "slot_insertion", episode_len=2, quiet=True)["per_episode"][0]["steps"] == 2


def test_cosine_schedule_decays_the_learning_rate_and_resumes_where_it_was_killed(tmp_path, demo_dir, monkeypatch):
    optimizer = train_py.make_optimizer(InterACT(InterACTConfig.preset("tiny")), 1e-3)
    for schedule, step, factor in (("cosine", 0, 1.0), ("cosine", 5, 0.5), ("cosine", 10, 0.0), ("constant", 5, 1.0)):
        train_py.set_learning_rate(optimizer, 1e-3, schedule, step, 10)
        assert [g["lr"] for g in optimizer.param_groups] == pytest.approx([1e-3 * factor], abs=1e-12)
    common = dict(data=demo_dir, policy_name="act", seed=3, save_every=3, log_every=1, preset="tiny", steps=6, recipe="cpu")
    straight = train_py.train(out=str(tmp_path / "straight"), **common)
    logged = [json.loads(line)["lr"] for line in open(tmp_path / "straight" / "log.jsonl")]
    assert logged == pytest.approx([1e-4 * 0.5 * (1 + math.cos(math.pi * s / 6)) for s in range(6)])
    real_batches = recordings.batches

    def killed_after_3(*args):  # the loader of a run killed during step 4
        loader = real_batches(*args)  # made now, as train() makes it: it draws from torch's global generator

        def three_then_kill():
            yield from (next(loader) for _ in range(3))
            raise KeyboardInterrupt
        return three_then_kill()

    monkeypatch.setattr(train_py, "batches", killed_after_3)
    with pytest.raises(KeyboardInterrupt):
        train_py.train(out=str(tmp_path / "killed"), **common)
    monkeypatch.setattr(train_py, "batches", real_batches)
    resumed = train_py.train(out=str(tmp_path / "killed"), resume=True, **common)
    a, b = (torch.load(path, weights_only=True) for path in (straight, resumed))
    assert a["training"]["lr_schedule"] == "cosine" and a["step"] == b["step"] == 6
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    constant = torch.load(train_py.train(out=str(tmp_path / "constant"), **{**common, "recipe": "paper"}), weights_only=True)
    assert not torch.equal(constant["model"]["model.head.weight"], a["model"]["model.head.weight"])  # it did decay


def test_bad_command_lines_and_a_missing_truncated_or_foreign_checkpoint_exit_in_one_line(tmp_path, capsys):
    torch.save({"step": 1}, tmp_path / "foreign.pt")  # a torch file, but not a checkpoint of this project
    (tmp_path / "truncated.pt").write_bytes((tmp_path / "foreign.pt").read_bytes()[:100])  # as if killed while saving
    torch.save({"config": {"backbone_layers": 3}, "policy": "interact", "model": {}}, tmp_path / "stride16.pt")  # retired
    for name, message in (("foreign.pt", "is not a checkpoint of this project"), ("truncated.pt", "cannot read checkpoint"),
                          ("missing.pt", "does not exist"), ("stride16.pt", "a model this version does not build")):
        bad = str(tmp_path / name)
        with pytest.raises(train_py.CommandError, match=message) as exc:  # a library call raises; only main() exits
            train_py.evaluate(bad, episodes=1)
        assert "\n" not in str(exc.value) and bad in str(exc.value)
        err = cli_error(["eval", "--ckpt", bad], capsys)
        assert err.startswith("error:") and bad in err
    for argv, message in [
        (["collect", "--task", "fold_laundry", "--episodes", "1", "--out", "x"], "unknown task 'fold_laundry'"),
        (["train", "--data", "/nonexistent/demos", "--steps", "1"], "no episodes"),
        (["eval", "--ckpt", "/nonexistent/checkpoint.pt"], "does not exist"),
        (["train", "--data", "d", "--steps", "-1"], "--steps: must be a whole number >= 1, got -1"),
        (["train", "--data", "d", "--batch-size", "0"], "--batch-size: must be a whole number >= 1, got 0"),
        (["eval", "--ckpt", "c.pt", "--mode", "open"], "invalid choice: 'open'"),
        (["train", "--data", "d", "--recipe", "fast"], "invalid choice: 'fast'"),
        (["collect", "--task", "transfer_cube", "--out", "x", "--image-size", "0", "0"], "--image-size: must be a whole"),
        (["collect", "--task", "transfer_cube", "--out", "x", "--cameras", "nosuchcam"], "invalid choice: 'nosuchcam'"),
        (["--out", "o", "train", "--data", "d"], "--out before the command"),  # the main job's flags
        (["--smoke", "collect", "--task", "transfer_cube", "--out", "x"], "--smoke before the command"),
    ]:
        assert message in cli_error(argv, capsys)


@pytest.mark.parametrize("mode", ["ensemble", "chunk"])
def test_batched_rollouts_equal_one_at_a_time(tmp_path, demo_dir, mode):
    ckpt = train_py.train(data=demo_dir, policy_name="interact", out=str(tmp_path / "m"), steps=2, preset="tiny")
    common = dict(episodes=3, mode=mode, episode_len=25, quiet=True, record_actions=True)
    batched = train_py.evaluate(ckpt, batch=3, out=str(tmp_path / "e.json"), **common)
    alone = train_py.evaluate(ckpt, batch=1, **common)
    for a, b in zip(batched["actions"], alone["actions"]):
        assert a.shape == (25, 14)
        np.testing.assert_allclose(a, b, atol=1e-4, rtol=0)
    assert not np.allclose(batched["actions"][0], batched["actions"][1])  # different seeds, different episodes
    written = json.load(open(tmp_path / "e.json"))
    assert set(batched["success"]) == {"touch", "lift", "transfer"} and written["success"] == batched["success"]
    detail = written["per_episode"]
    assert [d["seed"] for d in detail] == [train_py.EVAL_SEED_OFFSET + i for i in range(3)]
    assert all(set(d["subtasks"]) == {"touch", "lift", "transfer"} and d["steps"] == 25 for d in detail)


def test_eval_records_figure2_attention_and_its_phases_cut_at_the_subtasks(tmp_path, demo_dir):
    def steps(values):  # one arm-group value a step; the other groups take the rest
        return [{"t": t, **{arm: {"visual": v, "other_cls": 1 - v} for arm in ("arm1", "arm2")}} for t, v in enumerate(values)]
    subtasks = ("touch", "lift", "transfer")
    # touched after step 1 (reached_at 2), lifted after step 3: steps 0-1, 2-3, 4-5
    one = train_py.attention_phases(steps([0.1, 0.3, 0.5, 0.7, 0.9, 0.9]), {"reached_at": {"touch": 2, "lift": 4}}, subtasks)
    assert list(one) == ["to touch", "to lift", "to transfer"]
    assert [one[p]["arm1"]["visual"] for p in one] == pytest.approx([0.2, 0.6, 0.9])
    never = train_py.attention_phases(steps([0.4, 0.6]), {"reached_at": {}}, subtasks)  # no subtask: one phase
    assert list(never) == ["to touch"] and never["to touch"]["arm2"]["visual"] == pytest.approx(0.5)
    summary = train_py.summarize_phases([one, never])
    assert summary["to touch"]["arm1"]["visual"] == pytest.approx([0.35, np.std([0.2, 0.5], ddof=1), 2], abs=1e-4)
    assert summary["to transfer"]["arm1"]["visual"] == pytest.approx([0.9, 0.0, 1])  # only one rollout got there
    ckpt = train_py.train(data=demo_dir, policy_name="interact", out=str(tmp_path / "m"), steps=1, preset="tiny")
    path = str(tmp_path / "attention.json")
    train_py.evaluate(ckpt, episodes=2, mode="ensemble", episode_len=12, attention=path, quiet=True)
    data = json.load(open(path))
    assert [s["t"] for s in data["steps"]] == list(range(12))  # every step of the first rollout (ensembling)
    for arms in (step[arm] for step in data["steps"] for arm in ("arm1", "arm2")):
        assert set(arms) == {"latent", "own_joints", "other_cls", "visual_cls", "visual"}
        assert sum(arms.values()) == pytest.approx(1, abs=1e-3)
    assert data["seed"] == train_py.EVAL_SEED_OFFSET and isinstance(data["reached_at"], dict)
    # the summary over both rollouts: nothing reached in 12 steps, so one phase, of 12 steps each
    mean, std, n = data["phases"]["to touch"]["arm2"]["visual"]
    assert set(data["phases"]) == {"to touch"} and n == 2 and 0 < mean < 1 and std >= 0
    act = train_py.train(data=demo_dir, policy_name="act", out=str(tmp_path / "a"), steps=1, preset="tiny")
    with pytest.raises(train_py.CommandError, match="needs an InterACT checkpoint"):
        train_py.evaluate(act, episodes=1, episode_len=5, attention=path, quiet=True)


def test_eval_trace_holds_every_step_of_every_rollout_and_trace_summary_reads_it(tmp_path, demo_dir, envs):
    ckpt = train_py.train(data=demo_dir, policy_name="act", out=str(tmp_path / "m"), steps=1, preset="tiny")
    path = str(tmp_path / "trace.jsonl")
    res = train_py.evaluate(ckpt, episodes=3, batch=2, mode="chunk", episode_len=6, trace=path, quiet=True,
                            record_actions=True)  # two batches: the file is appended to, not overwritten
    steps = [json.loads(line) for line in open(path)]
    seeds = [train_py.EVAL_SEED_OFFSET + i for i in range(3)]
    assert [(s["seed"], s["t"]) for s in steps] == [(seed, t) for seed in seeds for t in range(1, 7)]
    for i, seed in enumerate(seeds):
        mine = [s for s in steps if s["seed"] == seed]
        np.testing.assert_allclose([s["action"] for s in mine], res["actions"][i], atol=1e-4, rtol=0)
        assert set(mine[-1]["subtasks"]) == {k for k, v in res["per_episode"][i]["subtasks"].items() if v}
        assert set(mine[0]["objects"]) == {"cube"} and len(mine[0]["objects"]["cube"]) == 7
    assert len({tuple(s["objects"]["cube"][:2]) for s in steps if s["t"] == 1}) == 3  # each episode its seed's cube
    # results/trace_summary.py on 3 scripted Peg Insertion demonstrations and one rollout that holds still: each
    # arm stands still to close, within mm of the grasp point, its reach follows the object (slope 1); every peg
    # goes in, its tip level with the socket's axis, nothing turned; the still rollout never closes, its tools
    # above the objects
    steps = trace_summary_py.demonstration_trace("peg_insertion", 3, episode_len=280)
    env, still = envs["peg_insertion"], sim_aloha.START_POSE.copy()
    still[list(sim_aloha.GRIPPER_INDICES)] = 1.0  # grippers open
    obs, _ = env.reset(seed=3)
    for t in range(1, 121):
        obs, _, _, _, info = env.step(still)
        steps.append(train_py.step_trace(env, 3, t, still, obs, info))
    with open(tmp_path / "peg.jsonl", "w") as f:
        f.writelines(json.dumps(step) + "\n" for step in steps)
    summary = trace_summary_py.summarize(tmp_path / "peg.jsonl")
    assert summary["episodes"] == 4 and sorted({s["seed"] for s in steps if s["t"] == 1}) == [0, 1, 2, 3]
    for arm in summary["arms"].values():
        assert arm["held"] == 3 and arm["median_mm"].max() < 5 and all(0.9 < s < 1.1 for s in arm["slopes"]), arm
        assert len(arm["descent_mm"]) == 3 and max(map(abs, arm["descent_mm"])) < 0.5, arm["descent_mm"]
        assert arm["succeeded"] == [True] * 3 and arm["error_mm"].shape == (3, 3)  # per rollout, as it closes
        assert len(set(arm["closing_steps"])) == 1 and 8 <= arm["closing_steps"][0] <= 16, arm["closing_steps"]  # one clock
        (distance, _, _, dz), = arm["never_closed"]
        assert distance > 50 and dz > 50, arm["never_closed"]
    assert list(summary["arms"]) == ["left (socket)", "right (peg)"] and len(summary["touched"]["inserted"]) == 3
    touch = dict(zip(trace_summary_py.TOUCH_FIELDS, np.median(summary["touched"]["inserted"], 0)))
    assert abs(touch["tip_y"]) <= 5 and abs(touch["tip_z"]) <= 5, touch  # the hole leaves 4 mm; the script comes 3-5 low
    assert abs(touch["peg_below"] - 10) <= 2 and abs(touch["socket_below"] - 15) <= 2 and abs(touch["tools_dz"] + 5) <= 2
    assert max(touch["peg_turned"], touch["socket_turned"]) < 10, touch
    assert trace_summary_py.report(summary)[2].startswith("inserted: 3/4; peg tip off the socket's axis")
    # the 3 demonstrations with each gripper command a ramp from 1 at step 60.5 to 0 at step 100.5: below 0.9 from
    # step 65 (the trace's t), below 0.1 from step 97, 32 steps to close
    demos = [step for step in steps if step["seed"] < 3]
    for step in demos:
        for grip in sim_aloha.GRIPPER_INDICES:
            step["action"][grip] = float(np.clip(1 - (step["t"] - 60.5) / 40, 0, 1))
    slow = trace_summary_py.summarize(demos)
    assert [arm["closing_steps"] for arm in slow["arms"].values()] == [[32] * 3] * 2
    assert "closes from 0.9 to 0.1 in a median 32 steps (32-32)" in trace_summary_py.report(slow)[0]


def test_trace_summary_of_slot_insertion_finds_where_the_beam_comes_down():
    # 3 scripted demonstrations: both arms close on the beam's grasp points and the beam comes down between the
    # rails at the slot's centre, following it (slope 1); a fourth, the second's steps with the slot recorded 25 mm
    # further along y, is read as 25 mm off, which the slope then shows
    steps = trace_summary_py.demonstration_trace("slot_insertion", 3)
    moved = [json.loads(json.dumps(s)) for s in steps if s["seed"] == 1]
    for s in moved:
        s["seed"] = 3
        s["objects"]["slot"][1] += 0.025
    summary = trace_summary_py.summarize(steps + moved)
    assert list(summary["arms"]) == ["left (beam)", "right (beam)"]
    for arm in summary["arms"].values():
        assert arm["held"] == 4 and arm["median_mm"].max() < 5, arm
    dx, dy, z, *_, inserted = np.array(summary["lowered"]).T
    assert np.abs(dx).max() < 2 and np.abs(dy[:3]).max() < 2 and abs(dy[3] + 25) < 2, summary["lowered"]
    assert (z < 20).all() and inserted.all()  # on the table between the rails, not on them (55 mm)
    line = trace_summary_py.report(summary)[-1]
    assert line.startswith("lowered after the lift: 4/4, onto the rails in 0, between them in 4"), line


def test_bad_episode_files_and_a_missing_optional_package_are_named(tmp_path, demo_dir, capsys, monkeypatch):
    (tmp_path / "corrupt" / "episode_000000").mkdir(parents=True)
    (tmp_path / "corrupt" / "episode_000000" / "action.npy").write_bytes(b"\x93NUMPY not really an array")
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "episode_000000.npz").write_bytes(b"PK")
    ep = recordings.read_episode(recordings.episode_files(demo_dir)[0])
    ep["observations/qpos"][7, 3] = np.nan
    recordings.write_episode(str(tmp_path / "nan" / "episode_000000"), ep)
    for data, camera, message in ((tmp_path / "corrupt", "top", r"cannot read episode .*episode_000000"),
                                  (tmp_path / "old", "top", r"holds .npz episodes, written by an older version of collect"),
                                  (tmp_path / "nan", "top", r"episode_000000: observations/qpos has NaN or inf at frame 7"),
                                  (demo_dir, "angle", r"has no images for camera 'angle'; it has \['top'\]")):
        pytest.raises(recordings.DatasetError, recordings.EpisodeData, str(data), (camera,)).match(message)
    err = cli_error(["train", "--data", str(tmp_path / "nan"), "--out", str(tmp_path / "o")], capsys)  # before training
    assert "frame 7" in err and not os.path.exists(tmp_path / "o")
    for module, call, message in (
            ("h5py", lambda: recordings.read_episode("episode_0.hdf5"), r"needs h5py \(pip install h5py\)"),
            ("cv2", lambda: recordings.decode_frame(np.zeros(100, np.uint8), "rec.hdf5"),
             r"rec.hdf5 holds JPEG-compressed frames; .*pip install opencv-python-headless")):
        monkeypatch.setitem(sys.modules, module, None)  # importing it now fails
        pytest.raises(recordings.DatasetError, call).match(message)


ALOHA_CAMERAS = ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")


def aloha_frames(length, size, seed):
    """Smooth synthetic camera frames (T, H, W, 3) uint8: JPEG keeps them within a few levels."""
    h, w = size
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    phase = np.random.default_rng(seed).uniform(0, 6, (length, 1, 1, 3))
    return (127 + 100 * np.sin(4 * x[None, ..., None] + 3 * y[None, ..., None] + phase)).astype(np.uint8)


def write_aloha_recording(path, length, size=(48, 64), compress=False, seed=0):
    """An episode in real ALOHA's layout: float64 arrays, four cameras, raw or JPEG-compressed frames
    zero-padded to one length with compress_len. Returns the raw frames {camera: (T, H, W, 3)}."""
    h5py = pytest.importorskip("h5py")  # optional dependency
    cv2 = pytest.importorskip("cv2") if compress else None  # optional dependency, OpenCV
    rng = np.random.default_rng(seed)
    frames = {cam: aloha_frames(length, size, seed * 10 + i) for i, cam in enumerate(ALOHA_CAMERAS)}
    with h5py.File(path, "w") as f:
        f.attrs["sim"], f.attrs["compress"] = False, compress
        for name in ("observations/qpos", "observations/qvel", "observations/effort", "action"):
            f[name] = rng.normal(size=(length, 14))  # float64, as many converters write
        if compress:
            encoded = {cam: [cv2.imencode(".jpg", frame)[1].ravel() for frame in frames[cam]] for cam in ALOHA_CAMERAS}
            padded = max(len(b) for bs in encoded.values() for b in bs)
            for cam, bs in encoded.items():
                f[f"observations/images/{cam}"] = np.stack([np.pad(b, (0, padded - len(b))) for b in bs])  # (T, L)
            f["compress_len"] = np.array([[len(b) for b in encoded[cam]] for cam in ALOHA_CAMERAS], np.float32)
        else:
            for cam in ALOHA_CAMERAS:
                f[f"observations/images/{cam}"] = frames[cam]  # (T, H, W, 3) uint8
    return frames


def eager_item(path, cameras, t, k, size):
    """What a training item must hold, from the whole episode read at once (the reference for lazy reads)."""
    ep = recordings.read_episode(path)
    frames = np.stack([recordings.decode_frame(ep[f"observations/images/{c}"][t], path) for c in cameras])
    images = resize_images(torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255, size)
    n = min(k, len(ep["action"]) - t)
    actions = np.zeros((k, 14), np.float32)
    actions[:n] = ep["action"][t:t + n]
    return torch.from_numpy(ep["observations/qpos"][t].astype(np.float32)), images, torch.from_numpy(actions)


@pytest.mark.parametrize("compress", [False, True], ids=["raw", "jpeg"])
def test_aloha_recordings_read_lazily_at_any_size(tmp_path, compress):
    data = tmp_path / "aloha"
    data.mkdir()
    raw = [write_aloha_recording(str(data / f"episode_{i}.hdf5"), length, (48, 64), compress, seed=i)
           for i, length in enumerate((30, 45))]  # two lengths
    cams = ("cam_high", "cam_right_wrist")
    dataset = recordings.EpisodeData(str(data), cams, chunk_size=10, image_size=(24, 32))
    assert dataset.recorded_size == (48, 64) and list(dataset.lengths) == [30, 45]
    assert all(a.dtype == np.float32 for a in dataset.qpos + dataset.actions)  # from float64
    for e, t in [(0, 0), (0, 25), (1, 44)]:  # 25 and 44: chunks running past the episode's end
        qpos, images, actions, is_pad = dataset[(e, t)]
        ref_qpos, ref_images, ref_actions = eager_item(dataset.files[e], cams, t, 10, (24, 32))
        assert images.shape == (2, 3, 24, 32)
        torch.testing.assert_close(qpos, ref_qpos)
        torch.testing.assert_close(images, ref_images)
        torch.testing.assert_close(actions, ref_actions)
        assert is_pad.tolist() == [t + i >= dataset.lengths[e] for i in range(10)]
    # the frames are the recorded ones: JPEG within a few levels, raw exactly
    frame = dataset.frame(1, "cam_right_wrist", 44).astype(int)
    assert np.abs(frame - raw[1]["cam_right_wrist"][44]).mean() < (3 if compress else 1e-9)
    with pytest.raises(recordings.DatasetError, match=r"no images for camera 'top'; it has \['cam_high', 'cam_left_wrist'"):
        recordings.EpisodeData(str(data), ("top",))


def test_training_items_read_only_their_frames_in_any_loader_process_and_stats_stream(demo_dir, monkeypatch):
    reads, real_read = [], recordings.NpyEpisode.read
    monkeypatch.setattr(recordings.NpyEpisode, "read", lambda self, name, start=None, stop=None: (
        reads.append((name, start, stop)), real_read(self, name, start, stop))[1])
    dataset = recordings.EpisodeData(demo_dir, ("top",), chunk_size=50)
    assert all(not n.startswith("observations/images") or (stop - start) == 1 for n, start, stop in reads)
    reads.clear()
    batch = dataset.sample(4, torch.Generator().manual_seed(0))
    assert len(reads) == 4 and all(n == "observations/images/top" and stop == start + 1 for n, start, stop in reads)
    for row, (e, t) in enumerate(dataset.sample_items(4, torch.Generator().manual_seed(0))):  # as whole episodes give
        _, ref_images, ref_actions = eager_item(dataset.files[e], ("top",), t, 50, dataset.image_size)
        torch.testing.assert_close(batch[1][row], ref_images)
        torch.testing.assert_close(batch[2][row], ref_actions)
    dataset = recordings.EpisodeData(demo_dir, ("top",), chunk_size=20, image_size=(24, 32))  # loader processes
    alone, workers = (list(recordings.batches(dataset, 3, seed=5, rank=0, start=2, steps=6, workers=n)) for n in (0, 2))
    assert len(alone) == len(workers) == 4
    assert all(torch.equal(x, y) for a, b in zip(alone, workers) for x, y in zip(a, b))
    assert not torch.equal(alone[0][0], alone[1][0])  # each step its own batch
    parts, stats = [np.random.default_rng(n).normal(3, 2, size=(n, 14)) for n in (5, 40, 17)], recordings.RunningStats()
    for p in parts:  # the normalisation statistics, streamed over episodes of different lengths
        stats.add(p)
    np.testing.assert_allclose(stats.mean_std(), [np.concatenate(parts).mean(0), np.concatenate(parts).std(0)], rtol=1e-5)


def test_resizing_is_area_averaging_and_the_policy_resizes_camera_frames_to_its_checkpoints_size(tmp_path, demo_dir):
    x = torch.arange(16.0).reshape(1, 1, 4, 4).expand(2, 3, 4, 4)  # (B, 3, 4, 4)
    torch.testing.assert_close(resize_images(x, (2, 2))[0, 0], torch.tensor([[2.5, 4.5], [10.5, 12.5]]))  # block means
    assert resize_images(x, (4, 4)) is x
    ckpt = train_py.train(demo_dir, policy_name="act", out=str(tmp_path / "o"), steps=1, preset="tiny", image_size=(24, 32))
    assert tuple(torch.load(ckpt, weights_only=True)["config"]["image_size"]) == (24, 32)
    policy = load_policy(ckpt).eval()
    frame = aloha_frames(1, (48, 64), 0)[0]  # a camera frame at the recorded size
    small = resize_images(torch.from_numpy(frame).permute(2, 0, 1)[None].float() / 255, (24, 32))
    small = (small[0].permute(1, 2, 0) * 255).round().clamp(0, 255).byte().numpy()
    a, b = (policy.reset() or policy.select_action(np.zeros(14), {"top": f}) for f in (frame, small))
    np.testing.assert_allclose(a, b, atol=0.05)  # the same picture, at either size (b lost some rounding)
    with pytest.raises(train_py.CommandError, match="image_size must be"):
        train_py.train(demo_dir, out=str(tmp_path / "p"), steps=1, preset="tiny", image_size=(0, 32))


def test_backbone_weights_are_loaded_by_torchvision_names_before_training(tmp_path, demo_dir):
    assert len(ResNet18().state_dict()) == 100  # torchvision's 122 keys less fc (2) and num_batches_tracked (20)
    torch.manual_seed(123)
    pretrained = ResNet18().state_dict()
    pretrained.update({"fc.weight": torch.zeros(1000, 512), "bn1.num_batches_tracked": torch.tensor(0)})  # dropped
    path = tmp_path / "resnet18.pth"
    torch.save(pretrained, path)
    backbone = ResNet18()
    load_torchvision_resnet18(backbone, path)
    assert all(torch.equal(v, pretrained[k]) for k, v in backbone.state_dict().items())
    ckpt = train_py.train(demo_dir, policy_name="act", out=str(tmp_path / "o"), steps=1, preset="tiny",
                          backbone_weights=str(path))
    w = torch.load(ckpt, weights_only=True)["model"]["model.visual.backbone.layer1.0.conv1.weight"]
    w0 = pretrained["layer1.0.conv1.weight"]
    assert (w - w0).abs().max() < 1e-3 < (ResNet18().layer1[0].conv1.weight - w0).abs().max()  # one step from the file's
    torch.save({"conv1.weight": torch.zeros(3)}, tmp_path / "bad.pth")
    for name, message in (("bad.pth", "cannot load backbone weights .*bad.pth"), ("missing.pth", "missing.pth.* do not exist")):
        with pytest.raises(train_py.CommandError, match=message):
            train_py.train(demo_dir, out=str(tmp_path / "p"), steps=1, preset="tiny", backbone_weights=str(tmp_path / name))


def write_result(results, task, variant, seed, ensemble, chunk=None, recipe="cpu", **fields):
    names = sim_aloha.SUBTASKS[task]
    r = {"task": task, "recipe": recipe, "variant": variant, "seed": seed, "steps": 100, "demos": 50, "precision": "fp32",
         "eval_episodes": 50, "success": {"ensemble": dict(zip(names, ensemble)), "chunk": dict(zip(names, chunk or ensemble))},
         **fields}
    path = train_py.result_path(str(results), recipe, task, variant, seed, fields.get("demonstrator", "scripted"))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    json.dump(r, open(path, "w"))


def table_row(text, label):  # the cells of the Markdown row that starts with label
    line = next(l for l in text.splitlines() if l.startswith(f"| {label}"))
    return [c.strip() for c in line.strip().strip("|").split("|")]


def test_tables_are_built_from_result_files(tmp_path, monkeypatch):
    write_result(tmp_path, "transfer_cube", "act", 0, (80, 60, 40))
    write_result(tmp_path, "transfer_cube", "act", 1, (90, 70, 60), precision="bf16")
    write_result(tmp_path, "transfer_cube", "act", 2, (100, 80, 50), chunk=(10, 10, 10))
    write_result(tmp_path, "peg_insertion", "interact", 0, (88, 70, 30),
                 config={"own_joint_dropout": 0.5, "own_joint_dropout_scope": "own_decoder"})
    write_result(tmp_path, "transfer_cube", "no_sync", 0, (98, 50, 60))
    write_result(tmp_path, "transfer_cube", "no_sync", 1, (96, 40, 66))
    for seed in (0, 1):  # two seeds that agree exactly: a std of 0 over seeds
        write_result(tmp_path, "transfer_cube", "no_cls", seed, (90, 76, 65))
    write_result(tmp_path, "peg_insertion", "no_cls", 0, (80, 60, 20))
    write_result(tmp_path, "transfer_cube", "act", 0, (10, 10, 10), recipe="paper")
    for seed, other_cls in ((0, 0.2), (1, 0.4)):  # Figure 2's across-episode phases, the arms' groups in two orders
        groups = {"other_cls": [other_cls, 0.1, 50], "visual_cls": [0.1, 0.1, 50], "visual": [0.7, 0.1, 50]}
        write_result(tmp_path, "transfer_cube", "interact", seed, (90, 80, 60 + 10 * seed), attention_phases={"to touch": {
            "arm1": groups, "arm2": dict(reversed(groups.items()))}}, config={"own_joint_dropout": 0.5})  # an old config
    write_result(tmp_path, "transfer_cube", "interact", 0, (90, 80, 60), demonstrator="human", attention_phases={
        "to touch": {"arm1": {**groups, "other_cls": [0.9, 0.1, 50]}, "arm2": groups}})  # its regime's Figure 2 alone
    figures = {}  # the plots, by file name: kept to be read instead of saved
    if importlib.util.find_spec("matplotlib"):
        import matplotlib.figure
        monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, path, **kw: figures.setdefault(
            os.path.basename(path), fig))
    os.makedirs(tmp_path / "archive" / "transfer_cube" / "act")  # not a recipe: not read
    json.dump({"task": "transfer_cube"}, open(tmp_path / "archive" / "transfer_cube" / "act" / "seed0.json", "w"))
    paths = train_py.write_tables(str(tmp_path))
    cpu, paper = open(paths["table1"]).read().split(", recipe `paper`")
    ensemble, chunk = cpu.split("### open-loop chunks")
    # mean, sample std of (80, 90, 100) = 90 ± 10; (60, 70, 80) = 70 ± 10; (40, 60, 50) = 50 ± 10; 3 seeds, 2 precisions
    assert table_row(ensemble, "ACT, ours")[1:4] == ["90 ± 10 (3, bf16/fp32)", "70 ± 10 (3, bf16/fp32)", "50 ± 10 (3, bf16/fp32)"]
    assert table_row(ensemble, "ACT, ours")[4:7] == ["–", "–", "–"]  # no ACT peg cell yet
    assert table_row(ensemble, "ACT, paper")[1:4] == ["82", "60", "50"]
    assert table_row(ensemble, "InterACT, ours")[4:7] == ["88 (1, fp32)", "70 (1, fp32)", "30 (1, fp32)"]
    assert table_row(chunk, "ACT, ours")[1] == "60 ± 44 (3, bf16/fp32)"  # (80, 90, 10): mean 60, sample std 43.6
    assert table_row(paper, "ACT, ours")[1] == "10 (1, fp32)"  # the other recipe's cells stay apart
    table2 = open(paths["table2"]).read()
    assert table_row(table2, "InterACT (no sync block), ours")[1:4] == ["97 ± 1 (2, fp32)", "45 ± 7 (2, fp32)", "63 ± 4 (2, fp32)"]
    assert table_row(table2, "InterACT (no sync block), paper")[1:4] == ["74", "54", "54"]
    assert ", recipe `paper`" not in table2  # no ablation on that recipe
    # the full model's setting, per task, named from the cells' configs (one before the scope existed)
    assert ("InterACT, the full model, in these cells: own-joint dropout 0.5, an arm hidden from its own decoder and "
            "the CVAE's qpos token only (peg_insertion); own-joint dropout 0.5, an arm hidden from its decoder and its "
            "CLS tokens, not yet from the CVAE's qpos token (trained before own_joint_dropout_scope existed) "
            "(transfer_cube).") in table2
    # the claim checked per subtask against the full model's 90 ± 0 / 80 ± 0 / 65 ± 7: no sync's touch 97 ± 1 is
    # above it by more than the spread (the binomial std of 50 rollouts at 93.5%: 3.5), its lift 45 ± 7 below,
    # its transfer 63 ± 4 within; no CLS's lift 76 ± 0 is 4 below 80 ± 0, within the binomial std at 78% (5.9)
    assert ("- InterACT (no sync block), transfer_cube: touch 97 against 90, spread 3: above; lift 45 against 80, "
            "spread 7: below; transfer 63 against 65, spread 7: within the spread") in table2
    assert ("- InterACT (no CLS tokens), transfer_cube: touch 90 against 90, spread 4: within the spread; lift 76 "
            "against 80, spread 6: within the spread; transfer 65 against 65, spread 7: within the spread") in table2
    assert "- InterACT (no CLS tokens), peg_insertion: 1 seed(s) against 1: needs 2 seeds of each" in table2
    assert ("table2.png" in figures) == (importlib.util.find_spec("matplotlib") is not None)  # its plot
    figure2 = open(paths["figure2"]).read()  # other_cls (0.2 + 0.4) / 2, CLS tokens in all 0.3 + 0.1
    assert "| transfer_cube | to touch | 0.40 ± 0.14 | 0.40 ± 0.14 | 2 / 100 |" in figure2
    assert "| transfer_cube | to touch | 1.00 ± 0.14 | 0.50 ± 0.14 | 1 / 50 |" in open(paths["figure2_human"]).read()
    assert "Human-like" not in table2 and "Human-like" in open(paths["table1"]).read()  # no ablation of that regime
    assert ("figure2_human.png" in figures) == ("figure2.png" in figures)
    for name, regime in (("table1.png", "scripted"), ("table1_human.png", "human-like"), ("figure2_human.png", "human-like")):
        assert name not in figures or figures[name]._suptitle.get_text() == f"{regime} demonstrations"  # each plot names its regime
    colours = {}  # each group's line colour in every panel of figure2.png
    for bars in (bars for ax in (figures["figure2.png"].axes if figures else ()) for bars in ax.containers):
        colours.setdefault(bars.get_label(), set()).add(bars.lines[0].get_color())
    assert all(len(c) == 1 for c in colours.values()) and len(colours) == (3 if figures else 0), colours


def claim_section(table1):  # the section of table1.md that sets the paper's claim against both regimes
    return table1.split("## The paper's claim")[1].split("\n## ")[0]


def test_the_claim_table_sets_interact_against_act_in_each_regime(tmp_path):
    human = {"demonstrator": "human"}
    for seed, (act, interact) in enumerate((((60, 40, 80), (70, 60, 92)), ((60, 44, 84), (70, 60, 90)))):
        write_result(tmp_path, "transfer_cube", "act", seed, act)  # transfer 82 ± 3 against 91 ± 1: beyond the spread
        write_result(tmp_path, "transfer_cube", "interact", seed, interact)
        write_result(tmp_path, "peg_insertion", "act", seed, (80, (50, 56)[seed], 20))
        write_result(tmp_path, "peg_insertion", "interact", seed, (80, 50, 20))  # contact 50 against 53: within
        write_result(tmp_path, "slot_insertion", "act", seed, (100, (10, 40)[seed]))  # 30 apart: a third seed due
        write_result(tmp_path, "slot_insertion", "interact", seed, (100, 30))
    write_result(tmp_path, "transfer_cube", "act", 0, (90, 50, 40), **human)
    write_result(tmp_path, "transfer_cube", "interact", 0, (90, 50, 30), **human)
    claim = claim_section(open(train_py.write_tables(str(tmp_path))["table1"]).read())
    assert table_row(claim, "transfer_cube transfer")[1:] == ["82 ± 3 (2)", "91 ± 1 (2)", "≥, by more than the spread",
                                                              "40 (1)", "30 (1)", "below (1 seed: no spread)", "50 / 82"]
    assert table_row(claim, "peg_insertion contact")[3] == "below, within the spread"
    assert table_row(claim, "peg_insertion insert")[3] == "≥, within the spread"  # equal means: the claim's ≥ holds
    assert table_row(claim, "slot_insertion insert")[3].startswith("≥ (a third seed due")
    assert ("- Scripted demonstrations: the claim fails: InterACT is below ACT on peg_insertion contact (not decided "
            "yet: slot_insertion insert still needs 2 seeds of each policy (3 where two are more than 20 apart)).") in claim
    assert ("- Human-like demonstrations: not decided yet: transfer_cube transfer, peg_insertion contact, "
            "peg_insertion insert, slot_insertion insert still need 2 seeds of each policy (3 where two are more "
            "than 20 apart).") in claim
    assert "transfer_cube touch 60 -> 90; transfer_cube lift 42 -> 50; transfer_cube transfer 82 -> 40." in claim
    assert "peg_insertion grasp" not in claim.split("- ACT from")[1]  # only subtasks measured in both regimes
    write_result(tmp_path, "slot_insertion", "act", 2, (100, 25))  # the third seed: ACT 25 ± 15 against 30 ± 0
    claim = claim_section(open(train_py.write_tables(str(tmp_path))["table1"]).read())
    assert table_row(claim, "slot_insertion insert")[1:4] == ["25 ± 15 (3)", "30 ± 0 (2)", "≥, within the spread"]
    assert "- Scripted demonstrations: the claim fails: InterACT is below ACT on peg_insertion contact." in claim
    for seed in (0, 1):  # human-like: InterACT level or above on every coordination subtask, 2 seeds each
        for task, act, interact in (("transfer_cube", (90, 50, 40), (90, 50, 40 + seed)),
                                    ("peg_insertion", (80, 50, 20), (80, 52, 20)), ("slot_insertion", (100, 60), (100, 70))):
            write_result(tmp_path, task, "act", seed, act, **human)
            write_result(tmp_path, task, "interact", seed, interact, **human)
    claim = claim_section(open(train_py.write_tables(str(tmp_path))["table1"]).read())
    assert "- Human-like demonstrations: the claim holds." in claim


def test_the_readmes_table1_is_the_committed_claim_table():
    claim = claim_section(open(os.path.join(train_py.HERE, "results", "table1.md")).read())
    rows = [l for l in claim.splitlines() if l.startswith("| ") and not l.startswith("| task")]
    readme = open(os.path.join(train_py.HERE, "README.md")).read()
    assert len(rows) == len(train_py.COORDINATION)
    assert [r for r in rows if r not in readme] == []  # each row as results/table1.md builds it from the result files


def write_two_seeds(results, variant, **tasks):  # per task its ensembled subtasks, as two seeds that agree
    for task, ensemble in tasks.items():
        for seed in (0, 1):
            write_result(results, task, variant, seed, ensemble)


def task_cells(results):  # {(task, variant): runs} of results' scripted cells, as write_tables has a recipe's
    return {(t, v): runs for (_, t, v), runs in train_py.load_results(str(results)).items()}


def grid_decision_text(results):  # what grid.md will say of the cells in results, without drawing every table's plots
    return "\n".join(train_py.grid_decision(task_cells(results)))


def test_the_grid_rule_takes_stage_1s_best_two_and_adopts_by_the_coordination_mean(tmp_path):
    cells = functools.partial(write_two_seeds, tmp_path)
    decision = functools.partial(grid_decision_text, tmp_path)

    # the control: coordination subtasks transfer 60, contact 50, insert 10, slot insert 50: mean 42.5
    cells("strong_joint_dropout", transfer_cube=(90, 80, 60), peg_insertion=(80, 50, 10), slot_insertion=(100, 50))
    cells("no_joint_dropout", slot_insertion=(100, 90), peg_insertion=(20, 10, 10))  # best on Slot, but Peg contact falls
    cells("interact", slot_insertion=(100, 80))
    cells("decoder_joint_dropout", slot_insertion=(100, 70))
    grid = decision()
    assert "- InterACT (own-joint dropout 0.5): slot_insertion insert 50; 60, 50, 10, 50: mean 42.5" in grid
    assert "- InterACT (no own-joint dropout): slot_insertion insert 90; ruled out, peg_insertion contact below the control's" in grid
    assert "- InterACT (0.5, 1 CLS token a segment): slot_insertion: needs 2 seeds" in grid
    assert "Not decided: stage 1 is not complete." in grid
    cells("one_cls", slot_insertion=(100, 60))  # stage 1 complete: 0.2 and the decoder-only scope go on, 1 CLS stays
    grid = decision()
    assert "- InterACT (0.5, 1 CLS token a segment): slot_insertion insert 60; left at stage 1" in grid
    assert "- InterACT (own-joint dropout 0.2, the preset's): slot_insertion insert 80; needs 2 seeds on transfer_cube, peg_insertion" in grid
    assert ("Not decided: stage 2 needs more seeds of InterACT (own-joint dropout 0.2, the preset's), InterACT (0.5, an arm hidden "
            "from its own decoder only) (the lines above say where).") in grid
    cells("interact", transfer_cube=(90, 80, 70), peg_insertion=(80, 50, 10))  # mean 52.5
    # the best mean (100, 20, 60, 70: 62.5), but its contact is 30 below the control's, beyond the spread (binomial: 6.7)
    cells("decoder_joint_dropout", transfer_cube=(100, 100, 100), peg_insertion=(80, 20, 60))
    grid = decision()
    assert ("- InterACT (0.5, an arm hidden from its own decoder only): slot_insertion insert 70; ruled out, peg_insertion "
            "contact below the control's; 100, 20, 60, 70: mean 62.5") in grid
    # the next takes its place
    assert "Not decided: stage 2 needs more seeds of InterACT (0.5, 1 CLS token a segment) (the lines above say where)." in grid
    cells("one_cls", transfer_cube=(90, 80, 60), peg_insertion=(80, 50, 10))  # 60, 50, 10, 60: mean 45
    assert "Adopted by the rule: InterACT (own-joint dropout 0.2, the preset's) (mean 52.5)." in decision()
    # two seeds 30 points apart on Peg contact (60 and 30 around the control's 50, within the spread) are not yet a mean
    write_result(tmp_path, "peg_insertion", "one_cls", 0, (80, 60, 10))
    write_result(tmp_path, "peg_insertion", "one_cls", 1, (80, 30, 10))
    grid = decision()
    assert ("- InterACT (0.5, 1 CLS token a segment): slot_insertion insert 60; needs a third seed on peg_insertion (2 seeds "
            "more than 20 points apart)") in grid
    assert "Not decided: stage 2 needs more seeds of InterACT (0.5, 1 CLS token a segment) (the lines above say where)." in grid
    write_result(tmp_path, "peg_insertion", "one_cls", 2, (80, 90, 10))  # contact 60: 60, 60, 10, 60
    assert "- InterACT (0.5, 1 CLS token a segment): slot_insertion insert 60; 60, 60, 10, 60: mean 47.5" in decision()
    assert "Adopted by the rule: InterACT (own-joint dropout 0.2, the preset's) (mean 52.5)." in decision()
    grid_md = open(train_py.write_tables(str(tmp_path))["grid"]).read()
    assert decision() in grid_md  # grid.md ends with it
    assert "- InterACT (own-joint dropout 0.2, the preset's), transfer_cube: touch 90 against 90" in grid_md  # vs the control
    # Table 1's cells of another regime (the grid's control and the model it adopted) are no grid of that regime's
    write_result(tmp_path, "slot_insertion", "interact", 0, (100, 50), demonstrator="human")
    write_result(tmp_path, "slot_insertion", "strong_joint_dropout", 0, (100, 40), demonstrator="human")
    grid_md = open(train_py.write_tables(str(tmp_path))["grid"]).read()
    assert "## Scripted demonstrations" in grid_md and "## Human-like" not in grid_md
    write_result(tmp_path, "slot_insertion", "one_cls", 0, (100, 40), demonstrator="human")  # a variant of its own
    assert "## Human-like" in open(train_py.write_tables(str(tmp_path))["grid"]).read()


def test_the_grid_rule_keeps_the_control_where_no_finalist_beats_it(tmp_path):
    write_two_seeds(tmp_path, "strong_joint_dropout", transfer_cube=(90, 80, 60), peg_insertion=(80, 50, 10),
                    slot_insertion=(100, 50))  # mean 42.5
    write_two_seeds(tmp_path, "no_joint_dropout", slot_insertion=(100, 90), peg_insertion=(20, 10, 10))  # out: Peg contact
    write_two_seeds(tmp_path, "interact", slot_insertion=(100, 50), transfer_cube=(90, 80, 60),
                    peg_insertion=(80, 46, 10))
    write_two_seeds(tmp_path, "decoder_joint_dropout", slot_insertion=(100, 45), transfer_cube=(90, 80, 60),
                    peg_insertion=(80, 50, 10))
    write_two_seeds(tmp_path, "one_cls", slot_insertion=(100, 44))  # the worst insert of stage 1: left there
    grid = grid_decision_text(tmp_path)
    assert "- InterACT (own-joint dropout 0.2, the preset's): slot_insertion insert 50; 60, 46, 10, 50: mean 41.5" in grid
    assert "- InterACT (0.5, an arm hidden from its own decoder only): slot_insertion insert 45; 60, 50, 10, 45: mean 41.2" in grid
    assert "- InterACT (0.5, 1 CLS token a segment): slot_insertion insert 44; left at stage 1" in grid
    assert grid.rstrip().endswith("Kept by the rule: InterACT (own-joint dropout 0.5), the control (mean 42.5)."), grid


def test_table2_and_the_grid_compare_no_cells_trained_apart_from_the_full_model_or_control(tmp_path):
    control = {"own_joint_dropout": 0.5, "own_joint_dropout_scope": "everywhere", "n_cls_arm": 7}
    earlier = {"own_joint_dropout": 0.5, "n_cls_arm": 7}  # a file from before the scope existed records none
    for seed in (0, 1):
        write_result(tmp_path, "slot_insertion", "strong_joint_dropout", seed, (100, 50), config=control)
        write_result(tmp_path, "slot_insertion", "no_joint_dropout", seed, (100, 90),  # the scope is moot at rate 0
                     config={**earlier, "own_joint_dropout": 0.0})
        write_result(tmp_path, "slot_insertion", "one_cls", seed, (100, 20), config={**earlier, "n_cls_arm": 1})
    verdicts = "\n".join(train_py.ablation_verdicts(task_cells(tmp_path), ["slot_insertion"], train_py.GRID, "the control"))
    assert "- InterACT (no own-joint dropout), slot_insertion: lift 100 against 100" in verdicts
    assert ("- InterACT (0.5, 1 CLS token a segment), slot_insertion: not compared, its cells and the control's were "
            "trained apart in own_joint_dropout_scope: rerun the older") in verdicts  # n_cls_arm is its own field
    grid = grid_decision_text(tmp_path)
    assert "ruled out" not in grid.split("(0.5, 1 CLS token a segment)")[1]  # 30 points below, yet not compared
    assert ("- InterACT (0.5, 1 CLS token a segment): slot_insertion insert 20; trained apart from the control, so not compared, "
            "on slot_insertion (own_joint_dropout_scope)") in grid
    assert "Not decided: InterACT (0.5, 1 CLS token a segment) and the control were trained apart" in grid
    for seed in (0, 1):  # the control's form: now it is compared, and falls
        write_result(tmp_path, "slot_insertion", "one_cls", seed, (100, 20), config={**control, "n_cls_arm": 1})
    grid = grid_decision_text(tmp_path)
    assert "- InterACT (0.5, 1 CLS token a segment): slot_insertion insert 20; ruled out, slot_insertion insert below the control's" in grid
    for seed in (0, 1):  # 1 CLS token falls on Peg Insertion too, where the control has one seed: not yet ruled out there
        write_result(tmp_path, "peg_insertion", "one_cls", seed, (60, 10, 0), config={**control, "n_cls_arm": 1})
    write_result(tmp_path, "peg_insertion", "strong_joint_dropout", 0, (60, 50, 5), config=control)
    grid = grid_decision_text(tmp_path)
    assert ("- InterACT (0.5, 1 CLS token a segment): slot_insertion insert 20; not yet compared on peg_insertion, where "
            "the control has fewer than 2 seeds") in grid
    assert "Not decided: the control needs 2 seeds on peg_insertion to be set against the variants there." in grid
    write_result(tmp_path, "peg_insertion", "strong_joint_dropout", 1, (60, 50, 5), config=control)
    assert ("slot_insertion insert 20; ruled out, peg_insertion contact, peg_insertion insert, slot_insertion insert "
            "below the control's") in grid_decision_text(tmp_path)
    write_result(tmp_path, "slot_insertion", "strong_joint_dropout", 1, (100, 50), config=earlier)  # seeds of the full model apart
    verdicts = "\n".join(train_py.ablation_verdicts(task_cells(tmp_path), ["slot_insertion"], train_py.GRID, "the control"))
    assert ("- InterACT (no own-joint dropout), slot_insertion: not compared, its cells and the control's were trained "
            "apart in own_joint_dropout_scope") in verdicts  # moot for the variant's runs, not among the control's
    one = tmp_path / "one"  # a single seed of the control: the lasting reason, trained apart, is the one given
    write_result(one, "slot_insertion", "strong_joint_dropout", 0, (100, 50), config=control)
    for seed in (0, 1):
        write_result(one, "slot_insertion", "one_cls", seed, (100, 20), config={**earlier, "n_cls_arm": 1})
    verdicts = "\n".join(train_py.ablation_verdicts(task_cells(one), ["slot_insertion"], train_py.GRID, "the control"))
    assert "(0.5, 1 CLS token a segment), slot_insertion: not compared" in verdicts and "needs 2 seeds" not in verdicts


def test_experiment_resumes_after_a_kill_and_refuses_a_result_of_other_settings(tmp_path, monkeypatch):
    results, out = str(tmp_path / "results"), str(tmp_path / "runs")
    monkeypatch.setattr(train_py, "fast_bf16", lambda: False)  # auto is fp32, as in the cells written here
    write_result(results, "transfer_cube", "act", 0, (1, 2, 3), steps=3, demos=2, eval_episodes=1,
                 preset="tiny", sim_version=sim_aloha.TASK_VERSIONS["transfer_cube"])  # finished, maybe elsewhere
    calls, real_evaluate = [], train_py.evaluate

    def killed_in_eval(*args, **kw):
        raise KeyboardInterrupt  # the run is killed after training, before the cell's result

    monkeypatch.setattr(train_py, "evaluate", killed_in_eval)
    common = dict(tasks=("transfer_cube",), seeds=(0,), results=results, out=out, demos=2, eval_episodes=1, smoke=True)
    with pytest.raises(KeyboardInterrupt):
        train_py.experiment(variants=("act", "interact"), steps=3, **common)
    path = train_py.result_path(results, "cpu", "transfer_cube", "interact", 0)
    assert not os.path.exists(path)
    log = os.path.join(out, "experiment_smoke", "cpu", train_py.task_dir("transfer_cube"), "interact", "seed0", "log.jsonl")
    trained = open(log).read()
    monkeypatch.setattr(train_py, "evaluate", lambda *a, **kw: calls.append(a) or real_evaluate(*a, **kw))
    train_py.experiment(variants=("act", "interact"), steps=3, **common)
    assert json.load(open(train_py.result_path(results, "cpu", "transfer_cube", "act", 0)))["success"]["ensemble"] == \
        {"touch": 1, "lift": 2, "transfer": 3}  # the finished cell was left alone
    r = json.load(open(path))
    assert r["steps"] == 3 and set(r["success"]) == {"ensemble", "chunk"} and len(calls) == 2
    assert (r["recipe"], r["variant"], r["training"]["lr_schedule"]) == ("cpu", "interact", "cosine")
    assert open(log).read() == trained  # resumed from the checkpoint: no step trained again
    assert {e["seed"] for e in r["per_episode"]["ensemble"]} == {train_py.EVAL_SEED_OFFSET}
    kept = open(path).read()
    with pytest.raises(train_py.CommandError, match=r"made with \{'steps': 3\}, this run asks for \{'steps': 4\}; --redo"):
        train_py.experiment(variants=("interact",), steps=4, **common)
    monkeypatch.setattr(train_py, "fast_bf16", lambda: True)  # a machine where auto means bf16: another cell
    with pytest.raises(train_py.CommandError, match=r"made with \{'precision': 'fp32'\}, this run asks for "
                       r"\{'precision': 'bf16'\}; --precision fp32 matches"):
        train_py.experiment(variants=("interact",), steps=3, **common)
    monkeypatch.setattr(train_py, "fast_bf16", lambda: False)
    assert open(path).read() == kept  # nothing lost
    train_py.experiment(variants=("interact",), steps=4, redo=True, **common)  # 3 steps are not 4: trained on from 3
    assert [json.loads(line)["step"] for line in open(log)] == [1, 2, 3, 4]
    assert (json.load(open(path))["steps"], json.load(open(path))["trained_from_step"]) == (4, 3)
    train_py.experiment(variants=("act",), steps=2, recipe="paper", **common)  # another recipe: another cell, place
    r = json.load(open(train_py.result_path(results, "paper", "transfer_cube", "act", 0)))
    assert (r["recipe"], r["training"]["lr_schedule"], r["config"]["own_joint_dropout"]) == ("paper", "constant", 0.0)
    with pytest.raises(train_py.CommandError, match="unknown recipe 'fast'"):
        train_py.experiment(variants=("act",), steps=2, recipe="fast", **common)


def test_a_result_of_the_same_variant_name_but_another_model_is_not_the_cell(tmp_path):
    # a preset changed since the cell ran (an adopted own-joint dropout rate): the old result is not skipped as
    # finished, and nothing is replaced without --redo; ACT's cells do not read the InterACT-only fields
    wanted = {"steps": 100, "demos": 50}
    path = train_py.result_path(str(tmp_path), "cpu", "slot_insertion", "interact", 0)
    model = lambda policy, **fields: (policy, InterACTConfig.preset("cpu", **fields).to_dict())
    write_result(tmp_path, "slot_insertion", "interact", 0, (100, 50), config=model("interact", own_joint_dropout=0.5)[1])
    assert train_py.finished(path, wanted, model=model("interact", own_joint_dropout=0.5))
    with pytest.raises(train_py.CommandError, match=r"made with \{'config': \{'own_joint_dropout': 0.5\}\}, this run "
                       r"asks for \{'config': \{'own_joint_dropout': 0.2\}\}; --redo replaces it"):
        train_py.finished(path, wanted, model=model("interact", own_joint_dropout=0.2))
    assert not train_py.finished(path, wanted, redo=True, model=model("interact", own_joint_dropout=0.2))  # redone
    assert train_py.finished(path, wanted, model=model("act", own_joint_dropout=0.2))  # ACT ignores the rate
    with pytest.raises(train_py.CommandError, match=r"'config': \{'d_model': 128\}"):  # but not the width
        train_py.finished(path, wanted, model=model("act", own_joint_dropout=0.2, d_model=64))
    old = {k: v for k, v in model("interact", own_joint_dropout=0.5)[1].items() if k != "own_joint_dropout_scope"}
    write_result(tmp_path, "slot_insertion", "interact", 0, (100, 50), config=old)  # before the scope was recorded
    with pytest.raises(train_py.CommandError, match=r"\{'config': \{'own_joint_dropout_scope': None\}\}"):
        train_py.finished(path, wanted, model=model("interact", own_joint_dropout=0.5))
    write_result(tmp_path, "slot_insertion", "interact", 0, (100, 50), config={**old, "own_joint_dropout": 0.0})
    assert train_py.finished(path, wanted, model=model("interact", own_joint_dropout=0.0))  # no dropout: scope moot
    with pytest.raises(train_py.CommandError, match=r"made with \{'config': \{'own_joint_dropout': 0.0\}\}, this"):
        train_py.finished(path, wanted, model=model("interact", own_joint_dropout=0.2))  # the rate alone, not the scope
    write_result(tmp_path, "slot_insertion", "interact", 0, (100, 50))  # no config recorded: taken as this model's
    assert train_py.finished(path, wanted, model=model("interact", own_joint_dropout=0.2))


def test_the_two_regimes_train_on_their_own_demonstrations_and_never_take_each_others_cells(tmp_path, monkeypatch):
    results, out = str(tmp_path / "results"), str(tmp_path / "runs")
    monkeypatch.setattr(train_py, "fast_bf16", lambda: False)
    write_result(results, "transfer_cube", "act", 0, (1, 2, 3), steps=3, demos=2, eval_episodes=1, preset="tiny",
                 sim_version=sim_aloha.TASK_VERSIONS["transfer_cube"])  # a finished scripted cell
    common = dict(tasks=("transfer_cube",), variants=("act",), seeds=(0,), steps=3, results=results, out=out, demos=2,
                  eval_episodes=1, smoke=True)
    rollouts = []
    real_evaluate = train_py.evaluate
    monkeypatch.setattr(train_py, "evaluate", lambda *a, **kw: rollouts.append(kw["episode_len"]) or real_evaluate(*a, **kw))
    train_py.experiment(demonstrator="human", **common)  # the scripted cell is not this regime's: trained here
    r = json.load(open(train_py.result_path(results, "cpu", "transfer_cube", "act", 0, "human")))
    assert r["demonstrator"] == "human" and r["success"]["ensemble"] != {"touch": 1, "lift": 2, "transfer": 3}
    assert rollouts == [60, 60]  # the smoke run's short rollouts, in both modes
    manifest = json.load(open(os.path.join(out, "data", train_py.task_dir("transfer_cube", True, "human"), "collect.json")))
    assert (manifest["demonstrator"], manifest["episode_len"]) == ("human", sim_aloha.HUMAN_EPISODE_LEN)
    train_py.experiment(demonstrator="scripted", **common)  # its own cell exists: nothing trained
    assert len(rollouts) == 2
    tables = open(os.path.join(results, "table1.md")).read()
    scripted, human = tables.split("## Human-like demonstrations (sim_aloha.HumanDemonstrator:")  # the class named as spelt
    assert "## Scripted demonstrations" in scripted and table_row(scripted, "ACT, ours")[1] == "1 (1, fp32)"
    assert table_row(human, "ACT, ours")[1] != "1 (1, fp32)"
    with pytest.raises(train_py.CommandError, match="demonstrator must be one of"):
        train_py.experiment(demonstrator="teleop", **common)
    moved = train_py.result_path(results, "cpu", "peg_insertion", "act", 0, "human")  # a scripted cell misplaced
    os.makedirs(os.path.dirname(moved))
    shutil.copy(train_py.result_path(results, "cpu", "transfer_cube", "act", 0), moved)
    with pytest.raises(train_py.CommandError, match="holds a cell of scripted demonstrations, in the human ones' place"):
        train_py.write_tables(results)


def test_demonstration_statistics_tell_the_regimes_apart(tmp_path, monkeypatch):
    demo_stats = tool("demo_stats")
    monkeypatch.setattr(demo_stats, "fit", lambda x, y, seed, steps=1500, f=demo_stats.fit: f(x, y, seed, 200))
    assert demo_stats.r_squared([1, 2, 3, 4], [3, 5, 7, 9]) == pytest.approx(1.0) and demo_stats.r_squared([1, 1], [2, 3]) == 0
    result = demo_stats.main(["--episodes", "6", "--tasks", "transfer_cube", "--out", str(tmp_path / "d.json")])
    scripted, human = (result["tasks"]["transfer_cube"][k] for k in ("scripted", "human"))
    assert scripted["gripper_events"]["left"]["close"][1] == 0 and human["gripper_events"]["left"]["close"][1] > 5
    left_in = human["triggered"]["left in"]
    assert left_in["trigger"] == "cube_at_meet" and left_in["r2_on_trigger"] > left_in["r2_on_own_clock"]
    assert all(0 <= v <= 1 for row in (scripted, human) for arm in row["probe"].values() for v in arm.values())
    assert json.load(open(tmp_path / "d.json"))["tasks"]["transfer_cube"]["human"]["triggered"] == human["triggered"]


def test_each_variant_trains_its_model_a_plain_experiment_writes_under_runs_and_the_committed_cells_hold(
        tmp_path, monkeypatch):
    built = {}
    monkeypatch.setattr(train_py, "train", lambda data, **kw: built.setdefault(kw["out"], kw) and "ckpt")
    evaluated = {"seeds": [0], "success": {"lift": 0, "insert": 0}, "per_episode": []}
    monkeypatch.setattr(train_py, "evaluate", lambda *a, **kw: evaluated)
    monkeypatch.setattr(train_py, "load_checkpoint", lambda path: {"step": 0, "config": {}, "training": {}})
    train_py.experiment(tasks=("slot_insertion",), variants=tuple(train_py.VARIANTS), steps=1, results=str(tmp_path / "r"),
                        out=str(tmp_path), demos=2, eval_episodes=1, smoke=True)
    trained = {}
    for variant, (policy, overrides) in train_py.VARIANTS.items():
        kw = trained[variant] = next(v for k, v in built.items() if os.sep + variant + os.sep in k)
        assert kw["policy_name"] == policy and kw["recipe"] == "cpu" and kw["overrides"] == overrides, variant
    for variant, fields in [("no_joint_dropout", {"own_joint_dropout": 0.0}), ("no_cls", {"cls_to_decoder": False}),
                            ("no_sync", {"sync_block": False}), ("no_cross_segment", {"cross_segment": False})]:
        assert trained[variant]["overrides"] == fields  # known answers, not the table's
    asked = []
    monkeypatch.setattr(train_py, "experiment", lambda *a: asked.append(a) or {})
    train_py.main(["experiment"])
    tasks, variants, seeds, steps, recipe, results, out, demos, eval_episodes, smoke = asked[0][:10]
    assert results == os.path.join("runs", "results") and (recipe, smoke) == ("cpu", False)
    # `experiment --results results` continues the committed cells of both regimes: each finished for the defaults,
    # one precision a regime and task
    committed = sorted(p for recipe in train_py.RECIPES for demonstrator in sim_aloha.DEMONSTRATORS
                       for p in glob.glob(train_py.result_path(os.path.join(train_py.HERE, "results"), recipe,
                                                               "*", "*", "*", demonstrator)))
    assert len(committed) >= 4
    precisions = {}
    for path in committed:
        with open(path) as f:
            assert json.load(f)["demonstrator"] in sim_aloha.DEMONSTRATORS, path  # each file says its regime itself
        r = train_py.read_result(path)
        assert r["variant"] in train_py.VARIANTS and path == train_py.result_path(
            os.path.join(train_py.HERE, "results"), r["recipe"], r["task"], r["variant"], r["seed"], r["demonstrator"])
        wanted = {"steps": steps, "demos": demos, "eval_episodes": eval_episodes, "preset": "cpu", "recipe": r["recipe"],
                  "sim_version": sim_aloha.TASK_VERSIONS[r["task"]], "precision": r["precision"]}
        # the model a cell trained is the cpu preset with its variant's fields (VARIANTS): a cell whose setting the
        # preset no longer is (an adopted change) must move to a variant that names it, or, as Table 2's ablations
        # of an earlier own-joint dropout, wait for their rerun, which a plain run then refuses to skip
        try:
            assert train_py.finished(path, wanted, model=train_py.variant_model(r["variant"])), path
        except train_py.CommandError as e:
            assert r["variant"] in train_py.TABLE2[1:] and "{'config': {'own_joint_dropout" in str(e), (path, e)
        precisions.setdefault((r["recipe"], r["demonstrator"], r["task"]), set()).add(r["precision"])
    assert all(len(p) == 1 for p in precisions.values()), precisions


def test_smoke_run_end_to_end(tmp_path):
    proc = subprocess.run([sys.executable, "train.py", "--smoke", "--out", str(tmp_path)], capture_output=True,
                          text=True, timeout=600, cwd=os.path.dirname(os.path.abspath(__file__)))
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("act", "interact"):  # the main job is Table 1's Transfer Cube cells of seed 0
        r = json.load(open(train_py.result_path(str(tmp_path / "results_smoke"), "cpu", "transfer_cube", name, 0)))
        assert set(r["success"]["chunk"]) == {"touch", "lift", "transfer"} and r["preset"] == "tiny"
        assert os.path.exists(tmp_path / "experiment_smoke" / "cpu" / train_py.task_dir("transfer_cube") / name / "seed0" / "checkpoint.pt")
    assert "InterACT, temporal ensemble" in proc.stdout and "transfer" in proc.stdout


def test_ddp_two_processes_gloo(tmp_path, demo_dir):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
                           "train.py", "train", "--data", demo_dir, "--steps", "2",
                           "--out", str(tmp_path / "ddp")], capture_output=True, text=True, timeout=600, env=env,
                          cwd=os.path.dirname(os.path.abspath(__file__)))
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = torch.load(tmp_path / "ddp" / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 2 and not any(k.startswith("module.") for k in ckpt["model"])
    assert "batch 8 x 2" in proc.stdout  # two ranks


def test_readme_python_blocks_run_and_its_commands_parse(tmp_path, monkeypatch):
    text = open(os.path.join(train_py.HERE, "README.md")).read()
    blocks = re.findall(r"^```(\w*)\n(.*?)^```$", text, re.S | re.M)  # (language, body), fences paired in order
    python = [body for language, body in blocks if language == "python"]
    assert python, "README.md has no ```python block"
    monkeypatch.chdir(tmp_path)  # a block that writes files writes them here
    for i, block in enumerate(python):
        exec(compile(block, f"README.md, python block {i + 1}", "exec"), {})
    lines = [l.split("#")[0].strip() for language, body in blocks if not language for l in body.splitlines()]
    commands = [l for l in lines if l.startswith("python train.py")]
    assert len(commands) >= 8
    for line in commands:  # every flag a command of the manual names exists (optional ones in [...] too)
        words = re.sub(r"[\[\]|]", " ", line).replace("\\", " ").split()[2:]
        words = [w for w in words if w != "..."]
        train_py.parse_args(words)


# ---------------------------------------------------------------------------------------------------
# LeRobot datasets (recordings.py): with PyAV and pyarrow installed; skipped, saying so, without them
def lerobot_episodes(n=2, t=24, size=(24, 32)):
    """Episodes whose frame t is a gray level of 8 t with a bright square: a frame read at the wrong time is off by 8."""
    g = np.random.default_rng(0)
    out = []
    for e in range(n):
        frames = np.zeros((t + e, *size, 3), np.uint8) + (8 * np.arange(t + e, dtype=np.uint8))[:, None, None, None]
        frames[:, 4:12, 4:12] = 250
        out.append({"observations/qpos": g.normal(size=(t + e, 14)).astype(np.float32),
                    "action": g.normal(size=(t + e, 14)).astype(np.float32), "observations/images/top": frames})
    return out


def write_lerobot(root, episodes, version="v3.0"):
    pytest.importorskip("av", reason="PyAV is optional: LeRobot datasets need it")
    pytest.importorskip("pyarrow", reason="pyarrow is optional: LeRobot datasets need it")
    writer = recordings.LeRobotWriter(str(root), "Do the task.", ["top"], episodes[0]["observations/images/top"].shape[1:3],
                                      version=version)
    for episode in episodes:
        writer.add(episode)
    writer.close()
    return str(root)


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_lerobot_round_trip_reads_back_and_trains(tmp_path, version):
    episodes = lerobot_episodes()
    root = write_lerobot(tmp_path / "ds", episodes, version)
    assert json.load(open(os.path.join(root, "meta", "info.json")))["codebase_version"] == version
    data = recordings.EpisodeData(root, ("top",))
    assert len(data.episodes) == 2 and list(data.lengths) == [24, 25]
    for e, episode in enumerate(episodes):
        assert np.array_equal(data.qpos[e], episode["observations/qpos"]) and np.array_equal(data.actions[e], episode["action"])
        for t in (0, 7, len(episode["action"]) - 1):  # each frame within the codec's error, and not its neighbour's
            error = np.abs(data.frame(e, "top", t).astype(int) - episode["observations/images/top"][t]).mean()
            assert error < 3, (e, t, error)
    files = data.episodes[0].files  # shared by the episodes, at most `limit` files open
    files.limit = 1
    for e in (0, 1, 0):
        assert np.abs(data.frame(e, "top", 3).astype(int) - episodes[e]["observations/images/top"][3]).mean() < 3
        assert len(files.open) == 1
    every = np.concatenate([ep["observations/qpos"] for ep in episodes])  # the dataset's own statistics
    np.testing.assert_allclose(data.stats["qpos_mean"], every.mean(0), atol=1e-5)
    np.testing.assert_allclose(data.stats["qpos_std"], every.std(0), atol=1e-5)
    ckpt = train_py.train(root, policy_name="act", out=str(tmp_path / "run"), steps=2, preset="tiny")
    assert train_py.load_checkpoint(ckpt)["step"] == 2


def test_lerobot_statistics_are_lerobots_per_episode_and_aggregated(tmp_path):
    episodes = lerobot_episodes()  # 24 and 25 frames
    import pyarrow.parquet as pq
    numeric = {"observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index",
               "next.done"}
    root = write_lerobot(tmp_path / "v3", episodes)
    rows = pq.read_table(os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")).to_pylist()
    for e, episode in enumerate(episodes):  # each episode's own, as columns "stats/<feature>/<stat>"
        qpos, frames = episode["observations/qpos"].astype(np.float64), episode["observations/images/top"]
        assert {c.split("/")[1] for c in rows[e] if c.startswith("stats/")} == numeric | {"observation.images.top"}
        direct = {"min": qpos.min(0), "max": qpos.max(0), "mean": qpos.mean(0), "std": qpos.std(0),
                  **{f"q{round(100 * q):02d}": np.quantile(qpos, q, axis=0) for q in (0.01, 0.1, 0.5, 0.9, 0.99)}}
        for stat, value in direct.items():
            np.testing.assert_allclose(rows[e][f"stats/observation.state/{stat}"], value, rtol=1e-12)
        assert rows[e]["stats/observation.state/count"] == [len(qpos)] and rows[e]["stats/index/min"] == [24.0 * e]
        pixels = frames.reshape(-1, 3) / 255  # under 100 frames LeRobot samples them all
        np.testing.assert_allclose(np.array(rows[e]["stats/observation.images.top/mean"]), pixels.mean(0).reshape(3, 1, 1))
        np.testing.assert_allclose(np.array(rows[e]["stats/observation.images.top/q99"]).ravel(), np.quantile(pixels, 0.99, 0))
        assert rows[e]["stats/observation.images.top/count"] == [len(frames)]
    stats = json.load(open(os.path.join(root, "meta", "stats.json")))  # the episodes' aggregated, as LeRobot's
    assert set(stats) == numeric | {"observation.images.top"}
    assert all(set(f) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"} for f in stats.values())
    qpos = [ep["observations/qpos"].astype(np.float64) for ep in episodes]
    every = np.concatenate(qpos)
    np.testing.assert_allclose(stats["observation.state"]["std"], every.std(0), rtol=1e-9)  # pooled exactly
    np.testing.assert_allclose(stats["observation.state"]["q50"],  # each quantile: the count-weighted mean
                               (24 * np.median(qpos[0], 0) + 25 * np.median(qpos[1], 0)) / 49, rtol=1e-12)
    assert stats["observation.state"]["count"] == [49] and stats["observation.images.top"]["count"] == [49]
    root = write_lerobot(tmp_path / "v21", episodes, version="v2.1")  # v2.1: per episode in a file of its own
    assert not os.path.exists(os.path.join(root, "meta", "stats.json"))
    path = os.path.join(root, "meta", "episodes_stats.jsonl")
    lines = [json.loads(line) for line in open(path)]
    assert [line["episode_index"] for line in lines] == [0, 1]
    assert set(lines[1]["stats"]["observation.state"]) == {"min", "max", "mean", "std", "count"}  # lerobot 0.3's
    np.testing.assert_allclose(lines[1]["stats"]["observation.state"]["mean"], qpos[1].mean(0), rtol=1e-12)
    for line in lines:  # training normalises by their aggregate
        line["stats"]["observation.state"]["mean"] = (np.array(line["stats"]["observation.state"]["mean"]) + 5).tolist()
    open(path, "w").writelines(json.dumps(line) + "\n" for line in lines)
    np.testing.assert_allclose(recordings.EpisodeData(root, ("top",)).stats["qpos_mean"], every.mean(0) + 5, atol=1e-5)


def test_the_lerobot_library_resumes_reopens_and_normalises_a_dataset_written_here(tmp_path):
    lerobot = pytest.importorskip("lerobot", reason="the LeRobot library is optional (lerobot 0.6 needs Python >= 3.12)")
    version = "v2.1" if tuple(int(x) for x in lerobot.__version__.split(".")[:2]) < (0, 4) else "v3.0"  # its format
    tool("lerobot_check").main(["--version", version, "--out", str(tmp_path / "ds"), "--json", str(tmp_path / "r.json")])
    report = json.load(open(tmp_path / "r.json"))
    if version == "v2.1":  # lerobot 0.3 opens it, its statistics aggregated from episodes_stats.jsonl
        assert (report["reopened_episodes"], report["frames"]) == (2, 24 + 25) and report["states_equal"]
        assert report["stats_equal"] and report["frames_mean_abs_difference"] < 3
        return
    assert (report["reopened_episodes"], report["frames"]) == (4, 24 + 25 + 20 + 20)  # 2 more by LeRobot's writer
    assert report["states_equal"] and report["quantiles_normalised"]
    ours = recordings.EpisodeData(str(tmp_path / "ds"), ("top",))  # and this project's reader reads LeRobot's
    assert list(ours.lengths) == [24, 25, 20, 20] and np.array_equal(ours.qpos[3], np.ones((20, 14), np.float32))


def test_collect_writes_a_lerobot_v3_dataset_that_trains(tmp_path, capsys):
    pa = pytest.importorskip("pyarrow", reason="pyarrow is optional: LeRobot datasets need it")
    pytest.importorskip("av", reason="PyAV is optional: LeRobot datasets need it")
    import pyarrow.parquet as pq
    root = str(tmp_path / "ds")
    train_py.main(["collect", "--task", "transfer_cube", "--episodes", "2", "--out", root, "--format", "lerobot",
                   "--image-size", "24", "32"])
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    assert (info["codebase_version"], info["fps"], info["total_episodes"], info["total_frames"]) == ("v3.0", 50, 2, 800)
    assert info["splits"] == {"train": "0:2"} and info["features"]["observation.images.top"]["info"]["video.codec"] == "av1"
    assert all(info["features"][key]["shape"] == [1] for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"))
    episodes = pq.read_table(os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")).to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(0, 400), (400, 800)]
    assert episodes[1]["videos/observation.images.top/from_timestamp"] == pytest.approx(8.0)  # 400 frames at 50 fps
    tasks = pq.read_table(os.path.join(root, "meta", "tasks.parquet"))
    assert tasks.column("task").to_pylist() == [train_py.TASK_DESCRIPTIONS["transfer_cube"]]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # LeRobot reads it with pandas
    data = pq.read_table(os.path.join(root, "data", "chunk-000", "file-000.parquet"))
    assert data.schema.field("observation.state").type == pa.list_(pa.float32(), 14)
    train_py.main(["train", "--data", root, "--cameras", "top", "--preset", "tiny", "--steps", "2", "--out", str(tmp_path / "r")])
    assert "steps 0..2" in capsys.readouterr().out
    # the dataset is written whole: not into a directory that has one
    assert "is not empty" in cli_error(["collect", "--task", "transfer_cube", "--episodes", "2", "--out", root,
                                        "--format", "lerobot"], capsys)


def test_lerobot_image_features_read_back_exactly_each_from_its_row_group(tmp_path, monkeypatch):
    episodes = lerobot_episodes(n=2, t=6)
    root = write_lerobot(tmp_path / "ds", episodes)
    import pyarrow as pa
    import pyarrow.parquet as pq
    shutil.rmtree(os.path.join(root, "videos"))  # the frames as PNG bytes in the data file instead
    path = os.path.join(root, "data", "chunk-000", "file-000.parquet")
    frames = [f for episode in episodes for f in episode["observations/images/top"]]  # 6 + 7 rows
    image = pytest.importorskip("PIL.Image", reason="Pillow (matplotlib's) writes the PNG frames of this test")

    def png(frame):
        buf = io.BytesIO()
        image.fromarray(frame).save(buf, format="PNG")
        return buf.getvalue()
    png = [{"bytes": png(f), "path": f"frame_{i:06d}.png"} for i, f in enumerate(frames)]
    pq.write_table(pq.read_table(path).append_column("observation.images.top", pa.array(png)), path, row_group_size=4)
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    info["features"]["observation.images.top"] = {"dtype": "image", "shape": [3, 24, 32], "names": ["channels", "height", "width"]}
    json.dump(info, open(os.path.join(root, "meta", "info.json"), "w"))
    data = recordings.EpisodeData(root, ("top",))
    monkeypatch.setattr(pq, "read_table", None)  # a frame never reads the whole image column
    assert all(np.array_equal(data.frame(e, "top", t), frames[6 * e + t]) for e in (0, 1) for t in range(6 + e))
    assert list(data.episodes[1].files.open) == [path]  # the data file opened once, for both episodes
    assert data.episodes[0].shape("observations/images/top") == (6, 24, 32, 3)


def test_lerobot_bad_datasets_give_one_line_errors(tmp_path, monkeypatch, capsys):
    root = write_lerobot(tmp_path / "ds", lerobot_episodes())
    import pyarrow.parquet as pq
    error = lambda: cli_error(["train", "--data", root, "--preset", "tiny", "--steps", "1", "--out", str(tmp_path / "o")], capsys)
    info_path = os.path.join(root, "meta", "info.json")
    info = json.load(open(info_path))
    json.dump({**info, "codebase_version": "v2.0"}, open(info_path, "w"))
    assert "codebase_version 'v2.0' is not supported" in error()
    json.dump(info, open(info_path, "w"))
    episodes_path = os.path.join(root, "meta", "episodes", "chunk-000", "file-000.parquet")
    table = pq.read_table(episodes_path)
    rows = table.to_pylist()
    rows[1]["dataset_from_index"], rows[1]["dataset_to_index"] = 5000, 5025  # past the data file's rows
    pq.write_table(table.from_pylist(rows, schema=table.schema), episodes_path)
    assert "(episode 1): rows 5000..5025 (index) of 25 frames expected" in error()
    pq.write_table(table, episodes_path)
    monkeypatch.setitem(sys.modules, "av", None)  # import av now fails
    assert "decoded (and written) with PyAV (pip install av)" in error()
    monkeypatch.undo()
    os.remove(info_path)
    assert "has a meta/ folder but no meta/info.json" in error()
