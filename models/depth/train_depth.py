#!/usr/bin/env python3
"""Train, export and check the small monocular depth network `depth-sim` for endo-edge.

The network maps one RGB frame, area-downsampled to 160x120, to metric z-depth at the same size.
It is trained only on hil-sim sequences written by `endo-edge sim-export` (rendered frames and
their ground-truth depth), so it knows the simulator's cavity, lighting and tool and nothing else.
For real endoscopic video, train it on real data or configure a network that was (for example a
fine-tuned Depth Anything or EndoDAC export; docs/depth-model.md gives the contract).

Contract of the exported ONNX graph (what the Rust `models::depth` loader expects):
  input  `rgb`   float32 [1, 3, 120, 160], RGB in [0, 1], the frame area-averaged to that size
  output `depth` float32 [1, 1, 120, 160], z-depth in units of 100 mm (positive; multiply by the
                 configured `depth.scale_mm = 100` to get millimetres)

Usage (CPU is enough; the shipped model took 25 minutes on 2 cores):
  python models/depth/train_depth.py --train data/depth/* --val data/depthval/* \
      --minutes 25 --threads 2 --out models/depth/depth-sim-half16-160x120.onnx
(`--arch half --width 16`, the defaults). On a GPU machine add `--device cuda --minutes 60` for a
longer-trained model, or `--width 24` for a wider one (about 2x the time per frame: measure it
against the frame budget first). `--arch unet --width 8` is the earlier full-resolution network.
"""
import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image

H, W = 120, 160
UNIT_MM = 100.0


def load_sequence(d: Path):
    """Frames and depth of one exported sequence, downsampled 4x (area average; depth over valid)."""
    rgbs, depths = [], []
    for line in (d / "rgb.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        _, rel = line.split()
        name = Path(rel).name
        rgb = np.asarray(Image.open(d / "rgb" / name).convert("RGB"), dtype=np.float32) / 255.0
        dep = np.asarray(Image.open(d / "depth" / name), dtype=np.float32) * 0.1  # 0.1 mm units
        fh, fw = rgb.shape[0] // H, rgb.shape[1] // W
        rgb = rgb[: H * fh, : W * fw].reshape(H, fh, W, fw, 3).mean(axis=(1, 3))
        dep = dep[: H * fh, : W * fw].reshape(H, fh, W, fw)
        valid = (dep > 0).sum(axis=(1, 3))
        dsum = dep.sum(axis=(1, 3))
        dep = np.where(valid == fh * fw, dsum / np.maximum(valid, 1), 0.0)
        rgbs.append(rgb.transpose(2, 0, 1))
        depths.append(dep[None])
    return np.stack(rgbs), np.stack(depths).astype(np.float32)


def load_all(dirs):
    xs, ys = [], []
    for d in dirs:
        x, y = load_sequence(Path(d))
        xs.append(x)
        ys.append(y)
    return torch.from_numpy(np.concatenate(xs)), torch.from_numpy(np.concatenate(ys))


def block(cin, cout):
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1), nn.ReLU(inplace=True),
    )


class DepthNet(nn.Module):
    """A four-level U-Net; the head predicts log depth, exponentiated in the graph."""

    def __init__(self, width=16):
        super().__init__()
        c = [width, width * 2, width * 4, width * 6]
        self.e0 = block(3, c[0])
        self.e1 = block(c[0], c[1])
        self.e2 = block(c[1], c[2])
        self.e3 = block(c[2], c[3])
        self.d2 = block(c[3] + c[2], c[2])
        self.d1 = block(c[2] + c[1], c[1])
        self.d0 = block(c[1] + c[0], c[0])
        self.head = nn.Conv2d(c[0], 1, 3, padding=1)

    def forward(self, x):
        x0 = self.e0(x)
        x1 = self.e1(F.max_pool2d(x0, 2))
        x2 = self.e2(F.max_pool2d(x1, 2))
        x3 = self.e3(F.max_pool2d(x2, 2))
        y = self.d2(torch.cat([F.interpolate(x3, scale_factor=2.0, mode="nearest"), x2], 1))
        y = self.d1(torch.cat([F.interpolate(y, scale_factor=2.0, mode="nearest"), x1], 1))
        y = self.d0(torch.cat([F.interpolate(y, scale_factor=2.0, mode="nearest"), x0], 1))
        return torch.exp(self.head(y))


