#!/usr/bin/env python3
"""Fine-tune endo-edge's depth network on real endoscopic video by self-supervision, together with
supervised simulator frames.

Starts from the shipped `depth-sim-half16-160x120.onnx` (its weights are read from the ONNX file) and
trains on two kinds of batch in turn:

- simulator frames with ground-truth depth (`endo-edge sim-export` folders): the supervised loss
  of train_depth.py (L1 on log depth + gradient term), which keeps the metric scale of the
  simulator (units of 100 mm, `depth.scale_mm = 100`);
- triplets of real video frames (t - k, t, t + k): a small pose network predicts the motion from
  frame t to each neighbour and a per-frame brightness change (gain and offset: the endoscope's
  light moves with the camera, so a surface point's brightness changes between frames, as
  AF-SfMLearner and EndoDAC model); each neighbour is warped into frame t through the predicted
  depth and motion, and the photometric loss 0.85 (1 - SSIM) / 2 + 0.15 L1 is taken per pixel as
  the minimum over the two neighbours (Monodepth2), with auto-masking (pixels where the unwarped
  neighbour already matches better are left out: a still camera or a moving instrument), a mask
  for the field of view (dark border) and for specular highlights, and an edge-aware smoothness
  term on mean-normalised inverse depth. Self-supervised depth has no scale of its own; the
  simulator batches hold it.

Real video (public, fetched by the user; never shipped with endo-edge):
  laparoscopic cholecystectomy clips, YimingRen111/Low-Light-Enhancement-for-Surgical-Videos at
  commit e4884ae, dataset/video/train/high/*.mp4 (MIT licence), 256x256 frames of 16:9 video
  squashed to a square: intrinsics from a 70 degree horizontal field of view, fy = fx * 16 / 9.

Usage:
  python models/depth/train_selfsup.py --sim DIR... --val DIR... --video MP4... \
      --init models/depth/depth-sim-half16-160x120.onnx --minutes 30 --threads 2 --out OUT.onnx
"""
import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_depth import (  # noqa: E402
    ARCHS, H, W, augment, contract, cosine_lr, export_onnx, load_all, loss_fn, metrics,
)


def load_video(paths, step):
    """Every `step`-th frame of each clip at W x H (area), uint8 [N, 3, H, W], and clip ranges."""
    import cv2

    frames, clips = [], []
    for p in paths:
        cap = cv2.VideoCapture(str(p))
        clip = []
        k = 0
        while True:
            ok, f = cap.read()
            if not ok:
                break
            if k % step == 0:
                f = cv2.resize(f, (W, H), interpolation=cv2.INTER_AREA)[:, :, ::-1]
                clip.append(np.ascontiguousarray(f.transpose(2, 0, 1)))
            k += 1
        if len(clip) >= 3:
            clips.append((len(frames), len(frames) + len(clip)))
            frames.extend(clip)
    return np.stack(frames), clips


def clip_lens(hfov_deg, aspect):
    """(fx, fy, cx, cy) of a clip resized to the network's W x H: a pinhole lens with `hfov_deg`
    across a scene `aspect` times as wide as high. The frames are squashed to W x H whatever their
    shape, so a pixel is `aspect * H / W` times as tall as wide in the scene (4:3 for 16:9 video at
    160 x 120)."""
    fx = (W / 2) / math.tan(math.radians(hfov_deg) / 2)
    return fx, fx * aspect * H / W, (W - 1) / 2, (H - 1) / 2


def triplets(video, centres, batch, gap, gen):
    """`batch` (target, previous, next) frames in [0, 1]: targets drawn from `centres`, each with
    its neighbours `gap` frames away (an int, or one gap per sample)."""
    c = centres[torch.randint(0, len(centres), (batch,), generator=gen).numpy()]

    def frame(i):
        return torch.from_numpy(video[i]).float() / 255

    return frame(c), frame(c - gap), frame(c + gap)


