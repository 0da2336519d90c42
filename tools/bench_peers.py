#!/usr/bin/env python3
"""Side-by-side frame times: dsup-wgpu against PyTorch eager (and ONNX Runtime when installed) on
the same machine, the same full-size R34 configuration and the same random weights.

    cargo build --release
    /usr/bin/python3 tools/bench_peers.py --image-size 512x128 --frames 3

The PyTorch model is the independent reference of tools/make_golden.py (official module order and
state_dict names). Its weights are written to a safetensors file that `dsup-wgpu bench` then
loads, so both engines run the same parameters. PyTorch recomputes the input-independent
vocabulary branch every frame (that is what the official forward does); its time is reported on
its own line so the figure without it can be read too. ONNX Runtime, when `onnxruntime` imports,
runs an export of the same model with every graph optimisation enabled (it constant-folds that
branch). Nothing here is needed by the tests.
"""
import argparse
import json
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import make_golden as mg  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent


def full_config(width, height):
    return dict(widths=[64, 128, 256, 512], d_model=256, heads=8, d_ffn=1024, pos_hidden=1024,
                decoder_layers=3, refinement_layers=3, anchor_rows=16, anchor_cols=64,
                image_height=height, image_width=width, top_k=256)


def median_time(fn, frames):
    fn()  # warm-up: allocator, oneDNN primitive caches
    times = []
    for _ in range(frames):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_torch(model, img, status, frames):
    th = model._trajectory_head
    n = th.vocab.shape[0]
    with torch.no_grad():
        total = median_time(lambda: model(img, status), frames)
        vocab = median_time(lambda: th.encoder(th.pos_embed(th.vocab.view(n, -1))[None]), frames)
    return total, vocab


class Traced(torch.nn.Module):
    """The forward as a tensor-only graph (the selected trajectory), for the ONNX export."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, img, status):
        return self.model(img, status)["trajectory"]


def exportable_adaptive_avg_pool2d(original):
    """The exporter rejects adaptive average pooling to a size that is not a factor of the input
    (128x512 gives a 4x16 map pooled to 16x64). When the output is a whole multiple of the input
    every bin covers exactly one input pixel, so repeating pixels is the same operation."""

    def pool(x, size):
        h, w = x.shape[-2:]
        oh, ow = size
        if oh % h == 0 and ow % w == 0:
            return x.repeat_interleave(oh // h, dim=-2).repeat_interleave(ow // w, dim=-1)
        return original(x, size)

    return pool


def bench_onnx(model, img, status, frames, threads, workdir):
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    path = workdir / "model.onnx"
    original = torch.nn.functional.adaptive_avg_pool2d
    torch.nn.functional.adaptive_avg_pool2d = exportable_adaptive_avg_pool2d(original)
    try:
        # Outside no_grad, so nn.MultiheadAttention takes its composite path (the fused inference
        # kernel has no ONNX form).
        torch.onnx.export(Traced(model), (img, status), str(path), opset_version=17,
                          input_names=["img", "status"], output_names=["trajectory"])
    finally:
        torch.nn.functional.adaptive_avg_pool2d = original
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    feed = {"img": img.numpy(), "status": status.numpy()}
    with torch.no_grad():
        want = model(img, status)["trajectory"].numpy()
    got = sess.run(None, feed)[0]
    print(f"onnxruntime: selected trajectory equals PyTorch's: {bool(np.array_equal(got, want))} "
          f"(max difference {float(np.abs(got - want).max()):.3g})", flush=True)
    return median_time(lambda: sess.run(None, feed), frames)


def bench_wgpu(binary, weights, frames, extra):
    cmd = [str(binary), "bench", "--weights", str(weights), "--frames", str(frames), *extra]
    print("+", " ".join(cmd), flush=True)
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    print(out, flush=True)
    m = re.search(r"end to end: median ([0-9.]+) ms per frame", out)
    if not m:
        raise SystemExit("could not read the frame time from dsup-wgpu bench")
    return float(m.group(1)) / 1e3


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--image-size", default="512x128", help="network input WIDTHxHEIGHT (512x128, 2048x512)")
    ap.add_argument("--frames", type=int, default=3, help="timed frames per engine, after one warm-up")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads for PyTorch and ONNX Runtime")
    ap.add_argument("--vocab", default=str(ROOT.parent / "shared" / "vocab" / "test_8192_kmeans.npy"))
    ap.add_argument("--binary", default=str(ROOT / "target" / "release" / "dsup-wgpu"))
    ap.add_argument("--skip-wgpu", action="store_true", help="time the peers only")
    ap.add_argument("--wgpu-args", default="", help="extra arguments for dsup-wgpu bench, as one string: --wgpu-args='--batch 2 --profile'")
    args = ap.parse_args()
    width, height = (int(v) for v in args.image_size.lower().split("x"))
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = full_config(width, height)
    model = mg.DriveSuprim(cfg, np.load(args.vocab).astype(np.float32)).eval()
    mg.randomise(model, torch.Generator().manual_seed(1234))
    rng = np.random.default_rng(7)
    img = torch.from_numpy(rng.integers(0, 256, (1, 3, height, width)).astype(np.float32) / 255)
    status = torch.zeros(1, 8)
    status[0, 1] = 1.0
    status[0, 4:] = torch.tensor([5.0, 0.1, 0.3, -0.2])

    print(f"config: R34, {width}x{height}, vocabulary {model._trajectory_head.vocab.shape[0]}, top-256, "
          f"batch 1, {args.threads} threads; torch {torch.__version__}", flush=True)
    results = {}
    total, vocab = bench_torch(model, img, status, args.frames)
    results["pytorch eager"] = total
    print(f"pytorch eager: {total * 1e3:.0f} ms per frame (of which the vocabulary branch {vocab * 1e3:.0f} ms)",
          flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        try:
            ort_time = bench_onnx(model, img, status, args.frames, args.threads, tmp)
        except Exception as e:  # the exporter's coverage varies across torch versions
            print(f"onnxruntime: export of the reference model failed ({type(e).__name__}: {e}), skipped")
            ort_time = None
        if ort_time is None and "onnxruntime" not in results:
            print("onnxruntime: not measured")
        else:
            results["onnxruntime"] = ort_time
            print(f"onnxruntime: {ort_time * 1e3:.0f} ms per frame", flush=True)
        if not args.skip_wgpu:
            weights = tmp / "r34.safetensors"
            sd = {k: v.detach().numpy() for k, v in model.state_dict().items()
                  if not k.endswith("num_batches_tracked")}
            meta = {k: cfg[k] for k in ["image_width", "image_height", "anchor_rows", "anchor_cols", "heads", "top_k"]}
            mg.save_safetensors(weights, sd, {"dsup_config": json.dumps(meta),
                                              "provenance": "random weights from tools/bench_peers.py"})
            results["dsup-wgpu"] = bench_wgpu(args.binary, weights, args.frames, args.wgpu_args.split())
    print("\nms per frame, and each engine's time over dsup-wgpu's (above 1: dsup-wgpu is faster)")
    ours = results.get("dsup-wgpu")
    for name, t in results.items():
        ratio = f"{t / ours:6.2f}x" if ours else ""
        print(f"  {name:14s} {t * 1e3:10.0f} {ratio}")


if __name__ == "__main__":
    main()
