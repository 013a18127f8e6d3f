"""Natural-image camera frames for the storage and decode benchmarks: the eight RGB photographs scikit-image
ships (no download), resized to the paper's 480x960 with pillow, and "drives" cut from them.

Rendered frames (the synthetic world's flat shading) compress unrealistically well; photographs do not.
Resizing smooths them a little, so real camera frames compress somewhat less than these."""

from __future__ import annotations

import os

import numpy as np

PHOTOGRAPHS = ("astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg", "hubble_deep_field.jpg", "ihc.png",
               "retina.jpg", "motorcycle_left.png")
HEIGHT, WIDTH = 480, 960


def _folder() -> str:
    try:
        import skimage
    except ImportError as err:  # pragma: no cover (make bench installs it)
        raise SystemExit("the storage benchmarks need scikit-image's photographs: pip install scikit-image") from err
    return os.path.join(os.path.dirname(skimage.__file__), "data")


def photographs(height: int = HEIGHT, width: int = WIDTH) -> list[np.ndarray]:
    """The eight photographs as (3, H, W) uint8 frames."""
    from PIL import Image

    out = []
    for name in PHOTOGRAPHS:
        with Image.open(os.path.join(_folder(), name)) as image:
            image = image.convert("RGB").resize((width, height), Image.BILINEAR)
            out.append(np.asarray(image).transpose(2, 0, 1).copy())
    return out


def drive(photo_index: int, steps, height: int = HEIGHT, width: int = WIDTH, step_px: int = 1) -> dict[int, np.ndarray]:
    """Frames of a camera panning across one photograph, at the given 0.1 s steps: the photograph resized to
    1.5 x (H, W), and each step's frame the (H, W) window ``step_px`` pixels further right and half that down,
    so no two steps give the same frame and every frame has the detail of the resized photograph (steps up to
    W / 2 / step_px; further ones repeat). Returns {step: (3, H, W) uint8}."""
    from PIL import Image

    with Image.open(os.path.join(_folder(), PHOTOGRAPHS[photo_index % len(PHOTOGRAPHS)])) as image:
        base = np.asarray(image.convert("RGB").resize((width * 3 // 2, height * 3 // 2), Image.BILINEAR))
    out = {}
    for k in sorted(set(int(s) for s in steps)):
        x = (k * step_px) % (width // 2)
        y = x * height // width
        out[k] = base[y : y + height, x : x + width].transpose(2, 0, 1).copy()
    return out


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio of two uint8 images (dB)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)
