#!/usr/bin/env python3
"""Converts an official DriveSuprim Lightning checkpoint (.ckpt) into the weight file dsup-wgpu
loads: the teacher's state_dict under its own names (prefix `agent.model.teacher.model.`
stripped, `num_batches_tracked` dropped), f32, as safetensors, with the model config in the
`__metadata__` entry `dsup_config` (JSON).

    python3 tools/export_checkpoint.py drivesuprim_r34.ckpt drivesuprim_r34.safetensors \
        [--image-size 512x2048] [--anchors 16x64] [--top-k 256] [--heads 8]

The backbone (ResNet34, V2-99 or ViT-L) is recognised from the tensor names and written into the
metadata with its defaults (R34 and V2-99: 512x2048 input, 16x64 anchors; ViT-L: 256x1024, 8x32).

Metadata schema (`dsup_config`, every field optional; shapes decide the rest):
    backbone                    "resnet34", "vov" or "vit" (else recognised from the tensors)
    image_width, image_height   backbone input in pixels (R34/V2-99: 2048x512, ViT-L: 1024x256)
    anchor_rows, anchor_cols    adaptive pool grid = image tokens (16x64; ViT-L 8x32)
    heads                       attention heads (8)
    top_k                       candidates kept for refinement (256)
    score                       {imi, tl, nc, dac, ddc, group, ttc, ep, lk, hc}: score weights
    stable_scores               false: the official two-step fp32 logarithms

Needs torch (any version that can unpickle the checkpoint; on torch >= 2.6 weights_only=False is
required because Lightning stores non-tensor objects). Only run it on checkpoints you trust:
unpickling executes code.
"""
import argparse
import json
import pathlib
import struct
import sys

import numpy as np
import torch

PREFIX = "agent.model.teacher.model."
# A tensor only each backbone has, and its official input size and token grid (HxW, rowsxcols).
BACKBONES = {
    "resnet34": ("_backbone.image_encoder.conv1.weight", (512, 2048), (16, 64)),
    "vov": ("_backbone.image_encoder.stem.stem_1/conv.weight", (512, 2048), (16, 64)),
    "vit": ("_backbone.image_encoder.pretrained.patch_embed.proj.weight", (256, 1024), (8, 32)),
}


def save_safetensors(path, tensors, metadata):
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        raw = np.ascontiguousarray(tensors[name]).tobytes()
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    header["__metadata__"] = metadata
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for b in blobs:
            f.write(b)
    tmp.replace(path)


def pair(text):
    a, b = text.lower().split("x")
    return int(a), int(b)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("output")
    ap.add_argument("--image-size", type=pair, help="HxW (default: the backbone's, 512x2048 or 256x1024)")
    ap.add_argument("--anchors", type=pair, help="rowsxcols (default: the backbone's, 16x64 or 8x32)")
    ap.add_argument("--top-k", type=int, default=256)
    ap.add_argument("--heads", type=int, default=8)
    args = ap.parse_args()

    try:
        ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    except TypeError:  # torch < 1.13 has no weights_only
        ckpt = torch.load(args.checkpoint, map_location="cpu")
    sd = ckpt.get("state_dict", ckpt)
    out = {k[len(PREFIX):]: v for k, v in sd.items() if k.startswith(PREFIX) and not k.endswith("num_batches_tracked")}
    if not out:
        sys.exit(f"no '{PREFIX}*' tensors in {args.checkpoint}: not a DriveSuprim training checkpoint?")
    bad = [k for k, v in out.items() if not torch.is_floating_point(v)]
    if bad:
        sys.exit(f"non-float tensors: {bad[:5]}")
    kinds = [k for k, (marker, _, _) in BACKBONES.items() if marker in out]
    if len(kinds) != 1:
        sys.exit(f"cannot tell the backbone: found the marker tensors of {kinds or 'none'} "
                 f"(expected one of {[m for m, _, _ in BACKBONES.values()]})")
    backbone = kinds[0]
    tensors = {k: v.detach().float().contiguous().numpy() for k, v in out.items()}
    _, size, anchors = BACKBONES[backbone]
    (h, w), (ar, ac) = args.image_size or size, args.anchors or anchors
    config = {"backbone": backbone, "image_height": h, "image_width": w, "anchor_rows": ar,
              "anchor_cols": ac, "heads": args.heads, "top_k": args.top_k}
    meta = {"dsup_config": json.dumps(config), "source": pathlib.Path(args.checkpoint).name}
    save_safetensors(pathlib.Path(args.output), tensors, meta)
    n = sum(t.size for t in tensors.values())
    print(f"wrote {args.output}: {len(tensors)} tensors, {n / 1e6:.2f}M parameters, config {config}")


if __name__ == "__main__":
    main()
