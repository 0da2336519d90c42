#!/usr/bin/env python3
"""Writes tests/fixtures/cv2_resize.bin: random uint8 RGB images resized by OpenCV's
cv2.resize(INTER_LINEAR), the reference for the preprocess kernel at integer and other ratios.

Format, little-endian, repeated until end of file:
    u32 src_w, src_h, dst_w, dst_h; src bytes (src_h*src_w*3); dst bytes (dst_h*dst_w*3)
Needs numpy and opencv-python-headless; CI does not run this, it reads the committed file.
"""
import pathlib
import struct

import cv2
import numpy as np

CASES = [
    # (src_w, src_h, dst_w, dst_h)
    (96, 64, 48, 32),    # 2x, the R34 ratio
    (96, 64, 24, 16),    # 4x, the ViT ratio
    (96, 64, 12, 8),     # 8x
    (96, 64, 37, 23),    # non-integer downscale
    (96, 64, 50, 41),
    (96, 64, 130, 70),   # upscale
    (33, 17, 16, 8),     # odd source, near-2x
]


def main() -> None:
    rng = np.random.default_rng(2024)
    out = bytearray()
    for sw, sh, dw, dh in CASES:
        src = rng.integers(0, 256, size=(sh, sw, 3), dtype=np.uint8)
        dst = cv2.resize(src, (dw, dh))  # default interpolation: INTER_LINEAR
        out += struct.pack("<4I", sw, sh, dw, dh) + src.tobytes() + dst.tobytes()
    path = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "cv2_resize.bin"
    path.write_bytes(bytes(out))
    print(f"wrote {path} ({len(out)} bytes) with OpenCV {cv2.__version__}")


if __name__ == "__main__":
    main()
