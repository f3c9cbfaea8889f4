#!/usr/bin/env python3
"""Depth maps and camera motion from endo-edge against a structure-from-motion reconstruction.

Real endoscopic video has no dense ground truth; a structure-from-motion (SfM) reconstruction
gives sparse points and camera poses up to one unknown scale. This script measures, on such a
sequence in the layout of the sinus endoscopy data of DenseDescriptorLearning-Pytorch
(`motion.yaml`, `structure.ply`, `view_indexes_per_point`, `visible_view_indexes`,
`camera_intrinsics_per_view`, frames named `<frame number>.jpg`):

- depth: for every frame, the SfM points seen in it are projected with the SfM pose; the depth of
  `endo-edge depth`'s PNG at those pixels, scaled per frame by the ratio of medians, gives AbsRel
  (mean |d - z| / z); the same for a constant depth (the median of the SfM depths), the baseline
  any useful depth must beat;
- motion: the positions of `endo-edge run --poses-out` against the SfM camera centres after a
  similarity alignment (Umeyama): ATE RMSE in SfM units and as a fraction of the SfM path length,
  beside the same figure for a camera that does not move; and the fraction of frames tracked.

With `--sfm-depth-out DIR` it writes the SfM's own geometry as depth maps in `endo-edge depth`'s
layout (16-bit PNG per frame, 0.01 mm, 0 outside the sequence's `undistorted_mask.bmp`), at the
scale of `--sfm-poses-out`: per frame, the SfM points seen in it, interpolated linearly in inverse
depth between them (nearest point beyond their hull). `photo-eval` with these maps and the SfM
poses shows what the reconstruction's own geometry scores in a warp, the reference a network's
depth is measured against (its shape between the points is an interpolation, not a measurement).

With `--mesh MESH.glb` (and `--poses`, `--depth` of the same run) it measures the map that
`endo-edge run --mesh-out` wrote against the SfM points: the run's camera poses are aligned to
the SfM's by a similarity (their centres, and a point on each optical axis at the median scene
depth, so that the turn about the path is fixed too), the mesh's vertices are carried along, and
nearest-neighbour distances give accuracy (mesh vertex to SfM point), completeness (SfM point to
mesh vertex), the shares within a tenth of the scene depth both ways, and the extent of both
(2nd to 98th percentile along the SfM's principal axes), all in units of the median scene depth.
A mesh of overlapping, misplaced surfaces (a smear) scores low precision and an extent larger
than the SfM's. `--unfused STEP` gives the same figures for the depth maps themselves (every
STEP-th frame lifted with the poses, no fusion): with the SfM's own depth and poses it is the
reference, and beside a run's mesh it shows what fusion added or lost. The SfM points are sparse: their own spacing, printed beside, is the floor of the
accuracy figure.

With `--sfm-poses-out FILE` it also writes the SfM camera poses in the layout `endo-edge
photo-eval --poses` reads (TUM, `frame tx ty tz qx qy qz qw`, world from camera, frames by
stem), in millimetres: at the scale of `--depth`'s maps (the median over frames of a frame's
median map depth at its SfM points over their median SfM depth), or with `--median-mm` at the
scale that puts the median SfM depth there. `photo-eval --pose-unit-mm 1` then warps through a
depth map and poses that are not the tracker's, which separates the depth's error from the
poses'.

Usage:
  python eval_sfm.py --seq SEQ_DIR [--depth DEPTH_DIR] [--poses POSES.txt]
                     [--sfm-poses-out FILE [--median-mm MM]] [--sfm-depth-out DIR]
                     [--mesh MESH.glb] [--unfused STEP] [--pose-unit-mm MM] [--json]
"""

import argparse
import json
import math
import pathlib
import struct
import sys

import numpy as np
from PIL import Image


def fail(msg):
    # Named after the script that runs (pair_photo.py reads poses with this module too).
    print(f"{pathlib.Path(sys.argv[0]).stem or 'eval_sfm'}: {msg}", file=sys.stderr)
    sys.exit(2)


def rotation(qx, qy, qz, qw):
    """The rotation matrix of a quaternion (normalised here)."""
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    return np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
    ])


