#!/usr/bin/env python3
"""Train endo-edge's depth network on real endoscopic video with the light's fall-off as its
teacher, together with supervised simulator frames.

On real tissue the depth from the light's fall-off (`depth.kind = "shading"`, docs/depth-model.md)
beats a constant depth map, and the network trained on the simulator does not. The shading has two
faults a network need not share: it puts dark metal far away (an instrument's shaft reads 2-2.3
times as far as it is on the simulator's grasper), and it cannot see shape that the light does not
show. This script trains the shipped architecture on two kinds of batch each step:

- simulator frames with ground-truth depth (`endo-edge sim-export` folders): the supervised loss
  of train_depth.py (L1 on log depth + gradient term), which holds the metric scale (units of
  100 mm) and the depth of instruments, whose ground truth the simulator has;
- real video frames with the shading's depth (`endo-edge depth` with `depth.kind = "shading"`, one
  16-bit PNG per frame) as a scale-free target: the L1 of the log ratio after its per-frame median
  is taken out (and the same gradient term), over pixels that are neither outside the field of view
  nor grey or white. Grey and white is where the shading is wrong: metal instruments (tissue is
  red, pink or yellow) and specular highlights.

Steps:
  # 1. frames of the real clips (every Nth frame of each, PNG, same size as the video)
  python models/depth/train_distill.py extract --video CLIP.mp4... --step 6 --out FRAMES
  # 2. the teacher's depth for each (the clips' lens in CONFIG's [camera])
  endo-edge depth --images FRAMES --out TEACHER --config CONFIG
  # 3. training, from the shipped network
  python models/depth/train_distill.py train --sim DIR... --val DIR... --frames FRAMES \
      --teacher TEACHER --init models/depth/depth-sim-half16-160x120.onnx --minutes 30 --out OUT.onnx

With `--video CLIP.mp4...` each step adds a third batch: triplets of frames 2-6 apart (`--gap`)
from the same clips (the teacher check's held-out clips left out), with train_selfsup.py's
photometric loss (a pose network, per-pixel minimum, auto-masking, a gain and offset for the
light); a range network's output is made z-depth through the clips' guessed lens (`--hfov-deg`,
`--aspect`) for the warp. Forty minutes of it from the shipped real-video network changed neither
its AbsRel on the sinus video nor its photo-eval figures (BENCHMARKS.md).

Real video (public, fetched by the user; never shipped with endo-edge): the laparoscopic
cholecystectomy clips of YimingRen111/Low-Light-Enhancement-for-Surgical-Videos at commit e4884ae,
dataset/video/train/high/*.mp4 (MIT licence; models/MANIFEST.toml).
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_depth import (  # noqa: E402
    ARCHS, H, W, augment, contract, cosine_lr, export_onnx, load_sequence, loss_fn, metrics, resume,
)
from train_selfsup import (  # noqa: E402
    PoseNet, clip_lens, init_from_onnx, load_video, net_for, selfsup_loss, triplets,
)


def extract(a):
    import cv2

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for p in sorted(a.video):
        cap = cv2.VideoCapture(str(p))
        k = 0
        while True:
            ok, f = cap.read()
            if not ok:
                break
            if k % a.step == 0:
                if not cv2.imwrite(str(out / f"{Path(p).stem}_{k:04d}.png"), f):
                    raise SystemExit(f"{out}: cannot write a frame")
                n += 1
            k += 1
        if k == 0:
            raise SystemExit(f"{p}: no frames could be decoded")
    print(f"wrote {n} frames of {len(a.video)} clips to {out}")


def ray_cos(fx, fy, cx, cy, fw, fh):
    """Per cell of the W x H grid over an fw x fh frame: the cosine of its ray's angle to the
    optical axis (z-depth = range x cosine), for a pinhole lens."""
    u = (np.arange(W) + 0.5) * fw / W - 0.5
    v = (np.arange(H) + 0.5) * fh / H - 0.5
    x = (u[None, :] - cx) / fx
    y = (v[:, None] - cy) / fy
    return (1.0 / np.sqrt(1.0 + x * x + y * y)).astype(np.float32)


def load_sim(dirs, target):
    """sim-export folders at W x H; with target "range" the ground truth is the distance along
    each pixel's ray (z-depth over the cosine, from the folder's intrinsics.json)."""
    xs, ys = [], []
    for d in dirs:
        x, y = load_sequence(Path(d))
        if target == "range":
            k = json.loads((Path(d) / "intrinsics.json").read_text())
            if any(abs(c) > 0 for c in k.get("distortion", [])):
                raise SystemExit(f"{d}: a distorted lens; export the training data without distortion")
            y = y / ray_cos(k["fx"], k["fy"], k["cx"], k["cy"], k["width"], k["height"])[None, None]
        xs.append(x)
        ys.append(y)
    return torch.from_numpy(np.concatenate(xs)), torch.from_numpy(np.concatenate(ys).astype(np.float32))


def load_real(frames: Path, teacher: Path):
    """Frames at W x H (area) in [0, 1] and the teacher's depth there (mean over fully valid
    cells, 0 elsewhere, millimetres), float32 [N, 3, H, W] and [N, 1, H, W], and the clip of each."""
    import cv2

    xs, ys, clips = [], [], []
    names = sorted(p.name for p in frames.glob("*.png"))
    if not names:
        raise SystemExit(f"{frames}: no PNG frames")
    for name in names:
        img = cv2.imread(str(frames / name), cv2.IMREAD_COLOR)
        dep = cv2.imread(str(teacher / name), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SystemExit(f"{frames / name}: not an image")
        if dep is None or dep.dtype != np.uint16 or dep.shape != img.shape[:2]:
            raise SystemExit(f"{teacher / name}: missing, not 16-bit or not the frame's size")
        x = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)[:, :, ::-1].astype(np.float32) / 255.0
        d = dep.astype(np.float32) * 0.01
        valid = (d > 0).astype(np.float32)
        dsum = cv2.resize(d, (W, H), interpolation=cv2.INTER_AREA)
        vfrac = cv2.resize(valid, (W, H), interpolation=cv2.INTER_AREA)
        y = np.where(vfrac > 0.999, dsum / np.maximum(vfrac, 1e-6), 0.0).astype(np.float32)
        xs.append(x.transpose(2, 0, 1))
        ys.append(y[None])
        clips.append(name.rsplit("_", 1)[0])
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys)), clips


def tissue_mask(x):
    """Pixels whose colour is tissue's: lit, not saturated white, and not grey (metal, highlights).
    One pixel of margin around what is left out."""
    mx = x.max(1, keepdim=True)[0]
    mn = x.min(1, keepdim=True)[0]
    sat = (mx - mn) / mx.clamp(min=1e-3)
    bad = (mx < 0.06) | (mx > 0.94) | (sat < 0.25)
    bad = F.max_pool2d(bad.float(), 3, 1, 1) > 0
    return ~bad


def teacher_loss(pred, teacher, x):
    """Scale-free L1 of the log ratio (its per-frame median taken out) plus a gradient term."""
    valid = (teacher > 0) & tissue_mask(x)
    lp = torch.log(pred.clamp(min=1e-4))
    lt = torch.log(teacher.clamp(min=1e-4))
    d = lp - lt
    b = d.shape[0]
    meds = []
    for i in range(b):
        v = d[i][valid[i]]
        meds.append(v.median() if v.numel() else d.new_zeros(()))
    d = d - torch.stack(meds).view(b, 1, 1, 1)
    d = torch.where(valid, d, torch.zeros_like(d))
    n = valid.sum().clamp(min=1)
    l1 = d.abs().sum() / n
    vx = valid[..., :, 1:] & valid[..., :, :-1]
    vy = valid[..., 1:, :] & valid[..., :-1, :]
    gx = (d[..., :, 1:] - d[..., :, :-1]).abs() * vx
    gy = (d[..., 1:, :] - d[..., :-1, :]).abs() * vy
    return l1 + 0.5 * (gx.sum() / vx.sum().clamp(min=1) + gy.sum() / vy.sum().clamp(min=1)), float(valid.float().mean())


@torch.no_grad()
def teacher_agreement(net, x, y):
    """AbsRel of the network against the teacher after per-frame median scaling, over tissue
    pixels, and the same for a constant depth (how much of the teacher's shape it carries)."""
    net.eval()
    num, num_c, n = 0.0, 0.0, 0
    for i in range(0, x.shape[0], 16):
        xb, yb = x[i:i + 16], y[i:i + 16]
        p = net(xb)
        valid = (yb > 0) & tissue_mask(xb)
        for j in range(xb.shape[0]):
            t = yb[j][valid[j]]
            if t.numel() < 50:
                continue
            q = p[j][valid[j]]
            q = q * (t.median() / q.median())
            c = t.median()
            num += ((q - t).abs() / t).sum().item()
            num_c += ((c - t).abs() / t).sum().item()
            n += t.numel()
    net.train()
    return {"teacher_abs_rel": num / max(n, 1), "constant_abs_rel": num_c / max(n, 1)}


def train(a):
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    gen = torch.Generator().manual_seed(a.seed)
    t0 = time.time()
    xs, ys = load_sim(a.sim, a.target)
    xv, yv = load_sim(a.val, a.target)
    xr, yr, clips = load_real(Path(a.frames), Path(a.teacher))
    # Whole clips held out of training for the teacher check (every tenth clip).
    names = sorted(set(clips))
    held = {c for i, c in enumerate(names) if i % 10 == 9}
    hold = torch.tensor([c in held for c in clips])
    xrv, yrv = xr[hold], yr[hold]
    xr, yr = xr[~hold], yr[~hold]
    print(f"loaded {xs.shape[0]} sim, {xv.shape[0]} validation, {xr.shape[0]} real training and "
          f"{xrv.shape[0]} real held-out frames ({len(names)} clips, {len(held)} held out) in "
          f"{time.time() - t0:.1f} s", flush=True)

    video = None
    if a.video:
        # The same clips held out as for the teacher check.
        train_clips = [p for p in sorted(a.video) if Path(p).stem not in held]
        video, vclips = load_video(train_clips, 1)
        gmax = a.gap[1]
        centres = np.concatenate([np.arange(s + gmax, e - gmax) for s, e in vclips])
        k = clip_lens(a.hfov_deg, a.aspect)
        # Range along each ray to z-depth through the clips' lens, for the warp.
        vcos = None
        if a.target == "range":
            vcos = torch.from_numpy(ray_cos(k[0], k[1], k[2], k[3], W, H))[None, None]
        print(f"loaded {video.shape[0]} video frames of {len(vclips)} clips for self-supervision", flush=True)

    net = net_for(a.init)
    init_from_onnx(net, a.init)
    before = {**metrics(net, xv, yv), **teacher_agreement(net, xrv, yrv)}
    print("validation before:", json.dumps(before), flush=True)
    pose = PoseNet()
    params = list(net.parameters()) + (list(pose.parameters()) if video is not None else [])
    opt = torch.optim.AdamW(params, lr=a.lr, weight_decay=1e-4)
    out = Path(a.out)
    ckpt = out.with_suffix(".pt")
    budget, step, log, done_s = a.minutes * 60.0, 0, [], 0.0
    if a.resume and ckpt.exists():
        step, log, done_s = resume(ckpt, net, opt, gen, extra={"pose": pose})
    start = time.time() - done_s
    while time.time() - start < budget:
        frac = (time.time() - start) / budget
        cosine_lr(opt, a.lr, frac)
        idx = torch.randint(0, xs.shape[0], (a.batch,), generator=gen)
        x, y = augment(xs[idx], ys[idx], gen)
        sup = loss_fn(net(x), y)
        ridx = torch.randint(0, xr.shape[0], (a.batch,), generator=gen)
        x2, y2 = augment(xr[ridx], yr[ridx], gen)
        real, kept = teacher_loss(net(x2), y2, x2)
        loss = sup + a.real_weight * real
        photo_kept = None
        if video is not None:
            g = torch.randint(a.gap[0], a.gap[1] + 1, (a.selfsup_batch,), generator=gen).numpy()
            tgt, prev, nxt = triplets(video, centres, a.selfsup_batch, g, gen)
            photo, photo_kept = selfsup_loss(net, pose, tgt, [prev, nxt], k, vcos)
            loss = loss + a.selfsup_weight * photo
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 100 == 0:
            entry = {"step": step, "seconds": round(time.time() - start, 1), "supervised": round(sup.item(), 5),
                     "teacher": round(real.item(), 5), "kept": round(kept, 3)}
            if photo_kept is not None:
                entry.update({"photometric": round(photo.item(), 5), "photometric_kept": round(photo_kept, 3)})
            if step % 500 == 0:
                entry.update(metrics(net, xv, yv))
                entry.update(teacher_agreement(net, xrv, yrv))
                torch.save({"net": net.state_dict(), "pose": pose.state_dict(), "opt": opt.state_dict(),
                            "step": step, "log": log + [entry],
                            "seconds": time.time() - start, "gen": gen.get_state()}, ckpt)
            log.append(entry)
            print(json.dumps(entry), flush=True)
    train_s = time.time() - start
    net.eval()
    final = {**metrics(net, xv, yv), **teacher_agreement(net, xrv, yrv)}
    print("validation after:", json.dumps(final), flush=True)
    max_diff = export_onnx(net.cpu(), out)
    report = {
        **contract(out, "range along each pixel's ray (depth.output = \"range\")" if a.target == "range" else "z-depth"),
        "parameters": sum(p.numel() for p in net.parameters()),
        "initialised_from": Path(a.init).name,
        "arch": next(k for k, v in ARCHS.items() if type(net) is v),
        "width": net.stem[0].out_channels if hasattr(net, "stem") else net.e0[0].out_channels,
        "trained_on": [Path(d).name for d in a.sim],
        "validated_on": [Path(d).name for d in a.val],
        "training_frames": int(xs.shape[0]),
        "real_frames": int(xr.shape[0]),
        "real_held_out_frames": int(xrv.shape[0]),
        "real_clips": len(names) - len(held),
        "teacher": "depth.kind = \"shading\" (endo-edge depth)",
        "self_supervised": None if video is None else {
            "clips": len(vclips), "frames": int(video.shape[0]), "gap": a.gap, "weight": a.selfsup_weight,
            "batch": a.selfsup_batch, "lens": {"hfov_deg": a.hfov_deg, "aspect": a.aspect},
        },
        "steps": step,
        "batch": a.batch,
        "train_seconds": round(train_s, 1),
        "device": "cpu",
        "threads": a.threads,
        "validation_before": before,
        "validation": final,
        "onnx_vs_torch_max_abs": max_diff,
        "log": log,
        "command": " ".join(sys.argv),
    }
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("extract", help="write every Nth frame of video clips as PNG")
    e.add_argument("--video", nargs="+", required=True)
    e.add_argument("--step", type=int, default=6)
    e.add_argument("--out", required=True)
    t = sub.add_parser("train", help="train from the shipped network")
    t.add_argument("--sim", nargs="+", required=True, help="sim-export directories (supervised)")
    t.add_argument("--val", nargs="+", required=True, help="held-out sim-export directories")
    t.add_argument("--frames", required=True, help="real frames (PNG), from `extract`")
    t.add_argument("--teacher", required=True, help="`endo-edge depth` output for the frames, same names")
    t.add_argument("--init", required=True, help="ONNX file of the same architecture to start from")
    t.add_argument("--target", choices=["z", "range"], default="z",
                   help="what the network learns: z-depth, or the range along each pixel's ray (the teacher's "
                        "maps must then be ranges too: `endo-edge depth` with camera.intrinsics = \"source\")")
    t.add_argument("--minutes", type=float, default=30.0)
    t.add_argument("--batch", type=int, default=12)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--real-weight", type=float, default=1.0)
    t.add_argument("--video", nargs="+", help="clips of the same video (MP4) for photometric self-supervision"
                   " between frames of a clip (train_selfsup.py's loss); the teacher's held-out clips are left out")
    t.add_argument("--gap", type=int, nargs=2, default=[2, 6], metavar=("MIN", "MAX"),
                   help="frames between the target and each neighbour, drawn per sample")
    t.add_argument("--selfsup-weight", type=float, default=1.0)
    t.add_argument("--selfsup-batch", type=int, default=6)
    t.add_argument("--hfov-deg", type=float, default=70.0, help="the clips' horizontal field of view")
    t.add_argument("--aspect", type=float, default=16 / 9, help="width / height of the scene the clips show")
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint beside --out (.pt)")
    t.add_argument("--out", required=True)
    a = ap.parse_args()
    extract(a) if a.cmd == "extract" else train(a)


if __name__ == "__main__":
    main()
