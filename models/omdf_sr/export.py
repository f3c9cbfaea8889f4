#!/usr/bin/env python3
"""Export a trained OmDF-SR checkpoint to ONNX (fp32, opset 17, fixed tile shape, DAFM state as
an explicit input and output), quantise it to int8 (static QDQ, per-tensor, calibrated on hil-sim
frames), check both against PyTorch and evaluate them against bicubic.

Graph contract (what the Rust `models::sr` loader expects):
  inputs   lr        float32 [1, 3, TH, TW]      RGB in [0, 1], one tile of the LR frame
           state_in  float32 [1, n_dafm, C]      the previous frame's state; zeros at the start
  outputs  hr        float32 [1, 3, TH*s, TW*s]  RGB, about [0, 1] (clamp before use)
           state_out float32 [1, n_dafm, C]      this tile's state (the pipeline averages tiles)

Usage:
  python models/omdf_sr/export.py --checkpoint /data/sr/paper-x2.pt --tile 128 128 \
      --calib /data/sr/train-* --val /data/sr/val-* --train-log /data/sr/paper-x2.json \
      --out models/omdf_sr/omdf-sr-paper-x2
writes OUT.onnx, OUT.int8.onnx and OUT.json (checks, op histogram, metrics, training summary).
Per-tensor quantisation is deliberate: tract releases before sonos/tract#2849 ignore the axis of
per-channel QuantizeLinear/DequantizeLinear.
"""
import argparse
import collections
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from data import bicubic_down, bicubic_up, psnr_y, real_hr_frames, sim_hr_frames, tower_degrade  # noqa: E402
from model import OmDFSR, count_parameters, macs_per_lr_pixel  # noqa: E402