class HalfDepthNet(nn.Module):
    """The same U-Net idea at half resolution: one full-resolution convolution averaged down, three
    levels at 80x60, 40x30 and 20x15, log depth predicted at 80x60, upsampled bilinearly to 160x120
    and corrected there by one 3x3 convolution that also sees the input colour (edges the coarse
    levels blur).

    In tract it takes about 0.6 of the full-resolution network's time per frame (10.5 against
    18.3 ms on one core, BENCHMARKS.md): much of that network's time went to its 160x120 levels,
    where 8-channel 3x3 convolutions spend more on gathering their inputs than on multiplying."""

    def __init__(self, width=16):
        super().__init__()
        c = [width, width * 2, width * 4]
        # The first convolution runs at full resolution (three input channels: tract's direct
        # convolution, cheap) and is averaged down, rather than strided: a strided convolution
        # sees only every other pixel, so a one-pixel camera motion changes its output (aliasing)
        # and the depth jitters from frame to frame.
        self.stem = nn.Sequential(nn.Conv2d(3, c[0], 3, padding=1), nn.ReLU(inplace=True))
        self.e0 = nn.Sequential(nn.Conv2d(c[0], c[0], 3, padding=1), nn.ReLU(inplace=True))
        self.e1 = block(c[0], c[1])
        self.e2 = block(c[1], c[2])
        self.d1 = block(c[2] + c[1], c[1])
        self.d0 = block(c[1] + c[0], c[0])
        self.head = nn.Conv2d(c[0], 1, 3, padding=1)
        self.refine = nn.Conv2d(4, 1, 3, padding=1)

    def forward(self, x):
        x0 = self.e0(F.avg_pool2d(self.stem(x), 2))
        x1 = self.e1(F.max_pool2d(x0, 2))
        x2 = self.e2(F.max_pool2d(x1, 2))
        y = self.d1(torch.cat([F.interpolate(x2, scale_factor=2.0, mode="nearest"), x1], 1))
        y = self.d0(torch.cat([F.interpolate(y, scale_factor=2.0, mode="nearest"), x0], 1))
        y = F.interpolate(self.head(y), scale_factor=2.0, mode="bilinear", align_corners=False)
        return torch.exp(y + self.refine(torch.cat([y, x], 1)))


ARCHS = {"unet": DepthNet, "half": HalfDepthNet}


def loss_fn(pred, gt):
    """L1 on log depth where the ground truth is valid, plus a gradient-matching term."""
    valid = gt > 0
    lp = torch.log(pred.clamp(min=1e-4))
    lg = torch.log((gt / UNIT_MM).clamp(min=1e-4))
    d = torch.where(valid, lp - lg, torch.zeros_like(lp))
    n = valid.sum().clamp(min=1)
    l1 = d.abs().sum() / n
    vx = valid[..., :, 1:] & valid[..., :, :-1]
    vy = valid[..., 1:, :] & valid[..., :-1, :]
    gx = (d[..., :, 1:] - d[..., :, :-1]).abs() * vx
    gy = (d[..., 1:, :] - d[..., :-1, :]).abs() * vy
    return l1 + 0.5 * (gx.sum() / vx.sum().clamp(min=1) + gy.sum() / vy.sum().clamp(min=1))


def augment(x, y, gen):
    b = x.shape[0]
    gain = torch.empty(b, 1, 1, 1).uniform_(0.6, 1.4, generator=gen)
    tint = torch.empty(b, 3, 1, 1).uniform_(0.9, 1.1, generator=gen)
    x = (x * gain * tint + torch.randn(x.shape, generator=gen) * 0.01).clamp(0, 1)
    flip = torch.rand(b, generator=gen) < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    y = torch.where(flip[:, None, None, None], y.flip(-1), y)
    return x, y


@torch.no_grad()
def metrics(net, x, y):
    """AbsRel, RMSE (mm) and delta<1.25 over valid pixels of every frame."""
    net.eval()
    abs_rel, sq, d125, n = 0.0, 0.0, 0.0, 0
    for i in range(0, x.shape[0], 16):
        p = net(x[i:i + 16]) * UNIT_MM
        g = y[i:i + 16]
        v = g > 0
        pv, gv = p[v], g[v]
        abs_rel += ((pv - gv).abs() / gv).sum().item()
        sq += ((pv - gv) ** 2).sum().item()
        d125 += (torch.maximum(pv / gv, gv / pv) < 1.25).sum().item()
        n += gv.numel()
    net.train()
    return {"abs_rel": abs_rel / n, "rmse_mm": math.sqrt(sq / n), "delta_1_25": d125 / n}


def cosine_lr(opt, base, frac):
    """Sets every parameter group's learning rate on a cosine from `base` (frac 0) to 0 (frac 1)."""
    for g in opt.param_groups:
        g["lr"] = base * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))


