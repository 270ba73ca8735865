"""InterACT: Inter-dependency aware Action Chunking with hierarchical attention Transformers.

One-file reference implementation of Lee et al., CoRL 2024 ("the paper"), and of the ACT baseline it
is compared against (Zhao et al., RSS 2023). Read top to bottom, it follows the paper:

    configuration   InterACTConfig: Appendix C's hyperparameters; presets "paper", "cpu", "tiny"
    primitives      sinusoidal positions, Attention, transformer encoder and decoder layers
    backbone        ResNet18 with frozen batch norm; VisualTokens: images -> one visual segment
    Sec. 3.1        hierarchical attention encoder: segment-wise + cross-segment layers, CLS tokens (Alg. 1)
    Sec. 3.2        multi-arm decoder: two arm decoders and a synchronization block (Alg. 2)
    CVAE and loss   as in ACT (the paper's beta = 10 implies it), L1 + beta KL
    the two models  InterACT (Fig. 1) and ACT
    run time        TemporalEnsembler, ChunkExecutor, Policy (normalisation + action selection)
    checkpoints     save_policy / load_policy (plain dicts that load with weights_only=True)

Imports only torch, numpy and the standard library, so the file can be copied alone.

Shapes: B batch; k chunk size; D model width; A state/action width, 14 = two arms x J; J values per arm,
7 (6 joints + gripper); C CLS tokens of a segment; n_cam cameras; H, W image size; h, w feature map
(H/32, W/32); N = n_cam * h * w visual tokens; L latent width;
S a token sequence's length.

Arms: arm1 is the left arm and arm2 the right, as the paper numbers them; qpos and actions hold arm1's J
values, then arm2's, in ALOHA's order. sim_aloha.py calls the same arms "left" and "right".
"""
import collections
import contextlib
import dataclasses
import math
import os

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# ----------------------------------------------------------------------------------------------------
# Configuration (Appendix C)


@dataclasses.dataclass
class InterACTConfig:
    # robot: two arms, each 6 joints + 1 gripper; arm1 (left) first, as in ALOHA
    state_dim: int = 14
    cameras: tuple = ("top",)
    image_size: tuple = (480, 640)  # (H, W) the data is recorded at; the model accepts any size
    # transformer, shared by InterACT and ACT (Appendix C, "common hyperparameters")
    d_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    dropout: float = 0.1
    chunk_size: int = 50  # k; ACT used 100, InterACT 50
    # hierarchical attention encoder: 3 segment-wise and 3 cross-segment layers, interleaved as 3 blocks
    encoder_blocks: int = 3
    n_cls_arm: int = 7  # CLS tokens prepended to each arm's joint segment
    n_cls_visual: int = 5  # CLS tokens prepended to the visual segment
    # multi-arm decoder (Appendix C): 4 layers per arm, 1 synchronization block
    decoder_layers: int = 4
    sync_after: int = 2  # the sync block sits after this many arm-decoder layers (official code: 2)
    sync_layers: int = 1
    # ablations of Table 2; all on is the full model
    cls_to_decoder: bool = True  # CLS tokens of the other arm and of vision join each arm's memory
    cross_segment: bool = True  # cross-segment layers between the segment-wise layers
    sync_block: bool = True  # synchronization block between the arm decoders
    # ours (results/README.md): while training, hide an arm's joint values in this fraction of the samples
    # (each arm drawn apart), so that the arm's state must be read from the image. 0 is the paper's; the cpu
    # preset's is 0.2. ACT ignores it. Where an arm is hidden from, own_joint_dropout_scope:
    #   "everywhere"   its decoder, its segment's CLS tokens (so no other token can pass its joints on) and
    #                  the CVAE encoder's qpos token (so the latent cannot either)
    #   "own_decoder"  its own decoder's memory and the CVAE's qpos token only: the other arm's decoder still
    #                  reads it through the CLS tokens, and so, through the cross-segment layers, does its own
    own_joint_dropout: float = 0.0
    own_joint_dropout_scope: str = "everywhere"
    # ACT baseline (Appendix C, "unique hyperparameters of ACT")
    act_encoder_layers: int = 4
    # ACT's code builds 7 decoder layers but only the first reaches the head, so the paper's ACT had one
    # live decoder layer (LeRobot builds 1). Here the head reads the last layer built
    act_decoder_layers: int = 1
    # CVAE, as in ACT; use_cvae=False trains L1 only with no latent token, as the public InterACT code
    use_cvae: bool = True
    latent_dim: int = 32
    cvae_encoder_layers: int = 4
    kl_weight: float = 10.0  # beta

    def __post_init__(self):
        self.cameras, self.image_size = tuple(self.cameras), tuple(self.image_size)
        if self.state_dim % 2:
            raise ValueError(f"state_dim must be even (two arms), got {self.state_dim}")
        if self.d_model % self.n_heads or self.d_model % 4:
            raise ValueError(f"d_model must be a multiple of n_heads and of 4, got d_model={self.d_model}, n_heads={self.n_heads}")
        # after layer 0 the sync block would mix the target tokens alone, which do not depend on the input
        if not 1 <= self.sync_after <= self.decoder_layers:
            raise ValueError(f"sync_after must be in 1..decoder_layers={self.decoder_layers}, got {self.sync_after}")
        if not 0 <= self.dropout < 1:  # p = 1 would drop every activation
            raise ValueError(f"dropout must be a fraction in [0, 1), got {self.dropout}")
        if not self.cameras:
            raise ValueError("cameras must name at least one camera, got ()")
        if not 0 <= self.own_joint_dropout <= 1:
            raise ValueError(f"own_joint_dropout must be a fraction in [0, 1], got {self.own_joint_dropout}")
        if self.own_joint_dropout_scope not in ("everywhere", "own_decoder"):
            raise ValueError(f"own_joint_dropout_scope must be 'everywhere' or 'own_decoder', "
                             f"got {self.own_joint_dropout_scope!r}")

    @property
    def arm_dim(self):  # J: values per arm (6 joints + gripper)
        return self.state_dim // 2

    @classmethod
    def preset(cls, name, **overrides):
        """"paper" (Appendix C); "cpu", the reduced one train.py runs on 2 CPU cores (the same structure at
        smaller sizes and 120x160 images, and own-joint dropout): the model of Table 1's InterACT cells, so
        InterACTConfig.preset("cpu") is the config they trained (each result file records its own); "tiny", toy
        sizes for the tests. How a model is trained (learning rate, schedule) is train.py's recipe, not the
        model's config."""
        presets = {
            "paper": {},
            # own-joint dropout 0.2: without it InterACT grasped the peg in 13% of rollouts, though it inserted the
            # beam in 88%; of a grid of rates and forms (none, 0.2, 0.5, an arm hidden from its own decoder only,
            # 1 CLS token a segment), 0.2 served the three tasks best by the grid's rule (results/grid.md)
            "cpu": dict(image_size=(120, 160), d_model=128, n_heads=4, dim_feedforward=512,
                        encoder_blocks=2, decoder_layers=2, sync_after=1, act_encoder_layers=2,
                        act_decoder_layers=2, cvae_encoder_layers=2, own_joint_dropout=0.2),
            # every structural piece at toy sizes: things connect, not learn (tests, `train.py --smoke`)
            "tiny": dict(image_size=(48, 64), d_model=32, n_heads=2, dim_feedforward=64, chunk_size=8,
                         encoder_blocks=2, decoder_layers=2, sync_after=1, n_cls_arm=3, n_cls_visual=2,
                         act_encoder_layers=2, act_decoder_layers=2, cvae_encoder_layers=1, latent_dim=4),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}, expected one of {sorted(presets)}")
        return cls(**{**presets[name], **overrides})

    def to_dict(self):
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d):
        """The inverse of to_dict."""
        if unknown := set(d) - {f.name for f in dataclasses.fields(cls)}:
            raise ValueError(f"unknown config fields {sorted(unknown)}: a model this version does not build")
        return cls(**d)


