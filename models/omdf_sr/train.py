#!/usr/bin/env python3
"""Train OmDF-SR (models/omdf_sr/model.py) for endo-edge, within a time budget.

Recipe: L1 loss, AdamW (lr 1e-3 after a 100-step linear warm-up, weight decay 1e-4, cosine
decay over the budget), batches of
64x64 LR patches. Data: HR/LR pairs from hil-sim (the noise-free HR views of `endo-edge
sim-export` sequences, bicubic-downscaled), real endoscopic video (`--real`, optional) and the
natural images scikit-image ships, mixed by `--mix`; LR augmented with Gaussian noise (half the
patches, sigma up to 4/255) and JPEG artefacts (30 %, quality 60-95), or with a real tower's
blur, sensor noise and block compression (`--tower`, the fraction of patches; see
`data.tower_degrade`), flips and quarter turns. The DAFM state input is zero for half the batches and
the previous batch's state for the other half, so the network learns to use a previous frame's
statistics without depending on them.

Usage (CPU; the shipped models: see models/MANIFEST.toml for their budgets):
  python models/omdf_sr/train.py --preset paper --scale 2 --minutes 40 --threads 2 \
      --sim /data/sr/train-* --val /data/sr/val-* --out /data/sr/paper-x2.pt --log /data/sr/paper-x2.json
On a GPU: add `--device cuda --batch 64 --minutes 240`; the recipe is otherwise the same.
"""
import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from data import PatchSampler, bicubic_down, bicubic_up, natural_images, psnr_y, real_hr_frames, sim_hr_frames  # noqa: E402
from model import PRESETS, OmDFSR, count_parameters, macs_per_lr_pixel  # noqa: E402


def run_tiles(model, lr_u8: np.ndarray, scale: int, device) -> np.ndarray:
    """Super-resolves a whole uint8 image (H, W multiples of the window) in one pass."""
    x = torch.from_numpy(lr_u8.astype(np.float32).transpose(2, 0, 1)[None] / 255.0).to(device)
    with torch.no_grad():
        y, _ = model(x, model.zero_state().to(device))
    return (y[0].clamp(0, 1).cpu().numpy().transpose(1, 2, 0) * 255.0 + 0.5).astype(np.uint8)