class PoseNet(nn.Module):
    """Frame t and a neighbour in, axis-angle rotation, translation (100 mm units) and the
    neighbour's log-gain and offset out."""

    def __init__(self):
        super().__init__()
        ch = [6, 16, 32, 64, 96, 128]
        layers = []
        for a, b in zip(ch[:-1], ch[1:]):
            layers += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.ReLU(inplace=True)]
        self.enc = nn.Sequential(*layers)
        self.out = nn.Conv2d(ch[-1], 8, 1)

    def forward(self, a, b):
        y = self.out(self.enc(torch.cat([a, b], 1))).mean((2, 3))
        return 0.01 * y[:, :3], 0.01 * y[:, 3:6], 0.1 * y[:, 6:7], 0.1 * y[:, 7:8]


def axis_angle_to_matrix(r):
    theta = r.norm(dim=1, keepdim=True).clamp(min=1e-8)
    k = r / theta
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    z = torch.zeros_like(kx)
    kk = torch.stack([z, -kz, ky, kz, z, -kx, -ky, kx, z], 1).view(-1, 3, 3)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=r.dtype).expand_as(kk)
    return eye + s * kk + (1 - c) * (kk @ kk)


def warp(src, depth, rot, trans, k):
    """Sample `src` where the pixels of the target, at `depth`, are seen after the motion."""
    b = src.shape[0]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=src.dtype), torch.arange(W, dtype=src.dtype), indexing="ij")
    fx, fy, cx, cy = k
    rays = torch.stack([(xs - cx) / fx, (ys - cy) / fy, torch.ones_like(xs)], 0).view(1, 3, -1)
    pts = rays * depth.view(b, 1, -1)
    moved = axis_angle_to_matrix(rot) @ pts + trans[:, :, None]
    z = moved[:, 2].clamp(min=1e-3)
    u = fx * moved[:, 0] / z + cx
    v = fy * moved[:, 1] / z + cy
    grid = torch.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], -1).view(b, H, W, 2)
    return F.grid_sample(src, grid, padding_mode="border", align_corners=True)


def ssim(x, y):
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx, my = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sx = F.avg_pool2d(x * x, 3, 1) - mx * mx
    sy = F.avg_pool2d(y * y, 3, 1) - my * my
    sxy = F.avg_pool2d(x * y, 3, 1) - mx * my
    n = (2 * mx * my + c1) * (2 * sxy + c2)
    d = (mx * mx + my * my + c1) * (sx + sy + c2)
    return ((1 - n / d) / 2).clamp(0, 1)


def photometric(a, b):
    return (0.85 * ssim(a, b) + 0.15 * (a - b).abs()).mean(1, keepdim=True)


