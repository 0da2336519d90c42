#!/usr/bin/env python3
"""Golden fixtures for training: the official modules' forward and autograd on small configs.

    PYTHONPATH=<timm 1.0 site> /usr/bin/python3 tools/make_training_golden.py

Needs torch (Debian's python3-torch is enough) and timm (pip install --target DIR --no-deps
timm; it imports torchvision). Writes tests/fixtures/training/resnet.safetensors: timm's own
ResNet of BasicBlocks (`create_model('resnet34', features_only=True)`, as the official backbone
builds it, with narrow stages and fewer blocks) in training mode over two views, one after the
other as the official step runs the student's views, each view's loss sum(out * d_output) so
that d_output is the gradient the head would send back. Stored: every parameter and BatchNorm
statistic before the step (`param.`), the images (NCHW), d_output and the outputs of both views,
every parameter's gradient summed over the views (`grad.`), the running statistics after both
forwards (`after.`), and in the metadata each gradient's relative L2 difference between runs on
one and on two threads: the official code's own disagreement, which the test's tolerance scales.

Also tests/fixtures/training/decoder.safetensors: two of PyTorch's own nn.TransformerDecoderLayer
(the official decoders' layer: post-norm, ReLU, dropout 0, batch_first) stacked over one memory,
d_model 32 over 8 heads, 37 queries and 13 memory tokens per item, every parameter redrawn; the
parameters (`param.`), the queries, memory, d_output and output, every gradient (`grad.`), and
the gradients of the queries and the memory (`d_tgt`, `d_memory`).
"""
import json
import pathlib
import sys

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from make_golden import save_safetensors  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
PREFIX = "_backbone.image_encoder."
# Stage widths and blocks the Rust test builds too: layer1's first block has a stride-1
# downsample (64 -> 8 channels), the others the usual stride-2 one; layer1 also has an identity
# block.
WIDTHS = (8, 12, 16, 20)
BLOCKS = (2, 1, 1, 1)
BATCH, HEIGHT, WIDTH = 2, 64, 48
VIEWS = 2


def backbone():
    import timm

    torch.manual_seed(0)
    model = timm.create_model("resnet34", pretrained=False, features_only=True,
                              channels=WIDTHS, layers=BLOCKS)
    gen = torch.Generator().manual_seed(1)
    # timm zero-initialises each block's last BatchNorm (zero_init_last) and starts the running
    # statistics at 0 and 1: redraw them so no gradient path is closed and no statistic trivial.
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if name.endswith("num_batches_tracked"):
                continue
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=gen) + 0.5)
            elif name.endswith("running_mean") or name.endswith(".bias"):
                t.copy_(torch.rand(t.shape, generator=gen) - 0.5)
            elif name.startswith("bn") or ".bn" in name or "downsample.1" in name:
                t.copy_(torch.rand(t.shape, generator=gen) + 0.5)
    return model


def run(model, images, d_outputs, threads):
    torch.set_num_threads(threads)
    m = backbone()
    m.load_state_dict(model.state_dict())
    m.train()
    outs = []
    for image, d_out in zip(images, d_outputs):
        out = m(image)[-1]
        (out * d_out).sum().backward()
        outs.append(out.detach())
    grads = {n: p.grad.detach().clone() for n, p in m.named_parameters()}
    return m, outs, grads


DECODER_PREFIX = "decoder.layers."
D_MODEL, HEADS, FFN = 32, 8, 64
QUERIES, TOKENS = 37, 13


def decoder_layers():
    from torch import nn

    torch.manual_seed(3)
    layers = nn.ModuleList(
        nn.TransformerDecoderLayer(D_MODEL, HEADS, FFN, dropout=0.0, batch_first=True) for _ in range(2))
    gen = torch.Generator().manual_seed(4)
    with torch.no_grad():
        for name, p in layers.named_parameters():
            # LayerNorms start at 1 and 0 and attention biases at 0: redraw every tensor.
            if "norm" in name and name.endswith("weight"):
                p.copy_(torch.rand(p.shape, generator=gen) + 0.5)
            else:
                p.copy_((torch.rand(p.shape, generator=gen) * 2 - 1) * (3.0 / p.shape[-1]) ** 0.5)
    return layers


