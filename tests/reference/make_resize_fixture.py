"""Writes common/camera/tests/fixtures/pillow_resize.bin: what Pillow does to one camera image.

The official agent resizes each camera frame with `PIL.Image.resize((640, 360))` (Pillow 10.4,
default BICUBIC, antialiased) after a JPEG round trip at quality 20 (OpenCV 4.8.1 on
libjpeg-turbo). This script makes a deterministic 400x225 BGR test image (a crop-sized
stand-in for a 1600x900 frame, same scale factor 0.4 -> 160x90) with smooth areas, hard
edges, saturated colours, 1-3 px stripes and noise, and stores

  1. the image (BGR, row-major),
  2. Pillow's resize of it,
  3. its JPEG round trip at quality 20 through Pillow's libjpeg-turbo (the same library and
     defaults OpenCV uses: standard tables, 4:2:0, ISLOW DCT, fancy upsampling),
  4. Pillow's resize of (3),

so the Rust test can measure the project's resize against Pillow and its JPEG round trip
against libjpeg-turbo. Layout (little endian): b"ADRSZ001", u32 width, height, out_width,
out_height, quality, then the four u8 arrays in that order. A JSON sidecar records the
versions. Run with Pillow 10.4.0:

It also writes common/camera/tests/fixtures/libjpeg_turbo_round_trips.bin: libjpeg-turbo's
round trip of small images on the format's other code paths (odd widths and heights: edge
replication in the encoder, context rows in the decoder; a chroma plane two samples wide, which
libjpeg-turbo replicates instead of filtering; partial blocks everywhere; the tiny config's
160x180 frame; qualities on both branches of libjpeg's quality scaling and beyond the baseline
limit). Layout: b"ADJPG001", u32 count, then per case u32 width, height, quality, the BGR image
and its round trip. Each file gets a JSON sidecar with the versions. Run with Pillow 10.4.0:

    python -m venv /tmp/pillow104 && /tmp/pillow104/bin/pip install pillow==10.4.0 numpy
    /tmp/pillow104/bin/python tests/reference/make_resize_fixture.py
"""

from __future__ import annotations

import io
import json
import struct
import sys
from pathlib import Path

import numpy as np
import PIL
from PIL import Image, features

WIDTH, HEIGHT = 400, 225
OUT_W, OUT_H = 160, 90  # x 0.4, as 1600x900 -> 640x360
QUALITY = 20
PILLOW = "10.4.0"
FIXTURES = Path(__file__).resolve().parents[2] / "common/camera/tests/fixtures"
OUT = FIXTURES / "pillow_resize.bin"
JPEG_OUT = FIXTURES / "libjpeg_turbo_round_trips.bin"
# (width, height, quality) of the JPEG edge cases
JPEG_CASES = [
    (123, 77, 20),  # odd sides: chroma 62 x 39, partial blocks on both edges
    (17, 9, 20),  # chroma 9 x 5
    (3, 5, 20),  # chroma 2 x 3: libjpeg-turbo replicates instead of the triangle filter
    (1, 1, 20),
    (160, 180, 20),  # the tiny config's native frame
    (64, 48, 75),  # quality scaling's upper branch (200 - 2q)
    (50, 30, 3),  # tables beyond 255 before the baseline limit
    (40, 24, 100),  # all-ones tables
]


def test_image(seed: int = 2026) -> np.ndarray:
    """A camera-like BGR image: sky and road gradients, boxes, fine stripes, noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    img = np.empty((HEIGHT, WIDTH, 3))
    sky = y < HEIGHT * 0.45
    img[..., 0] = np.where(sky, 215 - 40 * y / HEIGHT, 95 + 20 * x / WIDTH)  # B
    img[..., 1] = np.where(sky, 170 - 30 * y / HEIGHT, 90 + 10 * y / HEIGHT)  # G
    img[..., 2] = np.where(sky, 135 - 20 * y / HEIGHT, 85 + 15 * x / WIDTH)  # R
    for _ in range(24):  # hard-edged boxes in saturated colours
        x0, y0 = rng.integers(0, WIDTH - 10), rng.integers(0, HEIGHT - 10)
        w, h = rng.integers(3, 60), rng.integers(3, 40)
        img[y0 : y0 + h, x0 : x0 + w] = rng.integers(0, 256, 3)
    stripes = (x.astype(int) // 1 + y.astype(int) // 2) % 2 == 0  # 1-2 px checker strip
    band = (y > 150) & (y < 170)
    img[band & stripes] = 255
    img[band & ~stripes] = 0
    lines = (x.astype(int) % 3 == 0) & (y > 185) & (y < 215)  # 3 px period lines
    img[lines] = [20, 240, 250]
    img += rng.normal(0, 6, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def small_image(w: int, h: int, seed: int) -> np.ndarray:
    """A small BGR image: gradients, saturated boxes, a fine checker and noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.empty((h, w, 3))
    img[..., 0] = 200 - 120 * y / max(h, 1)
    img[..., 1] = 60 + 150 * x / max(w, 1)
    img[..., 2] = 128 + 100 * np.sin(x / 5.0 + y / 7.0)
    for _ in range(max(1, (w * h) // 600)):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        img[y0 : y0 + rng.integers(1, 20), x0 : x0 + rng.integers(1, 30)] = rng.integers(0, 256, 3)
    checker = (x.astype(int) + y.astype(int)) % 2 == 0
    img[(y > h * 0.6) & (y < h * 0.7) & checker] = 255
    img += rng.normal(0, 10, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def resize(bgr: np.ndarray) -> np.ndarray:
    # As the official ResizeCropFlipImage: the BGR array goes into Pillow as it is.
    return np.asarray(Image.fromarray(bgr).resize((OUT_W, OUT_H)))


def jpeg_round_trip(bgr: np.ndarray, quality: int = QUALITY) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(bgr[..., ::-1])).save(buf, format="JPEG", quality=quality)
    return np.ascontiguousarray(np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))[..., ::-1])


def main() -> int:
    if PIL.__version__ != PILLOW:
        print(f"needs Pillow {PILLOW} (the official agent's), found {PIL.__version__}", file=sys.stderr)
        return 1
    img = test_image()
    rt = jpeg_round_trip(img)
    parts = [img, resize(img), rt, resize(rt)]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "wb") as f:
        f.write(b"ADRSZ001" + struct.pack("<5I", WIDTH, HEIGHT, OUT_W, OUT_H, QUALITY))
        for p in parts:
            f.write(np.ascontiguousarray(p, dtype=np.uint8).tobytes())
    write_meta(OUT, {"size": [WIDTH, HEIGHT], "resized": [OUT_W, OUT_H], "jpeg_quality": QUALITY})
    with open(JPEG_OUT, "wb") as f:
        f.write(b"ADJPG001" + struct.pack("<I", len(JPEG_CASES)))
        for k, (w, h, q) in enumerate(JPEG_CASES):
            img = small_image(w, h, 2026 + k)
            f.write(struct.pack("<3I", w, h, q))
            f.write(img.tobytes())
            f.write(jpeg_round_trip(img, q).tobytes())
    write_meta(JPEG_OUT, {"cases": JPEG_CASES})
    return 0


def write_meta(out: Path, meta: dict) -> None:
    """The JSON sidecar of `out`: the versions that made it, `meta` and its size."""
    meta = {
        "pillow": PIL.__version__,
        "libjpeg_turbo": features.version("libjpeg_turbo"),
        "numpy": np.__version__,
        **meta,
        "bytes": out.stat().st_size,
    }
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {out} ({meta['bytes']} bytes): {meta}")


if __name__ == "__main__":
    sys.exit(main())