# ----------------------------------------------------------------------------------------------------
# Primitives
def sinusoid_1d(n, d):
    """Fixed sinusoidal positions (Vaswani et al.), (n, d)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]  # (n, 1)
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))  # (d/2,)
    table = torch.zeros(n, d)
    table[:, 0::2] = torch.sin(pos * freq)
    table[:, 1::2] = torch.cos(pos * freq)
    return table  # (n, d)


def sinusoid_2d(h, w, d):
    """2-D sinusoidal positions of a feature map, as DETR/ACT: half the channels encode the row, half the
    column, each over [0, 2 pi], every frequency x10 (ours: without it most channels are nearly constant on
    a small map; ACT grasped the cube in 10% of rollouts against 38% with it). (h * w, d), row-major."""
    half = d // 2
    y = torch.linspace(0, 2 * math.pi, h)[:, None].expand(h, w)  # (h, w)
    x = torch.linspace(0, 2 * math.pi, w)[None, :].expand(h, w)  # (h, w)
    freq = 10000.0 ** (-torch.arange(0, half, 2, dtype=torch.float32) / half)  # (half/2,)

    def encode(v):
        angles = v[..., None] * freq * 10  # (h, w, half/2)
        return torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2)  # (h, w, half)

    return torch.cat([encode(y), encode(x)], dim=-1).flatten(0, 1)  # (h * w, d)


class Attention(nn.Module):
    """softmax(Q K^T / sqrt(d_head)) V over n_heads, dropout on the weights: nn.MultiheadAttention's
    computation and parameter names (batch_first; its weights load here, tested equal)."""

    def __init__(self, d_model, n_heads, dropout):
        super().__init__()
        self.n_heads = n_heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))  # W_q, W_k, W_v stacked
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d_model))
        self.out_proj = nn.Linear(d_model, d_model)
        self.dropout = nn.Dropout(dropout)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, query, key, value, key_padding_mask=None, need_weights=False):
        """query (B, S_q, D), key and value (B, S_k, D); key_padding_mask (B, S_k), True = ignore.
        Returns the output (B, S_q, D) and, if need_weights, the weights averaged over heads (B, S_q, S_k)."""
        b, d, h = query.shape[0], query.shape[-1], self.n_heads
        w, bias = self.in_proj_weight.chunk(3), self.in_proj_bias.chunk(3)
        q, k, v = [F.linear(x, w[i], bias[i]).view(b, -1, h, d // h).transpose(1, 2)  # (B, heads, S, D/heads)
                   for i, x in enumerate((query, key, value))]
        scores = q @ k.transpose(-2, -1) / math.sqrt(d // h)  # (B, heads, S_q, S_k)
        if key_padding_mask is not None:
            scores = scores.masked_fill(key_padding_mask[:, None, None], float("-inf"))
        weights = scores.softmax(-1)  # (B, heads, S_q, S_k)
        out = (self.dropout(weights) @ v).transpose(1, 2).reshape(b, -1, d)  # (B, S_q, D)
        return self.out_proj(out), (weights.mean(1) if need_weights else None)


class EncoderLayer(nn.Module):
    """Pre-norm transformer layer (from scratch more stable than ACT's post-norm at the cpu preset's rate):
    self-attention + feed-forward, positions added to queries and keys at every layer (DETR/ACT), not values."""

    def __init__(self, cfg):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.attn = Attention(cfg.d_model, cfg.n_heads, cfg.dropout)
        self.norm2 = nn.LayerNorm(cfg.d_model)
        self.ff = nn.Sequential(nn.Linear(cfg.d_model, cfg.dim_feedforward), nn.ReLU(), nn.Dropout(cfg.dropout),
                                nn.Linear(cfg.dim_feedforward, cfg.d_model))
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x, pos, key_padding_mask=None):  # x, pos: (B, S, D); mask: (B, S) True = ignore
        h = self.norm1(x)
        x = x + self.dropout(self.attn(h + pos, h + pos, h, key_padding_mask=key_padding_mask)[0])
        return x + self.dropout(self.ff(self.norm2(x)))  # (B, S, D)


class DecoderLayer(nn.Module):
    """Pre-norm decoder layer: self-attention over the action queries, cross-attention to the memory, feed-forward."""

    def __init__(self, cfg):
        super().__init__()
        d = cfg.d_model
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = Attention(d, cfg.n_heads, cfg.dropout)
        self.cross_attn = Attention(d, cfg.n_heads, cfg.dropout)
        self.ff = nn.Sequential(nn.Linear(d, cfg.dim_feedforward), nn.ReLU(), nn.Dropout(cfg.dropout),
                                nn.Linear(cfg.dim_feedforward, d))
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x, query_pos, memory, memory_pos, memory_mask=None, attention=None):
        """x, query_pos (B, k, D); memory, memory_pos (B, S, D); memory_mask (B, S), True = not to attend to;
        attention: None, or a list to append the cross-attention weights (B, k, S) to (record_attention)."""
        h = self.norm1(x)
        x = x + self.dropout(self.self_attn(h + query_pos, h + query_pos, h)[0])
        h = self.norm2(x)
        out, weights = self.cross_attn(h + query_pos, memory + memory_pos, memory, key_padding_mask=memory_mask,
                                       need_weights=attention is not None)
        if attention is not None:
            attention.append(weights)  # (B, k, S)
        x = x + self.dropout(out)
        return x + self.dropout(self.ff(self.norm3(x)))  # (B, k, D)


# ----------------------------------------------------------------------------------------------------
# ResNet18 backbone. Parameter and buffer names are torchvision's, so an ImageNet state dict from a
# local file loads with load_torchvision_resnet18 (no weights can be downloaded by this file).
class FrozenBatchNorm2d(nn.Module):
    """Batch norm with fixed statistics and affine parameters, all buffers (DETR, ACT): batches of 8 give
    noisy statistics. Freshly built it is the identity."""

    def __init__(self, n):
        super().__init__()
        for name, value in [("weight", torch.ones(n)), ("bias", torch.zeros(n)),
                            ("running_mean", torch.zeros(n)), ("running_var", torch.ones(n))]:
            self.register_buffer(name, value)

    def forward(self, x):  # (B, c, h, w)
        scale = self.weight * (self.running_var + 1e-5).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


class BasicBlock(nn.Module):
    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = FrozenBatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = FrozenBatchNorm2d(c_out)
        self.downsample = (nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), FrozenBatchNorm2d(c_out))
                           if stride != 1 or c_in != c_out else None)

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(out)) + identity)


class ResNet18(nn.Module):
    """ResNet18 up to layer4 (no pooling, no fc): (B, 3, H, W) -> (B, 512, H/32, W/32)."""

    widths = (64, 64, 128, 256, 512)  # the stem's channels, then each stage's

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = FrozenBatchNorm2d(64)
        widths = self.widths
        for i in range(1, len(widths)):  # layer1 keeps the size, each later stage halves it
            setattr(self, f"layer{i}", nn.Sequential(BasicBlock(widths[i - 1], widths[i], 1 if i == 1 else 2),
                                                     BasicBlock(widths[i], widths[i], 1)))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # from scratch the frozen BN is the identity and nothing rescales the residual sum: each block's
        # last conv is scaled down so that activations do not double block after block
        for m in self.modules():
            if isinstance(m, BasicBlock):
                m.conv2.weight.data.mul_(0.2)

    def forward(self, x):  # (B, 3, H, W)
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)  # (B, 64, H/4, W/4)
        for i in range(1, len(self.widths)):
            x = getattr(self, f"layer{i}")(x)  # layer i halves H and W (but layer1) -> (B, widths[i], ...)
        return x  # (B, 512, H/32, W/32)


def load_torchvision_resnet18(backbone, path):
    """A torchvision resnet18 state dict from a local file (e.g. ImageNet weights saved with torch.save) into
    `backbone`, without fc and num_batches_tracked."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    state = {k: v for k, v in state.items() if not k.startswith("fc.") and not k.endswith("num_batches_tracked")}
    backbone.load_state_dict(state, strict=True)


