#!/usr/bin/env python3
"""onnxruntime's time per 640x480 frame for OmDF-SR ONNX files, tiled as endo-edge tiles (same
tile shape, overlap 8, tile count and placement), on a fixed number of threads; and the machine's dense fp32
matrix-multiply rate (numpy 4096x4096 sgemm) in the same run, as the ceiling to compare with.

    python models/omdf_sr/bench_speed.py --threads 2 FILE.onnx [FILE.int8.onnx ...]
"""
import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def sgemm_rate(n=4096, runs=3):
    """GFLOP/s of numpy's sgemm in a fresh interpreter without OpenBLAS core/L2 overrides."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")}
    code = (f"import numpy as np, time\na=np.random.rand({n},{n}).astype(np.float32)\nb=a.copy()\na@b\n"
            f"t=[]\nfor _ in range({runs}):\n s=time.perf_counter(); a@b; t.append(time.perf_counter()-s)\n"
            f"print(2*{n}**3/sorted(t)[len(t)//2]/1e9)")
    return float(subprocess.check_output([sys.executable, "-c", code], env=env, text=True).strip())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    import onnxruntime as ort

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from export import origins  # noqa: E402

    out = {"sgemm_gflops": sgemm_rate()}
    print(f"numpy sgemm 4096^3: {out['sgemm_gflops']:.1f} GFLOP/s", flush=True)
    rng = np.random.default_rng(0)
    frame = rng.random((3, 480, 640), dtype=np.float32)
    for path in args.models:
        so = ort.SessionOptions()
        so.intra_op_num_threads = args.threads
        so.inter_op_num_threads = 1
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        lr_in = next(i for i in sess.get_inputs() if len(i.shape) == 4)
        st_in = next(i for i in sess.get_inputs() if len(i.shape) == 3)
        th, tw = lr_in.shape[2], lr_in.shape[3]
        state = np.zeros(st_in.shape, np.float32)
        tiles = [(y, x) for y in origins(480, th, 8) for x in origins(640, tw, 8)]

        def once():
            for y, x in tiles:
                sess.run(None, {lr_in.name: frame[None, :, y : y + th, x : x + tw], st_in.name: state})

        once()
        ms = []
        for _ in range(args.runs):
            t = time.perf_counter()
            once()
            ms.append((time.perf_counter() - t) * 1e3)
        med = sorted(ms)[len(ms) // 2]
        report = json.loads(Path(path.replace(".int8.onnx", ".onnx").replace(".onnx", ".json")).read_text()) \
            if Path(path.replace(".int8.onnx", ".onnx").replace(".onnx", ".json")).exists() else {}
        macs = report.get("macs_per_lr_pixel", 0)
        gmac = macs * len(tiles) * th * tw / 1e9
        rate = gmac / (med / 1e3)
        out[Path(path).name] = {"ms": med, "gmac_per_frame": gmac, "gmac_per_s": rate,
                                "fraction_of_sgemm": 2 * rate / out["sgemm_gflops"]}
        print(f"onnxruntime {path}: {med:.1f} ms per 640x480 frame ({len(tiles)} tiles {tw}x{th}, {args.threads} threads), "
              f"{gmac:.1f} GMAC -> {rate:.1f} GMAC/s = {100 * 2 * rate / out['sgemm_gflops']:.1f} % of sgemm", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
