"""pair_photo.py on a scene whose answer is known.

A bumpy wall, tilted to the camera, carries a smooth random texture and is lit from the camera,
with the inverse-square fall-off of an endoscope's light. Two views of it, a few millimetres
apart, are drawn by casting rays. Through the true depth at the true pose the texture error must
fall well below that of the unwarped frame. Fitted from a pose a little off, the pose must come
back to the true one's error. With the pose fitted, the true depth must beat a
constant depth and the best tilted plane, and the plane must beat the constant; the true depth
turned inside out about its median must do worse than the true one.

Needs numpy, scipy and pillow (models/requirements.txt); no PyTorch. Run with
`python -m pytest models/depth/test_pair_photo.py`.
"""

import pathlib
import sys

import numpy as np
from PIL import Image
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import pair_photo  # noqa: E402

W, H = 200, 150
K = (150.0, 150.0, (W - 1) / 2, (H - 1) / 2)


def surface_z(x, y):
    """The wall: tilted (deeper to the right) with bumps, in mm."""
    return 50.0 + 0.35 * x + 3.0 * np.sin(x / 5.0) * np.cos(y / 6.0)


def texture_at(x, y, _cache={}):
    """A smooth random pattern on the wall, sampled at (x, y) mm."""
    if "t" not in _cache:
        rng = np.random.default_rng(3)
        _cache["t"] = gaussian_filter(rng.random((400, 400)), 2.0)
        _cache["t"] = (_cache["t"] - _cache["t"].min()) / np.ptp(_cache["t"])
    t = _cache["t"]
    return map_coordinates(t, [(y + 50.0) * 4.0, (x + 50.0) * 4.0], order=1, mode="reflect")


def render(world_from_cam):
    """The view of the wall from a camera, and its z-depth (mm)."""
    r, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
    v, u = np.mgrid[0:H, 0:W].astype(float)
    rays = np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones_like(u)], -1) @ r.T
    # March along each ray to where it meets the wall (the wall is a height field in z).
    s = np.full(u.shape, 50.0)
    for _ in range(60):
        p = c + rays * s[..., None]
        s += 0.5 * (surface_z(p[..., 0], p[..., 1]) - p[..., 2]) / rays[..., 2]
    p = c + rays * s[..., None]
    dist = np.linalg.norm(p - c, axis=-1)
    lum = 60.0 + 160.0 * texture_at(p[..., 0], p[..., 1])
    lum *= (50.0 / dist) ** 2
    depth = (p - c) @ r[:, 2]
    return np.clip(lum, 0, 255).astype(np.uint8), depth


def pose(rotvec_deg, t):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    m[:3, 3] = t
    return m


def test_true_geometry_beats_a_constant_and_a_plane(tmp_path):
    a_pose, b_pose = pose([0, 0, 0], [0, 0, 0]), pose([0.8, -1.5, 0.5], [3.0, 1.0, 2.0])
    (img_a, depth_a), (img_b, _) = render(a_pose), render(b_pose)
    fa, fb = tmp_path / "a.png", tmp_path / "b.png"
    Image.fromarray(np.stack([img_a] * 3, -1)).save(fa)
    Image.fromarray(np.stack([img_b] * 3, -1)).save(fb)
    b_from_a = np.linalg.inv(b_pose) @ a_pose
    # The tracker's pose is off a little: the fit starts from there.
    start = b_from_a @ pose([0.3, 0.2, 0.0], [0.3, -0.2, 0.2])
    e = pair_photo.pair_errors(fa, fb, depth_a, start, K, 0)
    exact = pair_photo.pair_errors(fa, fb, depth_a, b_from_a, K, 0)
    assert exact["depth, run's pose"] < 0.4 * exact["unwarped"], exact
    # The fit finds the true pose again from the tracker's.
    assert e["depth, fitted pose"] < 1.2 * exact["depth, run's pose"], (e, exact)
    assert e["depth, fitted pose"] < 0.5 * e["constant, fitted pose"], e
    assert e["depth, fitted pose"] < 0.6 * e["plane, fitted pose"], e
    assert e["plane, fitted pose"] < e["constant, fitted pose"], e
    med = np.median(depth_a)
    wrong = pair_photo.pair_errors(fa, fb, 2 * med - depth_a, start, K, 0)
    assert wrong["depth, fitted pose"] > 1.2 * e["depth, fitted pose"], (wrong, e)


def test_a_missing_depth_map_is_an_error_naming_it(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ("0000.png", "0001.png"):
        Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(frames / name)
    poses = tmp_path / "poses.txt"
    poses.write_text("0000 0 0 0 0 0 0 1\n0001 0 0 0 0 0 0 1\n")
    (tmp_path / "depth").mkdir()
    sys.argv = ["pair_photo.py", "--images", str(frames), "--depth", str(tmp_path / "depth"), "--poses", str(poses),
                "--gap", "1", "--step", "1"]
    try:
        pair_photo.main()
    except SystemExit as exit:
        assert "0000.png" in str(exit.code) and "--depth" in str(exit.code), exit.code
    else:
        raise AssertionError("no error for a missing depth map")


def test_a_tilt_that_is_the_scene_s_holds_on_the_next_pair(tmp_path):
    # Three views of the tilted wall: the plane fitted on the first pair is held to the second.
    poses = [pose([0, 0, 0], [0, 0, 0]), pose([0.8, -1.5, 0.5], [3.0, 1.0, 2.0]), pose([1.6, -3.0, 1.0], [6.0, 2.0, 4.0])]
    paths = []
    for i, p in enumerate(poses):
        img, depth = render(p)
        if i == 0:
            depth_a = depth
        paths.append(tmp_path / f"{i}.png")
        Image.fromarray(np.stack([img] * 3, -1)).save(paths[-1])
    rel = [np.linalg.inv(p) @ poses[0] for p in poses]
    e = pair_photo.pair_errors(paths[0], paths[1], depth_a, rel[1], K, 0, far=(paths[2], rel[2]))
    # The wall's tilt is real: fitted on one pair, it warps the other better than a constant.
    assert e["near pair's plane, far pair"] < 0.9 * e["constant, far pair"], e
    # Without the far frame the row has no such entries.
    assert "constant, far pair" not in pair_photo.pair_errors(paths[0], paths[1], depth_a, rel[1], K, 0)
