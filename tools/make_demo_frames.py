#!/usr/bin/env python3
"""Writes the demo frames under examples/frames/: synthetic 1920x1080 camera images (a road
drawn in perspective, different per frame and camera) for CAM_L1, CAM_L0, CAM_F0, CAM_R0,
CAM_R1, and an ego.json per frame. Pictures, not recordings: they exercise the input path, and
with the untrained demo model the plans mean nothing. Needs numpy and opencv-python-headless.
"""
import json
import pathlib

import cv2
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
W, H = 1920, 1080
FRAMES = [
    # (frame id, road curvature, driving command [left, straight, right, unknown], velocity, acceleration)
    ("0001", 0.0, [0, 1, 0, 0], [8.0, 0.0], [0.2, 0.0]),
    ("0002", 0.35, [1, 0, 0, 0], [6.5, 0.1], [-0.4, 0.05]),
    ("0003", -0.3, [0, 0, 1, 0], [4.0, -0.1], [0.0, 0.0]),
]
CAMERAS = {"CAM_L1": -2, "CAM_L0": -1, "CAM_F0": 0, "CAM_R0": 1, "CAM_R1": 2}


def camera_image(curve, yaw, rng):
    img = np.zeros((H, W, 3), np.uint8)
    horizon = H // 2 - 40
    sky = np.linspace(235, 150, horizon)
    img[:horizon] = np.stack([sky * 0.85, sky * 0.9, sky], -1)[:, None, :].astype(np.uint8)
    img[horizon:] = (90, 110, 80)  # grass
    # Road edges and the centre line, bent by the curvature and shifted by the camera's yaw.
    ys = np.arange(horizon + 1, H)
    depth = (ys - horizon) / (H - horizon)
    centre = W / 2 - yaw * 900 + curve * 900 * (1 - depth) ** 2
    half = 60 + 900 * depth
    for y, c, hw in zip(ys, centre, half):
        a, b = int(max(c - hw, 0)), int(min(c + hw, W))
        if a < b:
            img[y, a:b] = (70, 70, 74)
        for x in (c - hw * 0.95, c + hw * 0.95):
            if 0 <= x < W:
                img[y, int(x):int(x) + 2 + 8 * (y - horizon) // H] = (230, 230, 230)
        if (y // 25) % 2 == 0 and 0 <= c < W:
            img[y, int(c) - 3:int(c) + 3] = (240, 200, 40)
    noise = rng.integers(-6, 7, size=img.shape)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def main():
    rng = np.random.default_rng(3)
    for fid, curve, cmd, vel, acc in FRAMES:
        d = ROOT / "examples" / "frames" / fid
        d.mkdir(parents=True, exist_ok=True)
        for cam, yaw in CAMERAS.items():
            rgb = camera_image(curve, yaw, rng)
            cv2.imwrite(str(d / f"{cam}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])
        (d / "ego.json").write_text(json.dumps({"driving_command": cmd, "velocity": vel, "acceleration": acc}) + "\n")
        print("wrote", d)


if __name__ == "__main__":
    main()