def origins(size: int, tile: int, overlap: int):
    """Tile origins covering [0, size) as endo-edge's `models::Tiler` places them: as few tiles
    as an overlap of at least `overlap` allows, spread evenly from 0 to size - tile."""
    if size <= tile:
        return [0]
    n = -(-(size - tile) // (tile - overlap)) + 1
    return [i * (size - tile) // (n - 1) for i in range(n)]


def ramp(n: int, r: int):
    w = np.ones(n, np.float32)
    for i in range(min(r, n)):
        w[i] = w[n - 1 - i] = min(w[i], (i + 1) / (r + 1))
    return w


def tiled(session, lr_u8: np.ndarray, tile, scale: int, overlap: int, n_state: int, channels: int):
    """Super-resolves a uint8 image with the ONNX session, tile by tile, blending the overlaps
    linearly; the state is the mean of the tiles' states (one frame, zero state in)."""
    th, tw = tile
    h, w = lr_u8.shape[:2]
    x = lr_u8.astype(np.float32).transpose(2, 0, 1) / 255.0
    pad_h, pad_w = max(0, th - h), max(0, tw - w)
    if pad_h or pad_w:
        x = np.pad(x, ((0, 0), (0, pad_h), (0, pad_w)), mode="edge")
    H, W = x.shape[1:]
    acc = np.zeros((3, H * scale, W * scale), np.float32)
    wsum = np.zeros((H * scale, W * scale), np.float32)
    state = np.zeros((1, n_state, channels), np.float32)
    states = []
    wy, wx = ramp(th * scale, overlap * scale), ramp(tw * scale, overlap * scale)
    for y0 in origins(H, th, overlap):
        for x0 in origins(W, tw, overlap):
            t = x[None, :, y0 : y0 + th, x0 : x0 + tw]
            hr, st = session.run(["hr", "state_out"], {"lr": np.ascontiguousarray(t), "state_in": state})
            wgt = wy[:, None] * wx[None, :]
            acc[:, y0 * scale : (y0 + th) * scale, x0 * scale : (x0 + tw) * scale] += hr[0] * wgt
            wsum[y0 * scale : (y0 + th) * scale, x0 * scale : (x0 + tw) * scale] += wgt
            states.append(st)
    out = acc / wsum[None]
    out = out[:, : h * scale, : w * scale]
    return (np.clip(out, 0, 1).transpose(1, 2, 0) * 255.0 + 0.5).astype(np.uint8), np.mean(states, axis=0)


def ssim_y(a, b, border):
    from skimage.metrics import structural_similarity

    from data import y_channel

    ya, yb = y_channel(a), y_channel(b)
    if border:
        ya, yb = ya[border:-border, border:-border], yb[border:-border, border:-border]
    return float(structural_similarity(ya, yb, data_range=255.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False))


def evaluate(session, frames, tile, scale, overlap, n_state, channels, tower_seed=None):
    """Mean PSNR-Y / SSIM-Y of the network and of bicubic on HR frames downscaled by `scale`
    (bicubic), or, with `tower_seed`, downscaled and then given a real tower's degradations
    (`data.tower_degrade`, the same draws for both methods)."""
    rows = []
    rng = np.random.default_rng(tower_seed) if tower_seed is not None else None
    for hr in frames:
        h, w = (hr.shape[0] // scale) * scale, (hr.shape[1] // scale) * scale
        hr = np.ascontiguousarray(hr[:h, :w])
        lr = bicubic_down(hr, scale)
        if rng is not None:
            lr = tower_degrade(lr, rng)
        sr, _ = tiled(session, lr, tile, scale, overlap, n_state, channels)
        bic = bicubic_up(lr, scale)
        rows.append({"model_psnr": psnr_y(sr, hr, scale), "bicubic_psnr": psnr_y(bic, hr, scale),
                     "model_ssim": ssim_y(sr, hr, scale), "bicubic_ssim": ssim_y(bic, hr, scale)})
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    mean["psnr_gain_db"] = mean["model_psnr"] - mean["bicubic_psnr"]
    mean["images"] = len(rows)
    return mean


class Calib:
    """Calibration tiles for onnxruntime's static quantisation."""

    def __init__(self, frames, tile, scale, n_state, channels, count=48, seed=0):
        rng = np.random.default_rng(seed)
        th, tw = tile
        self.items = []
        for i in range(count):
            hr = frames[rng.integers(len(frames))]
            lr = bicubic_down(hr, scale)
            for _ in range(20):
                y, x = rng.integers(0, lr.shape[0] - th + 1), rng.integers(0, lr.shape[1] - tw + 1)
                t = lr[y : y + th, x : x + tw]
                if t.mean() > 12:
                    break
            arr = t.astype(np.float32).transpose(2, 0, 1)[None] / 255.0
            self.items.append({"lr": np.ascontiguousarray(arr), "state_in": np.zeros((1, n_state, channels), np.float32)})
        self.it = iter(self.items)

    def get_next(self):
        return next(self.it, None)

    def rewind(self):
        self.it = iter(self.items)


def op_histogram(path):
    m = onnx.load(path)
    hist = collections.Counter(n.op_type for n in m.graph.node)
    # Transposes of rank 5 or more are the expensive kind.
    high = sum(1 for n in m.graph.node if n.op_type == "Transpose"
               and any(a.name == "perm" and len(a.ints) >= 5 for a in n.attribute))
    return dict(sorted(hist.items(), key=lambda kv: -kv[1])), high


def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--tile", type=int, nargs=2, default=[128, 128], metavar=("TH", "TW"))
    ap.add_argument("--overlap", type=int, default=8)
    ap.add_argument("--calib", nargs="+", required=True, help="sim-export directories for calibration (training seed)")
    ap.add_argument("--val", nargs="+", required=True, help="sim-export directories of a held-out seed")
    ap.add_argument("--val-frames", type=int, default=12)
    ap.add_argument("--real", nargs="+", default=[], help="folders of real frames, PNG or JPEG (downscaled, then "
                    "super-resolved); the first is also reported as real_fp32 / real_int8")
    ap.add_argument("--real-max", type=int, default=50, help="at most this many frames of each real folder, evenly spaced")
    ap.add_argument("--train-log", help="the training log (JSON) to summarise in the report")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fp32-nodes", nargs="*", default=["/head/Conv", "/body_conv/Conv", "/deaf/edge/Conv", "/rec/Conv", "/Conv"],
                    help="nodes left in float32 by the int8 quantisation (default: the first convolution, the last "
                    "three and the fixed nearest-neighbour map)")
    ap.add_argument("--calib-tiles", type=int, default=48, help="calibration tiles for int8")
    ap.add_argument("--calibration", choices=["minmax", "percentile", "entropy"], default="percentile",
                    help="how activation ranges are calibrated for int8 (percentile and entropy hold every "
                         "activation of the calibration tiles: the paper network needs minmax in 24 GiB)")
    ap.add_argument("--quantise-attention", action="store_true",
                    help="also quantise the attention products (QK^T, A_s V, K^T Q, V A_c); by default they stay "
                         "float32: an attention map in uint8 has steps of 1/255 where its weights are about 1/64")
    ap.add_argument("--out", required=True, help="output path without extension")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ck = torch.load(args.checkpoint, map_location="cpu")
    model = OmDFSR(ck["preset"], ck["scale"]).eval()
    model.load_state_dict(ck["state_dict"])
    s, th, tw = ck["scale"], args.tile[0], args.tile[1]
    n, c = model.n_state, model.p.channels
    fp32, int8 = f"{args.out}.onnx", f"{args.out}.int8.onnx"
    lr = torch.rand(1, 3, th, tw)
    st = torch.zeros(1, n, c)
    torch.onnx.export(model, (lr, st), fp32, input_names=["lr", "state_in"], output_names=["hr", "state_out"],
                      opset_version=17, dynamo=False, do_constant_folding=True)
    onnx.checker.check_model(fp32)
    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    sess = ort.InferenceSession(fp32, so, providers=["CPUExecutionProvider"])
    x = torch.rand(1, 3, th, tw)
    st_in = torch.randn(1, n, c) * 0.1
    with torch.no_grad():
        ref_hr, ref_st = model(x, st_in)
    got_hr, got_st = sess.run(["hr", "state_out"], {"lr": x.numpy(), "state_in": st_in.numpy()})
    max_abs = float(max(np.abs(got_hr - ref_hr.numpy()).max(), np.abs(got_st - ref_st.numpy()).max()))
    print(f"{fp32}: ONNX vs PyTorch max abs difference {max_abs:.2e}", flush=True)

    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = f"{args.out}.pre.onnx"
    quant_pre_process(fp32, pre, skip_symbolic_shape=True)
    keep = list(args.fp32_nodes)
    # The layers on pooled vectors (squeeze-excitation, DAFM's weights) cost nothing and set
    # gains for whole feature maps: they stay float32.
    keep += [nd.name for nd in onnx.load(pre).graph.node
             if nd.op_type in ("Conv", "Gemm", "MatMul") and ("/se/" in nd.name or "/dafm/" in nd.name)]
    if not args.quantise_attention:
        # The attention products are the MatMuls of an OSA other than its qkv projection.
        keep += [nd.name for nd in onnx.load(pre).graph.node
                 if nd.op_type == "MatMul" and "/osa/" in nd.name and "/qkv/" not in nd.name]
    args.fp32_nodes = keep
    calib = sim_hr_frames(args.calib, s)
    t0 = time.time()
    quantize_static(pre, int8, Calib(calib, (th, tw), s, n, c, count=args.calib_tiles), quant_format=QuantFormat.QDQ, per_channel=False,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    op_types_to_quantize=["Conv", "MatMul", "Gemm"], nodes_to_exclude=args.fp32_nodes,
                    calibrate_method={"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
                                      "entropy": CalibrationMethod.Entropy}[args.calibration])
    Path(pre).unlink()
    print(f"{int8}: quantised in {time.time() - t0:.0f} s", flush=True)
    sess8 = ort.InferenceSession(int8, so, providers=["CPUExecutionProvider"])
    got8, _ = sess8.run(["hr", "state_out"], {"lr": x.numpy(), "state_in": st_in.numpy()})
    max_abs8 = float(np.abs(got8 - ref_hr.numpy()).max())

    val_all = sim_hr_frames(args.val, s)
    val = val_all[:: max(1, len(val_all) // args.val_frames)][: args.val_frames]
    report = {
        "preset": ck["preset"], "scale": s, "tile": [1, 3, th, tw], "state": [1, n, c], "overlap": args.overlap,
        "parameters": count_parameters(model), "macs_per_lr_pixel": round(macs_per_lr_pixel(model)),
        "onnx_vs_pytorch_max_abs": max_abs, "int8_vs_pytorch_max_abs": max_abs8,
        "ops_fp32": op_histogram(fp32)[0], "high_rank_transposes_fp32": op_histogram(fp32)[1],
        "ops_int8": op_histogram(int8)[0], "int8_fp32_nodes": args.fp32_nodes,
        "int8_calibration": args.calibration, "int8_calibration_tiles": args.calib_tiles,
        "sha256": {Path(fp32).name: sha256(fp32), Path(int8).name: sha256(int8)},
    }
    for name, se in (("fp32", sess), ("int8", sess8)):
        report[f"sim_{name}"] = evaluate(se, val, (th, tw), s, args.overlap, n, c)
        print(f"held-out sim ({len(val)} frames) {name}: {report[f'sim_{name}']}", flush=True)
    report["real"] = {}
    for i, folder in enumerate(args.real):
        count = sum(1 for f in Path(folder).iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg"))
        real = real_hr_frames([folder], every=max(1, -(-count // args.real_max)))
        key = Path(folder).name
        rows = {"folder": folder, "frames": len(real)}
        for name, se in (("fp32", sess), ("int8", sess8)):
            rows[name] = evaluate(se, real, (th, tw), s, args.overlap, n, c)
            print(f"real {key} ({len(real)} frames) {name}: {rows[name]}", flush=True)
            if i == 0:
                report[f"real_{name}"] = rows[name]
        rows["fp32_tower"] = evaluate(sess, real, (th, tw), s, args.overlap, n, c, tower_seed=1)
        print(f"real {key}, tower-degraded LR, fp32: {rows['fp32_tower']}", flush=True)
        report["real"][key] = rows
    if args.train_log:
        log = json.loads(Path(args.train_log).read_text())
        report["training"] = {k: log[k] for k in ("recipe", "sim_frames", "natural_images", "real_frames", "real_sources",
                                                  "real_val_sources", "batch_mix", "final") if k in log}
        report["training"]["curve"] = log.get("val", [])
    Path(f"{args.out}.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({k: report[k] for k in ("high_rank_transposes_fp32", "onnx_vs_pytorch_max_abs", "int8_vs_pytorch_max_abs")}))


if __name__ == "__main__":
    main()
