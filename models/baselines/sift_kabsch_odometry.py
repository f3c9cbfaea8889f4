#!/usr/bin/env python3
"""Outside baseline for endo-edge's odometry: OpenCV SIFT + Kabsch, frame to frame, as in the
anchored-odometry paper (SIFT keypoints, optionally only on the tool mask; matches lifted to 3D
with depth and intrinsics; Kabsch between consecutive frames; poses chained from the first).

A RANSAC loop around Kabsch (same threshold rule as endo-edge: inlier_mm + inlier_rel * depth)
is used, because plain least squares over SIFT matches with outliers is not a fair baseline.

Input: a sequence written by `endo-edge sim-export` (rgb/, depth/ in 0.1 mm, mask/,
intrinsics.json, groundtruth.txt). Output: ATE RMSE after rigid alignment, RPE, tracking rate,
time per frame; `--json` prints one JSON object as the last line.

    python models/baselines/sift_kabsch_odometry.py --seq /tmp/slow-survey [--anchored] --json
"""
import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np


def kabsch(p, q):
    """R, t minimising sum |q - (R p + t)|^2, with the reflection fix."""
    pc, qc = p.mean(0), q.mean(0)
    h = (p - pc).T @ (q - qc)
    u, s, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, qc - r @ pc


def ransac_kabsch(p, q, inlier_mm, inlier_rel, iters, rng):
    n = len(p)
    if n < 3:
        return None
    thr = inlier_mm + inlier_rel * np.abs(q[:, 2])
    best = None
    for _ in range(iters):
        idx = rng.choice(n, 3, replace=False)
        r, t = kabsch(p[idx], q[idx])
        inl = np.linalg.norm(q - (p @ r.T + t), axis=1) <= thr
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None or best.sum() < 3:
        return None
    for _ in range(3):
        r, t = kabsch(p[best], q[best])
        inl = np.linalg.norm(q - (p @ r.T + t), axis=1) <= thr
        if inl.sum() <= best.sum():
            break
        best = inl
    return r, t, int(best.sum())


def read_tum(path):
    poses = []
    for line in Path(path).read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        v = [float(x) for x in line.split()]
        t, q = np.array(v[1:4]), v[4:8]
        x, y, z, w = q
        r = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, t
        poses.append(m)
    return poses


def trajectory_errors(est, gt):
    """ATE RMSE after rigid alignment of positions, and RMS RPE of consecutive frames."""
    pe = np.array([e[:3, 3] for e in est])
    pg = np.array([g[:3, 3] for g in gt])
    r, t = kabsch(pe, pg)
    d = np.linalg.norm(pe @ r.T + t - pg, axis=1)
    rpe = []
    for i in range(len(est) - 1):
        de = np.linalg.inv(est[i]) @ est[i + 1]
        dg = np.linalg.inv(gt[i]) @ gt[i + 1]
        rpe.append(np.linalg.norm((np.linalg.inv(dg) @ de)[:3, 3]))
    return float(np.sqrt((d ** 2).mean())), float(d.max()), float(np.sqrt(np.mean(np.square(rpe)))) if rpe else 0.0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", required=True, help="a sim-export directory")
    ap.add_argument("--anchored", action="store_true", help="keypoints only on the tool mask")
    ap.add_argument("--ratio", type=float, default=0.8)
    ap.add_argument("--inlier-mm", type=float, default=0.5)
    ap.add_argument("--inlier-rel", type=float, default=0.01)
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--min-inliers", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    cv2.setNumThreads(a.threads)
    seq = Path(a.seq)
    k = json.loads((seq / "intrinsics.json").read_text())
    fx, fy, cx, cy = k["fx"], k["fy"], k["cx"], k["cy"]
    names = [ln.split()[1] for ln in (seq / "rgb.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    gt = read_tum(seq / "groundtruth.txt")
    sift = cv2.SIFT_create(nfeatures=1000)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    rng = np.random.default_rng(0)

    def lift(kps, depth):
        pts = np.full((len(kps), 3), np.nan)
        for i, kp in enumerate(kps):
            u, v = kp.pt
            x, y = int(round(u)), int(round(v))
            if 0 <= x < depth.shape[1] and 0 <= y < depth.shape[0]:
                z = depth[y, x]
                if z > 0:
                    pts[i] = ((u - cx) / fx * z, (v - cy) / fy * z, z)
        return pts

    poses = [np.eye(4)]
    tracked, times = 1, []
    prev = None
    for i, rel in enumerate(names):
        name = Path(rel).name
        t0 = time.perf_counter()
        img = cv2.imread(str(seq / "rgb" / name))
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        depth = cv2.imread(str(seq / "depth" / name), cv2.IMREAD_UNCHANGED).astype(np.float64) * 0.1
        mask = (gray > 12).astype(np.uint8) * 255
        mask = cv2.erode(mask, np.ones((9, 9), np.uint8))
        if a.anchored:
            tool = cv2.imread(str(seq / "mask" / name), cv2.IMREAD_GRAYSCALE)
            mask = cv2.bitwise_and(mask, cv2.erode(tool, np.ones((9, 9), np.uint8)))
        kps, desc = sift.detectAndCompute(gray, mask)
        pts = lift(kps, depth)
        if prev is not None:
            pose = None
            if desc is not None and prev[1] is not None and len(kps) >= 2 and len(prev[0]) >= 2:
                m = bf.knnMatch(desc, prev[1], k=2)
                good = [x[0] for x in m if len(x) == 2 and x[0].distance < a.ratio * x[1].distance]
                p = np.array([prev[2][g.trainIdx] for g in good]).reshape(-1, 3)
                q = np.array([pts[g.queryIdx] for g in good]).reshape(-1, 3)
                ok = np.isfinite(p).all(1) & np.isfinite(q).all(1)
                res = ransac_kabsch(p[ok], q[ok], a.inlier_mm, a.inlier_rel, a.iterations, rng)
                if res is not None and res[2] >= a.min_inliers:
                    r, t, _ = res
                    cur_from_prev = np.eye(4)
                    cur_from_prev[:3, :3], cur_from_prev[:3, 3] = r, t
                    pose = poses[-1] @ np.linalg.inv(cur_from_prev)
            if pose is None:
                pose = poses[-1]  # no estimate: hold the last pose
            else:
                tracked += 1
            poses.append(pose)
        prev = (kps, desc, pts)
        times.append((time.perf_counter() - t0) * 1000.0)
    n = min(len(poses), len(gt))
    ate, ate_max, rpe = trajectory_errors(poses[:n], gt[:n])
    times = np.array(times[1:]) if len(times) > 1 else np.array(times)
    out = {
        "method": "opencv-sift-kabsch-ransac",
        "sequence": seq.name,
        "anchored": a.anchored,
        "frames": n,
        "ate_rmse_mm": ate,
        "ate_max_mm": ate_max,
        "rpe_trans_mm": rpe,
        "tracked_fraction": tracked / max(n, 1),
        "track_p50_ms": float(np.percentile(times, 50)),
        "track_p99_ms": float(np.percentile(times, 99)),
        "opencv": cv2.__version__,
    }
    print(f"SIFT+Kabsch on {seq.name}: ATE {ate:.3f} mm (max {ate_max:.3f}), RPE {rpe:.4f} mm, "
          f"tracked {out['tracked_fraction']:.1%}, {out['track_p50_ms']:.1f} ms p50 per frame")
    if a.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