def read_motion(path):
    """world_from_camera per visible view: list of (R 3x3, t 3)."""
    poses, cur, block = [], {}, None
    for line in path.read_text().splitlines():
        s = line.strip()
        if s.startswith("poses[") and s.endswith(":") and "]" in s and not s.startswith("poses[]"):
            if cur:
                poses.append(cur)
            cur, block = {}, None
        elif s in ("position:", "orientation:"):
            block = s[:-1]
        elif block and ":" in s:
            k, v = s.split(":", 1)
            cur[(block, k.strip())] = float(v)
    if cur:
        poses.append(cur)
    out = []
    for p in poses:
        try:
            t = np.array([p[("position", a)] for a in "xyz"])
            qx, qy, qz, qw = (p[("orientation", a)] for a in "xyzw")
        except KeyError:
            fail(f"{path}: a pose without position or orientation")
        out.append((rotation(qx, qy, qz, qw), t))
    return out


def read_points(path):
    lines = path.read_text().splitlines()
    try:
        end = lines.index("end_header")
        count = next(int(l.split()[2]) for l in lines[:end] if l.startswith("element vertex"))
    except (ValueError, StopIteration):
        fail(f"{path}: not an ASCII PLY with vertices")
    pts = np.array([[float(v) for v in l.split()[:3]] for l in lines[end + 1:end + 1 + count]])
    if pts.shape != (count, 3):
        fail(f"{path}: {len(pts)} vertices of the {count} announced")
    return pts


def read_visibility(path, n_points):
    """Per point, the frame numbers that see it (a negative line starts the next point)."""
    seen, k = [[] for _ in range(n_points)], -1
    for line in path.read_text().split():
        v = int(float(line))
        if v < 0:
            k += 1
        elif 0 <= k < n_points:
            seen[k].append(v)
    return seen


