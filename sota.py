"""sota.py: the SO-TA policy model (Sec. III-B, IV, V and VI of the SO-TA paper).

One file, torch only (no torchvision, no downloaded weights, no simulator), in the
paper's reading order (Fig. sota_pipeline, top to bottom). Its input widths come from the
feature layout, lib/layout.py: copied with lib/__init__.py and lib/layout.py it runs
anywhere (tests/test_sota.py does that in an empty folder).

  1. ResNet-18 with GroupNorm + 2D sinusoidal PE -> Z_img (B, T_w, N_patch, d_model)
     (Sec. V-A; block "ResNet + 2D PE")                        ResNet18GN, sincos_2d,
                                                               Policy.encode_frames
  2. MLP token encoders -> Z_force, Z_pose (B, T_w, d_model); F/P conditioning
     projection -> z_fp (B, T_w, d_att) (Sec. V-A)             Policy.force_enc/pose_enc/fp_proj
  3. SO-TA OT-based attention (Sec. V-B, Fig. sota_compact): sub-queries and supply gamma
     (eq. gamma), keys/values, negative-cosine cost (eq. cost), uniform beta,
     log-domain Sinkhorn with duals kappa, nu (eq. sota_ot; eq. ot_obj, ot_marginals),
     tied merge z_sota = sum_l gamma_l z_sub_l, zeta = sum_l gamma_l Pi_l (eq. sota_merge)
                                                               SOTAAttention, sinkhorn
  4. Baselines with the same interfaces (Sec. VI): force-pose-conditioned cross-attention
     (CrossAttention) and concatenation (Policy(fusion="concat"))
  5. Frame-wise modal Transformer over [Z_force, Z_pose, Z_sota] + pooled softmax gate
     -> Z_frame; sinusoidal time encoding + temporal Transformer -> Z_fused (B, T_w, d)
     (Sec. V-C)                                                Policy._frame, Policy.fuse
  6. Diffusion (Sec. III-B): 1D conditional UNet with FiLM (ConditionalUnet1D),
     squared-cosine schedule (DiffusionSchedule, eq. diff_forward), eps-prediction loss
     (Policy.loss, eq. diff_eps), deterministic DDIM (ddim_sample, Policy.sample), EMA
  7. Interpretability (Sec. V-D): leave-one-out modal ratio (Policy.modal_ratios,
     eq. modal_ratio) and the OT heatmap on the patch grid (Policy.heatmap, eq. heatmap)
  8. Presets: PRESETS["paper"] (Table I) and PRESETS["quick"] (a 2-core CPU).

Run:  .venv/bin/python sota.py        (a few seconds: the counts use meta tensors)
prints Table II's parameter counts at the paper preset next to the paper's numbers. The
time of one decision at each preset is a benchmark beside this file:
`.venv/bin/python tools/bench.py model` (about 1 minute on an idle 2-core CPU).

Symbols (the paper's): B batch, T_w observation window, T_h action horizon, N_patch = h*w
patches, N_sub sub-queries, d_model backbone width, d_att OT/attention width, gamma the
supply (row marginal), beta the patch capacity (column marginal), eps_ot the entropic
temperature, N_ot Sinkhorn iterations, kappa/nu the log-domain duals, Pi the plan, zeta the
effective patch weights, N_diff training diffusion steps, N_infer inference steps.

Inputs are 02_preprocess's *normalised* features: o_force (B,T_w,9), o_pose (B,T_w,10),
actions (B,T_h,10) in [-1,1]; images float (N,3,H,W) in [0,1] (the model applies the
ImageNet mean/std itself). Training de-duplicates frames: encode_frames on the distinct
frames of a batch, gather into (B,T_w,N_patch,d_model), then fuse, then loss.

Design choices the paper leaves open (all documented again where they are coded):
- Presets. paper = Table I (224 px, ResNet-18 width 64 with the standard 7x7/2 stem and
  max-pool -> 7x7 = 49 patches, d_model 512, d_att 256, N_sub 2, eps_ot 0.2, N_ot 5, 4 heads).
  quick = 80 px, stem 7x7/2 without max-pool -> 5x5 = 25 patches (measured: the
  encoder sets the CPU step time; 5x5 keeps spatial selection meaningful), ResNet width
  16 (channels 16-32-64-128), d_model 128, d_att 64, 1+1 Transformer layers, UNet
  [64,128,256], everything else as the paper. 9.0 M parameters.
- Denoiser condition. FiLM reads Mish([step_emb; flatten(Z_fused)]) as in Diffusion
  Policy (d_cond = 0). With UNet widths [120,240,480] this gives DP 41.9 M (Table II: 40)
  and, since the concatenation's flattened Z_fused is 2x wider (d_cat = 512+512+10),
  70.0 M for concat (Table II: 69); a compact projection (d_cond > 0) could not
  reproduce the concat row. The FiLM Linear is split into its step part and its
  Z_fused part; the Z_fused part is computed once per decision (UNet.film_cond).
- Table II accounting (param_counts): sota/ca "fusion" = everything from the raw inputs to
  Z_fused including the ResNet (22.2 M; the paper's 21 M only fits with it); concat
  "fusion" = 0 and its ResNet + force MLP (11.4 M) count in the total only, as the
  paper's 69 + 0 = 81 implies.
- zeta = sum_l gamma_l Pi_l sums to sum_l gamma_l^2 (not 1) because Pi's rows sum to
  gamma; the heatmap (eq. heatmap) normalises it.
- The frame-wise Transformer gets a learned modality embedding (which token is which);
  leave-one-out zeroes the token, not its embedding.
- CA uses n_heads heads of d_att/n_heads with cosine/sqrt(d_head) (n_heads = 1 is the
  paper's single-query formula); aux zeta = the mean over heads.
- DDIM uses "trailing" timesteps (the first is always N_diff-1) so any N_infer in
  1..N_diff starts from pure noise; x0 is clipped to [-1,1] at every step.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import numbers
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# The input widths and the windows are the feature layout that 02_preprocess computes
# (lib/layout.py, its one home: plain Python, so importing the model loads no simulator),
# so the model and the features cannot disagree; a checkpoint stores both and load_policy
# checks them.
from lib.layout import FEATURE_LAYOUT as _LAYOUT

FUSIONS = ("sota", "ca", "concat")
MASKABLE = ("force", "pose", "image")
MODALITIES = ("force", "pose", "sota")  # token order of the frame-wise Transformer
IMAGENET_MEAN = (0.485, 0.456, 0.406)   # pixel normalisation (RGB, [0,1] scale)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------- config
# Config fields renamed since checkpoints were first written: old name -> new name,
# applied to every checkpoint read (lib/checkpoint.read_checkpoint).
CONFIG_RENAMED = {"force_extra": "extra"}     # 02_preprocess --force-extra became --extra
# What each Config field may hold (checked first in Config.__post_init__, so that a bad
# --model-json value is one clear error, not a TypeError deep inside the model): the type
# is the field's annotation; every int field is >= 1 except CONFIG_INT_MIN's; the float
# fields lie in CONFIG_FLOAT_RANGE's intervals, (low, high, low included).
CONFIG_INT_MIN = {"d_forcefeat": 0, "d_cond": 0}      # 0 = off
CONFIG_FLOAT_RANGE = {"eps_ot": (0.0, math.inf, False), "cosine_s": (0.0, math.inf, True),
                      "max_beta": (0.0, 1.0, False), "ema_power": (0.0, math.inf, False),
                      "ema_max": (0.0, 1.0, True)}


@dataclass
class Config:
    """All sizes of the policy. Defaults are the quick preset (see PRESETS)."""
    # vision: ResNet-18-GN. Grid = image_size / (stem_stride * (2 if max_pool) * 8).
    image_size: int = 80           # square input, px
    resnet_width: int = 16         # channels of stage 1 (ResNet-18: 64); stages w,2w,4w,8w
    stem_kernel: int = 7
    stem_stride: int = 2
    max_pool: bool = False         # the stem's 3x3 stride-2 max-pool
    gn_group_channels: int = 16    # GroupNorm groups = C // 16 (Diffusion Policy)
    channels_last: bool = True     # channels_last conv layout (1.15-1.7x on CPU)
    # tokens and fusion
    d_model: int = 128
    d_att: int = 64
    n_heads: int = 4               # heads of CA and of both Transformers
    n_layers_frame: int = 1        # frame-wise modal Transformer layers
    n_layers_temporal: int = 1     # temporal Transformer layers
    ff_mult: int = 4               # Transformer feed-forward width = ff_mult * d_model
    N_sub: int = 2
    eps_ot: float = 0.2
    N_ot: int = 5
    d_forcefeat: int = 0           # concat baseline: force MLP width (0: = d_model)
    # windows and features (lib/layout.FEATURE_LAYOUT: 8, 16, 9, 10, 10)
    T_w: int = _LAYOUT["T_w"]
    T_h: int = _LAYOUT["T_h"]
    d_force: int = _LAYOUT["d_force"]
    extra: tuple = ()              # 02_preprocess --extra: input columns past the paper's
    d_pose: int = _LAYOUT["d_pose"]
    d_action: int = _LAYOUT["d_action"]
    # diffusion
    unet_dims: tuple = (64, 128, 256)
    unet_kernel: int = 5
    unet_groups: int = 8
    d_step: int = 64               # diffusion-step embedding width
    d_cond: int = 0                # 0: FiLM reads flattened Z_fused; >0: Linear to d_cond first
    N_diff: int = 100
    N_infer: int = 10
    cosine_s: float = 0.008
    max_beta: float = 0.999
    # EMA (Diffusion Policy): decay = min(ema_max, 1 - (1 + step)^-ema_power)
    ema_power: float = 0.75
    ema_max: float = 0.9999

    def __post_init__(self):
        self._check_fields()
        self.unet_dims = tuple(int(d) for d in self.unet_dims)
        if self.d_model % self.n_heads or self.d_att % self.n_heads:
            raise ValueError(f"error: d_model={self.d_model} and d_att={self.d_att} "
                             f"must be divisible by n_heads={self.n_heads}")
        if self.d_model % 4:
            raise ValueError("error: d_model must be divisible by 4 (2D sinusoidal PE)")
        if not 1 <= self.N_infer <= self.N_diff:
            raise ValueError(f"error: N_infer={self.N_infer} must be in 1..N_diff={self.N_diff}")
        if any(d % self.unet_groups for d in self.unet_dims):
            raise ValueError(f"error: unet_dims={self.unet_dims} must be divisible by "
                             f"unet_groups={self.unet_groups}")
        if self.T_h % 2 ** (len(self.unet_dims) - 1):
            raise ValueError(f"error: T_h={self.T_h} must be divisible by "
                             f"2^(len(unet_dims)-1)={2 ** (len(self.unet_dims) - 1)} (UNet levels)")
        if self.grid[0] < 1:
            raise ValueError(f"error: image_size={self.image_size} is too small for the ResNet")

    def _check_fields(self):
        """Types and ranges of the fields (CONFIG_INT_MIN, CONFIG_FLOAT_RANGE); ValueError
        naming the first bad field. A bool is not taken for an int (JSON true is no size)."""
        def is_int(v):
            return isinstance(v, numbers.Integral) and not isinstance(v, bool)
        for f in dataclasses.fields(self):
            v, name = getattr(self, f.name), f.name
            if f.type == "bool" and not isinstance(v, bool):
                raise ValueError(f"error: {name}={v!r} must be true or false")
            if f.type == "int":
                least = CONFIG_INT_MIN.get(name, 1)
                if not is_int(v) or v < least:
                    raise ValueError(f"error: {name}={v!r} must be an integer >= {least}")
            if f.type == "float":
                lo, hi, closed = CONFIG_FLOAT_RANGE.get(name, (-math.inf, math.inf, True))
                ok = (isinstance(v, numbers.Real) and not isinstance(v, bool)
                      and (lo <= v if closed else lo < v) and v <= hi)
                if not ok:
                    rng = (f"{'>=' if closed else '>'} {lo:g}" if hi == math.inf else
                           f"in {'[' if closed else '('}{lo:g}, {hi:g}]")
                    raise ValueError(f"error: {name}={v!r} must be a number {rng}")
            if name == "unet_dims" and (isinstance(v, (str, bytes)) or not hasattr(v, "__len__")
                                        or not len(v) or not all(is_int(d) and d >= 1 for d in v)):
                raise ValueError(f"error: unet_dims={v!r} must be a non-empty list of integers >= 1")
            if name == "extra" and (isinstance(v, (str, bytes)) or not hasattr(v, "__iter__")
                                    or not all(isinstance(e, str) for e in v)):
                raise ValueError(f"error: extra={v!r} must be a list of feature names")

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        """Inverse of dataclasses.asdict; an unknown key is an error (typos). A stored
        checkpoint's renamed fields are mapped by lib/checkpoint.read_checkpoint."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"error: unknown Config field(s) {unknown}")
        return cls(**d)

    @property
    def grid(self) -> tuple:
        """Patch grid (h, w) for image_size: 224 paper -> 7x7, 80 quick -> 5x5."""
        s = _conv_out(self.image_size, self.stem_kernel, self.stem_stride, self.stem_kernel // 2)
        if self.max_pool:
            s = _conv_out(s, 3, 2, 1)
        for _ in range(3):          # stages 2-4 halve (3x3 stride-2 conv, pad 1)
            s = _conv_out(s, 3, 2, 1)
        return (s, s)

    @property
    def N_patch(self) -> int:
        h, w = self.grid
        return h * w

    @property
    def d_vis(self) -> int:
        return 8 * self.resnet_width


def _conv_out(n, k, s, p):
    return (n + 2 * p - k) // s + 1


PRESETS = {
    # Table I. The UNet widths make the DP part about 40 M (Table II) with FiLM reading the
    # flattened Z_fused (see Diffusion section and docs/choices.md, "Denoiser condition").
    "paper": Config(image_size=224, resnet_width=64, stem_stride=2, max_pool=True,
                    d_model=512, d_att=256, n_heads=4, n_layers_frame=1, n_layers_temporal=2,
                    N_sub=2, eps_ot=0.2, N_ot=5,
                    unet_dims=(120, 240, 480), d_step=128, d_cond=0,
                    N_diff=100, N_infer=10),
    # 2-core CPU: 80 px, no max-pool -> 5x5 grid; width 16 (the encoder sets the step time).
    "quick": Config(),
}


# ----------------------------------------------------------------------------- Sinkhorn
def sinkhorn(cost, gamma, beta, eps, n_iters):
    """Entropic OT plan by log-domain Sinkhorn (eq. sota_ot; Sec. III-C eq. ot_obj/ot_marginals).

    cost (..., N_sub, N_patch); gamma (..., N_sub) row marginal (supply); beta (..., N_patch)
    or (N_patch,) column marginal (capacity); eps = eps_ot; n_iters = N_ot.
    Returns Pi (..., N_sub, N_patch), float32. Each iteration updates kappa (rows) then nu
    (columns), so after the last one the column sums equal beta exactly and the row sums
    carry the remaining error. Runs in float32 with autocast off: the plan lives in the
    kernel's tail, which fp16/bf16 loses. Differentiable (unrolled).
    """
    with torch.autocast(device_type=cost.device.type, enabled=False):
        C = cost.float()
        log_gamma = gamma.float().clamp_min(1e-30).log()          # (..., N_sub)
        log_beta = beta.float().clamp_min(1e-30).log()            # (..., N_patch)
        log_beta = log_beta.expand(C.shape[:-2] + C.shape[-1:])
        log_K = -C / eps                                           # (..., N_sub, N_patch)
        nu = torch.zeros_like(log_beta)
        kappa = torch.zeros_like(log_gamma)
        for _ in range(n_iters):
            # kappa_l <- log gamma_l - log sum_p exp(-C_lp / eps_ot + nu_p)
            kappa = log_gamma - torch.logsumexp(log_K + nu.unsqueeze(-2), dim=-1)
            # nu_p <- log beta_p - log sum_l exp(-C_lp / eps_ot + kappa_l)
            nu = log_beta - torch.logsumexp(log_K + kappa.unsqueeze(-1), dim=-2)
        # Pi_lp = exp(kappa_l - C_lp / eps_ot + nu_p)
        return torch.exp(kappa.unsqueeze(-1) + log_K + nu.unsqueeze(-2))


# ----------------------------------------------------------------------------- vision
def _gn(c, group_channels):
    """GroupNorm with about c // group_channels groups (Diffusion Policy: c // 16), rounded
    down to a divisor of c."""
    g = max(1, c // group_channels)
    while c % g:
        g -= 1
    return nn.GroupNorm(g, c)


class BasicBlock(nn.Module):
    """ResNet basic block with GroupNorm (BatchNorm and EMA do not mix)."""

    def __init__(self, c_in, c_out, stride, gc):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.gn1 = _gn(c_out, gc)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.gn2 = _gn(c_out, gc)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out, gc))

    def forward(self, x):
        y = F.relu(self.gn1(self.conv1(x)))
        y = self.gn2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


