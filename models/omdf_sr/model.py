"""OmDF-SR: Omni-Directional Focus and Scale super-resolution (Sun & Song), on the Omni-SR design
(Wang et al., CVPR 2023), written for fast inference export.

Structure (numbers refer to the OmDF-SR paper's equations):

    I_LR ─ conv3x3 ─ X0 ─ OSAG × n ─ conv3x3 ─ DEAF ─ X_DF
    I_HR = PixelShuffle(conv3x3(X0 + X_DF)) + nearest(I_LR)                      (11)

    OSAG (12, 13):  X_res = GlobalOSAB(MesoOSAB(LCB(X_{i-1})))
                    X_i   = ESA(conv3x3(X_res + X_{i-1}))
    LCB:            1x1 conv (expand), depthwise 3x3, squeeze-excitation, 1x1 conv, residual
    OSAB:           x + OSA(LN(x)) fused by DAFM, then x + FFN(LN(x))
    OSA (1-4):      Q, K, V = 1x1 projections of the tokens of a P x P window (Meso, 5) or of a
                    G x G dilated grid (Global, 6); spatial attention A_s = softmax(QK^T/sqrt(C)),
                    channel attention A_c = softmax(K^T Q / sqrt(N)); outputs A_s V and V A_c
    DAFM (7, 8):    w = softmax(FC2(ReLU(FC1(avgpool(X))))) gives the weights (w_s, w_c) of the
                    two streams; X'_t = GELU(X * ReLU(ReLU(w_s A_s V) + ReLU(w_c V A_c))
                    + beta * X'_{t-1})
    DEAF (9, 10):   E = W_e * X + b_e (depthwise 3x3, initialised as a Laplacian high-pass);
                    X' = X + E

Deliberate choices, each for the appliance:
- The DAFM feedback state X'_{t-1} is carried between frames as the channel means of each DAFM's
  output (one vector of C per DAFM), not the full feature map: an endoscope moves between frames
  and the frame is processed in tiles, so a per-pixel map from the previous frame would not line
  up, while its channel statistics do. The exported graph takes `state_in` [1, n_dafm, C] and
  returns `state_out` of the same shape; the pipeline hands one frame's (mean over tiles) state
  to the next. beta is learned, one per DAFM, initialised at 0.1.
- The reconstruction adds the nearest-neighbour enlarged input, so the network learns the
  residual to it: it trains in minutes on a CPU instead of hours. Nearest enlargement is a fixed
  1x1 map of the input onto the reconstruction's channels, added before the one PixelShuffle, so
  the graph has no resize operator and no second shuffle. (Files exported before this change
  repeat the channels and shuffle twice; the result is the same.)
- `fold` > 1 computes the features on the pixel-unshuffled tile (the `fast` preset,
  docs/sr-speed.md): faster in tract, but it did not learn past +0.4 dB in the runs made.
- Layer norm over channels is computed in NCHW (mean and variance over dim 1), and each OSA
  rearranges its Q, K and V together, once in and once out, so a block costs two rank-6
  transposes instead of the eight of a naive port.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class Preset:
    """Sizes of one OmDF-SR variant."""

    name: str
    channels: int
    groups: int
    window: int
    ffn_expand: float
    lcb_expand: float
    esa_channels: int
    # "exact": softmax as usual. "clipped": exp of the logits clipped to +-LOGIT_CLIP over their
    # sum, without the row maximum (see `attention_softmax`).
    softmax: str = "exact"
    # Pixel-unshuffle factor: the features are computed at H/fold x W/fold on the LR tile folded
    # into 3 * fold^2 channels, and the reconstruction unfolds by scale * fold.
    fold: int = 1
    # A bias on the Q, K, V projection. Without it, the layer norm's bias before it still shifts
    # the tokens, and tract runs the projection as one product with no broadcast add.
    qkv_bias: bool = True


PRESETS = {
    # The paper's sizes (Omni-SR's: 64 channels, 5 OSAGs of one block, window 8).
    "paper": Preset("paper", channels=64, groups=5, window=8, ffn_expand=2.0, lcb_expand=2.0, esa_channels=16),
    # Sized for a 640x480 keyframe on two CPU cores in tract (see models/omdf_sr/README.md): one
    # OSAG (Meso + Global OSA, DAFM, LCB, ESA), 16 channels, the clipped softmax.
    "lite": Preset("lite", channels=16, groups=1, window=8, ffn_expand=1.0, lcb_expand=1.0, esa_channels=4,
                   softmax="clipped"),
    # The lite block on a folded tile: the LR tile pixel-unshuffled by 2 (12 channels at half
    # size), the same OSAG at 32 channels there, and one pixel shuffle by 4 at the end. About the
    # lite network's multiply-adds per LR pixel, but every attention window covers 16x16 LR
    # pixels, tract runs a quarter as many products, each twice as deep, and its 3x3
    # convolutions see a quarter of the positions; no Q, K, V bias. Measured, not shipped: it did
    # not learn past +0.4 dB over bicubic in 4,500 steps (docs/sr-speed.md).
    "fast": Preset("fast", channels=32, groups=1, window=8, ffn_expand=1.0, lcb_expand=1.0, esa_channels=8,
                   softmax="clipped", fold=2, qkv_bias=False),
}

LOGIT_CLIP = 30.0


def attention_softmax(x, kind: str):
    """Softmax over the last axis. `clipped` is softmax(clip(x, -30, 30)) computed as exp / sum
    without subtracting the row maximum: the clip alone keeps exp finite and the sum positive
    (e^30 * 64 fits float32), and it exports to element-wise ops and one sum, where tract's
    row maximum over rows of 16-64 values cost more than the rest of the softmax."""
    if kind == "exact":
        return torch.softmax(x, dim=-1)
    e = torch.exp(torch.clamp(x, -LOGIT_CLIP, LOGIT_CLIP))
    return e / e.sum(dim=-1, keepdim=True)


class LayerNorm2d(nn.Module):
    """Layer norm over the channels of an NCHW tensor, without leaving NCHW."""

    def __init__(self, c: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1, c, 1, 1))
        self.bias = nn.Parameter(torch.zeros(1, c, 1, 1))
        self.eps = eps

    def forward(self, x):
        d = x - x.mean(dim=1, keepdim=True)
        # The reciprocal is taken on the one-channel variance, not divided into every channel.
        r = torch.rsqrt((d * d).mean(dim=1, keepdim=True) + self.eps)
        return d * r * self.weight + self.bias


class SqueezeExcitation(nn.Module):
    def __init__(self, c: int, reduction: int = 4):
        super().__init__()
        hidden = max(4, c // reduction)
        self.fc1 = nn.Conv2d(c, hidden, 1)
        self.fc2 = nn.Conv2d(hidden, c, 1)

    def forward(self, x):
        s = x.mean(dim=(2, 3), keepdim=True)
        return x * torch.sigmoid(self.fc2(F.relu(self.fc1(s))))


class LCB(nn.Module):
    """Local Convolution Block: inverted bottleneck with squeeze-excitation."""

    def __init__(self, c: int, expand: float):
        super().__init__()
        h = int(round(c * expand))
        self.expand = nn.Conv2d(c, h, 1)
        self.dw = nn.Conv2d(h, h, 3, padding=1, groups=h)
        self.se = SqueezeExcitation(h)
        self.project = nn.Conv2d(h, c, 1)

    def forward(self, x):
        y = F.gelu(self.expand(x))
        y = F.gelu(self.dw(y))
        y = self.se(y)
        return x + self.project(y)


def dims(x):
    """The shape as Python ints: an exported graph then has constant shapes instead of
    Shape/Gather chains (the tile shape is fixed at export)."""
    return tuple(int(v) for v in x.shape)


def partition(x, p: int, mode: str):
    """(B, C, H, W) -> (B * H*W/p^2, p^2, C): P x P windows (`meso`) or a dilated grid with
    p x p points spread over the frame (`global`)."""
    b, c, h, w = dims(x)
    if mode == "meso":
        x = x.view(b, c, h // p, p, w // p, p).permute(0, 2, 4, 3, 5, 1)
    else:
        x = x.view(b, c, p, h // p, p, w // p).permute(0, 3, 5, 2, 4, 1)
    return x.reshape(-1, p * p, c)


def merge(t, b: int, c: int, h: int, w: int, p: int, mode: str):
    """Inverse of `partition`."""
    if mode == "meso":
        t = t.view(b, h // p, w // p, p, p, c).permute(0, 5, 1, 3, 2, 4)
    else:
        t = t.view(b, h // p, w // p, p, p, c).permute(0, 5, 3, 1, 4, 2)
    return t.reshape(b, c, h, w)


class OSA(nn.Module):
    """Omni self-attention on tokens (eq. 1-4): spatial and channel streams, before fusion."""

    def __init__(self, c: int, softmax: str = "exact", qkv_bias: bool = True):
        super().__init__()
        self.qkv = nn.Linear(c, 3 * c, bias=qkv_bias)  # W^Q, W^K, W^V (eq. 1)
        self.c = c
        self.softmax = softmax

    def forward(self, tokens):
        n = int(tokens.shape[1])
        q, k, v = self.qkv(tokens).split(self.c, dim=-1)
        # 1/sqrt(C) scales Q (N x C values) rather than the N x N product: the same result.
        a_s = attention_softmax((q * (1.0 / math.sqrt(self.c))) @ k.transpose(1, 2), self.softmax)  # (eq. 2) N x N
        a_c = attention_softmax(k.transpose(1, 2) @ q / math.sqrt(n), self.softmax)  # (eq. 3) C x C
        return a_s @ v, v @ a_c  # the two streams of eq. 4


class DAFM(nn.Module):
    """Dual-stream adaptive focus (eq. 7-8): pooled features -> two FC layers -> softmax weights
    of the spatial and channel streams; fused, gated with X, plus the fed-back state."""

    def __init__(self, c: int, reduction: int = 4):
        super().__init__()
        self.fc1 = nn.Linear(c, max(4, c // reduction))
        self.fc2 = nn.Linear(max(4, c // reduction), 2)
        self.beta = nn.Parameter(torch.tensor(0.1))

    def weights(self, x):
        """(eq. 7) x: (B, C, H, W) -> (B, 2) softmax weights."""
        return torch.softmax(self.fc2(F.relu(self.fc1(x.mean(dim=(2, 3))))), dim=-1)

    def forward(self, x, ys, yc, state):
        """x, ys, yc: (B, C, H, W); state: (B, C) channel means of X'_{t-1}. Returns X'_t."""
        w = self.weights(x)
        ws = w[:, 0].view(-1, 1, 1, 1)
        wc = w[:, 1].view(-1, 1, 1, 1)
        fused = F.relu(F.relu(ws * ys) + F.relu(wc * yc))
        return F.gelu(x * fused + self.beta * state[:, :, None, None])  # (eq. 8)


class OSAB(nn.Module):
    """One OSA block (Meso on windows or Global on a dilated grid) with its FFN."""

    def __init__(self, c: int, window: int, mode: str, ffn_expand: float, softmax: str = "exact",
                 qkv_bias: bool = True):
        super().__init__()
        self.norm1 = LayerNorm2d(c)
        self.osa = OSA(c, softmax, qkv_bias)
        self.dafm = DAFM(c)
        self.proj = nn.Conv2d(c, c, 1)
        self.norm2 = LayerNorm2d(c)
        h = int(round(c * ffn_expand))
        self.ffn = nn.Sequential(nn.Conv2d(c, h, 1), nn.GELU(), nn.Conv2d(h, c, 1))
        self.window = window
        self.mode = mode

    def forward(self, x, state):
        b, c, hh, ww = dims(x)
        y = self.norm1(x)
        ys, yc = self.osa(partition(y, self.window, self.mode))
        # Both streams go back to NCHW in one rearrangement.
        both = merge(torch.cat([ys, yc], dim=-1), b, 2 * c, hh, ww, self.window, self.mode)
        ys, yc = both[:, :c], both[:, c:]
        xt = self.dafm(y, ys, yc, state)
        x = x + self.proj(xt)
        x = x + self.ffn(self.norm2(x))
        return x, xt.mean(dim=(2, 3))


class ESA(nn.Module):
    """Enhanced spatial attention (RFANet), as Omni-SR ends each group."""

    def __init__(self, c: int, f: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c, f, 1)
        self.conv_f = nn.Conv2d(f, f, 1)
        self.conv2 = nn.Conv2d(f, f, 3, stride=2)
        self.conv3 = nn.Conv2d(f, f, 3, padding=1)
        self.conv4 = nn.Conv2d(f, c, 1)

    def forward(self, x):
        c1 = self.conv1(x)
        c2 = F.max_pool2d(self.conv2(c1), kernel_size=7, stride=3)
        c3 = F.interpolate(self.conv3(c2), size=dims(x)[2:], mode="bilinear", align_corners=False)
        return x * torch.sigmoid(self.conv4(c3 + self.conv_f(c1)))


class OSAG(nn.Module):
    def __init__(self, p: Preset):
        super().__init__()
        c = p.channels
        self.lcb = LCB(c, p.lcb_expand)
        self.meso = OSAB(c, p.window, "meso", p.ffn_expand, p.softmax, p.qkv_bias)
        self.glob = OSAB(c, p.window, "global", p.ffn_expand, p.softmax, p.qkv_bias)
        self.conv = nn.Conv2d(c, c, 3, padding=1)
        self.esa = ESA(c, p.esa_channels)

    def forward(self, x, s_meso, s_glob):
        r = self.lcb(x)
        r, n_meso = self.meso(r, s_meso)
        r, n_glob = self.glob(r, s_glob)  # (eq. 12)
        return self.esa(self.conv(r + x)), n_meso, n_glob  # (eq. 13)


class DEAF(nn.Module):
    """Dynamic edge adjustment (eq. 9-10): a learned depthwise edge convolution, initialised as a
    Laplacian high-pass, added to the features."""

    def __init__(self, c: int, gain: float = 0.1):
        super().__init__()
        self.edge = nn.Conv2d(c, c, 3, padding=1, groups=c)
        lap = torch.tensor([[0.0, -1.0, 0.0], [-1.0, 4.0, -1.0], [0.0, -1.0, 0.0]]) * gain
        with torch.no_grad():
            self.edge.weight.copy_(lap.expand(c, 1, 3, 3))
            self.edge.bias.zero_()

    def forward(self, x):
        return x + self.edge(x)


class OmDFSR(nn.Module):
    """The whole network. forward(lr, state) -> (hr, new_state); lr in [0, 1], (B, 3, H, W) with H
    and W multiples of window; state (B, 2 * groups, C), zeros for the first frame."""

    def __init__(self, preset: str = "paper", scale: int = 2):
        super().__init__()
        p = PRESETS[preset]
        self.preset, self.scale, self.p = preset, scale, p
        c = p.channels
        f = p.fold
        self.unfold_in = nn.PixelUnshuffle(f) if f > 1 else nn.Identity()
        self.head = nn.Conv2d(3 * f * f, c, 3, padding=1)
        self.body = nn.ModuleList(OSAG(p) for _ in range(p.groups))
        self.body_conv = nn.Conv2d(c, c, 3, padding=1)
        self.deaf = DEAF(c)
        self.rec = nn.Conv2d(c, 3 * (scale * f) ** 2, 3, padding=1)
        # Start as the nearest-neighbour enlargement; training learns the residual.
        with torch.no_grad():
            self.rec.weight.mul_(0.01)
            self.rec.bias.zero_()
        self.shuffle = nn.PixelShuffle(scale * f)
        # The nearest-neighbour enlargement of the input as a fixed 1x1 convolution of the folded
        # input onto the reconstruction's channels: each output sub-pixel copies the LR pixel it
        # lies in. Added before the one pixel shuffle, so the graph has no expand and no second
        # shuffle. A buffer, not a parameter: it is not trained and not in the checkpoint.
        big = scale * f
        near = torch.zeros(3 * big * big, 3 * f * f, 1, 1)
        for ch in range(3):
            for i in range(big):
                for j in range(big):
                    near[ch * big * big + i * big + j, ch * f * f + (i // scale) * f + j // scale] = 1.0
        self.register_buffer("near", near, persistent=False)

    @property
    def n_state(self) -> int:
        return 2 * self.p.groups

    def zero_state(self, batch: int = 1):
        return torch.zeros(batch, self.n_state, self.p.channels)

    def forward(self, lr, state):
        folded = self.unfold_in(lr)
        x0 = self.head(folded)
        x = x0
        new = []
        for i, g in enumerate(self.body):
            x, sm, sg = g(x, state[:, 2 * i], state[:, 2 * i + 1])
            new += [sm, sg]
        xdf = self.deaf(self.body_conv(x))
        hr = self.shuffle(self.rec(x0 + xdf) + F.conv2d(folded, self.near))  # (eq. 11)
        return hr, torch.stack(new, dim=1)


def count_parameters(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def macs_per_lr_pixel(model: OmDFSR, tile: int = 64) -> float:
    """Multiply-adds per low-resolution pixel, counted with forward hooks on a tile."""
    total = [0]

    def conv_hook(mod, inp, out):
        k = mod.kernel_size[0] * mod.kernel_size[1] * (mod.in_channels // mod.groups)
        total[0] += out.numel() * k

    def lin_hook(mod, inp, out):
        total[0] += out.numel() * mod.in_features

    hooks = []
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            hooks.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.Linear):
            hooks.append(m.register_forward_hook(lin_hook))
    with torch.no_grad():
        model(torch.zeros(1, 3, tile, tile), model.zero_state())
    for h in hooks:
        h.remove()
    # Attention matmuls per OSAB: N x N x C twice (QK^T, A_s V) and C x C x N twice.
    p = model.p
    n = p.window * p.window
    tokens = (tile // p.fold) ** 2
    per_block = tokens * (2 * n * p.channels + 2 * p.channels * p.channels)
    total[0] += per_block * 2 * p.groups
    return total[0] / (tile * tile)