def resize_images(images, size):
    """(..., 3, H, W) float images -> (..., 3, *size) by area averaging (antialiased). Training data and
    Policy's camera frames both go through it, so cameras of any size give frames of the training size."""
    size = tuple(size)
    if tuple(images.shape[-2:]) == size:
        return images
    lead = images.shape[:-3]
    out = F.interpolate(images.reshape(-1, *images.shape[-3:]), size=size, mode="area")  # (n, 3, *size)
    return out.reshape(*lead, 3, *size)


class VisualTokens(nn.Module):
    """All cameras' images, in [0, 1], -> one sequence of visual tokens with 2-D sinusoidal positions
    (Sec. 3.1: "convert and flatten the images along the spatial dimension"); ImageNet-normalised here."""

    def __init__(self, cfg):
        super().__init__()
        self.backbone = ResNet18().to(memory_format=torch.channels_last)  # see forward
        self.project = nn.Conv2d(ResNet18.widths[-1], cfg.d_model, 1)  # 1x1 projection of layer4's 512 to D
        self.camera_embed = nn.Parameter(torch.randn(len(cfg.cameras), cfg.d_model) * 0.02)  # which camera
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)  # ImageNet's
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, images):  # (B, n_cam, 3, H, W)
        b, n_cam = images.shape[:2]
        x = (images.flatten(0, 1) - self.mean) / self.std  # (B * n_cam, 3, H, W)
        # channels-last memory layout: the same numbers, convolutions 1.2-1.4x faster on a CPU (oneDNN)
        x = x.contiguous(memory_format=torch.channels_last)
        feat = self.project(self.backbone(x))  # (B * n_cam, D, h, w)
        d, h, w = feat.shape[1:]
        tokens = feat.flatten(2).transpose(1, 2).reshape(b, n_cam * h * w, d)  # (B, N, D)
        pos = sinusoid_2d(h, w, d).to(feat)[None, None] + self.camera_embed[None, :, None]  # (1, n_cam, h*w, D)
        return tokens, pos.reshape(1, n_cam * h * w, d).expand(b, -1, -1)  # (B, N, D) twice


# ----------------------------------------------------------------------------------------------------
# Sec. 3.1, Algorithm 1: the hierarchical attention encoder.

# What the encoder returns, by name: each a (tokens (B, S, D), positions (B, S, D)) pair. The CLS groups are
# the segments' summaries (Algorithm 1 line 16); the decoder's memories are built from these names.
CLS_GROUPS = ("cls_arm1", "cls_arm2", "cls_visual")


