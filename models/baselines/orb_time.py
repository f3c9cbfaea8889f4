"""Time OpenCV's ORB (detect + describe, 1,000 features, one thread) on a folder of frames.

The reference for the tracker's cost per frame in scripts/bench-realtime.sh: ORB-SLAM-class
trackers spend about twice this per frame. Decoding and the grey conversion are outside the
timing, as the appliance's tracker receives decoded frames.

    python models/baselines/orb_time.py --frames DIR [--features 1000] [--json]
"""
import argparse
import json
import pathlib
import time

import cv2
import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", required=True, help="folder of PNG/JPEG frames, sorted by name")
    ap.add_argument("--features", type=int, default=1000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    files = sorted(p for p in pathlib.Path(a.frames).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not files:
        raise SystemExit(f"{a.frames}: no PNG or JPEG frames")
    orb = cv2.ORB_create(nfeatures=a.features)
    times, counts = [], []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise SystemExit(f"{f}: cannot decode")
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        t0 = time.perf_counter()
        kp, desc = orb.detectAndCompute(grey, None)
        times.append((time.perf_counter() - t0) * 1e3)
        counts.append(len(kp))
    t = np.array(times)
    out = {
        "method": "opencv-orb",
        "opencv": cv2.__version__,
        "frames": len(files),
        "features_p50": float(np.median(counts)),
        "time_p50_ms": float(np.percentile(t, 50)),
        "time_p99_ms": float(np.percentile(t, 99)),
    }
    print(json.dumps(out) if a.json else f"ORB {a.features}: {out['frames']} frames, p50 {out['time_p50_ms']:.2f} ms, p99 {out['time_p99_ms']:.2f} ms")


if __name__ == "__main__":
    main()