def validate(model, frames, scale, device, crop=(192, 256)):
    """Mean PSNR-Y (border = scale) of model and bicubic on centre crops of held-out HR frames
    (the crop shrunk to a multiple of the window where a frame is smaller)."""
    model.eval()
    pm, pb = [], []
    win = model.p.window * model.p.fold
    for hr in frames:
        ch = min(crop[0], hr.shape[0] // scale // win * win) * scale
        cw = min(crop[1], hr.shape[1] // scale // win * win) * scale
        y0, x0 = (hr.shape[0] - ch) // 2, (hr.shape[1] - cw) // 2
        hr = np.ascontiguousarray(hr[y0 : y0 + ch, x0 : x0 + cw])
        lr = bicubic_down(hr, scale)
        pm.append(psnr_y(run_tiles(model, lr, scale, device), hr, scale))
        pb.append(psnr_y(bicubic_up(lr, scale), hr, scale))
    model.train()
    return float(np.mean(pm)), float(np.mean(pb))


def ssim_y_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """1 - SSIM on BT.601 luma (11x11 Gaussian window, sigma 1.5, the SR literature's SSIM),
    averaged over the batch, for RGB in [0, 1]."""
    w = torch.tensor([65.481, 128.553, 24.966], device=a.device).view(1, 3, 1, 1) / 255.0
    ya, yb = (a * w).sum(1, keepdim=True), (b * w).sum(1, keepdim=True)
    g = torch.exp(-((torch.arange(11, device=a.device) - 5.0) ** 2) / (2 * 1.5**2))
    g = (g / g.sum()).view(1, 1, 11, 1)

    def blur(x):
        return F.conv2d(F.conv2d(x, g), g.transpose(2, 3))

    c1, c2 = (0.01 * (235 - 16) / 255) ** 2, (0.03 * (235 - 16) / 255) ** 2
    ma, mb = blur(ya), blur(yb)
    va, vb, cov = blur(ya * ya) - ma * ma, blur(yb * yb) - mb * mb, blur(ya * yb) - ma * mb
    ssim = ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2))
    return 1.0 - ssim.mean()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    ap.add_argument("--scale", type=int, default=2, choices=[2, 4])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--patch", type=int, default=64, help="LR patch side")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--sim", nargs="+", required=True, help="sim-export directories (training)")
    ap.add_argument("--val", nargs="+", required=True, help="sim-export directories of another seed")
    ap.add_argument("--val-frames", type=int, default=8)
    ap.add_argument("--no-natural", action="store_true")
    ap.add_argument("--real", nargs="+", default=[], help="real endoscopic video for training: folders of frames, "
                    "MP4 files or folders of them (the HR targets, bicubic-downscaled like the others)")
    ap.add_argument("--real-every", type=int, default=10, help="every N-th frame of the real video")
    ap.add_argument("--real-val", nargs="+", default=[], help="real video held out for validation (PSNR beside the sim's)")
    ap.add_argument("--mix", type=float, nargs=3, default=None, metavar=("SIM", "REAL", "NATURAL"),
                    help="share of each source in a batch (default 2 0 1, or 2 2 1 with --real)")
    ap.add_argument("--tower", type=float, default=0.0, help="fraction of patches given a real tower's degradations")
    ap.add_argument("--ssim-weight", type=float, default=0.0, help="loss = L1 + this x (1 - SSIM-Y)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compile", action="store_true", help="torch.compile the training step (about 1.4x faster on CPU after ~2.5 min of compiling)")
    ap.add_argument("--resume", help="start from this checkpoint (weights only; the schedule restarts)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--log", required=True)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = torch.device(args.device)

    sim = sim_hr_frames(args.sim, args.scale)
    nat = [] if args.no_natural else natural_images()
    real = real_hr_frames(args.real, every=args.real_every) if args.real else []
    real_val_all = real_hr_frames(args.real_val, every=args.real_every) if args.real_val else []
    real_val = real_val_all[:: max(1, len(real_val_all) // args.val_frames)][: args.val_frames]
    val_all = sim_hr_frames(args.val, args.scale)
    val = val_all[:: max(1, len(val_all) // args.val_frames)][: args.val_frames]
    mix = args.mix or [2.0, 2.0 if real else 0.0, 1.0]
    mix = [m if src else 0.0 for m, src in zip(mix, (sim, real, nat))]
    # Patches per batch from each source, in proportion to the mix (the simulator takes the rest).
    n_real = round(args.batch * mix[1] / sum(mix))
    n_nat = round(args.batch * mix[2] / sum(mix))
    n_sim = args.batch - n_real - n_nat
    samplers = [(n, PatchSampler(imgs, args.scale, args.patch, seed=args.seed + i, tower_p=args.tower))
                for i, (n, imgs) in enumerate(((n_sim, sim), (n_real, real), (n_nat, nat))) if n > 0]
    model = OmDFSR(args.preset, args.scale).to(device)
    if args.resume:
        ck = torch.load(args.resume, map_location=device)
        assert ck["preset"] == args.preset and ck["scale"] == args.scale, "checkpoint of another preset or scale"
        model.load_state_dict(ck["state_dict"])
    step_fn = torch.compile(model) if args.compile else model
    params = count_parameters(model)
    macs = macs_per_lr_pixel(model)
    print(f"{args.preset} x{args.scale}: {params} parameters, {macs:.0f} MACs per LR pixel; "
          f"{len(sim)} sim frames, {len(real)} real frames, {len(nat)} natural images, {len(val)} + {len(real_val)} "
          f"validation frames; per batch {n_sim} sim + {n_real} real + {n_nat} natural", flush=True)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    budget = args.minutes * 60.0
    start = time.monotonic()
    log = {"resumed_from": args.resume, "preset": args.preset, "scale": args.scale, "parameters": params, "macs_per_lr_pixel": macs,
           "recipe": {k: v for k, v in vars(args).items() if k not in ("sim", "val")},
           "sim_frames": len(sim), "natural_images": len(nat), "real_frames": len(real), "real_sources": args.real,
           "real_val_sources": args.real_val, "batch_mix": {"sim": n_sim, "real": n_real, "natural": n_nat},
           "steps": [], "val": []}
    step = 0
    prev_state = model.zero_state(args.batch).to(device)
    running = []
    next_val = 0.0
    while True:
        elapsed = time.monotonic() - start
        frac = elapsed / budget
        if frac >= 1.0:
            break
        # Linear warm-up over the first 100 steps (Adam's first steps move every weight by about
        # the learning rate), then cosine decay over the time budget.
        warm = min(1.0, (step + 1) / 100)
        for g in opt.param_groups:
            g["lr"] = args.lr * warm * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))
        parts = [smp.batch(n) for n, smp in samplers]
        lr_a, hr_a = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        lr_t, hr_t = torch.from_numpy(lr_a).to(device), torch.from_numpy(hr_a).to(device)
        state = prev_state if step % 2 else model.zero_state(args.batch).to(device)
        out, new_state = step_fn(lr_t, state)
        loss = F.l1_loss(out, hr_t)
        if args.ssim_weight:
            loss = loss + args.ssim_weight * ssim_y_loss(out, hr_t)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        prev_state = new_state.detach()
        running.append(loss.item())
        step += 1
        if step % 50 == 0:
            log["steps"].append({"step": step, "t_s": round(elapsed, 1), "loss": float(np.mean(running)),
                                 "lr": opt.param_groups[0]["lr"]})
            print(f"step {step} t {elapsed:.0f}s loss {np.mean(running):.5f}", flush=True)
            running = []
        if elapsed >= next_val:
            pm, pb = validate(model, val[:3], args.scale, device)
            row = {"step": step, "t_s": round(elapsed, 1), "psnr_y": pm, "bicubic_psnr_y": pb}
            msg = f"  val@{step}: model {pm:.2f} dB, bicubic {pb:.2f} dB, gain {pm - pb:+.2f}"
            if real_val:
                rm, rb = validate(model, real_val, args.scale, device)
                row.update(real_psnr_y=rm, real_bicubic_psnr_y=rb)
                msg += f"; real {rm:.2f} dB, bicubic {rb:.2f} dB, gain {rm - rb:+.2f}"
            log["val"].append(row)
            print(msg, flush=True)
            next_val += budget / 8
            torch.save({"preset": args.preset, "scale": args.scale, "state_dict": model.state_dict()}, args.out)
    pm, pb = validate(model, val, args.scale, device)
    log["final"] = {"steps": step, "minutes": round((time.monotonic() - start) / 60, 1), "val_frames": len(val),
                    "psnr_y": pm, "bicubic_psnr_y": pb, "gain_db": pm - pb,
                    "beta": [float(m.beta.detach()) for m in model.modules() if hasattr(m, "beta")]}
    print(f"final after {step} steps: model {pm:.2f} dB, bicubic {pb:.2f} dB, gain {pm - pb:+.2f} dB", flush=True)
    if real_val:
        rm, rb = validate(model, real_val, args.scale, device)
        log["final"].update(real_val_frames=len(real_val), real_psnr_y=rm, real_bicubic_psnr_y=rb, real_gain_db=rm - rb)
        print(f"  real: model {rm:.2f} dB, bicubic {rb:.2f} dB, gain {rm - rb:+.2f} dB", flush=True)
    torch.save({"preset": args.preset, "scale": args.scale, "state_dict": model.state_dict()}, args.out)
    Path(args.log).write_text(json.dumps(log, indent=1))


if __name__ == "__main__":
    main()