def quaternion(r):
    """(qx, qy, qz, qw) of a rotation matrix (Shepperd's method, the largest pivot)."""
    t = np.trace(r)
    cases = [t, r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(cases))
    if k == 0:
        w = math.sqrt(1 + t) / 2
        q = [(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w]
    else:
        i, j, l = (k - 1, k % 3, (k + 1) % 3)
        v = math.sqrt(1 + r[i, i] - r[j, j] - r[l, l]) / 2
        q = [0.0, 0.0, 0.0, (r[l, j] - r[j, l]) / (4 * v)]
        q[i], q[j], q[l] = v, (r[j, i] + r[i, j]) / (4 * v), (r[l, i] + r[i, l]) / (4 * v)
    q = np.array(q)
    return q / np.linalg.norm(q)


def write_sfm_poses(path, seq, views, poses, mm, result):
    """The SfM poses as TUM lines in millimetres, `mm` per SfM unit."""
    lines = ["# SfM poses of " + str(seq) + f", world from camera, millimetres ({mm:.6g} per SfM unit)"]
    for i, v in enumerate(views):
        r, t = poses[i]
        q = quaternion(r)
        x, y, z = t * mm
        lines.append(f"{v:08d} {x:.6f} {y:.6f} {z:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    path.write_text("\n".join(lines) + "\n")
    result["sfm_poses_out"] = {"path": str(path), "mm_per_sfm_unit": mm}


def write_sfm_depth(out, seq, views, poses, pts, per_view, f, cx, cy, mm, min_points):
    """Per view, the depth of its SfM points (millimetres, `mm` per SfM unit) interpolated over the
    frame: linear in inverse depth on a 4-pixel grid, the nearest point beyond their hull."""
    from scipy.interpolate import griddata

    mask_path = seq / "undistorted_mask.bmp"
    frame = next(iter(sorted(seq.glob("*.jpg"))), None)
    if frame is None:
        fail(f"--seq {seq}: no frames (*.jpg) to size the depth maps")
    w, h = Image.open(frame).size
    mask = np.asarray(Image.open(mask_path).convert("L")) > 0 if mask_path.is_file() else np.ones((h, w), bool)
    if mask.shape != (h, w):
        fail(f"{mask_path}: {mask.shape[1]}x{mask.shape[0]}, the frames are {w}x{h}")
    out.mkdir(parents=True, exist_ok=True)
    gy, gx = np.mgrid[0:h:4, 0:w:4]
    written = 0
    for i, v in enumerate(views):
        r, t = poses[i]
        xc = (pts[per_view[v]] - t) @ r
        z = xc[:, 2]
        keep = z > 1e-9
        u, q, z = f * xc[keep, 0] / z[keep] + cx, f * xc[keep, 1] / z[keep] + cy, z[keep]
        inside = (u >= 0) & (q >= 0) & (u < w) & (q < h)
        if inside.sum() < max(min_points, 3):
            continue
        uv, inv = np.stack([u[inside], q[inside]], 1), 1.0 / z[inside]
        lin = griddata(uv, inv, (gx, gy), method="linear")
        inv_grid = np.where(np.isnan(lin), griddata(uv, inv, (gx, gy), method="nearest"), lin)
        full = np.asarray(Image.fromarray((1.0 / inv_grid).astype(np.float32)).resize((w, h), Image.BILINEAR))
        d = np.where(mask, np.clip(full * mm * 100.0, 1, 65535), 0).astype(np.uint16)
        Image.fromarray(d).save(out / f"{v:08d}.png")
        written += 1
    return written


def read_glb_positions(path):
    """Every vertex of a GLB's mesh primitives (float VEC3 POSITION accessors) as stored in its
    buffer: endo-edge keeps world millimetres there and converts to glTF's metres and axes in the
    root node, so the stored positions are in the frame of `--poses-out`."""
    try:
        data = path.read_bytes()
    except OSError as e:
        fail(f"--mesh {path}: {e.strerror}")
    if len(data) < 20 or data[:4] != b"glTF":
        fail(f"--mesh {path}: not a GLB file")
    length = min(struct.unpack_from("<I", data, 8)[0], len(data))
    doc, blob, off = None, b"", 12
    while off + 8 <= length:
        n, kind = struct.unpack_from("<II", data, off)
        body = data[off + 8:off + 8 + n]
        if kind == 0x4E4F534A:
            try:
                doc = json.loads(body)
            except ValueError:
                fail(f"--mesh {path}: its JSON chunk does not parse")
        elif kind == 0x004E4942:
            blob = body
        off += 8 + n
    if doc is None:
        fail(f"--mesh {path}: no JSON chunk")
    out = []
    try:
        for mesh in doc.get("meshes", []):
            for prim in mesh.get("primitives", []):
                a = doc["accessors"][prim["attributes"]["POSITION"]]
                if a.get("componentType") != 5126 or a.get("type") != "VEC3":
                    fail(f"--mesh {path}: a POSITION accessor that is not float VEC3")
                view = doc["bufferViews"][a["bufferView"]]
                start = view.get("byteOffset", 0) + a.get("byteOffset", 0)
                stride, count = view.get("byteStride", 12), a["count"]
                if count and start + (count - 1) * stride + 12 > len(blob):
                    fail(f"--mesh {path}: a POSITION accessor runs past the buffer")
                out.append(np.ndarray((count, 3), "<f4", blob, start, (stride, 4)).astype(np.float64))
    except (KeyError, IndexError, TypeError):
        fail(f"--mesh {path}: a mesh primitive without a readable POSITION accessor")
    if not out or sum(len(v) for v in out) == 0:
        fail(f"--mesh {path}: no vertices")
    return np.concatenate(out)


def read_tum(path):
    """`--poses-out` lines by frame stem: (R world_from_camera, t)."""
    out = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        c = line.split()
        if len(c) != 8:
            fail(f"--poses {path} line {n}: expected `frame tx ty tz qx qy qz qw`")
        try:
            t = np.array([float(x) for x in c[1:4]])
            qx, qy, qz, qw = (float(x) for x in c[4:8])
        except ValueError:
            fail(f"--poses {path} line {n}: a value that is not a number")
        if not math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw) > 0:
            fail(f"--poses {path} line {n}: a zero quaternion")
        out[pathlib.Path(c[0]).stem] = (rotation(qx, qy, qz, qw), t)
    return out


def mesh_against_sfm(verts, ours, views, poses, pts, seen, depth_ours, depth_sfm, tau=0.1):
    """The figures of `--mesh` (see the module's documentation), in units of `depth_sfm`: `verts`
    and the poses `ours` (by stem) in millimetres, `depth_ours` their median scene depth, and
    `depth_sfm` the SfM's, in its units."""
    from scipy.spatial import cKDTree

    keys = [(i, v) for i, v in enumerate(views) if f"{v:08d}" in ours]
    axis = np.array([0.0, 0.0, 1.0])
    src, dst = [], []
    for i, v in keys:
        r, t = ours[f"{v:08d}"]
        rs, ts = poses[i]
        src += [t, t + depth_ours * (r @ axis)]
        dst += [ts, ts + depth_sfm * (rs @ axis)]
    s, r, t = umeyama(np.array(src), np.array(dst))
    mesh = s * verts @ r.T + t
    tracked = {v for _, v in keys}
    used = np.array([any(v in tracked for v in vs) for vs in seen])
    ref = pts[used]
    if len(ref) < 10:
        fail("--mesh: fewer than 10 SfM points are seen by the tracked frames")
    acc = cKDTree(ref).query(mesh)[0] / depth_sfm
    comp = cKDTree(mesh).query(ref)[0] / depth_sfm
    spacing = cKDTree(ref).query(ref, k=2)[0][:, 1] / depth_sfm
    # Extents along the SfM cloud's principal axes, 2nd to 98th percentile.
    centre = ref.mean(0)
    _, _, axes = np.linalg.svd(ref - centre, full_matrices=False)
    ext = lambda p: [float(x) for x in np.diff(np.percentile((p - centre) @ axes.T, [2, 98], axis=0), axis=0)[0] / depth_sfm]
    prec, rec = float((acc <= tau).mean()), float((comp <= tau).mean())
    return {"vertices": len(verts), "sfm_points": int(len(ref)), "tau": tau,
            "accuracy_median": float(np.median(acc)), "accuracy_p90": float(np.percentile(acc, 90)),
            "completeness_median": float(np.median(comp)), "completeness_p90": float(np.percentile(comp, 90)),
            "precision": prec, "recall": rec, "f_score": 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0,
            "sfm_spacing_median": float(np.median(spacing)), "extent_mesh": ext(mesh), "extent_sfm": ext(ref),
            "alignment_scale": float(s)}


def lift_depth(depth_dir, frames, poses_mm, f, cx, cy, step=8):
    """Every `step`-th pixel of the depth maps of `frames`, lifted to the world of `poses_mm`."""
    out = []
    for v in frames:
        png = depth_dir / f"{v:08d}.png"
        if not png.is_file():
            continue
        d = np.asarray(Image.open(png), dtype=np.float64)[::step, ::step] / 100.0
        ys, xs = np.nonzero(d > 0)
        z = d[ys, xs]
        r, t = poses_mm[f"{v:08d}"]
        cam = np.stack([(xs * step - cx) / f * z, (ys * step - cy) / f * z, z], 1)
        out.append(cam @ r.T + t)
    if not out:
        fail(f"--depth {depth_dir}: no map of a tracked frame to lift")
    return np.concatenate(out)


def umeyama(src, dst):
    """Similarity (s, R, t) minimising |dst - (s R src + t)|."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    e = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2, 2] = -1
    r = u @ e @ vt
    var = (a * a).sum() / len(src)
    s = np.trace(np.diag(d) @ e) / var if var > 0 else 1.0
    return s, r, mu_d - s * r @ mu_s


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seq", required=True, type=pathlib.Path)
    ap.add_argument("--depth", type=pathlib.Path, help="endo-edge depth output (16-bit PNGs, 0.01 mm)")
    ap.add_argument("--poses", type=pathlib.Path, help="endo-edge run --poses-out file (TUM, names)")
    ap.add_argument("--min-points", type=int, default=20, help="SfM points a frame needs to be scored")
    ap.add_argument("--sfm-poses-out", type=pathlib.Path, help="write the SfM poses in millimetres (TUM, stems)")
    ap.add_argument("--median-mm", type=float,
                    help="for --sfm-poses-out: the median SfM depth in millimetres (default: the scale of --depth)")
    ap.add_argument("--sfm-depth-out", type=pathlib.Path,
                    help="write the SfM points' depth interpolated per frame, at the scale of --sfm-poses-out")
    ap.add_argument("--mesh", type=pathlib.Path,
                    help="endo-edge run --mesh-out GLB of the --poses run, measured against the SfM points "
                         "(needs --poses and --depth)")
    ap.add_argument("--unfused", type=int, metavar="STEP",
                    help="the same figures as --mesh for the depth maps themselves, unfused: every STEP-th "
                         "frame's --depth lifted with --poses (every 8th pixel), the map fusion would start from")
    ap.add_argument("--pose-unit-mm", type=float, default=1000.0,
                    help="for --mesh: millimetres per unit of --poses' translation (1000: metres, as --poses-out)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    seq = args.seq
    for name in ("motion.yaml", "structure.ply", "view_indexes_per_point", "visible_view_indexes", "camera_intrinsics_per_view"):
        if not (seq / name).is_file():
            fail(f"--seq {seq}: no {name}")
    views = [int(float(v)) for v in (seq / "visible_view_indexes").read_text().split()]
    poses = read_motion(seq / "motion.yaml")
    if len(poses) < len(views):
        fail(f"{seq / 'motion.yaml'}: {len(poses)} poses for {len(views)} visible views")
    f, cx, cy = (float(v) for v in (seq / "camera_intrinsics_per_view").read_text().split()[:3])
    result = {"sequence": str(seq), "views": len(views), "intrinsics": {"f": f, "cx": cx, "cy": cy}}

    if (args.mesh or args.unfused) and not (args.poses and args.depth):
        fail("--mesh and --unfused need --poses (to align the map) and --depth (its scale) of the same run")
    if args.unfused is not None and args.unfused < 1:
        fail(f"--unfused {args.unfused}: a step of at least 1")
    if not args.pose_unit_mm > 0:
        fail(f"--pose-unit-mm {args.pose_unit_mm}: must be positive")
    if args.sfm_depth_out and not args.sfm_poses_out:
        fail("--sfm-depth-out needs --sfm-poses-out (the maps are at its scale)")
    if args.depth or args.sfm_poses_out:
        pts = read_points(seq / "structure.ply")
        seen = read_visibility(seq / "view_indexes_per_point", len(pts))
        per_view = {v: [] for v in views}
        for k, vs in enumerate(seen):
            for v in vs:
                if v in per_view:
                    per_view[v].append(k)

    if args.sfm_poses_out and args.median_mm is None and not args.depth:
        fail("--sfm-poses-out needs --depth (whose scale it takes) or --median-mm")
    if args.sfm_poses_out and args.median_mm is not None:
        if not args.median_mm > 0:
            fail(f"--median-mm {args.median_mm}: must be positive")
        medians = []
        for i, v in enumerate(views):
            if len(per_view[v]) >= args.min_points:
                r, t = poses[i]
                z = ((pts[per_view[v]] - t) @ r)[:, 2]
                if (z > 0).sum() >= args.min_points:
                    medians.append(np.median(z[z > 0]))
        if not medians:
            fail(f"--seq {seq}: no view with {args.min_points} SfM points in front of it")
        write_sfm_poses(args.sfm_poses_out, seq, views, poses, args.median_mm / float(np.median(medians)), result)

    if args.depth:
        ours, const, used, points, scales = [], [], 0, 0, []
        medians_ours, medians_sfm = [], []
        for i, v in enumerate(views):
            png = args.depth / f"{v:08d}.png"
            if not png.is_file() or len(per_view[v]) < args.min_points:
                continue
            d = np.asarray(Image.open(png), dtype=np.float64) / 100.0
            r, t = poses[i]
            xc = (pts[per_view[v]] - t) @ r  # camera_from_world = R^T (X - t)
            z = xc[:, 2]
            keep = z > 1e-9
            u = np.round(f * xc[keep, 0] / z[keep] + cx).astype(int)
            w = np.round(f * xc[keep, 1] / z[keep] + cy).astype(int)
            z = z[keep]
            inside = (u >= 0) & (w >= 0) & (u < d.shape[1]) & (w < d.shape[0])
            u, w, z = u[inside], w[inside], z[inside]
            dd = d[w, u]
            ok = dd > 0
            if ok.sum() < args.min_points:
                continue
            z, dd = z[ok], dd[ok]
            medians_ours.append(float(np.median(d[d > 0])))
            medians_sfm.append(float(np.median(z)))
            s = np.median(z) / np.median(dd)
            scales.append(1.0 / s)
            ours.append(float(np.mean(np.abs(s * dd - z) / z)))
            const.append(float(np.mean(np.abs(np.median(z) - z) / z)))
            used += 1
            points += len(z)
        if used == 0:
            fail(f"--depth {args.depth}: no frame with {args.min_points} SfM points inside a depth map")
        result["depth"] = {"frames": used, "points": points, "abs_rel": float(np.mean(ours)),
                           "abs_rel_constant": float(np.mean(const))}
        if args.sfm_poses_out and args.median_mm is None:
            write_sfm_poses(args.sfm_poses_out, seq, views, poses, float(np.median(scales)), result)

    if args.sfm_depth_out:
        mm = result["sfm_poses_out"]["mm_per_sfm_unit"]
        n = write_sfm_depth(args.sfm_depth_out, seq, views, poses, pts, per_view, f, cx, cy, mm, args.min_points)
        result["sfm_depth_out"] = {"path": str(args.sfm_depth_out), "frames": n}

    if args.poses:
        ours = read_tum(args.poses)
        keys = [(i, v) for i, v in enumerate(views) if f"{v:08d}" in ours]
        if len(keys) < 3:
            fail(f"--poses {args.poses}: {len(keys)} frames in common with the SfM views")
        src = np.array([ours[f"{v:08d}"][1] for _, v in keys])
        dst = np.array([poses[i][1] for i, _ in keys])
        s, r, t = umeyama(src, dst)
        err = dst - (s * (r @ src.T).T + t)
        ate = float(np.sqrt((err * err).sum(1).mean()))
        still = float(np.sqrt(((dst - dst.mean(0)) ** 2).sum(1).mean()))
        all_dst = np.array([poses[i][1] for i in range(len(views))])
        path = float(np.linalg.norm(np.diff(all_dst, axis=0), axis=1).sum())
        result["motion"] = {"frames": len(views), "tracked": len(keys), "tracked_fraction": len(keys) / len(views),
                            "ate_sfm_units": ate, "ate_still_camera": still, "sfm_path_length": path,
                            "ate_fraction_of_path": ate / path if path > 0 else float("nan"),
                            "still_fraction_of_path": still / path if path > 0 else float("nan"), "scale": s}

    mm = {k: (r, t * args.pose_unit_mm) for k, (r, t) in ours.items()} if args.poses else {}
    if args.mesh:
        verts = read_glb_positions(args.mesh)
        result["mesh"] = mesh_against_sfm(verts, mm, views, poses, pts, seen, float(np.median(medians_ours)),
                                          float(np.median(medians_sfm)))
    if args.unfused:
        verts = lift_depth(args.depth, [v for v in views[::args.unfused] if f"{v:08d}" in mm], mm, f, cx, cy)
        result["unfused"] = mesh_against_sfm(verts, mm, views, poses, pts, seen, float(np.median(medians_ours)),
                                             float(np.median(medians_sfm)))

    if "depth" in result:
        d = result["depth"]
        print(f"depth: {d['frames']} frames, {d['points']} SfM points: AbsRel {d['abs_rel']:.3f} after per-frame median "
              f"scaling (a constant depth: {d['abs_rel_constant']:.3f})")
    if "motion" in result:
        m = result["motion"]
        print(f"motion: {m['tracked']} of {m['frames']} frames tracked ({100 * m['tracked_fraction']:.1f}%); ATE after "
              f"similarity alignment {m['ate_sfm_units']:.4f} SfM units = {100 * m['ate_fraction_of_path']:.1f}% of the "
              f"path ({m['sfm_path_length']:.3f}); a still camera: {100 * m['still_fraction_of_path']:.1f}%")
    for key, what in (("mesh", "mesh"), ("unfused", "unfused depth")):
        if key not in result:
            continue
        m = result[key]
        fmt = lambda e: " x ".join(f"{x:.2f}" for x in e)
        print(f"{what}: {m['vertices']} vertices against {m['sfm_points']} SfM points, in units of the median scene "
              f"depth: accuracy median {m['accuracy_median']:.3f} p90 {m['accuracy_p90']:.3f} (SfM spacing "
              f"{m['sfm_spacing_median']:.3f}), completeness median {m['completeness_median']:.3f} p90 "
              f"{m['completeness_p90']:.3f}; within {m['tau']:g}: precision {100 * m['precision']:.1f}%, recall "
              f"{100 * m['recall']:.1f}%, F {100 * m['f_score']:.1f}%; extent {fmt(m['extent_mesh'])} against the "
              f"SfM's {fmt(m['extent_sfm'])}")
    if "sfm_depth_out" in result:
        o = result["sfm_depth_out"]
        print(f"SfM depth: {o['frames']} maps written to {o['path']} "
              f"({result['sfm_poses_out']['mm_per_sfm_unit']:.4g} mm per SfM unit)")
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
