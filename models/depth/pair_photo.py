"""Does a depth carry what a pose cannot absorb? The error in texture of frame pairs, with
the relative pose fitted again for the depth and for a constant depth.

`endo-edge photo-eval` warps each pair through the run's poses: a depth can lose there because
the poses are wrong. Here each pair's relative pose is fitted again (robust least squares on the
difference in texture, the luma relative to its local mean, from the run's pose) twice. Once it is fitted through the depth, and once
through a constant depth, the median of the first frame's. With a fitted pose a constant depth
is a homography-like warp. A depth that warps better than that carries geometry that the camera's
motion cannot explain away. One that does not carries none this measure can see, whatever the
poses.

    python models/depth/pair_photo.py --images FRAMES --depth DEPTH_PNGS --poses poses.txt \\
        [--hfov 70 | --fx F --fy F --cx X --cy Y] [--gap 3] [--step 10] [--width 480]

The depth PNGs are `endo-edge depth`'s (0.01 mm per count, 0 = none, the frames' stems). The
poses are TUM lines `frame tx ty tz qx qy qz qw`, world from camera, frame by file name or stem.
Use `--pose-unit-mm 1000` for `--poses-out`'s metres and 1 for millimetres. It prints one line
per pair and the means: unwarped, each depth at the run's pose and at the fitted pose.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))
import eval_sfm  # noqa: E402

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def read_poses(path: Path, unit_mm: float) -> dict[str, np.ndarray]:
    """World-from-camera 4×4 matrices in millimetres, by frame stem (eval_sfm.py's reader)."""
    poses = {}
    for stem, (r, t) in eval_sfm.read_tum(path).items():
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, t * unit_mm
        poses[stem] = m
    return poses


def texture(path: Path, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Where the frame's texture can be compared, and the texture. The luma is area-averaged to
    `width` when wider and smoothed by a 1-pixel Gaussian; the texture is the luma as a percentage of its local mean (a 4-pixel Gaussian),
    minus 100. The light at the scope's tip moves with it, so a frame pair's brightness differs
    smoothly with the distance; the texture does not."""
    im = Image.open(path).convert("L")
    if width and im.width > width:
        im = im.resize((width, round(im.height * width / im.width)), Image.Resampling.BOX)
    luma = gaussian_filter(np.asarray(im, dtype=np.float32), 1.0)
    tex = 100.0 * luma / np.maximum(gaussian_filter(luma, 4.0), 1.0) - 100.0
    # Where the local mean sees the dark outside the optics, the texture is the rim's, which
    # does not move with the scene: those pixels are not compared.
    inside = gaussian_filter((luma > 8).astype(np.float32), 4.0) > 0.99
    return inside, tex


def residuals(p, rays, z, ref, target, target_inside, valid, k):
    """Target sampled where the pose `p` (rotation vector, translation in mm) and the pinhole
    `k` = (fx, fy, cx, cy) put the points, minus the reference; 0 outside."""
    fx, fy, cx, cy = k
    pts = (rays * z[:, None]) @ Rotation.from_rotvec(p[:3]).as_matrix().T + p[3:6]
    zc = np.maximum(pts[:, 2], 1e-3)
    h, w = target.shape
    u = fx * pts[:, 0] / zc + cx
    v = fy * pts[:, 1] / zc + cy
    ok = valid & (pts[:, 2] > 1e-3) & (u > 1) & (u < w - 2) & (v > 1) & (v < h - 2)
    ok &= map_coordinates(target_inside, [v, u], order=0, mode="constant", cval=0) > 0
    return np.where(ok, map_coordinates(target, [v, u], order=1, mode="nearest") - ref, 0.0)


def pair_errors(fa: Path, fb: Path, depth: np.ndarray, b_from_a: np.ndarray, k, width: int,
                far: tuple[Path, np.ndarray] | None = None) -> dict | None:
    """The mean texture error of frame `fb` warped onto frame `fa`: unwarped; through `depth`
    (z-depth of `fa` in mm, 0 = none, any size) and through a constant depth, each at the pose
    `b_from_a` (4×4, mm) and at the pose fitted from it; and through the best tilted plane at
    its fitted pose. `k` = (fx, fy, cx, cy) at the analysed size. None when fewer than 100
    pixels can be compared.

    With `far` = (frame `fc`, `c_from_a`), the plane is also held to a second pair, `fc` onto
    `fa`: the tilt fitted on the first pair is kept and only the pose is fitted, beside a
    constant depth at its fitted pose on that pair. Its tilt has two parameters the constant
    lacks, fitted on the pair it is scored on; a tilt that is the scene's also helps on another
    pair, freedom does not."""
    (inside, ref), (target_inside, target) = texture(fa, width), texture(fb, width)
    target_inside = target_inside.astype(np.uint8)
    h, w = ref.shape
    ys, xs = np.mgrid[8 : h - 8 : 2, 8 : w - 8 : 2]
    xs, ys = xs.ravel().astype(float), ys.ravel().astype(float)
    # The depth map at the frame's analysed size, sampled at the nearest pixel.
    z = depth[np.minimum((ys / h * depth.shape[0]).astype(int), depth.shape[0] - 1),
              np.minimum((xs / w * depth.shape[1]).astype(int), depth.shape[1] - 1)]
    refv = map_coordinates(ref, [ys, xs], order=1)
    valid = (z > 0) & inside[ys.astype(int), xs.astype(int)]
    if valid.sum() < 100:
        return None
    rays = np.stack([(xs - k[2]) / k[0], (ys - k[3]) / k[1], np.ones_like(xs)], 1)
    p0 = np.r_[Rotation.from_matrix(b_from_a[:3, :3]).as_rotvec(), b_from_a[:3, 3]]
    n = valid.sum()
    still = valid & target_inside[ys.astype(int), xs.astype(int)].astype(bool)
    row = {"unwarped": np.abs(np.where(still, map_coordinates(target, [ys, xs], order=1) - refv, 0)).sum() / n}
    for name, zz in (("depth", z), ("constant", np.full_like(z, np.median(z[valid])))):
        args = (rays, zz, refv, target, target_inside, valid, k)
        row[f"{name}, run's pose"] = np.abs(residuals(p0, *args)).sum() / n
        fit = least_squares(residuals, p0, args=args, loss="soft_l1", f_scale=5.0, diff_step=1e-4, max_nfev=60)
        row[f"{name}, fitted pose"] = np.abs(residuals(fit.x, *args)).sum() / n
    # The best tilted plane: inverse depth linear in the ray, its mean held at the constant's so
    # that the fit cannot trade it against the translation.
    inv0 = 1.0 / np.median(z[valid])

    def plane(q):
        zq = 1.0 / np.maximum(inv0 + q[6] * rays[:, 0] + q[7] * rays[:, 1], 1e-6)
        return residuals(q[:6], rays, zq, refv, target, target_inside, valid, k)

    fit = least_squares(plane, np.r_[p0, 0.0, 0.0], loss="soft_l1", f_scale=5.0, diff_step=1e-4, max_nfev=80)
    row["plane, fitted pose"] = np.abs(plane(fit.x)).sum() / n
    if far is not None:
        far_inside, far_target = texture(far[0], width)
        far_inside = far_inside.astype(np.uint8)
        q0 = np.r_[Rotation.from_matrix(far[1][:3, :3]).as_rotvec(), far[1][:3, 3]]
        tilt = 1.0 / np.maximum(inv0 + fit.x[6] * rays[:, 0] + fit.x[7] * rays[:, 1], 1e-6)
        for name, zz in (("constant, far pair", np.full_like(z, 1.0 / inv0)), ("near pair's plane, far pair", tilt)):
            args = (rays, zz, refv, far_target, far_inside, valid, k)
            f2 = least_squares(residuals, q0, args=args, loss="soft_l1", f_scale=5.0, diff_step=1e-4, max_nfev=60)
            row[name] = np.abs(residuals(f2.x, *args)).sum() / n
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=Path, required=True)
    ap.add_argument("--depth", type=Path, required=True)
    ap.add_argument("--poses", type=Path, required=True)
    ap.add_argument("--pose-unit-mm", type=float, default=1000.0)
    ap.add_argument("--hfov", type=float, default=70.0, help="pinhole of this horizontal field of view (degrees)")
    ap.add_argument("--fx", type=float)
    ap.add_argument("--fy", type=float)
    ap.add_argument("--cx", type=float)
    ap.add_argument("--cy", type=float)
    ap.add_argument("--gap", type=int, default=3)
    ap.add_argument("--step", type=int, default=10, help="every this many frames starts a pair")
    ap.add_argument("--width", type=int, default=480, help="analyse wider frames at this width")
    ap.add_argument("--depth-unit-mm", type=float, default=0.01)
    ap.add_argument("--plane-check", action="store_true",
                    help="also hold each pair's fitted plane to the pair twice as far apart (its pose fitted, "
                         "the tilt kept): does the tilt the plane finds transfer, as the scene's would?")
    a = ap.parse_args()

    frames = sorted(p for p in a.images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(frames) <= a.gap:
        sys.exit(f"--images {a.images}: {len(frames)} frames, fewer than a pair {a.gap} apart")
    poses = read_poses(a.poses, a.pose_unit_mm)
    full_w, full_h = Image.open(frames[0]).size
    s = a.width / full_w if a.width and full_w > a.width else 1.0
    if a.fx is not None:
        if None in (a.fy, a.cx, a.cy):
            sys.exit("--fx needs --fy, --cx and --cy")
        k = (a.fx * s, a.fy * s, (a.cx + 0.5) * s - 0.5, (a.cy + 0.5) * s - 0.5)
    else:
        f = (full_w / 2) / np.tan(np.radians(a.hfov / 2)) * s
        k = (f, f, (full_w * s - 1) / 2, (full_h * s - 1) / 2)

    rows = []
    reach = 2 * a.gap if a.plane_check else a.gap
    for i in range(0, len(frames) - reach, a.step):
        fa, fb = frames[i], frames[i + a.gap]
        if fa.stem not in poses or fb.stem not in poses:
            continue
        far = None
        if a.plane_check:
            fc = frames[i + 2 * a.gap]
            if fc.stem not in poses:
                continue
            far = (fc, np.linalg.inv(poses[fc.stem]) @ poses[fa.stem])
        dpath = a.depth / f"{fa.stem}.png"
        if not dpath.is_file():
            sys.exit(f"--depth {a.depth}: no {dpath.name} for frame {fa.name}")
        depth = np.asarray(Image.open(dpath), dtype=np.float64) * a.depth_unit_mm
        row = pair_errors(fa, fb, depth, np.linalg.inv(poses[fb.stem]) @ poses[fa.stem], k, a.width, far)
        if row is None:
            continue
        rows.append(row)
        print(f"{fa.name}: " + ", ".join(f"{key} {val:.3f}" for key, val in row.items()), flush=True)
    if not rows:
        sys.exit("no pair had poses and depth")
    mean = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}
    print(f"mean over {len(rows)} pairs {a.gap} frames apart (texture, % of the local mean): "
          + ", ".join(f"{key} {val:.3f}" for key, val in mean.items()))
    d, c = mean["depth, fitted pose"], mean["constant, fitted pose"]
    print(f"fitted poses: the depth's error is {100 * d / c:.1f}% of the constant's, the best plane's "
          f"{100 * mean['plane, fitted pose'] / c:.1f}%")
    if a.plane_check:
        held = 100 * mean["near pair's plane, far pair"] / mean["constant, far pair"]
        print(f"the plane held to the pair {2 * a.gap} frames apart (tilt from the {a.gap}-frame pair, pose fitted): "
              f"{held:.1f}% of the constant's there")


if __name__ == "__main__":
    main()
