"""Writes common/camera/tests/fixtures/libjpeg_turbo_round_trips.bin: libjpeg-turbo's own JPEG
round trip of small test images at the edges of the format.

The camera's JPEG round trip (common/camera/src/jpeg) runs libjpeg-turbo's lossy core with the
settings OpenCV's imencode/imdecode use (libjpeg's defaults: Annex K tables at
`jpeg_set_quality(q, force_baseline=TRUE)`, 4:2:0, ISLOW DCT, fancy upsampling) and claims the
same bytes. make_resize_fixture.py checks that on one 400x225 camera-like image; this fixture
adds the sizes and qualities that take other code paths: odd widths and heights (edge
replication in the encoder, context rows in the decoder), a chroma plane of two samples (plain
replication instead of the triangle filter), partial blocks everywhere, the tiny config's
160x180 frame, and qualities on both branches of libjpeg's quality scaling.

Each image goes through Pillow (which calls libjpeg-turbo with those defaults): RGB in, encode,
decode to RGB. Layout (little endian): b"ADJPG001", u32 count, then per case u32 width, height,
quality, the BGR image and its round trip (u8, row-major). A JSON sidecar records the
versions. Run with Pillow 10.4.0 (the venv of make_resize_fixture.py):

    /tmp/pillow104/bin/python tests/reference/make_jpeg_fixture.py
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

PILLOW = "10.4.0"
OUT = Path(__file__).resolve().parents[2] / "common/camera/tests/fixtures/libjpeg_turbo_round_trips.bin"
# (width, height, quality)
CASES = [
    (123, 77, 20),  # odd sides: chroma 62 x 39, partial blocks on both edges
    (17, 9, 20),  # chroma 9 x 5
    (3, 5, 20),  # chroma 2 x 3: libjpeg-turbo replicates instead of the triangle filter
    (1, 1, 20),
    (160, 180, 20),  # the tiny config's native frame
    (64, 48, 75),  # quality scaling's upper branch (200 - 2q)
    (50, 30, 3),  # tables beyond 255 before the baseline limit
    (40, 24, 100),  # all-ones tables
]


def test_image(w: int, h: int, seed: int) -> np.ndarray:
    """BGR: gradients, saturated boxes, a fine checker and noise."""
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


def round_trip(bgr: np.ndarray, quality: int) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(bgr[..., ::-1])).save(buf, format="JPEG", quality=quality)
    rgb = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    return np.ascontiguousarray(rgb[..., ::-1])


def main() -> int:
    if PIL.__version__ != PILLOW:
        print(f"needs Pillow {PILLOW}, found {PIL.__version__}", file=sys.stderr)
        return 1
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "wb") as f:
        f.write(b"ADJPG001" + struct.pack("<I", len(CASES)))
        for k, (w, h, q) in enumerate(CASES):
            img = test_image(w, h, 2026 + k)
            f.write(struct.pack("<3I", w, h, q))
            f.write(img.tobytes())
            f.write(round_trip(img, q).tobytes())
    meta = {
        "pillow": PIL.__version__,
        "libjpeg_turbo": features.version("libjpeg_turbo"),
        "numpy": np.__version__,
        "cases": CASES,
        "bytes": OUT.stat().st_size,
    }
    OUT.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {OUT} ({meta['bytes']} bytes): {meta}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
