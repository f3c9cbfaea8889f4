"""Training and evaluation data for OmDF-SR: HR/LR pairs from hil-sim sequences, from real
endoscopic video and from the natural images that scikit-image ships, with the bicubic
degradation of the SR literature or the degradations of a real tower (`tower_degrade`)."""
from __future__ import annotations

import io
import random
from pathlib import Path

import numpy as np
from PIL import Image


def bicubic_down(hr: np.ndarray, scale: int) -> np.ndarray:
    """uint8 HxWx3 -> uint8 (H/s)x(W/s)x3, PIL's antialiased bicubic (a = -0.5), as the Rust
    evaluation (image's CatmullRom) and most SR benchmarks do."""
    h, w = hr.shape[:2]
    img = Image.fromarray(hr).resize((w // scale, h // scale), Image.BICUBIC)
    return np.asarray(img)


def bicubic_up(lr: np.ndarray, scale: int) -> np.ndarray:
    h, w = lr.shape[:2]
    return np.asarray(Image.fromarray(lr).resize((w * scale, h * scale), Image.BICUBIC))


def y_channel(rgb: np.ndarray) -> np.ndarray:
    """ITU-R BT.601 luma of 8-bit RGB, in [16, 235] as in the SR literature (float64)."""
    x = rgb.astype(np.float64)
    return 16.0 + (65.481 * x[..., 0] + 128.553 * x[..., 1] + 24.966 * x[..., 2]) / 255.0


def psnr_y(a: np.ndarray, b: np.ndarray, border: int) -> float:
    ya, yb = y_channel(a), y_channel(b)
    if border:
        ya, yb = ya[border:-border, border:-border], yb[border:-border, border:-border]
    mse = np.mean((ya - yb) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


def tower_degrade(lr: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a real endoscopy tower does to a frame on top of the optics' resolution, applied to
    a bicubic-downscaled uint8 LR image: slight blur (lens, focus; half the time, Gaussian sigma
    0.3-0.8 LR pixels), sensor noise (always; signal-dependent, variance read^2 + gain * value
    with read sigma 0-3 and gain 0-0.06 in 8-bit units, the same on the three channels half the
    time as after a camera's demosaicing and luma processing) and block compression (70 % of
    the time; JPEG at quality 40-95 with 4:2:0 chroma, the blocks and chroma loss of the H.264
    and MJPEG streams towers send)."""
    x = lr.astype(np.float32)
    if rng.random() < 0.5:
        import cv2

        sigma = float(rng.uniform(0.3, 0.8))
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
    read, gain = float(rng.uniform(0.0, 3.0)), float(rng.uniform(0.0, 0.06))
    sd = np.sqrt(read * read + gain * np.clip(x, 0, 255))
    if rng.random() < 0.5:
        n = rng.standard_normal(x.shape[:2], dtype=np.float32)[..., None]
    else:
        n = rng.standard_normal(x.shape, dtype=np.float32)
    x = np.clip(x + sd * n + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.7:
        buf = io.BytesIO()
        Image.fromarray(x).save(buf, format="JPEG", quality=int(rng.integers(40, 96)), subsampling=2)
        x = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    return x


def real_hr_frames(paths, every: int = 1, limit: int = 0):
    """Frames of real video as uint8 RGB: folders of PNG/JPEG frames, MP4/AVI files, or folders
    of such files (each file or folder read in name order, every `every`-th frame). A file that
    cannot be decoded is an error naming it."""
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            inner = sorted(q for q in p.iterdir() if q.suffix.lower() in (".png", ".jpg", ".jpeg", ".mp4", ".avi"))
            if not inner:
                raise FileNotFoundError(f"{p}: no PNG, JPEG or video files")
            files += inner
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    out, still = [], 0
    for f in files:
        if f.suffix.lower() in (".mp4", ".avi"):
            import cv2

            cap = cv2.VideoCapture(str(f))
            i, got = 0, 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                if i % every == 0:
                    out.append(np.ascontiguousarray(bgr[:, :, ::-1]))
                    got += 1
                i += 1
            cap.release()
            if got == 0:
                raise ValueError(f"{f}: no frame could be decoded")
        else:
            if still % every == 0:
                try:
                    out.append(np.asarray(Image.open(f).convert("RGB")))
                except OSError as e:
                    raise ValueError(f"{f}: {e}") from e
            still += 1
        if limit and len(out) >= limit:
            return out[:limit]
    return out


def sim_hr_frames(dirs, scale: int):
    """The noise-free HR views (`hr<scale>/`) of sequences written by `endo-edge sim-export`."""
    out = []
    for d in dirs:
        for f in sorted((Path(d) / f"hr{scale}").glob("*.png")):
            out.append(np.asarray(Image.open(f).convert("RGB")))
    return out


def natural_images():
    """scikit-image's sample photographs (colour ones; grey ones as RGB)."""
    from skimage import data

    names = ["astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "retina", "hubble_deep_field",
             "colorwheel", "logo", "motorcycle_left", "page", "camera", "moon", "brick", "grass", "gravel"]
    out = []
    for n in names:
        try:
            im = getattr(data, n)()
        except Exception:  # noqa: BLE001 - an image that needs a download is skipped
            continue
        if im.ndim == 2:
            im = np.stack([im] * 3, axis=-1)
        if im.shape[-1] == 4:
            im = im[..., :3]
        if im.dtype != np.uint8:
            im = (np.clip(im, 0, 1) * 255).astype(np.uint8) if im.max() <= 1.0 else im.astype(np.uint8)
        out.append(np.ascontiguousarray(im))
    return out


class PatchSampler:
    """Random HR patches and their degraded LR versions."""

    def __init__(self, images, scale: int, lr_patch: int, noise_p: float = 0.5, jpeg_p: float = 0.3, seed: int = 0,
                 tower_p: float = 0.0):
        """`tower_p`: the fraction of patches degraded by `tower_degrade`; the others get the
        bicubic degradation with light noise (`noise_p`) and JPEG (`jpeg_p`)."""
        self.images = [im for im in images if min(im.shape[:2]) >= lr_patch * scale]
        if not self.images:
            raise ValueError(f"no image is at least {lr_patch * scale} pixels on its shorter side")
        self.scale, self.lr_patch = scale, lr_patch
        self.noise_p, self.jpeg_p, self.tower_p = noise_p, jpeg_p, tower_p
        self.rng = random.Random(seed)
        self.nrng = np.random.default_rng(seed)

    def one(self):
        s, p = self.scale, self.lr_patch
        hp = p * s
        for _ in range(20):
            im = self.images[self.rng.randrange(len(self.images))]
            y = self.rng.randrange(0, im.shape[0] - hp + 1)
            x = self.rng.randrange(0, im.shape[1] - hp + 1)
            hr = im[y : y + hp, x : x + hp]
            # Skip patches outside the endoscope's optics (black) or featureless.
            if hr.mean() > 12 and hr.std() > 2:
                break
        k = self.rng.randrange(4)
        hr = np.rot90(hr, k)
        if self.rng.random() < 0.5:
            hr = hr[:, ::-1]
        hr = np.ascontiguousarray(hr)
        lr = bicubic_down(hr, s)
        if self.rng.random() < self.tower_p:
            return tower_degrade(lr, self.nrng), hr
        if self.rng.random() < self.noise_p:
            sigma = self.rng.uniform(0.0, 4.0)
            lr = np.clip(lr.astype(np.float32) + self.nrng.normal(0, sigma, lr.shape), 0, 255).astype(np.uint8)
        if self.rng.random() < self.jpeg_p:
            buf = io.BytesIO()
            Image.fromarray(lr).save(buf, format="JPEG", quality=self.rng.randrange(60, 96))
            lr = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
        return lr, hr

    def batch(self, n: int):
        pairs = [self.one() for _ in range(n)]
        lr = np.stack([p[0] for p in pairs]).astype(np.float32).transpose(0, 3, 1, 2) / 255.0
        hr = np.stack([p[1] for p in pairs]).astype(np.float32).transpose(0, 3, 1, 2) / 255.0
        return lr, hr