class HierarchicalAttentionEncoder(nn.Module):
    """Three segments, arm1 joints, arm2 joints and visual features, each with its CLS tokens prepended. A block
    is a segment-wise layer (ONE set of weights, applied to each segment on its own) and a cross-segment layer
    over all CLS tokens, whose outputs are written back into their segments before the next block."""

    def __init__(self, cfg):
        super().__init__()
        d, j = cfg.d_model, cfg.arm_dim
        self.cfg = cfg
        # Sec. 3.1: "each raw joint position is embedded into a single token through a linear layer". Each joint
        # has its own (a weight and a bias, nn.Linear(1, D)'s init), so a token says which joint it is as strongly
        # as its value: with one shared Linear(1, D) and a small joint embedding (the official code's), permuting
        # an arm's joints moved its CLS outputs by 0.02 of what new values do; 0.9-1.0 here (results/README.md)
        self.joint_weight = nn.Parameter(torch.empty(2 * j, d).uniform_(-1, 1))  # (2J, D)
        self.joint_bias = nn.Parameter(torch.empty(2 * j, d).uniform_(-1, 1))  # (2J, D)
        self.cls_tokens = nn.ParameterDict({name: nn.Parameter(torch.randn(n, d) * 0.02) for name, n in (
            ("arm1", cfg.n_cls_arm), ("arm2", cfg.n_cls_arm), ("visual", cfg.n_cls_visual))})  # (n, D) each
        # positions inside a segment (Algorithm 1 line 7); image tokens bring 2-D sinusoids instead
        self.arm_pos = nn.Parameter(torch.randn(cfg.n_cls_arm + j, d) * 0.02)
        self.visual_cls_pos = nn.Parameter(torch.randn(cfg.n_cls_visual, d) * 0.02)
        # the CLS tokens' own positions in the cross-segment sequence (Algorithm 1 line 13)
        self.cross_pos = (nn.Parameter(torch.randn(2 * cfg.n_cls_arm + cfg.n_cls_visual, d) * 0.02)
                          if cfg.cross_segment else None)
        self.segment_encoder = nn.ModuleList([EncoderLayer(cfg) for _ in range(cfg.encoder_blocks)])
        # one after each segment-wise layer; without CLS tokens in the decoders' memories (Table 2's no-CLS) the
        # last block's would write CLS tokens that nothing reads, so it is not built
        n_cross = (cfg.encoder_blocks - (not cfg.cls_to_decoder)) if cfg.cross_segment else 0
        self.cross_segment_encoder = nn.ModuleList([EncoderLayer(cfg) for _ in range(n_cross)])
        self.norm = nn.LayerNorm(d)

    def forward(self, qpos, visual, visual_pos, hidden=None):
        """qpos (B, A) normalised, arm1's J then arm2's; visual, visual_pos (B, N, D) the visual tokens and their
        positions; hidden (B, 2) bool or None, the arms whose joint tokens are hidden (own-joint dropout).
        Returns {name: (tokens (B, S, D), positions (B, S, D))} for cls_arm1, arm1, cls_arm2, arm2, cls_visual, visual."""
        cfg, b = self.cfg, qpos.shape[0]
        c_arm, c_vis, j = cfg.n_cls_arm, cfg.n_cls_visual, cfg.arm_dim
        joints = qpos[..., None] * self.joint_weight + self.joint_bias  # (B, 2J, D): joint i's own linear map
        arms = torch.stack([  # Algorithm 1 line 6: S_i' = [CLS_i, S_i]
            torch.cat([self.cls_tokens["arm1"].expand(b, -1, -1), joints[:, :j]], 1),
            torch.cat([self.cls_tokens["arm2"].expand(b, -1, -1), joints[:, j:]], 1)], 1)  # (B, 2, C+J, D)
        arms = arms.flatten(0, 1)  # (2B, C+J, D): both arm segments as separate batch items
        arm_pos = self.arm_pos.expand(2 * b, -1, -1)  # (2B, C+J, D)
        vis = torch.cat([self.cls_tokens["visual"].expand(b, -1, -1), visual], 1)  # (B, C_vis + N, D)
        vis_pos = torch.cat([self.visual_cls_pos.expand(b, -1, -1), visual_pos], 1)  # (B, C_vis + N, D)
        arm_mask = None if hidden is None else torch.cat([  # (2B, C+J): True = a joint token of a hidden arm
            torch.zeros(2 * b, c_arm, dtype=torch.bool, device=qpos.device), hidden.reshape(2 * b, 1).expand(-1, j)], 1)

        for i, segment_layer in enumerate(self.segment_encoder):
            # segment-wise: the same weights on each segment on its own (Algorithm 1 line 9)
            arms = segment_layer(arms, arm_pos, arm_mask)  # (2B, C+J, D)
            vis = segment_layer(vis, vis_pos)  # (B, C_vis + N, D)
            if i < len(self.cross_segment_encoder):
                # cross-segment over all CLS tokens (Algorithm 1 lines 12-15), written back in place
                arm_cls = arms[:, :c_arm].reshape(b, 2 * c_arm, -1)  # (B, 2C, D): arm1's then arm2's
                cls = torch.cat([arm_cls, vis[:, :c_vis]], 1)  # (B, 2C + C_vis, D)
                cls = self.cross_segment_encoder[i](cls, self.cross_pos.expand(b, -1, -1))  # (B, 2C + C_vis, D)
                arms = torch.cat([cls[:, :2 * c_arm].reshape(2 * b, c_arm, -1), arms[:, c_arm:]], 1)  # (2B, C+J, D)
                vis = torch.cat([cls[:, 2 * c_arm:], vis[:, c_vis:]], 1)  # (B, C_vis + N, D)

        arms, vis = self.norm(arms).reshape(b, 2, c_arm + j, -1), self.norm(vis)  # (B, 2, C+J, D), (B, C_vis+N, D)
        arm_pos = arm_pos.reshape(b, 2, c_arm + j, -1)
        # Algorithm 1 line 16: {CLS_arm1, S'_arm1, CLS_arm2, S'_arm2, CLS_visual, S'_visual} as (tokens, pos)
        return {
            "cls_arm1": (arms[:, 0, :c_arm], arm_pos[:, 0, :c_arm]), "arm1": (arms[:, 0, c_arm:], arm_pos[:, 0, c_arm:]),
            "cls_arm2": (arms[:, 1, :c_arm], arm_pos[:, 1, :c_arm]), "arm2": (arms[:, 1, c_arm:], arm_pos[:, 1, c_arm:]),
            "cls_visual": (vis[:, :c_vis], vis_pos[:, :c_vis]), "visual": (vis[:, c_vis:], vis_pos[:, c_vis:]),
        }


# ----------------------------------------------------------------------------------------------------
# Sec. 3.2, Algorithm 2: the multi-arm decoder.
Memory = collections.namedtuple("Memory", "tokens pos mask layout")  # one arm decoder's memory (memories())

