#!/usr/bin/env python3
"""Train OmDF-SR (models/omdf_sr/model.py) for endo-edge, within a time budget.

Recipe: L1 loss, AdamW (lr 1e-3 after a 100-step linear warm-up, weight decay 1e-4, cosine
decay over the budget), batches of
64x64 LR patches. Data: HR/LR pairs from hil-sim (the noise-free HR views of `endo-edge
sim-export` sequences, bicubic-downscaled) and the natural images scikit-image ships; LR
augmented with Gaussian noise (half the patches, sigma up to 4/255) and JPEG artefacts (30 %,
quality 60-95), flips and quarter turns. The DAFM state input is zero for half the batches and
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
from data import PatchSampler, bicubic_down, bicubic_up, natural_images, psnr_y, sim_hr_frames  # noqa: E402
from model import OmDFSR, count_parameters, macs_per_lr_pixel  # noqa: E402


def run_tiles(model, lr_u8: np.ndarray, scale: int, device) -> np.ndarray:
    """Super-resolves a whole uint8 image (H, W multiples of the window) in one pass."""
    x = torch.from_numpy(lr_u8.astype(np.float32).transpose(2, 0, 1)[None] / 255.0).to(device)
    with torch.no_grad():
        y, _ = model(x, model.zero_state().to(device))
    return (y[0].clamp(0, 1).cpu().numpy().transpose(1, 2, 0) * 255.0 + 0.5).astype(np.uint8)


def validate(model, frames, scale, device, crop=(192, 256)):
    """Mean PSNR-Y (border = scale) of model and bicubic on centre crops of held-out HR frames."""
    model.eval()
    pm, pb = [], []
    ch, cw = crop[0] * scale, crop[1] * scale
    for hr in frames:
        y0, x0 = (hr.shape[0] - ch) // 2, (hr.shape[1] - cw) // 2
        hr = np.ascontiguousarray(hr[y0 : y0 + ch, x0 : x0 + cw])
        lr = bicubic_down(hr, scale)
        pm.append(psnr_y(run_tiles(model, lr, scale, device), hr, scale))
        pb.append(psnr_y(bicubic_up(lr, scale), hr, scale))
    model.train()
    return float(np.mean(pm)), float(np.mean(pb))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper", choices=["paper", "lite"])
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
    val_all = sim_hr_frames(args.val, args.scale)
    val = val_all[:: max(1, len(val_all) // args.val_frames)][: args.val_frames]
    # Two thirds of the patches from the simulator, one third from photographs.
    sampler_sim = PatchSampler(sim, args.scale, args.patch, seed=args.seed)
    sampler_nat = PatchSampler(nat, args.scale, args.patch, seed=args.seed + 1) if nat else None
    model = OmDFSR(args.preset, args.scale).to(device)
    if args.resume:
        ck = torch.load(args.resume, map_location=device)
        assert ck["preset"] == args.preset and ck["scale"] == args.scale, "checkpoint of another preset or scale"
        model.load_state_dict(ck["state_dict"])
    step_fn = torch.compile(model) if args.compile else model
    params = count_parameters(model)
    macs = macs_per_lr_pixel(model)
    print(f"{args.preset} x{args.scale}: {params} parameters, {macs:.0f} MACs per LR pixel; "
          f"{len(sim)} sim frames, {len(nat)} natural images, {len(val)} validation frames", flush=True)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    budget = args.minutes * 60.0
    start = time.monotonic()
    log = {"resumed_from": args.resume, "preset": args.preset, "scale": args.scale, "parameters": params, "macs_per_lr_pixel": macs,
           "recipe": {k: v for k, v in vars(args).items() if k not in ("sim", "val")},
           "sim_frames": len(sim), "natural_images": len(nat), "steps": [], "val": []}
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
        n_nat = args.batch // 3 if sampler_nat else 0
        lr_a, hr_a = sampler_sim.batch(args.batch - n_nat)
        if n_nat:
            lr_b, hr_b = sampler_nat.batch(n_nat)
            lr_a, hr_a = np.concatenate([lr_a, lr_b]), np.concatenate([hr_a, hr_b])
        lr_t, hr_t = torch.from_numpy(lr_a).to(device), torch.from_numpy(hr_a).to(device)
        state = prev_state if step % 2 else model.zero_state(args.batch).to(device)
        out, new_state = step_fn(lr_t, state)
        loss = F.l1_loss(out, hr_t)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        prev_state = new_state.detach()
        running.append(loss.item())
        step += 1
        if step % 50 == 0:
            log["steps"].append({"step": step, "t_s": round(elapsed, 1), "l1": float(np.mean(running)),
                                 "lr": opt.param_groups[0]["lr"]})
            print(f"step {step} t {elapsed:.0f}s l1 {np.mean(running):.5f}", flush=True)
            running = []
        if elapsed >= next_val:
            pm, pb = validate(model, val[:3], args.scale, device)
            log["val"].append({"step": step, "t_s": round(elapsed, 1), "psnr_y": pm, "bicubic_psnr_y": pb})
            print(f"  val@{step}: model {pm:.2f} dB, bicubic {pb:.2f} dB, gain {pm - pb:+.2f}", flush=True)
            next_val += budget / 8
            torch.save({"preset": args.preset, "scale": args.scale, "state_dict": model.state_dict()}, args.out)
    pm, pb = validate(model, val, args.scale, device)
    log["final"] = {"steps": step, "minutes": round((time.monotonic() - start) / 60, 1), "val_frames": len(val),
                    "psnr_y": pm, "bicubic_psnr_y": pb, "gain_db": pm - pb,
                    "beta": [float(m.beta.detach()) for m in model.modules() if hasattr(m, "beta")]}
    print(f"final after {step} steps: model {pm:.2f} dB, bicubic {pb:.2f} dB, gain {pm - pb:+.2f} dB", flush=True)
    torch.save({"preset": args.preset, "scale": args.scale, "state_dict": model.state_dict()}, args.out)
    Path(args.log).write_text(json.dumps(log, indent=1))


if __name__ == "__main__":
    main()