def decoder_run(threads):
    torch.set_num_threads(threads)
    layers = decoder_layers()
    gen = torch.Generator().manual_seed(5)
    tgt = torch.randn((BATCH, QUERIES, D_MODEL), generator=gen).requires_grad_()
    memory = torch.randn((BATCH, TOKENS, D_MODEL), generator=gen).requires_grad_()
    d_out = torch.rand((BATCH, QUERIES, D_MODEL), generator=gen) * 2 - 1
    x = tgt
    for layer in layers:
        x = layer(x, memory)
    (x * d_out).sum().backward()
    grads = {n: p.grad.detach().clone() for n, p in layers.named_parameters()}
    return layers, tgt, memory, d_out, x.detach(), grads


def decoder_golden():
    layers, tgt, memory, d_out, out, grads = decoder_run(threads=1)
    *_, grads2 = decoder_run(threads=2)
    tensors = {f"param.{DECODER_PREFIX}{n}": p.detach().numpy() for n, p in layers.named_parameters()}
    tensors.update({f"grad.{DECODER_PREFIX}{n}": g.numpy() for n, g in grads.items()})
    tensors.update({"tgt": tgt.detach().numpy(), "memory": memory.detach().numpy(), "d_output": d_out.numpy(),
                    "output": out.numpy(), "d_tgt": tgt.grad.numpy(), "d_memory": memory.grad.numpy()})
    self_check = {DECODER_PREFIX + n: float((g - grads2[n]).norm() / max(g.norm(), 1e-30)) for n, g in grads.items()}
    meta = {"d_model": str(D_MODEL), "heads": str(HEADS), "ffn": str(FFN), "layers": "2",
            "self_check": json.dumps(self_check), "torch": torch.__version__}
    out_path = ROOT / "tests/fixtures/training/decoder.safetensors"
    save_safetensors(out_path, {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in tensors.items()}, meta)
    print(f"wrote {out_path} ({out_path.stat().st_size} bytes); worst self-disagreement {max(self_check.values()):.2e}")


def main():
    torch.use_deterministic_algorithms(True)
    decoder_golden()
    model = backbone()
    gen = torch.Generator().manual_seed(2)
    images = [torch.rand((BATCH, 3, HEIGHT, WIDTH), generator=gen) for _ in range(VIEWS)]
    with torch.no_grad():
        # In evaluation mode: a training-mode probe would move the running statistics.
        shape = model.eval()(images[0])[-1].shape
    d_outputs = [torch.rand(shape, generator=gen) * 2 - 1 for _ in range(VIEWS)]
    before = {n: t.clone() for n, t in model.state_dict().items() if "num_batches" not in n}
    trained, outs, grads = run(model, images, d_outputs, threads=1)
    _, _, grads2 = run(model, images, d_outputs, threads=2)
    self_check = {
        n: float((g - grads2[n]).norm() / max(g.norm(), 1e-30)) for n, g in grads.items()
    }
    tensors = {}
    for n, t in before.items():
        tensors[f"param.{PREFIX}{n}"] = t.numpy().astype(np.float32)
    for n, g in grads.items():
        tensors[f"grad.{PREFIX}{n}"] = g.numpy().astype(np.float32)
    for n, t in trained.state_dict().items():
        if "running" in n:
            tensors[f"after.{PREFIX}{n}"] = t.numpy().astype(np.float32)
    for v in range(VIEWS):
        tensors[f"image.{v}"] = images[v].numpy()
        tensors[f"d_output.{v}"] = d_outputs[v].numpy()
        tensors[f"output.{v}"] = outs[v].numpy()
    meta = {
        "widths": json.dumps(WIDTHS), "blocks": json.dumps(BLOCKS),
        "self_check": json.dumps({PREFIX + n: v for n, v in self_check.items()}),
        "torch": torch.__version__,
    }
    out = ROOT / "tests/fixtures/training/resnet.safetensors"
    out.parent.mkdir(parents=True, exist_ok=True)
    save_safetensors(out, tensors, meta)
    worst = max(self_check.values())
    print(f"wrote {out} ({out.stat().st_size} bytes); worst self-disagreement {worst:.2e}")


if __name__ == "__main__":
    main()