class MultiArmDecoder(nn.Module):
    """Two arm decoders run in parallel on their own memories; after `sync_after` layers the synchronization
    block (self-attention over both arms' intermediate queries) shares information between them; then the
    rest of the layers; then one 7-value head per arm. Where the paper is open we chose: the sync block after
    layer 2 of 4 (the official code's), with residuals like any transformer layer; the CVAE latent z as one
    extra memory token of both arms (ACT puts it in its encoder input: here that would be one segment's)."""

    def __init__(self, cfg):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.arm_decoders = nn.ModuleList(
            [nn.ModuleList([DecoderLayer(cfg) for _ in range(cfg.decoder_layers)]) for _ in range(2)])
        # the layers of the synchronization block (cfg.sync_block switches it on; Table 2's ablation)
        self.synchronization_block = nn.ModuleList(
            [EncoderLayer(cfg) for _ in range(cfg.sync_layers if cfg.sync_block else 0)])
        self.arm_embed = (nn.Parameter(torch.randn(2, 1, d) * 0.02)  # tells the sync block whose query is whose
                          if cfg.sync_block else None)
        self.target_tokens = nn.Parameter(torch.randn(2, cfg.chunk_size, d) * 0.02)  # T_pos, one set per arm
        self.latent_pos = nn.Parameter(torch.randn(1, 1, d) * 0.02) if cfg.use_cvae else None
        self.norms = nn.ModuleList([nn.LayerNorm(d) for _ in range(2)])
        self.heads = nn.ModuleList([nn.Linear(d, cfg.arm_dim) for _ in range(2)])
        self.recording = None  # a dict while record_attention is on

    # Algorithm 2 lines 8 and 13, by the encoder's output names, in memory order: arm1 sees {S_arm1, CLS_arm2,
    # CLS_visual, S_visual}, arm2 the mirror (no-CLS, Table 2, drops CLS_GROUPS); each to its kind (Figure 2)
    ARM_MEMORY = {"arm1": {"arm1": "own_joints", "cls_arm2": "other_cls", "cls_visual": "visual_cls", "visual": "visual"},
                  "arm2": {"cls_arm1": "other_cls", "arm2": "own_joints", "cls_visual": "visual_cls", "visual": "visual"}}

    def memories(self, enc, latent, hidden=None):
        """Per arm, a Memory: its tokens [latent, its groups] (B, S, D) and their positions (B, S, D); a mask
        (B, S) hiding its own joint tokens where hidden (B, 2) says so, or None; its layout [(kind, n_tokens)]."""
        out = []
        for a, arm in enumerate(("arm1", "arm2")):
            parts = [(kind, *enc[n]) for n, kind in self.ARM_MEMORY[arm].items()
                     if self.cfg.cls_to_decoder or n not in CLS_GROUPS]
            if latent is not None:
                parts.insert(0, ("latent", latent, self.latent_pos.expand(latent.shape[0], -1, -1)))
            layout = [(kind, t.shape[1]) for kind, t, _ in parts]
            mask = None if hidden is None else hidden[:, a:a + 1] & torch.cat(  # (B, S)
                [torch.full((n,), kind == "own_joints", device=hidden.device) for kind, n in layout])
            out.append(Memory(torch.cat([t for _, t, _ in parts], 1), torch.cat([p for _, _, p in parts], 1), mask, layout))
        return out

    def forward(self, enc, latent, hidden=None):
        """enc: the encoder's outputs; latent (B, 1, D) the projected CVAE latent z, or None without the CVAE;
        hidden (B, 2) as the encoder's. Returns the chunk (B, k, A): arm1's J values, then arm2's, per step."""
        memories = self.memories(enc, latent, hidden)
        b = enc["visual"][0].shape[0]
        query_pos = [self.target_tokens[a].expand(b, -1, -1) for a in range(2)]  # 2 x (B, k, D)
        x = [q.clone() for q in query_pos]  # target tokens start as their positional embeddings
        attention = [[], []] if self.recording is not None else [None, None]  # see record_attention
        for i in range(self.cfg.decoder_layers):
            if i == self.cfg.sync_after and self.cfg.sync_block:
                x = self.synchronize(x, query_pos)
            x = [self.arm_decoders[a][i](x[a], query_pos[a], memories[a].tokens, memories[a].pos, memories[a].mask,
                                         attention[a]) for a in range(2)]  # 2 x (B, k, D)
        if self.cfg.sync_after == self.cfg.decoder_layers and self.cfg.sync_block:
            x = self.synchronize(x, query_pos)
        if self.recording is not None:  # Figure 2: {arm: {kind: (B, layers, k) attention mass on its tokens}}
            for a, arm in enumerate(("arm1", "arm2")):
                weights = torch.stack(attention[a], 1).detach().float()  # (B, layers, k, S)
                layout = memories[a].layout
                masses = weights.split([n for _, n in layout], dim=-1)  # per kind (B, layers, k, n)
                self.recording[arm] = {kind: m.sum(-1) for (kind, _), m in zip(layout, masses)}
        return torch.cat([self.heads[a](self.norms[a](x[a])) for a in range(2)], -1)  # (B, k, 2J): arm1, arm2

    def synchronize(self, x, query_pos):  # Algorithm 2 lines 17-20
        k = x[0].shape[1]
        both = torch.cat(x, 1)  # (B, 2k, D): concatenated arm outputs
        pos = torch.cat([query_pos[a] + self.arm_embed[a] for a in range(2)], 1)  # (B, 2k, D)
        for layer in self.synchronization_block:
            both = layer(both, pos)
        return [both[:, :k], both[:, k:]]  # split back, 2 x (B, k, D)


# ----------------------------------------------------------------------------------------------------
# CVAE encoder (ACT's; the paper's beta = 10 implies it): qpos and the action chunk -> the latent's mean, log-variance
class CVAEEncoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d = cfg.d_model
        self.cls = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.qpos_proj = nn.Linear(cfg.state_dim, d)
        self.action_proj = nn.Linear(cfg.state_dim, d)
        self.layers = nn.ModuleList([EncoderLayer(cfg) for _ in range(cfg.cvae_encoder_layers)])
        self.norm = nn.LayerNorm(d)
        self.to_latent = nn.Linear(d, 2 * cfg.latent_dim)
        self.register_buffer("pos", sinusoid_1d(cfg.chunk_size + 2, d)[None], persistent=False)  # (1, k+2, D)

    def forward(self, qpos, actions, is_pad):  # (B, A), (B, k, A), (B, k)
        b = qpos.shape[0]
        x = torch.cat([self.cls.expand(b, -1, -1), self.qpos_proj(qpos)[:, None], self.action_proj(actions)], 1)  # (B, k+2, D)
        mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=is_pad.device), is_pad], 1)  # (B, k+2)
        for layer in self.layers:
            x = layer(x, self.pos, key_padding_mask=mask)
        return self.to_latent(self.norm(x[:, 0])).chunk(2, dim=-1)  # mu, logvar: (B, L) each


def kl_divergence(mu, logvar):
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over latent dims, averaged over the batch (ACT)."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()


