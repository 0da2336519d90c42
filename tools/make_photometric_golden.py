#!/usr/bin/env python3
"""Golden tensors for the photometric augmentation kernels (tests/kernels/photometric.rs):
torchvision's own tensor functions (adjust_brightness/contrast/saturation/hue in a given
order, rgb_to_grayscale to three channels, gaussian_blur with kernel 9, solarize at 0.5), the
operations the official feature builder's ColorJitter, RandomGrayscale, GaussianBlur and
RandomSolarize apply to the float image, on images of ToTensor values (k / 255) of awkward
sizes, each with one fixed draw.

    /usr/bin/python3 tools/make_photometric_golden.py [--out tests/fixtures/training/photometric.safetensors]
"""
import argparse
import json
import pathlib

import numpy as np
import torch
import torchvision
import torchvision.transforms.functional as F

ROOT = pathlib.Path(__file__).resolve().parent.parent

# (height, width, draw): order of the jitter's operations (0 brightness, 1 contrast,
# 2 saturation, 3 hue), their factors, greyscale, blur sigma (None: no blur), solarize.
CASES = [
    (23, 37, dict(jitter=True, order=[3, 1, 0, 2], factors=[1.31, 0.72, 1.13, 0.083],
                  grey=False, sigma=1.37, solarize=True)),
    (9, 16, dict(jitter=True, order=[0, 1, 2, 3], factors=[0.64, 1.38, 0.81, -0.097],
                 grey=False, sigma=None, solarize=False)),
    (20, 64, dict(jitter=True, order=[2, 3, 1, 0], factors=[1.02, 0.93, 1.19, -0.031],
                  grey=True, sigma=0.23, solarize=False)),
    (31, 11, dict(jitter=False, order=[0, 1, 2, 3], factors=[1.0, 1.0, 1.0, 0.0],
                  grey=False, sigma=1.99, solarize=True)),
    (12, 40, dict(jitter=True, order=[1, 3, 2, 0], factors=[1.4, 0.6, 1.2, 0.1],
                  grey=False, sigma=0.75, solarize=False)),
]


def augment(img, d):
    """img: (3, h, w) float32 in [0, 1]."""
    if d["jitter"]:
        b, c, s, h = d["factors"]
        for op in d["order"]:
            if op == 0:
                img = F.adjust_brightness(img, b)
            elif op == 1:
                img = F.adjust_contrast(img, c)
            elif op == 2:
                img = F.adjust_saturation(img, s)
            else:
                img = F.adjust_hue(img, h)
    if d["grey"]:
        img = F.rgb_to_grayscale(img, num_output_channels=3)
    if d["sigma"] is not None:
        img = F.gaussian_blur(img, [9, 9], [d["sigma"], d["sigma"]])
    if d["solarize"]:
        img = F.solarize(img, 0.5)
    return img


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "tests/fixtures/training/photometric.safetensors"))
    args = ap.parse_args()
    from safetensors.torch import save_file
    rng = np.random.default_rng(41)
    tensors, draws = {}, []
    for i, (h, w, d) in enumerate(CASES):
        pixels = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        # Flat grey runs and saturated primaries, where the hue conversion branches.
        pixels[0, : w // 2] = 128
        pixels[1, :3] = [[255, 0, 0], [0, 255, 0], [0, 0, 255]]
        pixels[2, :2] = [[0, 0, 0], [255, 255, 255]]
        img = torch.from_numpy(pixels).permute(2, 0, 1).float() / 255.0
        # The draw's floats as the kernels read them (f32).
        d = dict(d, factors=[float(np.float32(f)) for f in d["factors"]],
                 sigma=None if d["sigma"] is None else float(np.float32(d["sigma"])))
        out = augment(img, d)
        tensors[f"input.{i}"] = img.permute(1, 2, 0).contiguous()
        tensors[f"output.{i}"] = out.permute(1, 2, 0).contiguous()
        draws.append(d)
    meta = {"draws": json.dumps(draws), "torch": torch.__version__, "torchvision": torchvision.__version__}
    save_file(tensors, args.out, metadata=meta)
    print(f"wrote {len(CASES)} cases to {args.out}")


if __name__ == "__main__":
    main()
