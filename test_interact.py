"""The test suite: model (interact.py), sim (sim_aloha.py), pipeline (train.py).

Every test asserts a property that could be false; all are deterministic on a CPU.
"""
import math

import numpy as np
import pytest
import torch

from interact import (ACT, ChunkExecutor, InterACT, InterACTConfig, Policy, ResNet18, TemporalEnsembler,
                      kl_divergence, load_policy, load_torchvision_resnet18, save_policy)

torch.set_num_threads(2)


def tiny_config(**overrides):
    """The smallest config that keeps every structural feature (several blocks, sync in the middle)."""
    base = dict(d_model=32, n_heads=2, dim_feedforward=64, chunk_size=8, encoder_blocks=2, decoder_layers=2,
                sync_after=1, n_cls_arm=3, n_cls_visual=2, act_encoder_layers=2, act_decoder_layers=2,
                cvae_encoder_layers=1, latent_dim=4, image_size=(64, 64))
    return InterACTConfig(**{**base, **overrides})


def batch(cfg, b=2, seed=0, n_cam=None):
    g = torch.Generator().manual_seed(seed)
    n_cam = len(cfg.cameras) if n_cam is None else n_cam
    h, w = cfg.image_size
    qpos = torch.randn(b, cfg.state_dim, generator=g)
    images = torch.rand(b, n_cam, 3, h, w, generator=g)
    actions = torch.randn(b, cfg.chunk_size, cfg.state_dim, generator=g)
    is_pad = torch.zeros(b, cfg.chunk_size, dtype=torch.bool)
    is_pad[0, cfg.chunk_size // 2:] = True
    return qpos, images, actions, is_pad


# ---------------------------------------------------------------------------------------------------
# interact.py: configuration and shapes


def test_paper_defaults_are_appendix_c():
    cfg = InterACTConfig()
    assert (cfg.d_model, cfg.n_heads, cfg.dim_feedforward, cfg.dropout, cfg.chunk_size) == (512, 8, 3200, 0.1, 50)
    assert (cfg.encoder_blocks, cfg.decoder_layers, cfg.sync_layers) == (3, 4, 1)
    assert (cfg.n_cls_arm, cfg.n_cls_visual, cfg.latent_dim, cfg.kl_weight) == (7, 5, 32, 10.0)
    assert (cfg.lr, cfg.batch_size, cfg.state_dim, cfg.cameras) == (1e-5, 8, 14, ("top",))
    assert (cfg.act_encoder_layers, cfg.act_decoder_layers) == (4, 7)
    assert cfg.cls_to_decoder and cfg.cross_segment and cfg.sync_block
    assert InterACTConfig.preset("paper") == cfg
    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        InterACTConfig.preset("gpu")


@pytest.mark.parametrize("preset", ["paper", "cpu"])
@pytest.mark.parametrize("model_cls", [InterACT, ACT])
def test_output_shapes(preset, model_cls):
    torch.manual_seed(0)
    for cameras in [("top",), ("top", "left_wrist")]:
        cfg = InterACTConfig.preset(preset, cameras=cameras)
        model = model_cls(cfg).eval()
        for b in (1, 3):
            qpos = torch.randn(b, 14)
            images = torch.rand(b, len(cameras), 3, 64, 96)  # any size the backbone accepts
            with torch.no_grad():
                a_hat, losses = model(qpos, images)
            assert a_hat.shape == (b, cfg.chunk_size, 14) and losses == {}


# ---------------------------------------------------------------------------------------------------
# Information flow between arms (Sec. 3, Table 2 ablations)


def arm_outputs_change(cfg, change_arm):
    """Does changing one arm's joints change the OTHER arm's predicted actions?"""
    torch.manual_seed(0)
    model = InterACT(cfg).eval()
    qpos, images, _, _ = batch(cfg)
    qpos2 = qpos.clone()
    j = cfg.arm_dim
    if change_arm == 2:
        qpos2[:, j:] += 1.0
    else:
        qpos2[:, :j] += 1.0
    with torch.no_grad():
        out1, _ = model(qpos, images)
        out2, _ = model(qpos2, images)
    other = slice(0, j) if change_arm == 2 else slice(j, 2 * j)
    own = slice(j, 2 * j) if change_arm == 2 else slice(0, j)
    assert (out1[..., own] - out2[..., own]).abs().max() > 1e-4  # its own arm does react
    return (out1[..., other] - out2[..., other]).abs().max().item() > 1e-5


ABLATIONS_OFF = dict(cls_to_decoder=False, cross_segment=False, sync_block=False)


@pytest.mark.parametrize("change_arm", [1, 2])
def test_arms_independent_with_all_ablations_off(change_arm):
    assert not arm_outputs_change(tiny_config(**ABLATIONS_OFF), change_arm)


@pytest.mark.parametrize("only", ["cls_to_decoder", "cross_segment", "sync_block"])
@pytest.mark.parametrize("change_arm", [1, 2])
def test_each_component_alone_connects_the_arms(only, change_arm):
    assert arm_outputs_change(tiny_config(**{**ABLATIONS_OFF, only: True}), change_arm)


@pytest.mark.parametrize("ablations", [ABLATIONS_OFF, {}])
def test_image_reaches_both_arms(ablations):
    cfg = tiny_config(**ablations)
    torch.manual_seed(0)
    model = InterACT(cfg).eval()
    qpos, images, _, _ = batch(cfg)
    with torch.no_grad():
        out1, _ = model(qpos, images)
        out2, _ = model(qpos, images.flip(-1))
    j = cfg.arm_dim
    assert (out1[..., :j] - out2[..., :j]).abs().max() > 1e-5
    assert (out1[..., j:] - out2[..., j:]).abs().max() > 1e-5


def test_segment_wise_layer_does_not_mix_segments():
    """Without cross-segment layers the arm1 segment's encoder output ignores arm2's joints."""
    cfg = tiny_config(cross_segment=False)
    torch.manual_seed(0)
    model = InterACT(cfg).eval()
    qpos, images, _, _ = batch(cfg)
    visual, pos = model.visual(images)
    qpos2 = qpos.clone()
    qpos2[:, cfg.arm_dim:] += 1.0
    with torch.no_grad():
        e1, e2 = model.encoder(qpos, visual, pos), model.encoder(qpos2, visual, pos)
    assert torch.equal(e1["arm1"][0], e2["arm1"][0]) and torch.equal(e1["cls_arm1"][0], e2["cls_arm1"][0])
    assert not torch.equal(e1["arm2"][0], e2["arm2"][0])


# ---------------------------------------------------------------------------------------------------
# Training signal


@pytest.mark.parametrize("model_cls", [InterACT, ACT])
def test_every_parameter_gets_gradient(model_cls):
    cfg = tiny_config(dropout=0.0)
    torch.manual_seed(0)
    model = model_cls(cfg)
    _, losses = model(*batch(cfg))
    losses["loss"].backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not dead, f"parameters without gradient: {dead}"
    if model_cls is InterACT:
        assert {"encoder.cls_tokens.arm1", "encoder.cls_tokens.visual"} <= {n for n, _ in model.named_parameters()}


def test_kl_closed_form():
    mu = torch.tensor([[1.0, 2.0]])
    logvar = torch.tensor([[0.0, math.log(4.0)]])
    # KL = 1/2 sum(sigma^2 + mu^2 - 1 - log sigma^2) = 1/2 [(1 + 1 - 1 - 0) + (4 + 4 - 1 - log 4)]
    expected = 0.5 * ((1 + 1 - 1) + (4 + 4 - 1 - math.log(4.0)))
    assert kl_divergence(mu, logvar).item() == pytest.approx(expected, rel=1e-6)
    assert kl_divergence(torch.zeros(3, 5), torch.zeros(3, 5)).item() == 0.0


def test_l1_ignores_padded_steps_and_divides_by_valid_entries():
    cfg = tiny_config(dropout=0.0)
    torch.manual_seed(0)
    model = InterACT(cfg)
    qpos, images, actions, is_pad = batch(cfg)
    torch.manual_seed(1)
    a_hat, losses = model(qpos, images, actions, is_pad)
    changed = actions.clone()
    changed[is_pad] += 100.0  # only the padded steps
    torch.manual_seed(1)
    _, losses2 = model(qpos, images, changed, is_pad)
    assert losses2["l1"].item() == pytest.approx(losses["l1"].item(), rel=1e-6)
    assert losses2["kl"].item() == pytest.approx(losses["kl"].item(), rel=1e-6)  # CVAE masks them too
    valid = ~is_pad
    by_hand = (a_hat - actions).abs()[valid].mean()  # mean over valid (step, dim) entries only
    assert losses["l1"].item() == pytest.approx(by_hand.item(), rel=1e-5)
    assert losses["loss"].item() == pytest.approx(losses["l1"].item() + cfg.kl_weight * losses["kl"].item(), rel=1e-5)


@pytest.mark.parametrize("model_cls", [InterACT, ACT])
def test_one_batch_overfits(model_cls):
    cfg = tiny_config(dropout=0.0, image_size=(32, 32))
    torch.manual_seed(0)
    model = model_cls(cfg)
    data = batch(cfg, b=2)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    first = last = None
    for step in range(300):  # stops as soon as the loss is 10x down
        _, losses = model(*data)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        last = losses["loss"].item()
        first = first if first is not None else last
        if last < first / 10:
            break
    assert last < first / 10, (first, last)


# ---------------------------------------------------------------------------------------------------
# Run time: ensembling, chunk execution, policy, checkpoints


def test_temporal_ensembling_matches_hand_computation():
    ens = TemporalEnsembler(chunk_size=3, m=0.5)
    c0 = torch.tensor([[[1.0], [2.0], [3.0]]])  # (B=1, k=3, A=1) predicted at t = 0
    c1 = torch.tensor([[[10.0], [20.0], [30.0]]])  # at t = 1
    c2 = torch.tensor([[[100.0], [200.0], [300.0]]])  # at t = 2
    c3 = torch.tensor([[[1000.0], [2000.0], [3000.0]]])  # at t = 3
    w0, w1, w2 = 1.0, math.exp(-0.5), math.exp(-1.0)  # i = 0 is the oldest prediction
    assert ens.update(c0).item() == pytest.approx(1.0)
    assert ens.update(c1).item() == pytest.approx((w0 * 2 + w1 * 10) / (w0 + w1))
    assert ens.update(c2).item() == pytest.approx((w0 * 3 + w1 * 20 + w2 * 100) / (w0 + w1 + w2))
    # at t = 3, c0 no longer covers the step: c1[2], c2[1], c3[0] with c1 the oldest
    assert ens.update(c3).item() == pytest.approx((w0 * 30 + w1 * 200 + w2 * 1000) / (w0 + w1 + w2))
    ens.reset()
    assert ens.update(c3).item() == pytest.approx(1000.0)


def test_chunk_executor_runs_open_loop():
    ex = ChunkExecutor(chunk_size=4, steps=2)
    assert ex.needs_chunk()
    ex.update(torch.arange(4.0).view(1, 4, 1))
    assert [ex.next().item(), ex.next().item()] == [0.0, 1.0] and ex.needs_chunk()
    with pytest.raises(ValueError, match="steps must be in 1..chunk_size=4, got 5"):
        ChunkExecutor(4, 5)


def make_policy(mode, cfg=None, **kw):
    cfg = cfg or tiny_config()
    torch.manual_seed(0)
    stats = {"qpos_mean": np.full(14, 0.5), "qpos_std": np.full(14, 2.0),
             "action_mean": np.arange(14.0), "action_std": np.full(14, 3.0)}
    return Policy(InterACT(cfg), stats, mode=mode, **kw)


def test_policy_unnormalizes_and_executes_chunks():
    policy = make_policy("chunk", chunk_steps=3)
    cfg = policy.model.cfg
    qpos = np.linspace(-1, 1, 14)
    image = (np.arange(64 * 64 * 3) % 251).astype(np.uint8).reshape(64, 64, 3)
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


def test_policy_ensemble_first_step_is_first_action_and_std_is_clipped():
    policy = make_policy("ensemble")
    stats = {"qpos_mean": np.zeros(14), "qpos_std": np.zeros(14), "action_mean": np.zeros(14),
             "action_std": np.full(14, 1e-5)}
    clipped = Policy(InterACT(tiny_config()), stats)
    assert torch.all(clipped.qpos_std == 1e-2) and torch.all(clipped.action_std == 1e-2)
    image = np.zeros((64, 64, 3), np.uint8)
    first = policy.select_action(np.zeros(14), {"top": image})
    policy.reset()
    assert np.allclose(policy.select_action(np.zeros(14), {"top": image}), first)  # reset forgets chunks


@pytest.mark.parametrize("model_cls", [InterACT, ACT])
def test_save_load_roundtrip_weights_only(tmp_path, model_cls):
    cfg = tiny_config(cameras=("top", "angle"))
    torch.manual_seed(0)
    stats = {"qpos_mean": np.full(14, 0.3), "qpos_std": np.full(14, 1.5),
             "action_mean": np.full(14, -0.2), "action_std": np.full(14, 0.7)}
    policy = Policy(model_cls(cfg), stats).eval()
    path = tmp_path / "policy.pt"
    save_policy(path, policy)
    ckpt = torch.load(path, weights_only=True)  # no pickled objects inside
    assert ckpt["config"]["cameras"] == ("top", "angle") and ckpt["policy"] in ("interact", "act")
    loaded = load_policy(path)
    assert type(loaded.model) is model_cls and loaded.model.cfg == cfg
    qpos = np.linspace(0, 1, 14)
    images = {"top": np.full((64, 64, 3), 7, np.uint8), "angle": np.full((64, 64, 3), 200, np.uint8)}
    np.testing.assert_array_equal(policy.select_action(qpos, images), loaded.select_action(qpos, images))
    assert not list(tmp_path.glob("*.tmp*"))


def test_backbone_uses_torchvision_names(tmp_path):
    backbone = ResNet18()
    names = set(backbone.state_dict())
    for expected in ["conv1.weight", "bn1.running_var", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
                     "layer2.0.downsample.1.running_mean", "layer4.1.bn2.bias"]:
        assert expected in names
    assert len(names) == 100  # torchvision's 122 keys less fc (2) and num_batches_tracked (20)
    # a torchvision-format file (with fc and num_batches_tracked) loads, values included
    torch.manual_seed(1)
    state = {k: torch.randn_like(v) for k, v in ResNet18().state_dict().items()}
    state.update({"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000),
                  "bn1.num_batches_tracked": torch.tensor(0)})
    torch.save(state, tmp_path / "resnet18.pth")
    load_torchvision_resnet18(backbone, tmp_path / "resnet18.pth")
    assert torch.equal(backbone.state_dict()["layer3.1.conv2.weight"], state["layer3.1.conv2.weight"])


# ---------------------------------------------------------------------------------------------------
# Bad input


def test_bad_inputs_raise_naming_the_shape():
    cfg = tiny_config()
    model = InterACT(cfg).eval()
    qpos, images, actions, is_pad = batch(cfg)
    with pytest.raises(ValueError, match=r"qpos must be \(B, 14\), got \(2, 12\)"):
        model(qpos[:, :12], images)
    with pytest.raises(ValueError, match=r"images must be .*got \(2, 3, 64, 64\)"):
        model(qpos, images[:, 0])
    with pytest.raises(ValueError, match=r"images must be .*got \(2, 1, 4, 64, 64\)"):
        model(qpos, torch.rand(2, 1, 4, 64, 64))
    with pytest.raises(ValueError, match="qpos contains NaN"):
        model(qpos.index_fill(1, torch.tensor([3]), float("nan")), images)
    with pytest.raises(ValueError, match="images contains NaN"):
        model(qpos, images.index_fill(0, torch.tensor([1]), float("nan")))
    with pytest.raises(ValueError, match=r"actions must be .*got \(2, 7, 14\)"):
        model(qpos, images, actions[:, :7], is_pad)
    policy = Policy(model)
    with pytest.raises(ValueError, match=r"qpos must be \(14,\), got \(13,\)"):
        policy.select_action(np.zeros(13), {"top": np.zeros((64, 64, 3), np.uint8)})
    with pytest.raises(ValueError, match=r"images lacks cameras \['top'\]"):
        policy.select_action(np.zeros(14), {"left_wrist": np.zeros((64, 64, 3), np.uint8)})
    with pytest.raises(ValueError, match="unknown config fields"):
        InterACTConfig.from_dict({"d_model": 32, "colour": "red"})