# ----------------------------------------------------------------------------------------------------
# Shared by InterACT and ACT: input checks, the CVAE and the loss; subclasses implement predict(qpos, images, z, hidden)
class ActionChunkingModel(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.cvae_encoder = CVAEEncoder(cfg) if cfg.use_cvae else None

    def check_inputs(self, qpos, images, actions, is_pad):
        cfg, b, n_cam = self.cfg, qpos.shape[0], len(self.cfg.cameras)
        if qpos.ndim != 2 or qpos.shape[1] != cfg.state_dim:
            raise ValueError(f"qpos must be (B, {cfg.state_dim}), got {tuple(qpos.shape)}")
        if images.ndim != 5 or images.shape[:3] != (b, n_cam, 3):
            raise ValueError(f"images must be (B={b}, n_cam={n_cam}, 3, H, W), got {tuple(images.shape)}")
        named = [("qpos", qpos), ("images", images)]
        if actions is not None:
            k = cfg.chunk_size
            if actions.shape != (b, k, cfg.state_dim):
                raise ValueError(f"actions must be (B={b}, k={k}, {cfg.state_dim}), got {tuple(actions.shape)}")
            if is_pad is not None and (is_pad.shape != (b, k) or is_pad.dtype != torch.bool):
                raise ValueError(f"is_pad must be a bool tensor (B={b}, k={k}), got {is_pad.dtype} {tuple(is_pad.shape)}")
            named.append(("actions", actions))
        for name, t in named:  # on an accelerator the check would wait for the device every pass: CPU tensors only
            if t.device.type == "cpu" and not torch.isfinite(t).all():
                raise ValueError(f"{name} contains NaN or inf")

    def forward(self, qpos, images, actions=None, is_pad=None):
        """qpos (B, A) and actions (B, k, A) normalised; images (B, n_cam, 3, H, W) in [0, 1]; is_pad
        (B, k) True past the episode end. Returns a_hat (B, k, A) and the losses ({} without actions)."""
        self.check_inputs(qpos, images, actions, is_pad)
        b = qpos.shape[0]
        hidden = self.hidden_arms(b, qpos.device)  # (B, 2) or None: own-joint dropout's draw (training, InterACT)
        if actions is None:  # inference: z is the prior's mean (ACT); None without the CVAE
            z = qpos.new_zeros(b, self.cfg.latent_dim) if self.cfg.use_cvae else None  # (B, L)
            return self.predict(qpos, images, z, hidden), {}
        is_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device) if is_pad is None else is_pad
        z = None
        if self.cfg.use_cvae:
            # a hidden arm's joints are zeros (the dataset's mean) to the CVAE too, or the latent would carry them
            seen = qpos if hidden is None else qpos * ~hidden.repeat_interleave(self.cfg.arm_dim, 1)  # (B, A)
            mu, logvar = self.cvae_encoder(seen, actions, is_pad)  # (B, L) each
            z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)  # reparameterised sample, (B, L)
        a_hat = self.predict(qpos, images, z, hidden)  # (B, k, A)
        # L1 over the valid (non-padded) steps, divided by their number of entries, not by B * k * A
        valid = (~is_pad)[..., None].to(a_hat.dtype)  # (B, k, 1)
        l1 = ((a_hat - actions).abs() * valid).sum() / (valid.sum() * actions.shape[-1]).clamp(min=1)
        kl = kl_divergence(mu, logvar) if self.cfg.use_cvae else l1.new_zeros(())
        return a_hat, {"loss": l1 + self.cfg.kl_weight * kl, "l1": l1, "kl": kl}

    def hidden_arms(self, b, device):  # own-joint dropout: InterACT's; ACT sees qpos as one token, always
        return None


# ----------------------------------------------------------------------------------------------------
# The two models: InterACT (Fig. 1) and the ACT baseline. Each implements predict(qpos, images, z, hidden).
class InterACT(ActionChunkingModel):
    """Visual tokens -> hierarchical attention encoder -> multi-arm decoder (Fig. 1)."""

    def __init__(self, cfg=None):
        cfg = cfg or InterACTConfig()
        super().__init__(cfg)
        self.visual = VisualTokens(cfg)
        self.encoder = HierarchicalAttentionEncoder(cfg)
        self.latent_proj = nn.Linear(cfg.latent_dim, cfg.d_model) if cfg.use_cvae else None
        self.decoder = MultiArmDecoder(cfg)

    def predict(self, qpos, images, z, hidden=None):
        """qpos (B, A) normalised, images (B, n_cam, 3, H, W) in [0, 1], z (B, L), hidden (B, 2) bool or None
        (hidden_arms) -> chunk (B, k, A)."""
        visual, visual_pos = self.visual(images)  # (B, N, D) twice
        everywhere = self.cfg.own_joint_dropout_scope == "everywhere"
        enc = self.encoder(qpos, visual, visual_pos, hidden if everywhere else None)
        latent = self.latent_proj(z)[:, None] if z is not None else None  # (B, 1, D)
        return self.decoder(enc, latent, hidden)  # (B, k, A)

    def hidden_arms(self, b, device):
        """Own-joint dropout: while training, (B, 2) bool, arm a hidden in sample b with probability
        cfg.own_joint_dropout, each arm drawn apart; None at inference or with p = 0."""
        p = self.cfg.own_joint_dropout
        return torch.rand(b, 2, device=device) < p if self.training and p > 0 else None


class ACT(ActionChunkingModel):
    """The baseline: one transformer encoder over [latent, qpos, image tokens], one decoder with k learned
    queries, one linear head, which (unlike in ACT's code) reads the LAST decoder layer: every layer is live."""

    def __init__(self, cfg=None):
        cfg = cfg or InterACTConfig()
        super().__init__(cfg)
        d = cfg.d_model
        self.visual = VisualTokens(cfg)
        self.latent_proj = nn.Linear(cfg.latent_dim, d) if cfg.use_cvae else None
        self.qpos_proj = nn.Linear(cfg.state_dim, d)
        self.extra_pos = nn.Parameter(torch.randn(1, 1 + cfg.use_cvae, d) * 0.02)  # learned positions of [latent,] qpos
        self.encoder = nn.ModuleList([EncoderLayer(cfg) for _ in range(cfg.act_encoder_layers)])
        self.encoder_norm = nn.LayerNorm(d)
        self.queries = nn.Parameter(torch.randn(1, cfg.chunk_size, d) * 0.02)
        self.decoder = nn.ModuleList([DecoderLayer(cfg) for _ in range(cfg.act_decoder_layers)])
        self.decoder_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.state_dim)

    def predict(self, qpos, images, z, hidden=None):
        """qpos (B, A) normalised, images (B, n_cam, 3, H, W) in [0, 1], z (B, L) -> chunk (B, k, A)."""
        b = qpos.shape[0]
        visual, visual_pos = self.visual(images)  # (B, N, D) twice
        latent = [self.latent_proj(z)[:, None]] if z is not None else []  # (B, 1, D), none without the CVAE
        x = torch.cat(latent + [self.qpos_proj(qpos)[:, None], visual], 1)  # (B, 2+N, D)
        pos = torch.cat([self.extra_pos.expand(b, -1, -1), visual_pos], 1)  # (B, 2+N, D)
        for layer in self.encoder:
            x = layer(x, pos)
        memory = self.encoder_norm(x)
        query_pos = self.queries.expand(b, -1, -1)  # (B, k, D)
        y = query_pos.clone()
        for layer in self.decoder:
            y = layer(y, query_pos, memory, pos)  # (B, k, D)
        return self.head(self.decoder_norm(y))  # (B, k, A)


MODELS = {"interact": InterACT, "act": ACT}


@contextlib.contextmanager
def record_attention(model):
    """Figure 2: where each arm decoder's cross-attention goes, by kind of memory token; outputs unchanged.

        with record_attention(model) as rec:
            model(qpos, images)
        rec["arm1"]["other_cls"]   # (B, decoder_layers, k): attention mass on arm2's CLS tokens, the last pass

    Kinds: "latent", "own_joints", "other_cls", "visual_cls", "visual" (those the memory has); they add up to 1."""
    if not isinstance(model, InterACT):
        raise ValueError(f"record_attention needs an InterACT model (the multi-arm decoder), got {type(model).__name__}")
    rec = model.decoder.recording = {}
    try:
        yield rec
    finally:
        model.decoder.recording = None


