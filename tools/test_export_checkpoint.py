#!/usr/bin/env python3
"""Checks tools/export_checkpoint.py on synthetic Lightning checkpoints of all three backbones:
the narrow reference models of make_golden.py wrapped as DriveSuprim's training checkpoint is
(`state_dict` with the teacher under `agent.model.teacher.model.`, the student beside it,
`num_batches_tracked` counters, optimizer state), exported, and compared tensor by tensor; then
`dsup-wgpu info` must load each export strictly and name its backbone.

    /usr/bin/python3 tools/test_export_checkpoint.py [--binary target/release/dsup-wgpu]

Needs torch; not part of CI (which has no torch).
"""
import argparse
import json
import pathlib
import struct
import subprocess
import sys
import tempfile

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import make_golden as mg  # noqa: E402

TOOLS = pathlib.Path(__file__).resolve().parent


def read_safetensors(path):
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    meta = header.pop("__metadata__", {})
    data = raw[8 + n:]
    tensors = {k: np.frombuffer(data[v["data_offsets"][0]:v["data_offsets"][1]], np.float32).reshape(v["shape"])
               for k, v in header.items()}
    return tensors, meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=str(mg.ROOT / "target" / "release" / "dsup-wgpu"))
    args = ap.parse_args()
    vocab = np.load(mg.ROOT.parent / "shared" / "vocab" / "test_8192_kmeans.npy").astype(np.float32)[::32][:256]
    failures = 0
    with tempfile.TemporaryDirectory() as tmp:
        for kind, golden in mg.GOLDEN.items():
            cfg = dict(mg.DECODER_SMALL, **golden)
            torch.manual_seed(0)
            teacher = mg.DriveSuprim(cfg, np.ascontiguousarray(vocab)).eval()
            mg.randomise(teacher, torch.Generator().manual_seed(5))
            student = mg.DriveSuprim(cfg, np.ascontiguousarray(vocab))
            sd = {f"agent.model.teacher.model.{k}": v for k, v in teacher.state_dict().items()}
            sd.update({f"agent.model.student.model.{k}": v for k, v in student.state_dict().items()})
            ckpt = {"state_dict": sd, "epoch": 7, "optimizer_states": [{"state": {}}]}
            ckpt_path = pathlib.Path(tmp) / f"{kind}.ckpt"
            out_path = pathlib.Path(tmp) / f"{kind}.safetensors"
            torch.save(ckpt, ckpt_path)
            size = f"{cfg['image_height']}x{cfg['image_width']}"
            anchors = f"{cfg['anchor_rows']}x{cfg['anchor_cols']}"
            subprocess.run([sys.executable, str(TOOLS / "export_checkpoint.py"), str(ckpt_path), str(out_path),
                            "--image-size", size, "--anchors", anchors, "--top-k", str(cfg["top_k"])], check=True)
            tensors, meta = read_safetensors(out_path)
            want = {k: v.numpy() for k, v in teacher.state_dict().items() if not k.endswith("num_batches_tracked")}
            config = json.loads(meta["dsup_config"])
            problems = []
            if sorted(tensors) != sorted(want):
                problems.append(f"names differ: {sorted(set(tensors) ^ set(want))[:5]}")
            problems += [f"{k} differs" for k in want if k in tensors and not np.array_equal(tensors[k], want[k])]
            if config.get("backbone") != kind:
                problems.append(f"metadata backbone {config.get('backbone')}")
            binary = pathlib.Path(args.binary)
            if binary.exists():
                info = subprocess.run([str(binary), "info", "--weights", str(out_path)], capture_output=True, text=True)
                if info.returncode != 0 or f"({kind})" not in info.stdout:
                    problems.append(f"dsup-wgpu info failed: {info.stderr.strip()[-300:]}")
            else:
                print(f"(no {binary}: the strict load was not checked)")
            print(f"{kind}: {len(tensors)} tensors, config {config}: {'ok' if not problems else problems}")
            failures += bool(problems)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
