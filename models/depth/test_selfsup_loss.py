"""The self-supervised loss of train_selfsup.py is correct, not only running: on a simulated pair
with known depth and motion it is lowest at the true depth and the true motion.

Needs PyTorch (models/requirements.txt); CI does not run it. Usage (frames 10 and 13 of a
fast pan at the network's 160x120, where the translation makes depth matter):
  printf '[source]\nwidth = 160\nheight = 120\n' > /tmp/small.toml
  endo-edge sim-export --config /tmp/small.toml --profile fast-pan --seconds 2 --hr none --out /tmp/seq
  SEQ=/tmp/seq python -m pytest models/depth/test_selfsup_loss.py
On the slow survey (nearly a pure rotation over three frames) depth hardly changes the warp, and
the light moving with the camera leaves a depth 0.8 times the truth marginally lower (0.0189 against
0.0192): a pair must carry translation for the photometric loss to measure depth.
"""
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from train_selfsup import H, W, photometric, warp

SEQ = os.environ.get("SEQ")


def quat_to_matrix(qx, qy, qz, qw):
    return np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
    ])


def matrix_to_axis_angle(r):
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    if angle < 1e-9:
        return np.zeros(3)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return v * angle


@pytest.mark.skipif(not SEQ, reason="set SEQ to a sim-export folder")
def test_loss_is_lowest_at_the_true_depth_and_motion():
    from PIL import Image

    seq = Path(SEQ)
    meta = json.loads((seq / "intrinsics.json").read_text())
    rows = [l.split() for l in (seq / "groundtruth.txt").read_text().splitlines() if not l.startswith("#")]
    i, j = 10, 13

    def load(k):
        img = np.asarray(Image.open(seq / "rgb" / f"{k:06d}.png").convert("RGB").resize((W, H), Image.BOX),
                         dtype=np.float32) / 255
        dep = np.asarray(Image.open(seq / "depth" / f"{k:06d}.png").resize((W, H), Image.NEAREST),
                         dtype=np.float32) * 0.1 / 100  # 0.1 mm units -> 100 mm units
        return torch.from_numpy(img.transpose(2, 0, 1))[None], torch.from_numpy(dep)[None, None]

    def pose(k):
        r = rows[k]
        m = np.eye(4)
        m[:3, :3] = quat_to_matrix(*map(float, r[4:8]))
        m[:3, 3] = np.array(list(map(float, r[1:4]))) / 100
        return m

    tgt, depth = load(i)
    src, _ = load(j)
    s = W / meta["width"]
    k = (meta["fx"] * s, meta["fy"] * s, (meta["cx"] + 0.5) * s - 0.5, (meta["cy"] + 0.5) * s - 0.5)
    j_from_i = np.linalg.inv(pose(j)) @ pose(i)
    rot = torch.tensor(matrix_to_axis_angle(j_from_i[:3, :3]), dtype=torch.float32)[None]
    trans = torch.tensor(j_from_i[:3, 3], dtype=torch.float32)[None]
    valid = depth > 0

    def loss(d, r=rot, t=trans):
        e = photometric(warp(src, d.clamp(min=1e-3), r, t, k), tgt)
        return float(e[valid].mean())

    truth = loss(depth)
    for scale in (0.6, 0.8, 1.25, 1.6):
        assert truth < loss(depth * scale), scale
    assert truth < loss(torch.full_like(depth, float(depth[valid].median())))
    assert truth < loss(depth, r=torch.zeros_like(rot), t=torch.zeros_like(trans))