# ----------------------------------------------------------------------------------------------------
# Run time: temporal ensembling (ACT), open-loop chunk execution, and the policy wrapper.
class Executor:
    """TemporalEnsembler's and ChunkExecutor's interface, for B episodes in lockstep: reset(B); add(chunk, rows),
    chunk (n, k, A) for the episodes rows ((B,) bool) that needs_chunk(); next() -> (B, A); keep(rows)."""
    state = ()  # the names of the (B, ...) tensors held per episode

    def check(self, chunk, rows):  # -> rows as a (B,) bool mask on chunk's device, checked against chunk
        b = self.batch_size
        rows = torch.ones(b, dtype=torch.bool) if rows is None else torch.as_tensor(rows, dtype=torch.bool)
        if rows.shape != (b,):
            raise ValueError(f"rows must be a ({b},) bool mask, got shape {tuple(rows.shape)}")
        n = int(rows.sum())
        if chunk.ndim != 3 or chunk.shape[:2] != (n, self.chunk_size):
            raise ValueError(f"chunk must be (n={n}, k={self.chunk_size}, A), got {tuple(chunk.shape)}")
        return rows.to(chunk.device)

    def keep(self, rows):  # rows (B,) bool
        self.batch_size = int(rows.sum())
        for name in self.state:
            t = getattr(self, name)
            if t is not None:
                setattr(self, name, t[rows.to(t.device)])


class TemporalEnsembler(Executor):
    """ACT's temporal ensembling: queried every step, the action now is the average of every chunk predicted
    so far that covers this step, weighted exp(-m * i), i = 0 for the OLDEST (m > 0: older ones weigh more, as
    ACT). A running average per future step: ACT's sum over its list of past chunks in O(k) a step."""
    state = ("average", "weight", "count")

    def __init__(self, chunk_size, m=0.01):
        if chunk_size < 1 or m < 0:
            raise ValueError(f"need chunk_size >= 1 and m >= 0, got chunk_size={chunk_size}, m={m}")
        self.chunk_size, self.m = chunk_size, m
        self.reset()

    def reset(self, batch_size=1):
        self.batch_size = batch_size
        self.average = self.weight = self.count = None  # (B, k, A), (B, k), (B, k) once a chunk arrived

    def needs_chunk(self):  # (B,) bool: every episode, every step
        return torch.ones(self.batch_size, dtype=torch.bool)

    def add(self, chunk, rows=None):
        rows = self.check(chunk, rows)
        if self.average is None:
            b, k, a = self.batch_size, self.chunk_size, chunk.shape[-1]
            self.average = chunk.new_zeros(b, k, a)
            self.weight, self.count = chunk.new_zeros(b, k), torch.zeros(b, k, dtype=torch.long, device=chunk.device)
        w = torch.exp(-self.m * self.count[rows].to(chunk.dtype))  # (n, k): weight of the newest prediction
        total = self.weight[rows] + w  # (n, k)
        self.average[rows] += (chunk - self.average[rows]) * (w / total)[..., None]  # running weighted mean
        self.weight[rows], self.count[rows] = total, self.count[rows] + 1

    def next(self):  # -> (B, A), then every episode's window moves one step on
        if self.average is None or not bool((self.count[:, 0] > 0).all()):
            raise RuntimeError("TemporalEnsembler.next: no chunk covers the current step of every episode; add one first")
        action = self.average[:, 0]  # (B, A)
        shift = lambda t: torch.cat([t[:, 1:], torch.zeros_like(t[:, :1])], 1)  # step j + 1 becomes step j
        self.average, self.weight, self.count = shift(self.average), shift(self.weight), shift(self.count)
        return action


class ChunkExecutor(Executor):
    """The other mode: query once, execute the first `steps` actions of the chunk open loop, query
    again (LeRobot measured this above ensembling on transfer cube: 87.6% against 70.8%)."""
    state = ("queue", "position")

    def __init__(self, chunk_size, steps=None):
        steps = chunk_size if steps is None else steps
        if not 1 <= steps <= chunk_size:
            raise ValueError(f"steps must be in 1..chunk_size={chunk_size}, got {steps}")
        self.chunk_size, self.steps = chunk_size, steps
        self.reset()

    def reset(self, batch_size=1):
        self.batch_size = batch_size
        self.queue = None  # (B, steps, A): the actions still to execute, once a chunk arrived
        self.position = torch.full((batch_size,), self.steps, dtype=torch.long)  # (B,) next index; none yet

    def needs_chunk(self):  # (B,) bool: the episodes whose queue is used up
        return self.position >= self.steps

    def add(self, chunk, rows=None):
        rows = self.check(chunk, rows)
        if self.queue is None:
            self.queue = chunk.new_zeros(self.batch_size, self.steps, chunk.shape[-1])
        self.queue[rows] = chunk[:, :self.steps]
        self.position[rows.cpu()] = 0

    def next(self):  # -> (B, A)
        if self.queue is None or bool(self.needs_chunk().any()):
            raise RuntimeError("ChunkExecutor.next: an episode's chunk is used up; add a new one first")
        action = self.queue[torch.arange(self.batch_size), self.position.to(self.queue.device)]  # (B, A)
        self.position += 1
        return action