class ResNet18GN(nn.Module):
    """ResNet-18 trunk (no pooling, no fc), GroupNorm. (N,3,H,W) -> (N, 8w, h, w)."""

    def __init__(self, cfg: Config):
        super().__init__()
        w, gc = cfg.resnet_width, cfg.gn_group_channels
        k = cfg.stem_kernel
        stem = [nn.Conv2d(3, w, k, cfg.stem_stride, k // 2, bias=False), _gn(w, gc), nn.ReLU()]
        if cfg.max_pool:
            stem.append(nn.MaxPool2d(3, 2, 1))
        self.stem = nn.Sequential(*stem)
        layers, c = [], w
        for i, c_out in enumerate((w, 2 * w, 4 * w, 8 * w)):
            stride = 1 if i == 0 else 2
            layers += [BasicBlock(c, c_out, stride, gc), BasicBlock(c_out, c_out, 1, gc)]
            c = c_out
        self.layers = nn.Sequential(*layers)

    def forward(self, x):
        return self.layers(self.stem(x))


def sincos_1d(n, d, device=None):
    """Sinusoidal encoding (n, d) of positions 0..n-1 (Vaswani et al.)."""
    pos = torch.arange(n, dtype=torch.float32, device=device)[:, None]
    i = torch.arange(d // 2, dtype=torch.float32, device=device)[None]
    ang = pos / (10000.0 ** (2 * i / d))
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


def sincos_2d(h, w, d, device=None):
    """Deterministic 2D PE (h*w, d): half the channels encode the row, half the column."""
    pe_r = sincos_1d(h, d // 2, device)[:, None, :].expand(h, w, d // 2)
    pe_c = sincos_1d(w, d // 2, device)[None, :, :].expand(h, w, d // 2)
    return torch.cat([pe_r, pe_c], dim=-1).reshape(h * w, d)


def mlp(d_in, d_hidden, d_out):
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.Mish(), nn.Linear(d_hidden, d_out))


# ----------------------------------------------------------------------------- attention
class SOTAAttention(nn.Module):
    """OT-based attention of Sec. V-B (Fig. sota_compact). Shapes use n = (B*T_w)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.N_sub, self.d_att, self.eps_ot, self.N_ot = cfg.N_sub, cfg.d_att, cfg.eps_ot, cfg.N_ot
        self.proj_qry = nn.Linear(cfg.d_att, cfg.N_sub * cfg.d_att)
        self.proj_gamma = nn.Linear(cfg.d_att, cfg.N_sub)
        self.proj_key = nn.Linear(cfg.d_model, cfg.d_att)
        self.proj_val = nn.Linear(cfg.d_model, cfg.d_att)

    def forward(self, z_fp, Z_img):
        """z_fp (n, d_att), Z_img (n, N_patch, d_model) -> z_sota (n, d_att), aux."""
        n, P, _ = Z_img.shape
        z_qry = self.proj_qry(z_fp).view(n, self.N_sub, self.d_att)   # (n, N_sub, d_att)
        gamma = torch.softmax(self.proj_gamma(z_fp).float(), dim=-1)   # eq. (gamma)
        z_key = self.proj_key(Z_img)                                   # (n, P, d_att)
        z_val = self.proj_val(Z_img)                                   # (n, P, d_att)
        # The cost and the plan in float32 even under autocast: the einsum would otherwise
        # run in bf16/fp16 and the cosines lose their third digit before the Sinkhorn.
        with torch.autocast(device_type=Z_img.device.type, enabled=False):
            # eq. (cost): negative cosine between l2-normalised sub-queries and keys
            C = -torch.einsum("nld,npd->nlp", F.normalize(z_qry.float(), dim=-1),
                              F.normalize(z_key.float(), dim=-1))      # (n, N_sub, P)
            beta = torch.full((P,), 1.0 / P, device=Z_img.device)     # uniform capacity
            Pi = sinkhorn(C, gamma, beta, self.eps_ot, self.N_ot)      # eq. (sota_ot)
            # eq. (sota_merge): tied merge, zeta = sum_l gamma_l Pi_l (sums to sum_l gamma_l^2)
            zeta = torch.einsum("nl,nlp->np", gamma, Pi)               # (n, P)
        z_sota = torch.einsum("np,npd->nd", zeta.to(z_val.dtype), z_val)  # (n, d_att)
        return z_sota, {"zeta": zeta, "gamma": gamma, "Pi": Pi}


class CrossAttention(nn.Module):
    """Force-pose-conditioned cross-attention baseline (Sec. VI-B): one query, softmax over
    patches of cosine / sqrt(d_head); n_heads heads of d_head = d_att / n_heads (Table I:
    4 heads). With n_heads = 1 this is exactly the paper's formula with sqrt(d_att)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.h, self.d_att = cfg.n_heads, cfg.d_att
        self.proj_qry = nn.Linear(cfg.d_att, cfg.d_att)
        self.proj_key = nn.Linear(cfg.d_model, cfg.d_att)
        self.proj_val = nn.Linear(cfg.d_model, cfg.d_att)

    def forward(self, z_fp, Z_img):
        n, P, _ = Z_img.shape
        dh = self.d_att // self.h
        q = F.normalize(self.proj_qry(z_fp).view(n, self.h, dh).float(), dim=-1)
        k = F.normalize(self.proj_key(Z_img).view(n, P, self.h, dh).float(), dim=-1)
        v = self.proj_val(Z_img).view(n, P, self.h, dh)
        zeta_h = torch.softmax(torch.einsum("nhd,nphd->nhp", q, k) / math.sqrt(dh), dim=-1)
        z_ca = torch.einsum("nhp,nphd->nhd", zeta_h.to(v.dtype), v).reshape(n, self.d_att)
        return z_ca, {"zeta": zeta_h.mean(1), "zeta_heads": zeta_h}


def _transformer(cfg, n_layers):
    layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.ff_mult * cfg.d_model,
                                       dropout=0.0, activation="gelu", batch_first=True,
                                       norm_first=True)
    return nn.TransformerEncoder(layer, n_layers, norm=nn.LayerNorm(cfg.d_model),
                                 enable_nested_tensor=False)


# ----------------------------------------------------------------------------- diffusion
class DiffusionSchedule:
    """Squared-cosine DDPM schedule ("squaredcos_cap_v2", Nichol & Dhariwal 2021).

    alpha_bar(t) = cos^2(((t / N_diff) + s) / (1 + s) * pi/2), s = 0.008;
    beta_i = min(1 - alpha_bar(i+1)/alpha_bar(i), max_beta) is G^diff_s of eq. (diff_forward);
    alphas_cumprod[i] = prod_{j<=i} (1 - beta_j) (index i = diffusion step i+1 of the paper).
    """

    def __init__(self, N_diff=100, s=0.008, max_beta=0.999):
        self.N_diff = N_diff
        f = lambda t: math.cos((t / N_diff + s) / (1 + s) * math.pi / 2) ** 2
        betas = [min(1 - f(i + 1) / f(i), max_beta) for i in range(N_diff)]
        self.betas = torch.tensor(betas, dtype=torch.float64)
        self.alphas_cumprod = torch.cumprod(1 - self.betas, 0)    # float64 (N_diff,)

    def add_noise(self, y0, eps, s):
        """y_s = sqrt(abar_s) y0 + sqrt(1 - abar_s) eps (closed form of eq. diff_forward).
        y0, eps (B, T_h, d); s (B,) long in [0, N_diff)."""
        ab = self.alphas_cumprod.to(y0.device)[s].to(y0.dtype).view(-1, 1, 1)
        return ab.sqrt() * y0 + (1 - ab).sqrt() * eps

    def ddim_timesteps(self, n_infer):
        """n_infer decreasing steps, 'trailing' spacing: the first is always N_diff-1 (pure
        noise), so even N_infer = 1 starts from the right noise level."""
        if not 1 <= n_infer <= self.N_diff:
            raise ValueError(f"error: n_infer={n_infer} must be in 1..N_diff={self.N_diff}")
        ts = [round(self.N_diff - k * self.N_diff / n_infer) - 1 for k in range(n_infer)]
        return ts


def ddim_sample(eps_fn, noise, schedule: DiffusionSchedule, n_infer, clip=1.0):
    """Deterministic DDIM (eta = 0). eps_fn(y (B,T_h,d), s (B,) long) -> eps_hat.
    x0 is clipped to [-clip, clip] each step and eps re-derived from the clipped x0, so the
    last step returns the clipped x0. Returns y_0 (B, T_h, d)."""
    y = noise
    ab_all = schedule.alphas_cumprod
    ts = schedule.ddim_timesteps(n_infer)
    for k, t in enumerate(ts):
        ab_t = float(ab_all[t])
        ab_prev = float(ab_all[ts[k + 1]]) if k + 1 < len(ts) else 1.0
        s = torch.full((y.shape[0],), t, dtype=torch.long, device=y.device)
        eps = eps_fn(y, s)
        x0 = (y - math.sqrt(1 - ab_t) * eps) / math.sqrt(ab_t)
        x0 = x0.clamp(-clip, clip)
        eps = (y - math.sqrt(ab_t) * x0) / math.sqrt(1 - ab_t)
        y = math.sqrt(ab_prev) * x0 + math.sqrt(1 - ab_prev) * eps
    return y


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in, c_out, k, groups):
        super().__init__(nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class CondResBlock1D(nn.Module):
    """Conv-GN-Mish x2 with FiLM (per-channel scale and bias) between them.
    The FiLM Linear reads Mish([step_emb ; cond]); since Mish is elementwise it splits into
    W_s Mish(step_emb) + (W_c Mish(cond) + b), and the second term, fixed during one
    decision, is computed once (UNet.film_cond) and reused at every DDIM step."""

    def __init__(self, c_in, c_out, d_step, d_cond, k, groups):
        super().__init__()
        self.c_out = c_out
        self.block1 = Conv1dBlock(c_in, c_out, k, groups)
        self.block2 = Conv1dBlock(c_out, c_out, k, groups)
        self.film_step = nn.Linear(d_step, 2 * c_out, bias=False)
        self.film_cond = nn.Linear(d_cond, 2 * c_out)
        self.res = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x, step_m, film_c):
        """x (B, C_in, T); step_m = Mish(step_emb) (B, d_step); film_c (B, 2 C_out)."""
        h = self.block1(x)
        sb = (self.film_step(step_m) + film_c).unsqueeze(-1)
        scale, bias = sb[:, :self.c_out], sb[:, self.c_out:]
        h = self.block2(scale * h + bias)
        return h + self.res(x)


class ConditionalUnet1D(nn.Module):
    """1D conditional UNet over the action chunk's time axis (Diffusion Policy).

    eps_hat(y_s, s, Z_fused) of eq. (diff_eps). The condition is the flattened Z_fused
    (T_w * d), optionally first projected to d_cond; every residual block reads it through
    FiLM together with the sinusoidal diffusion-step embedding."""

    def __init__(self, cfg: Config, d_fused: int):
        super().__init__()
        dims, k, g, ds = cfg.unet_dims, cfg.unet_kernel, cfg.unet_groups, cfg.d_step
        d_flat = cfg.T_w * d_fused
        if cfg.d_cond > 0:
            self.cond_proj = nn.Sequential(nn.Linear(d_flat, cfg.d_cond), nn.Mish())
            d_cond = cfg.d_cond
        else:
            self.cond_proj = nn.Identity()
            d_cond = d_flat
        self.d_step = ds
        self.step_mlp = nn.Sequential(nn.Linear(ds, 4 * ds), nn.Mish(), nn.Linear(4 * ds, ds))
        blk = lambda ci, co: CondResBlock1D(ci, co, ds, d_cond, k, g)
        chans = (cfg.d_action,) + tuple(dims)
        self.down = nn.ModuleList()
        for i, (ci, co) in enumerate(zip(chans[:-1], chans[1:])):
            last = i == len(dims) - 1
            self.down.append(nn.ModuleList([blk(ci, co), blk(co, co),
                                            nn.Conv1d(co, co, 3, 2, 1) if not last else nn.Identity()]))
        self.mid = nn.ModuleList([blk(dims[-1], dims[-1]), blk(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for ci, co in reversed(list(zip(chans[1:-1], chans[2:]))):    # (dim_in, dim_out) pairs
            self.up.append(nn.ModuleList([blk(2 * co, ci), blk(ci, ci),
                                          nn.ConvTranspose1d(ci, ci, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(dims[0], dims[0], k, g), nn.Conv1d(dims[0], cfg.d_action, 1))

    def _blocks(self):
        for lvl in self.down:
            yield from lvl[:2]
        yield from self.mid
        for lvl in self.up:
            yield from lvl[:2]

    def film_cond(self, Z_fused):
        """Z_fused (B, T_w, d) -> list of per-block FiLM terms (B, 2 C); once per decision."""
        c = F.mish(self.cond_proj(Z_fused.flatten(1)))
        return [b.film_cond(c) for b in self._blocks()]

    def forward(self, y, s, films):
        """y (B, T_h, d_action) noisy chunk; s (B,) long step; films from film_cond."""
        step_m = F.mish(self.step_mlp(sincos_1d_at(s, self.d_step)))
        x = y.transpose(1, 2)                                      # (B, d_action, T_h)
        it = iter(films)
        skips = []
        for b1, b2, down in self.down:
            x = b2(b1(x, step_m, next(it)), step_m, next(it))
            skips.append(x)
            x = down(x)
        for b in self.mid:
            x = b(x, step_m, next(it))
        for b1, b2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = b2(b1(x, step_m, next(it)), step_m, next(it))
            x = up(x)
        return self.final(x).transpose(1, 2)                       # (B, T_h, d_action)


def sincos_1d_at(s, d):
    """Sinusoidal embedding (B, d) of integer diffusion steps s (B,)."""
    i = torch.arange(d // 2, dtype=torch.float32, device=s.device)
    ang = s.float()[:, None] * torch.exp(-math.log(10000.0) * i / (d // 2 - 1))[None]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


# ----------------------------------------------------------------------------- policy
def frames_to_tensor(frames):
    """(N, H, W, 3) uint8 frames (numpy or torch) -> (N, 3, H, W) float in [0, 1], the input
    of Policy.encode_frames (the model applies its own pixel normalisation). The permuted
    view keeps channels_last strides, which the convolutions want."""
    if not isinstance(frames, torch.Tensor):
        frames = torch.from_numpy(np.ascontiguousarray(frames))
    return frames.permute(0, 3, 1, 2).float().div_(255.0)


class Policy(nn.Module):
    """Tri-modal diffusion policy with SO-TA ("sota"), cross-attention ("ca") or
    concatenation ("concat") fusion (Fig. sota_pipeline, Sec. VI).

    mask: subset of {"force", "pose", "image"}; those normalised inputs are zeroed inside
    the policy (o_force / o_pose before their encoders; image: the patch tokens / pooled
    feature), so training and rollout mask the same way.
    """

    def __init__(self, cfg: Config, fusion: str = "sota", mask=()):
        super().__init__()
        if fusion not in FUSIONS:
            raise ValueError(f"error: fusion={fusion!r} must be one of {FUSIONS}")
        self.cfg, self.fusion = cfg, fusion
        self.set_mask(mask)
        self.schedule = DiffusionSchedule(cfg.N_diff, cfg.cosine_s, cfg.max_beta)
        self.register_buffer("pix_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pix_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        # ---- vision: ResNet-18-GN (block "ResNet + 2D PE")
        self.resnet = ResNet18GN(cfg)
        if cfg.channels_last:
            self.resnet.to(memory_format=torch.channels_last)
        d = cfg.d_model
        if fusion == "concat":
            dff = cfg.d_forcefeat or d
            self.force_mlp = mlp(cfg.d_force, dff, dff)                # z_force (Sec. VI-A)
            self.d_fused = cfg.d_vis + dff + cfg.d_pose                # d_cat
        else:
            self.patch_proj = nn.Conv2d(cfg.d_vis, d, 1)               # 8w channels -> d_model
            # ---- token encoders and F/P conditioning projection (Sec. V-A)
            self.force_enc = mlp(cfg.d_force, d, d)                    # -> Z_force
            self.pose_enc = mlp(cfg.d_pose, d, d)                      # -> Z_pose
            self.fp_proj = nn.Linear(2 * d, cfg.d_att)                 # -> z_fp
            self.attn = SOTAAttention(cfg) if fusion == "sota" else CrossAttention(cfg)
            self.att_out = nn.Linear(cfg.d_att, d)                     # z_sota (d_att) -> token (d_model)
            # ---- frame-wise modal fusion (Sec. V-C)
            self.modal_emb = nn.Parameter(torch.zeros(3, d))           # which token is which
            nn.init.normal_(self.modal_emb, std=0.02)
            self.frame_tf = _transformer(cfg, cfg.n_layers_frame)
            self.gate_head = nn.Linear(d, 3)                           # pooled -> w_gate
            # ---- temporal Transformer
            self.temporal_tf = _transformer(cfg, cfg.n_layers_temporal)
            self.d_fused = d
        # ---- diffusion denoiser
        self.unet = ConditionalUnet1D(cfg, self.d_fused)

    def set_mask(self, mask):
        """Change the zero-mask (e.g. an evaluation-time ablation of a trained policy)."""
        bad = sorted(set(mask) - set(MASKABLE))
        if bad:
            raise ValueError(f"error: mask {bad} not in {MASKABLE}")
        self.mask = tuple(sorted(set(mask)))

    # -------------------------------------------------------------- vision
    def encode_frames(self, img):
        """img (N, 3, H, W) float in [0,1] -> Z_img tokens (N, N_patch, d_model) with 2D PE;
        for concat the pooled ResNet feature as one token: (N, 1, d_vis)."""
        N = img.shape[0]
        if "image" in self.mask:      # masked: the tokens are zeros anyway; skip the ResNet
            P, dd = (1, self.cfg.d_vis) if self.fusion == "concat" else (self.cfg.N_patch, self.cfg.d_model)
            return img.new_zeros(N, P, dd)
        x = (img - self.pix_mean) / self.pix_std
        if self.cfg.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        fmap = self.resnet(x)                                          # (N, 8w, h, w)
        if self.fusion == "concat":
            return fmap.mean(dim=(2, 3)).unsqueeze(1)                  # z_vis (N, 1, d_vis)
        fmap = self.patch_proj(fmap)                                   # (N, d_model, h, w)
        h, w = fmap.shape[-2:]
        tokens = fmap.flatten(2).transpose(1, 2)                       # (N, h*w, d_model)
        return tokens + sincos_2d(h, w, tokens.shape[-1], tokens.device).to(tokens.dtype)

    # -------------------------------------------------------------- fusion
    def _masked(self, Z_img, o_force, o_pose):
        if "force" in self.mask:
            o_force = torch.zeros_like(o_force)
        if "pose" in self.mask:
            o_pose = torch.zeros_like(o_pose)
        if "image" in self.mask:
            Z_img = torch.zeros_like(Z_img)
        return Z_img, o_force, o_pose

    def _tokens(self, Z_img, o_force, o_pose):
        """-> (tokens (n, 3, d_model) = [Z_force, Z_pose, Z_sota], aux), n = B*T_w."""
        B, T = o_force.shape[:2]
        Z_force = self.force_enc(o_force)                              # (B, T_w, d_model)
        Z_pose = self.pose_enc(o_pose)                                 # (B, T_w, d_model)
        z_fp = self.fp_proj(torch.cat([Z_force, Z_pose], -1))          # (B, T_w, d_att)
        P = Z_img.shape[-2]
        z_att, aux = self.attn(z_fp.reshape(B * T, -1), Z_img.reshape(B * T, P, -1))
        Z_sota = self.att_out(z_att).view(B, T, -1)                    # (B, T_w, d_model)
        tokens = torch.stack([Z_force, Z_pose, Z_sota], dim=2).view(B * T, 3, -1)
        aux = {**aux, "z_att": z_att}    # z_sota (eq. sota_merge) or z_ca: what the image gave
        return tokens, {k: v.view(B, T, *v.shape[1:]) for k, v in aux.items()}

    def _frame(self, tokens):
        """Frame-wise modal Transformer + pooled softmax gate. tokens (n,3,d) -> Z_frame (n,d), gate (n,3)."""
        H = self.frame_tf(tokens + self.modal_emb)                     # (n, 3, d_model)
        gate = torch.softmax(self.gate_head(H.mean(1)), dim=-1)        # w_gate (n, 3)
        return torch.einsum("nm,nmd->nd", gate, H), gate

    def fuse(self, Z_img, o_force, o_pose):
        """Z_img (B, T_w, N_patch, d_model) [concat: (B, T_w, 1, d_vis) or (B, T_w, d_vis)],
        o_force (B, T_w, 9), o_pose (B, T_w, 10) normalised -> (Z_fused (B, T_w, d), aux).
        aux: zeta (B,T_w,N_patch), gamma (B,T_w,N_sub), Pi (B,T_w,N_sub,N_patch) [sota],
        z_att (B,T_w,d_att) (z_sota [sota], z_ca [ca]), gate (B,T_w,3), Z_frame
        (B,T_w,d_model) [sota, ca]; {} for concat."""
        B, T = o_force.shape[:2]
        if self.fusion == "concat":
            Z_img = Z_img.reshape(B, T, -1)
        Z_img, o_force, o_pose = self._masked(Z_img, o_force, o_pose)
        if self.fusion == "concat":
            return torch.cat([Z_img, self.force_mlp(o_force), o_pose], dim=-1), {}
        tokens, aux = self._tokens(Z_img, o_force, o_pose)
        Z_frame, gate = self._frame(tokens)
        Z_frame = Z_frame.view(B, T, -1)
        x = Z_frame + sincos_1d(T, Z_frame.shape[-1], Z_frame.device).to(Z_frame.dtype)
        Z_fused = self.temporal_tf(x)                                  # (B, T_w, d_model)
        aux.update(gate=gate.view(B, T, 3), Z_frame=Z_frame)
        return Z_fused, aux

    def encode_obs(self, frames, o_force, o_pose):
        """Convenience: frames (B, T_w, 3, H, W) in [0,1] -> fuse(...). No de-duplication."""
        B, T = frames.shape[:2]
        Z_img = self.encode_frames(frames.flatten(0, 1))
        return self.fuse(Z_img.view(B, T, *Z_img.shape[1:]), o_force, o_pose)

    # -------------------------------------------------------------- diffusion
    def loss(self, Z_fused, actions, n_draws=1, generator=None):
        """eq. (diff_eps): mean ||eps - eps_hat(y_s, s, Z_fused)||^2 over n_draws noise draws per
        observation. Z_fused (B, T_w, d); actions (B, T_h, 10) normalised."""
        films = self.unet.film_cond(Z_fused)                           # once per observation
        y0 = actions
        if n_draws > 1:
            films = [f.repeat_interleave(n_draws, 0) for f in films]
            y0 = actions.repeat_interleave(n_draws, 0)
        s = torch.randint(0, self.cfg.N_diff, (y0.shape[0],), device=y0.device, generator=generator)
        eps = torch.randn(y0.shape, device=y0.device, dtype=y0.dtype, generator=generator)
        y_s = self.schedule.add_noise(y0, eps, s)
        return F.mse_loss(self.unet(y_s, s, films), eps)

    @torch.no_grad()
    def sample(self, Z_fused, n_infer=None, noise=None, generator=None):
        """Deterministic DDIM given the noise: -> (B, T_h, 10) normalised actions in [-1,1]."""
        n_infer = self.cfg.N_infer if n_infer is None else n_infer
        B = Z_fused.shape[0]
        if noise is None:
            noise = torch.randn(B, self.cfg.T_h, self.cfg.d_action, device=Z_fused.device,
                                generator=generator)
        films = self.unet.film_cond(Z_fused)                           # once per decision
        return ddim_sample(lambda y, s: self.unet(y, s, films), noise, self.schedule, n_infer)

    # -------------------------------------------------------------- interpretability
    def modal_ratios(self, Z_img, o_force, o_pose):
        """eq. (modal_ratio): leave-one-out influence of (force, pose, sota) tokens on
        Z_frame. Returns (B, T_w, 3), non-negative, sums to 1 over the last axis."""
        if self.fusion == "concat":
            raise ValueError("error: modal_ratios needs the frame-wise Transformer (sota or ca)")
        B, T = o_force.shape[:2]
        Z_img, o_force, o_pose = self._masked(Z_img, o_force, o_pose)
        tokens, _ = self._tokens(Z_img, o_force, o_pose)
        Z_frame, _ = self._frame(tokens)
        diffs = []
        for m in range(3):
            t_m = tokens.clone()
            t_m[:, m] = 0.0              # zero token m (its modality embedding stays)
            diffs.append((Z_frame - self._frame(t_m)[0]).norm(dim=-1))
        diffs = torch.stack(diffs, -1)                                  # (n, 3)
        ratios = diffs / diffs.sum(-1, keepdim=True).clamp_min(1e-12)
        return ratios.view(B, T, 3)

    def heatmap(self, Z_img, o_force, o_pose, ratios=None):
        """eq. (heatmap): w_sota * zeta / sum_p zeta on the patch grid -> (B, T_w, h, w).
        ratios: modal_ratios(...) if already computed (saves a pass)."""
        if self.fusion == "concat":
            raise ValueError("error: heatmap needs patch weights zeta (sota or ca)")
        _, aux = self.fuse(Z_img, o_force, o_pose)
        if ratios is None:
            ratios = self.modal_ratios(Z_img, o_force, o_pose)
        zeta = aux["zeta"]
        zeta_n = zeta / zeta.sum(-1, keepdim=True).clamp_min(1e-30)
        hm = ratios[..., 2:3] * zeta_n                                   # (B, T_w, P)
        P = hm.shape[-1]
        h, w = self.cfg.grid if self.cfg.N_patch == P else (int(round(math.sqrt(P))),) * 2
        if h * w != P:
            raise ValueError(f"error: cannot place {P} patches on a grid")
        return hm.view(*hm.shape[:2], h, w)


# ----------------------------------------------------------------------------- EMA
class EMA:
    """Exponential moving average of a model's weights, used for evaluation.
    decay(step) = min(ema_max, 1 - (1 + step)^-power) (Diffusion Policy); step 0 -> decay 0,
    so the first update copies the model."""

    def __init__(self, model: nn.Module, power=0.75, max_decay=0.9999):
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    def decay(self, step=None):
        step = self.step if step is None else step
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + step) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module):
        d = self.decay()
        # One multi-tensor kernel per op instead of two small ops per parameter (~100
        # tensors); the same element-wise arithmetic as pe.mul_(d).add_(p, alpha=1-d).
        # A frozen weight (requires_grad False, e.g. 03_train --freeze-encoder) is copied:
        # d*p + (1-d)*p is not p in floating point, and the EMA encoder must stay the one
        # whose tokens 03_train caches.
        pairs = list(zip(self.model.parameters(), model.parameters()))
        ema_p = [pe for pe, p in pairs if p.requires_grad]
        torch._foreach_mul_(ema_p, d)
        torch._foreach_add_(ema_p, [p.detach() for pe, p in pairs if p.requires_grad],
                            alpha=1 - d)
        for pe, p in pairs:
            if not p.requires_grad:
                pe.copy_(p)
        for be, b in zip(self.model.buffers(), model.buffers()):
            be.copy_(b)
        self.step += 1

    def state_dict(self):
        return {"model": self.model.state_dict(), "step": self.step,
                "power": self.power, "max_decay": self.max_decay}

    def load_state_dict(self, sd):
        self.model.load_state_dict(sd["model"])
        self.step, self.power, self.max_decay = sd["step"], sd["power"], sd["max_decay"]


# ----------------------------------------------------------------------------- counts
def param_counts(policy: Policy) -> dict:
    """Table II accounting. dp: the denoiser (UNet incl. its condition and step MLPs).
    fusion: for sota/ca everything from the raw inputs to Z_fused, ResNet included (the
    paper's 21 M only fits with the ResNet in it). For concat the paper reports 0 M fusion
    and 81 M total, i.e. the ResNet + force MLP counted in the total only: 'encoders'."""
    n = lambda m: sum(p.numel() for p in m.parameters())
    dp = n(policy.unet)
    total = n(policy)
    if policy.fusion == "concat":
        return {"dp": dp, "fusion": 0, "encoders": total - dp, "total": total}
    return {"dp": dp, "fusion": total - dp, "encoders": 0, "total": total}


TABLE_II_M = {"sota": (40, 21, 61), "ca": (40, 21, 61), "concat": (69, 0, 81)}


def main():
    ap = argparse.ArgumentParser(description="Print Table II's parameter counts at the paper "
                                             "preset, next to the paper's (CPU timings of one "
                                             "decision: tools/bench.py model).")
    ap.parse_args()
    print("Table II, paper preset, M parameters (paper's value in brackets)")
    print(f"{'fusion':8s} {'DP':>12s} {'fusion':>12s} {'encoders':>9s} {'total':>12s}")
    for fu in FUSIONS:
        with torch.device("meta"):          # counts only: no memory, no init time
            c = param_counts(Policy(PRESETS["paper"], fu))
        pd, pf, pt = TABLE_II_M[fu]
        print(f"{fu:8s} {c['dp']/1e6:6.1f} [{pd:3d}] {c['fusion']/1e6:6.1f} [{pf:3d}] "
              f"{c['encoders']/1e6:9.1f} {c['total']/1e6:6.1f} [{pt:3d}]")
    print("(sota/ca: fusion includes the ResNet-18-GN, 11.2 M; concat: ResNet + force MLP are "
          "'encoders', counted in the total only, as Table II does)")


if __name__ == "__main__":
    main()