def smoothness(depth, img):
    disp = 1.0 / depth.clamp(min=1e-3)
    disp = disp / disp.mean((2, 3), keepdim=True)
    dx = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    ix = (img[..., :, 1:] - img[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (img[..., 1:, :] - img[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def selfsup_loss(net, pose, target, sources, k, cos=None):
    """Photometric loss of `sources` warped into `target` through the network's depth; `cos`
    (1 x 1 x H x W) turns a network that predicts range along each ray into z-depth."""
    depth = net(target)
    if cos is not None:
        depth = depth * cos
    luma = target.mean(1, keepdim=True)
    valid = (luma > 0.06) & (target.max(1, keepdim=True)[0] < 0.94)  # field of view, no highlights
    reproj, ident = [], []
    for s in sources:
        rot, trans, gain, offset = pose(target, s)
        warped = warp(s, depth, rot, trans, k) * torch.exp(gain)[:, :, None, None] + offset[:, :, None, None]
        reproj.append(photometric(warped, target))
        ident.append(photometric(s, target) + 1e-5 * torch.randn_like(luma))
    reproj, ident = torch.cat(reproj, 1), torch.cat(ident, 1)
    best, _ = reproj.min(1, keepdim=True)
    auto = best < ident.min(1, keepdim=True)[0]
    m = (valid & auto).float()
    photo = (best * m).sum() / m.sum().clamp(min=1)
    return photo + 1e-3 * smoothness(depth, target), float(m.mean())


def net_for(path):
    """An untrained network of the architecture of the ONNX file `path`, read from the training
    report beside it (`arch`, `width`; a report without `arch` is the earlier full-resolution U-Net)."""
    report = Path(path).with_suffix(".json")
    r = json.loads(report.read_text()) if report.exists() else {}
    return ARCHS[r.get("arch", "unet")](r.get("width", 8))


def init_from_onnx(net, path):
    import onnx
    from onnx import numpy_helper

    weights = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in onnx.load(str(path)).graph.initializer}
    state = net.state_dict()
    loaded = {k: weights[k] for k in state if k in weights and weights[k].shape == state[k].shape}
    if len(loaded) != len(state):
        raise SystemExit(f"{path}: {len(loaded)} of {len(state)} tensors match this network")
    net.load_state_dict(loaded)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", nargs="+", required=True, help="sim-export directories (supervised)")
    ap.add_argument("--val", nargs="+", required=True, help="held-out sim-export directories")
    ap.add_argument("--video", nargs="+", required=True, help="real video clips (self-supervised)")
    ap.add_argument("--init", required=True, help="ONNX file of the same architecture to start from")
    ap.add_argument("--frame-step", type=int, default=2, help="keep every Nth video frame")
    ap.add_argument("--gap", type=int, default=1, help="kept frames between t and its neighbours")
    ap.add_argument("--hfov-deg", type=float, default=70.0)
    ap.add_argument("--aspect", type=float, default=16 / 9,
                    help="width / height of the scene the clips show (16:9 video squashed to a square)")
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--selfsup-weight", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()

    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    gen = torch.Generator().manual_seed(a.seed)
    t0 = time.time()
    xs, ys = load_all(a.sim)
    xv, yv = load_all(a.val)
    video, clips = load_video(a.video, a.frame_step)
    print(f"loaded {xs.shape[0]} sim, {xv.shape[0]} validation and {video.shape[0]} video frames "
          f"({len(clips)} clips) in {time.time() - t0:.1f} s", flush=True)
    k = clip_lens(a.hfov_deg, a.aspect)
    centres = np.concatenate([np.arange(s + a.gap, e - a.gap) for s, e in clips])

    net, pose = net_for(a.init), PoseNet()
    init_from_onnx(net, a.init)
    before = metrics(net, xv, yv)
    print("validation before:", json.dumps(before), flush=True)
    opt = torch.optim.AdamW(list(net.parameters()) + list(pose.parameters()), lr=a.lr, weight_decay=1e-4)
    budget, start, step, log = a.minutes * 60.0, time.time(), 0, []
    while time.time() - start < budget:
        frac = (time.time() - start) / budget
        cosine_lr(opt, a.lr, frac)
        idx = torch.randint(0, xs.shape[0], (a.batch,), generator=gen)
        x, y = augment(xs[idx], ys[idx], gen)
        sup = loss_fn(net(x), y)
        tgt, prev, nxt = triplets(video, centres, a.batch, a.gap, gen)
        self_l, kept = selfsup_loss(net, pose, tgt, [prev, nxt], k)
        loss = sup + a.selfsup_weight * self_l
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 50 == 0:
            entry = {"step": step, "seconds": round(time.time() - start, 1), "supervised": round(sup.item(), 5),
                     "selfsup": round(self_l.item(), 5), "kept": round(kept, 3)}
            if step % 500 == 0:
                entry.update(metrics(net, xv, yv))
                torch.save({"depth": net.state_dict(), "pose": pose.state_dict(), "step": step},
                           Path(a.out).with_suffix(".pt"))
            log.append(entry)
            print(json.dumps(entry), flush=True)
    train_s = time.time() - start
    net.eval()
    final = metrics(net, xv, yv)
    print("validation after:", json.dumps(final), flush=True)
    out = Path(a.out)
    max_diff = export_onnx(net.cpu(), out)
    report = {
        **contract(out),
        "initialised_from": Path(a.init).name,
        "arch": next(k for k, v in ARCHS.items() if type(net) is v),
        "width": net.e0[0].out_channels,
        "sim": [Path(d).name for d in a.sim],
        "validated_on": [Path(d).name for d in a.val],
        "video_clips": len(clips),
        "video_frames": int(video.shape[0]),
        "steps": step,
        "batch": a.batch,
        "train_seconds": round(train_s, 1),
        "threads": a.threads,
        "validation_before": before,
        "validation": final,
        "onnx_vs_torch_max_abs": max_diff,
        "log": log,
        "command": " ".join(sys.argv),
    }
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
