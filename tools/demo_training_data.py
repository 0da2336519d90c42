#!/usr/bin/env python3
"""Training data for the demo model in the layout `dsup-wgpu train` reads: one sample folder per
synthetic road scene of demo_scenes.py, with the five 1920x1080 cameras (JPEG), ego.json,
gt_trajectory.json (the official 8 poses, every fifth of the 40), scores.safetensors (the demo's
eight metric labels of every vocabulary entry) and rotations.json with three rotated views and
their labels, drawn as the official offline file draws them (each view rotated with probability
0.5 by a uniform angle in [-30, 30] degrees, else not at all).

    /usr/bin/python3 tools/demo_training_data.py OUT [--scenes 2400] [--seed 2026] [--vocab-out V.npy]

A rotated view is the same road seen by an ego turned left by the angle: its labels are the
scene's with the heading error grown by the angle, scored against the ground truth rotated by
minus the angle (the official rotated target). The pictures of the rotated views are not
rendered: `train` cuts them from the panorama, as the official augmentation does.

The cameras are rendered exactly where the model reads them: for a 512x128 input, the official
crop-and-resize reads two of every eight rows and, for each of the four views' windows, two of
every eight panorama columns (OpenCV's 8x INTER_LINEAR). Those pixels are rendered; the rest of
each camera is filled from a render at an eighth of the resolution, so the files look like the
scene without costing a full render. Deterministic from the seed.
"""
import argparse
import json
import math
import multiprocessing
import os
import pathlib

import demo_scenes as scenes
import numpy as np
from demo_vocabulary import demo_vocabulary

ROOT = pathlib.Path(__file__).resolve().parent.parent
WIDTH, HEIGHT = 512, 128
METRIC_KEYS = ["no_at_fault_collisions", "drivable_area_compliance", "time_to_collision_within_bound",
               "ego_progress", "driving_direction_compliance", "lane_keeping", "traffic_light_compliance",
               "history_comfort"]
SIDE_CROP, CROP_ROWS = 416, 28
SIDE_WIDTH = scenes.WIDTH - 2 * SIDE_CROP
# The panorama [L1 | L0 cropped | F0 | R0 cropped | R1]: each camera's first panorama column and
# the camera column it starts at.
PANORAMA = [("CAM_L1", 0, 0, scenes.WIDTH), ("CAM_L0", 1920, SIDE_CROP, SIDE_WIDTH),
            ("CAM_F0", 3008, 0, scenes.WIDTH), ("CAM_R0", 4928, SIDE_CROP, SIDE_WIDTH),
            ("CAM_R1", 6016, 0, scenes.WIDTH)]
PANORAMA_WIDTH = 7936
WINDOW = 4096
CENTRED = (PANORAMA_WIDTH - WINDOW) // 2
JPEG_QUALITY = 92
MAX_ROT_DEG, ROT_PROB = 30.0, 0.5


def window_start(theta_deg):
    """The official window: offset int(6016 / 180 * theta) columns left of the centred one."""
    return CENTRED - int(6016 / 180 * theta_deg)


