"""Tests of the training data: the real tower's degradations and the real-video reader
(numpy, Pillow and OpenCV only; run with `python -m pytest models/omdf_sr/test_data.py -q`)."""
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from data import PatchSampler, real_hr_frames, tower_degrade  # noqa: E402


def flat(level: int, size=(64, 64)) -> np.ndarray:
    return np.full((*size, 3), level, np.uint8)


def test_tower_degradation_is_repeatable_for_a_seed_and_keeps_shape_and_mean():
    rng_img = np.random.default_rng(3)
    img = rng_img.integers(40, 200, (48, 64, 3)).astype(np.uint8)
    a = tower_degrade(img, np.random.default_rng(5))
    b = tower_degrade(img, np.random.default_rng(5))
    c = tower_degrade(img, np.random.default_rng(6))
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert abs(float(a.mean()) - float(img.mean())) < 3.0


def test_sensor_noise_grows_with_the_signal():
    # Over many draws the spread of a flat bright patch exceeds a flat dark one's: the noise
    # variance is read^2 + gain * value.
    dark = [tower_degrade(flat(20), np.random.default_rng(s)).std() for s in range(40)]
    bright = [tower_degrade(flat(220), np.random.default_rng(s)).std() for s in range(40)]
    assert np.mean(bright) > 1.3 * np.mean(dark)
    assert np.mean(dark) > 0.3


def test_the_sampler_applies_the_tower_degradation_at_its_rate():
    img = np.random.default_rng(0).integers(30, 220, (256, 256, 3)).astype(np.uint8)
    clean = PatchSampler([img], 2, 32, noise_p=0.0, jpeg_p=0.0, seed=1, tower_p=0.0)
    tower = PatchSampler([img], 2, 32, noise_p=0.0, jpeg_p=0.0, seed=1, tower_p=1.0)
    from data import bicubic_down

    for sampler, degraded in ((clean, False), (tower, True)):
        lr, hr = sampler.one()
        assert lr.shape == (32, 32, 3) and hr.shape == (64, 64, 3)
        assert np.array_equal(lr, bicubic_down(hr, 2)) != degraded


def test_real_frames_are_read_from_folders_and_videos_every_nth(tmp_path):
    for i in range(6):
        Image.fromarray(flat(10 * i + 30, (40, 50))).save(tmp_path / f"f{i:02}.png")
    got = real_hr_frames([tmp_path], every=2)
    assert [int(f[0, 0, 0]) for f in got] == [30, 50, 70]
    assert got[0].shape == (40, 50, 3)
    assert len(real_hr_frames([tmp_path], limit=4)) == 4

    import cv2

    video = tmp_path / "clip" / "c.avi"
    video.parent.mkdir()
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    assert w.isOpened()
    for i in range(5):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    frames = real_hr_frames([video.parent], every=1)
    assert len(frames) == 5 and frames[0].shape == (48, 64, 3)


def test_bad_real_input_is_an_error_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        real_hr_frames([tmp_path / "nowhere"])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="empty"):
        real_hr_frames([empty])
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video")
    with pytest.raises(ValueError, match="bad.mp4"):
        real_hr_frames([bad])
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "x.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="x.png"):
        real_hr_frames([junk])
