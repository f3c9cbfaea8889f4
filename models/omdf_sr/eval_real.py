#!/usr/bin/env python3
"""Compare exported OmDF-SR files against bicubic on folders of real frames, in one run.

Each HR frame is downscaled (bicubic, antialiased) and super-resolved with each file in tiles,
exactly as `export.py` and endo-edge's `models::Tiler` tile it; PSNR-Y and SSIM-Y (border =
scale) against the HR frame, beside bicubic. Two degradations: `clean` (bicubic only, the SR
literature's protocol and `sr-eval`'s) and `tower` (then blur, sensor noise and block
compression, `data.tower_degrade`, the same draws for every method).

Usage:
  python models/omdf_sr/eval_real.py --models A.onnx B.onnx --real FOLDER [FOLDER ...] [--max 50]
prints one line per (folder, degradation, file) and a JSON summary on the last line.
"""
import argparse
import json
import sys
from pathlib import Path

import onnx
import onnxruntime as ort

sys.path.insert(0, str(Path(__file__).resolve().parent))
from data import real_hr_frames  # noqa: E402
from export import evaluate  # noqa: E402


def contract(path: str):
    """(tile, scale, n_state, channels) of an exported file, read from its graph's shapes."""
    g = onnx.load(path).graph
    dims = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim] for v in list(g.input) + list(g.output)}
    if not {"lr", "state_in", "hr"} <= dims.keys():
        raise ValueError(f"{path}: not an OmDF-SR export (inputs lr, state_in; output hr)")
    lr, st, hr = dims["lr"], dims["state_in"], dims["hr"]
    return (lr[2], lr[3]), hr[2] // lr[2], st[1], st[2]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--real", nargs="+", required=True, help="folders of real HR frames (PNG or JPEG) or of videos")
    ap.add_argument("--video-every", type=int, default=25, help="every N-th frame of each video in a folder of videos")
    ap.add_argument("--max", type=int, default=50, help="at most this many frames per folder, evenly spaced")
    ap.add_argument("--overlap", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tower-seed", type=int, default=1)
    args = ap.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    nets = [(m, contract(m), ort.InferenceSession(m, so, providers=["CPUExecutionProvider"])) for m in args.models]
    out = []
    for folder in args.real:
        count = sum(1 for f in Path(folder).iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if count:
            frames = real_hr_frames([folder], every=max(1, -(-count // args.max)))
        else:
            every = real_hr_frames([folder], every=args.video_every)
            frames = every[:: max(1, -(-len(every) // args.max))]
        for deg, seed in (("clean", None), ("tower", args.tower_seed)):
            for m, (tile, scale, n, c), sess in nets:
                r = evaluate(sess, frames, tile, scale, args.overlap, n, c, tower_seed=seed)
                row = {"folder": "/".join(Path(folder).parts[-2:]), "frames": len(frames), "degradation": deg, "model": Path(m).name,
                       "scale": scale, **r}
                out.append(row)
                print(f"{row['folder']} ({len(frames)} frames, x{scale}, {deg}) {row['model']}: "
                      f"PSNR-Y {r['model_psnr']:.2f} dB vs bicubic {r['bicubic_psnr']:.2f} ({r['psnr_gain_db']:+.2f}), "
                      f"SSIM-Y {r['model_ssim']:.4f} vs {r['bicubic_ssim']:.4f}", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