def read_columns(theta_deg):
    """Panorama columns the resize of the view rotated by theta reads."""
    start = window_start(theta_deg)
    scale = WINDOW // WIDTH
    return start + (scale * np.arange(WIDTH)[:, None] + [scale // 2 - 1, scale // 2]).reshape(-1)


def camera_images(scene, angles, rng):
    """The five cameras (uint8 RGB), exact at the pixels the views of `angles` read."""
    scale = 1024 // HEIGHT
    rows = CROP_ROWS + (scale * np.arange(HEIGHT)[:, None] + [scale // 2 - 1, scale // 2]).reshape(-1)
    columns = np.unique(np.concatenate([read_columns(a) for a in [0.0, *angles]]))
    images = {}
    for camera, pano0, cam0, width in PANORAMA:
        # A coarse render for the unread pixels, every eighth pixel, repeated.
        v, u = np.mgrid[4:scenes.HEIGHT:8, 4:scenes.WIDTH:8].astype(np.float64)
        coarse = scenes.render(scene, camera, u, v, rng)
        img = np.repeat(np.repeat(coarse, 8, 0), 8, 1)[:scenes.HEIGHT, :scenes.WIDTH]
        mine = columns[(columns >= pano0) & (columns < pano0 + width)] - pano0 + cam0
        if mine.size:
            vv, uu = np.meshgrid(rows.astype(np.float64), mine.astype(np.float64), indexing="ij")
            img[np.ix_(rows, mine)] = scenes.render(scene, camera, uu, vv, rng)
        images[camera] = np.rint(img).astype(np.uint8)
    return images


def rotated_truth(truth, theta_deg):
    """The official rotated target: positions rotated by -theta, headings less theta, wrapped."""
    t = -math.radians(theta_deg)
    c, s = math.cos(t), math.sin(t)
    out = truth.astype(np.float64).copy()
    out[:, 0], out[:, 1] = c * truth[:, 0] - s * truth[:, 1], s * truth[:, 0] + c * truth[:, 1]
    out[:, 2] = (truth[:, 2] + t + math.pi) % (2 * math.pi) - math.pi
    return out.astype(np.float32)


def labels_file(path, labels):
    """The eight metrics' labels as a safetensors file of f16 vectors (written here: the format
    is a JSON header and the raw data, and numpy is all this tool needs)."""
    header, blobs, offset = {}, [], 0
    for i, key in enumerate(METRIC_KEYS):
        blob = np.ascontiguousarray(labels[:, i]).astype("<f2").tobytes()
        header[key] = {"dtype": "F16", "shape": [labels.shape[0]], "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(len(text).to_bytes(8, "little") + text + b"".join(blobs))


def write_sample(job):
    index, seed, directory, vocab = job
    from PIL import Image
    rng = np.random.default_rng([seed, index])
    scene = scenes.sample_scene(rng)
    angles = [float(rng.uniform(-MAX_ROT_DEG, MAX_ROT_DEG)) if rng.uniform() < ROT_PROB else 0.0
              for _ in range(3)]
    folder = pathlib.Path(directory) / f"{index:05d}"
    tmp = folder.with_name(folder.name + ".partial")
    tmp.mkdir(parents=True, exist_ok=True)
    for camera, img in camera_images(scene, angles, rng).items():
        Image.fromarray(img).save(tmp / f"{camera}.jpg", quality=JPEG_QUALITY)
    (tmp / "ego.json").write_text(json.dumps(scene.ego_status()) + "\n")
    truth = scene.truth()
    (tmp / "gt_trajectory.json").write_text(json.dumps({
        "trajectory": [[round(float(v), 5) for v in p] for p in truth[4::5]],
        "turn": scenes.turn_of(truth)}) + "\n")
    labels_file(tmp / "scores.safetensors", scenes.metric_labels(scene, vocab, truth))
    rotations = []
    for r, theta in enumerate(angles):
        turned = scenes.Scene(**{**scene.__dict__, "heading_error": scene.heading_error + math.radians(theta)})
        name = f"rot{r}.safetensors"
        labels_file(tmp / name, scenes.metric_labels(turned, vocab, rotated_truth(truth, theta)))
        rotations.append({"rot": theta, "scores": name})
    (tmp / "rotations.json").write_text(json.dumps(rotations) + "\n")
    tmp.replace(folder)
    return index


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--scenes", type=int, default=2400)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--vocab", default=str(ROOT.parent / "shared" / "vocab" / "test_8192_kmeans.npy"))
    ap.add_argument("--vocab-out", help="also write the demo vocabulary (.npy) here")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    args = ap.parse_args()
    vocab = demo_vocabulary(np.load(args.vocab))
    if args.vocab_out:
        np.save(args.vocab_out, vocab)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [(i, args.seed, str(out), vocab) for i in range(args.scenes) if not (out / f"{i:05d}").is_dir()]
    with multiprocessing.Pool(args.jobs) as pool:
        for n, _ in enumerate(pool.imap_unordered(write_sample, todo, chunksize=4), 1):
            if n % 100 == 0 or n == len(todo):
                print(f"{n}/{len(todo)} samples", flush=True)


if __name__ == "__main__":
    main()
