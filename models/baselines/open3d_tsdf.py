#!/usr/bin/env python3
"""Outside baseline for endo-edge's meshing: Open3D's TSDF integration (ScalableTSDFVolume,
marching cubes) on the same simulated keyframes, with the same voxel size, truncation band,
depth range and true poses.

Input: a sequence written by `endo-edge sim-export` (rgb/, depth/ in 0.1 mm, intrinsics.json,
groundtruth.txt) and the keyframe list that `endo-edge mesh-eval --keyframes-out` wrote for the
same run. Output: a PLY mesh in the simulator's world frame, millimetres (evaluate it with
`endo-edge mesh-eval --mesh FILE` on the same run), and the time per keyframe; `--json` prints
one JSON object as the last line.

    python models/baselines/open3d_tsdf.py --seq /tmp/seq --keyframes /tmp/kf.txt --out /tmp/o3d.ply --json
"""
import argparse
import json
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from PIL import Image


def quat_to_matrix(qx, qy, qz, qw):
    x, y, z, w = qx, qy, qz, qw
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", required=True, type=Path)
    ap.add_argument("--keyframes", required=True, type=Path, help="one frame number per line")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--voxel-mm", type=float, default=1.0)
    ap.add_argument("--truncation-voxels", type=float, default=4.0)
    ap.add_argument("--min-depth-mm", type=float, default=5.0)
    ap.add_argument("--max-depth-mm", type=float, default=150.0)
    ap.add_argument("--fov-threshold", type=int, default=12, help="luminance below this is outside the optics")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    meta = json.loads((a.seq / "intrinsics.json").read_text())
    unit = meta["depth_unit_mm"]
    k = o3d.camera.PinholeCameraIntrinsic(meta["width"], meta["height"], meta["fx"], meta["fy"], meta["cx"], meta["cy"])
    poses = [list(map(float, l.split())) for l in (a.seq / "groundtruth.txt").read_text().splitlines()
             if l.strip() and not l.startswith("#")]
    frames = [int(l) for l in a.keyframes.read_text().split()]
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=a.voxel_mm, sdf_trunc=a.truncation_voxels * a.voxel_mm,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    times = []
    for f in frames:
        rgb = np.asarray(Image.open(a.seq / "rgb" / f"{f:06d}.png").convert("RGB"))
        depth = np.asarray(Image.open(a.seq / "depth" / f"{f:06d}.png")).astype(np.float32) * unit
        # Only what the optics see, as endo-edge fuses only inside the field-of-view circle.
        luma = rgb @ np.array([0.299, 0.587, 0.114])
        depth[luma < a.fov_threshold] = 0.0
        _, tx, ty, tz, qx, qy, qz, qw = poses[f]
        world_from_camera = np.eye(4)
        world_from_camera[:3, :3] = quat_to_matrix(qx, qy, qz, qw)
        world_from_camera[:3, 3] = [tx, ty, tz]
        t0 = time.perf_counter()
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(depth),
            depth_scale=1.0, depth_trunc=a.max_depth_mm, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, k, np.linalg.inv(world_from_camera))
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    mesh = vol.extract_triangle_mesh()
    extract_s = time.perf_counter() - t0
    mesh.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(a.out), mesh, write_ascii=False)
    result = {
        "method": "open3d-scalable-tsdf",
        "open3d": o3d.__version__,
        "keyframes": len(frames),
        "integrate_ms_p50": 1000 * float(np.median(times)) if times else 0.0,
        "integrate_ms_max": 1000 * float(np.max(times)) if times else 0.0,
        "extract_ms": 1000 * extract_s,
        "vertices": len(mesh.vertices),
        "faces": len(mesh.triangles),
        "out": str(a.out),
    }
    print(f"Open3D {o3d.__version__}: {len(frames)} keyframes, integrate p50 {result['integrate_ms_p50']:.1f} ms, "
          f"extract {result['extract_ms']:.1f} ms, {result['vertices']} vertices, {result['faces']} faces -> {a.out}")
    if a.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