class Policy(nn.Module):
    """What runs on the robot: normalisation (its statistics are buffers, so they travel in the
    state_dict), the model, and ensembling or chunk execution, for one episode or a batch of them.

        policy = Policy(model, stats, mode="ensemble")      # or mode="chunk", chunk_steps=n
        policy.reset()                                      # at the start of each episode
        action = policy.select_action(qpos, {"top": image}) # (14,) numpy; images (H, W, 3) uint8
        policy.reset(batch_size=B)                          # B episodes in lockstep:
        actions = policy.select_action(qpos, images)        # qpos (B, 14), images (B, H, W, 3) -> (B, 14)

    compile=True: the queries go through torch.compile (compiled_query, the optional block at the end)."""

    def __init__(self, model, stats=None, mode="ensemble", m=0.01, chunk_steps=None, compile=False):
        super().__init__()
        a = model.cfg.state_dim
        self.model = model
        stats = stats or {"qpos_mean": np.zeros(a), "qpos_std": np.ones(a),
                          "action_mean": np.zeros(a), "action_std": np.ones(a)}
        for name in ("qpos_mean", "qpos_std", "action_mean", "action_std"):
            value = torch.as_tensor(np.asarray(stats[name]), dtype=torch.float32)
            if value.shape != (a,):
                raise ValueError(f"stats[{name!r}] must have shape ({a},), got {tuple(value.shape)}")
            if name.endswith("std"):
                value = value.clamp(min=1e-2)  # ACT: a joint that never moves must not blow up
            self.register_buffer(name, value)
        if mode not in ("ensemble", "chunk"):
            raise ValueError(f"mode must be 'ensemble' or 'chunk', got {mode!r}")
        self.mode, k = mode, model.cfg.chunk_size
        self.executor = TemporalEnsembler(k, m) if mode == "ensemble" else ChunkExecutor(k, chunk_steps)
        # a function, not a module attribute, so that the state_dict does not hold the model twice
        self.compiled = torch.compile(model.forward, dynamic=False) if compile else None
        self.padded_batch = 1

    def reset(self, batch_size=1):
        self.executor.reset(batch_size)
        self.padded_batch = batch_size

    def keep(self, rows):  # go on with only the episodes rows ((B,) bool) of a batch
        self.executor.keep(torch.as_tensor(rows, dtype=torch.bool))

    def normalize_qpos(self, qpos):  # the dataset's mean and std, as ACT
        return (qpos - self.qpos_mean) / self.qpos_std

    def normalize_actions(self, actions):  # the training targets
        return (actions - self.action_mean) / self.action_std

    def images_to_tensor(self, images, batch_size):
        """{camera: (B, H, W, 3) uint8, any size} -> (B, n_cam, 3, H, W) in [0, 1] at the config's size and order."""
        if missing := [c for c in self.model.cfg.cameras if c not in images]:
            raise ValueError(f"images lacks cameras {missing}; got {sorted(images)}")
        frames = []
        for cam in self.model.cfg.cameras:
            img = np.asarray(images[cam])
            if img.ndim != 4 or img.shape[0] != batch_size or img.shape[3] != 3 or img.dtype != np.uint8:
                raise ValueError(f"images[{cam!r}] must be (H, W, 3) uint8, or (B={batch_size}, H, W, 3) with "
                                 f"a batch of qpos, got {img.shape} {img.dtype}")
            frame = torch.from_numpy(np.ascontiguousarray(img)).permute(0, 3, 1, 2).float().div(255)  # (B, 3, h, w)
            frames.append(resize_images(frame, self.model.cfg.image_size))  # (B, 3, H, W)
        return torch.stack(frames, 1).to(self.qpos_mean.device)  # (B, n_cam, 3, H, W)

    def query(self, qpos, images):  # (n, A) normalised, (n, n_cam, 3, H, W) -> (n, k, A) normalised chunks
        return self.model(qpos, images)[0] if self.compiled is None else self.compiled_query(qpos, images)

    @torch.no_grad()
    def select_action(self, qpos, images):
        """qpos (14,) and images {camera: (H, W, 3) uint8} -> (14,); or a batch: (B, 14), (B, H, W, 3)
        -> (B, 14), B as given to reset(batch_size=B). Un-normalised joint targets, numpy."""
        a = self.model.cfg.state_dim
        qpos = np.asarray(qpos, dtype=np.float32)
        if qpos.ndim not in (1, 2) or qpos.shape[-1] != a:
            raise ValueError(f"qpos must be ({a},) or (B, {a}), got {qpos.shape}")
        single = qpos.ndim == 1
        if single:
            qpos, images = qpos[None], {cam: np.asarray(img)[None] for cam, img in images.items()}
        if qpos.shape[0] != self.executor.batch_size:
            raise ValueError(f"qpos holds {qpos.shape[0]} episodes but the policy was reset for "
                             f"{self.executor.batch_size}; call policy.reset(batch_size={qpos.shape[0]})")
        rows = self.executor.needs_chunk()  # (B,) the episodes that need a new chunk now
        if rows.any():
            was_training = self.model.training
            self.model.eval()
            q = self.normalize_qpos(torch.from_numpy(qpos[rows.numpy()]).to(self.qpos_mean.device))  # (n, A)
            chunk = self.query(q, self.images_to_tensor(images, len(qpos))[rows.to(q.device)])  # (n, k, A)
            self.model.train(was_training)
            self.executor.add(chunk.float() * self.action_std + self.action_mean, rows)  # un-normalised
        action = self.executor.next().cpu().numpy()  # (B, A)
        return action[0] if single else action

    # -- optional: torch.compile (Policy(compile=True)), for a robot's batch-1 latency ------------------------
    def compiled_query(self, qpos, images):
        """The query through torch.compile (inductor; a C++ compiler on a CPU) with the weights frozen in as
        constants: at the cpu preset on 2 cores a batch-1 query takes about half the time (results/README.md),
        after a first query that compiles (10-35 s). One graph per batch size, so fewer episodes
        than reset's batch are padded up to it; the graph keeps the weights of its first query."""
        n, pad = len(qpos), self.padded_batch - len(qpos)
        if pad > 0:  # the padding rows are discarded
            qpos = torch.cat([qpos, qpos[:1].expand(pad, -1)])  # (padded_batch, A)
            images = torch.cat([images, images[:1].expand(pad, -1, -1, -1, -1)])
        import torch._inductor.config as inductor  # only here: importing it costs a second
        try:
            with inductor.patch(freezing=True):  # weights as constants (torch.compile's options= does not reach it)
                return self.compiled(qpos, images)[0][:n]
        except torch._dynamo.exc.BackendCompilerFailed as e:
            raise RuntimeError("Policy(compile=True): torch.compile could not build the model (its CPU backend needs a "
                               f"C++ compiler such as gcc); use compile=False. {str(e).splitlines()[0] if str(e) else ''}") from e


# ----------------------------------------------------------------------------------------------------
# Checkpoints: plain dicts of tensors, numbers and strings, so torch.load(..., weights_only=True) works.
class WriteError(OSError):
    """A file could not be written (a full disk, a read-only directory); what was at its path is unchanged."""


def atomic_save(obj, path, save=None):
    """save(obj, tmp) (torch.save by default), then rename tmp to path: a crash never leaves half a file, and a
    failed write raises WriteError naming the path and the cause, the file already there intact."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        (save or torch.save)(obj, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # torch.save reports a full disk as its zip writer's RuntimeError
        cause = e.strerror if isinstance(e, OSError) and e.strerror else str(e).strip().splitlines()[0]
        raise WriteError(f"cannot write {path}: {cause} (the file there, if any, is unchanged)") from e
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_policy(path, policy):
    name = next(n for n, cls in MODELS.items() if type(policy.model) is cls)
    atomic_save({"config": policy.model.cfg.to_dict(), "policy": name, "model": policy.state_dict()}, path)


def load_policy(path, mode="ensemble", m=0.01, chunk_steps=None, map_location="cpu", compile=False):
    """A Policy from save_policy's file or train.py's checkpoint (same keys), or from such a dict, loaded."""
    ckpt = path if isinstance(path, dict) else torch.load(path, map_location=map_location, weights_only=True)
    model = MODELS[ckpt["policy"]](InterACTConfig.from_dict(ckpt["config"]))
    policy = Policy(model, mode=mode, m=m, chunk_steps=chunk_steps, compile=compile)
    policy.load_state_dict(ckpt["model"])
    return policy.eval()