def resume(ckpt: Path, net, opt, gen, map_location=None, extra=None):
    """Restores a checkpoint written during training (network, optimiser, random generator and,
    for each `extra` name, that module's state where the checkpoint holds it); returns the step,
    the log and the seconds already trained."""
    state = torch.load(ckpt, map_location=map_location)
    net.load_state_dict(state["net"])
    for name, module in (extra or {}).items():
        if name in state:
            module.load_state_dict(state[name])
    opt.load_state_dict(state["opt"])
    gen.set_state(state["gen"])
    print(f"resumed from {ckpt} at step {state['step']} ({state['seconds']:.0f} s)", flush=True)
    return state["step"], state["log"], state["seconds"]


def contract(out: Path, kind="z-depth"):
    """The report's description of the exported file `out`: name, checksum, input and output."""
    return {
        "file": out.name,
        "sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
        "input": {"name": "rgb", "shape": [1, 3, H, W], "range": "RGB in [0, 1]"},
        "output": {"name": "depth", "shape": [1, 1, H, W], "unit_mm": UNIT_MM, "kind": kind},
    }


def export_onnx(net, out: Path) -> float:
    """Writes `net` (in eval mode, on the CPU) to `out` with the appliance's contract (`rgb`
    1x3xHxW in, `depth` out) and returns the largest difference between onnxruntime and PyTorch
    on a random frame."""
    probe = torch.rand(1, 3, H, W)
    torch.onnx.export(net, probe, str(out), input_names=["rgb"], output_names=["depth"], opset_version=17,
                      dynamo=False)
    import onnxruntime as ort

    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref = net(probe).numpy()
    max_diff = float(np.abs(ref - sess.run(None, {"rgb": probe.numpy()})[0]).max())
    print(f"onnxruntime vs PyTorch max abs difference {max_diff:.2e}", flush=True)
    return max_diff


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", nargs="+", required=True, help="sim-export directories to train on")
    ap.add_argument("--val", nargs="+", required=True, help="held-out sim-export directories")
    ap.add_argument("--minutes", type=float, default=20.0, help="training time budget")
    ap.add_argument("--arch", choices=sorted(ARCHS), default="half",
                    help="half: the shipped half-resolution network; unet: the earlier full-resolution one")
    ap.add_argument("--width", type=int, default=16, help="channels of the first level")
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true", help="continue from the checkpoint beside --out (.pt)")
    ap.add_argument("--out", required=True, help="ONNX file to write; a .json report goes beside it")
    a = ap.parse_args()

    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    gen = torch.Generator().manual_seed(a.seed)
    t0 = time.time()
    xt, yt = load_all(a.train)
    xv, yv = load_all(a.val)
    print(f"loaded {xt.shape[0]} training and {xv.shape[0]} validation frames in {time.time() - t0:.1f} s",
          flush=True)

    net = ARCHS[a.arch](a.width).to(a.device)
    params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
    budget = a.minutes * 60.0
    out = Path(a.out)
    ckpt = out.with_suffix(".pt")
    step, log, done_s = 0, [], 0.0
    if a.resume and ckpt.exists():
        step, log, done_s = resume(ckpt, net, opt, gen, map_location=a.device)
    t_start = time.time() - done_s
    while time.time() - t_start < budget:
        frac = (time.time() - t_start) / budget
        cosine_lr(opt, a.lr, frac)
        idx = torch.randint(0, xt.shape[0], (a.batch,), generator=gen)
        x, y = augment(xt[idx], yt[idx], gen)
        loss = loss_fn(net(x.to(a.device)), y.to(a.device))
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 100 == 0:
            m = metrics(net, xv.to(a.device), yv.to(a.device)) if step % 500 == 0 else {}
            entry = {"step": step, "seconds": round(time.time() - t_start, 1), "loss": round(loss.item(), 5), **m}
            log.append(entry)
            print(json.dumps(entry), flush=True)
            if step % 500 == 0:
                torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "step": step, "log": log,
                            "seconds": time.time() - t_start, "gen": gen.get_state()}, ckpt)
    train_s = time.time() - t_start
    net = net.cpu().eval()
    final = metrics(net, xv, yv)
    print("final validation:", json.dumps(final), flush=True)

    max_diff = export_onnx(net, out)
    report = {
        **contract(out),
        "parameters": params,
        "arch": a.arch,
        "width": a.width,
        "trained_on": [Path(d).name for d in a.train],
        "validated_on": [Path(d).name for d in a.val],
        "training_frames": int(xt.shape[0]),
        "steps": step,
        "batch": a.batch,
        "train_seconds": round(train_s, 1),
        "device": a.device,
        "threads": a.threads,
        "validation": final,
        "onnx_vs_torch_max_abs": max_diff,
        "log": log,
        "command": " ".join(sys.argv),
    }
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
