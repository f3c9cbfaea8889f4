"""eval_sfm.py's map figures (`--mesh`) on a scene whose answer is known.

The SfM points lie on a bumpy wall; the run's poses and mesh are the same scene in another frame
(a known similarity: turned, moved, in millimetres at another scale). A mesh on the wall must
score near-perfect accuracy and precision; the same mesh with a second copy of the wall a third
of the scene depth nearer (a smear of two disagreeing keyframes) must lose half its precision and
keep its recall; a mesh turned about the camera path must be found misplaced (the optical axes
fix that turn, which the camera centres, all on one line here, leave open). Then a GLB written here in
endo-edge's layout (world millimetres in the buffer, the conversion in the root node) is read
back vertex for vertex.

Needs numpy, scipy and pillow (models/requirements.txt); no PyTorch. Run with
`python -m pytest models/depth/test_eval_sfm.py`.
"""

import json
import math
import pathlib
import struct
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import eval_sfm  # noqa: E402

DEPTH = 5.0  # SfM units from the cameras to the wall


def wall(n):
    """n x n points of the wall z = DEPTH + bumps, in SfM units."""
    g = np.linspace(-4.0, 4.0, n)
    x, y = np.meshgrid(g, g)
    z = DEPTH + 0.3 * np.sin(x) * np.cos(0.7 * y)
    return np.stack([x.ravel(), y.ravel(), z.ravel()], 1)


def rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def scene():
    """SfM poses (cameras on a line along x, looking at +z), points, visibility, the run's poses
    (the same cameras in millimetres under a known similarity), that similarity as a function,
    and its scale."""
    views = list(range(10))
    poses = [(np.eye(3), np.array([-2.0 + 0.4 * i, 0.0, 0.0])) for i in views]
    pts = wall(60)
    seen = [views[:] for _ in range(len(pts))]
    # ours = s R p + t: millimetres (12 per SfM unit), turned and moved.
    s, r, t = 12.0, rot([0.3, -1.0, 0.2], 0.7), np.array([5.0, -30.0, 2.0])
    ours = {f"{v:08d}": (r @ rs, s * r @ ts + t) for v, (rs, ts) in zip(views, poses)}
    to_ours = lambda p: s * p @ r.T + t
    return views, poses, pts, seen, ours, to_ours, s


def test_a_mesh_on_the_wall_is_accurate_and_complete():
    views, poses, pts, seen, ours, to_ours, s = scene()
    mesh = to_ours(wall(90))
    m = eval_sfm.mesh_against_sfm(mesh, ours, views, poses, pts, seen, s * DEPTH, DEPTH)
    assert abs(m["alignment_scale"] - 1 / s) < 1e-6
    assert m["accuracy_median"] < 0.02 and m["completeness_median"] < 0.02
    assert m["precision"] > 0.99 and m["recall"] > 0.99
    for a, b in zip(m["extent_mesh"], m["extent_sfm"]):
        assert abs(a - b) < 0.05


def test_a_smear_loses_precision_not_recall():
    views, poses, pts, seen, ours, to_ours, s = scene()
    good = wall(90)
    near = good - np.array([0.0, 0.0, DEPTH / 3])
    m = eval_sfm.mesh_against_sfm(to_ours(np.concatenate([good, near])), ours, views, poses, pts, seen,
                                  s * DEPTH, DEPTH)
    assert 0.45 < m["precision"] < 0.55
    assert m["recall"] > 0.99
    assert m["accuracy_p90"] > 0.3
    # The smear is thicker along the view than the wall.
    assert max(m["extent_mesh"]) > 0 and sorted(m["extent_mesh"])[0] > sorted(m["extent_sfm"])[0] + 0.2


def test_a_mesh_turned_about_the_path_is_misplaced():
    views, poses, pts, seen, ours, to_ours, s = scene()
    # The wall turned by 40 degrees about the line of the camera centres (x): the centres alone
    # cannot see this, the optical axes can.
    turned = wall(90) @ rot([1.0, 0.0, 0.0], math.radians(40)).T
    m = eval_sfm.mesh_against_sfm(to_ours(turned), ours, views, poses, pts, seen, s * DEPTH, DEPTH)
    assert m["precision"] < 0.5


def write_glb(path, positions):
    """A GLB in endo-edge's layout: two chunk meshes, world millimetres in the buffer, a root
    node turning and scaling to glTF's metres."""
    halves = np.array_split(positions.astype("<f4"), 2)
    blob, views, accessors, meshes = b"", [], [], []
    for i, h in enumerate(halves):
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": h.nbytes})
        accessors.append({"bufferView": i, "componentType": 5126, "type": "VEC3", "count": len(h)})
        meshes.append({"primitives": [{"attributes": {"POSITION": i}}]})
        blob += h.tobytes()
    doc = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(blob)}], "bufferViews": views,
           "accessors": accessors, "meshes": meshes,
           "nodes": [{"children": [1, 2], "rotation": [1, 0, 0, 0], "scale": [0.001] * 3}, {"mesh": 0}, {"mesh": 1}],
           "scenes": [{"nodes": [0]}], "scene": 0}
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)


def test_glb_positions_read_back(tmp_path):
    pts = np.random.default_rng(1).normal(size=(101, 3)) * 40.0
    glb = tmp_path / "map.glb"
    write_glb(glb, pts)
    got = eval_sfm.read_glb_positions(glb)
    assert got.shape == pts.shape
    assert np.abs(got - pts).max() < 1e-4


def test_a_file_that_is_not_glb_is_an_error_naming_it(tmp_path, capsys):
    bad = tmp_path / "map.glb"
    bad.write_bytes(b"PLY not a GLB at all")
    try:
        eval_sfm.read_glb_positions(bad)
    except SystemExit as e:
        assert e.code == 2
    else:
        raise AssertionError("no error")
    assert str(bad) in capsys.readouterr().err
