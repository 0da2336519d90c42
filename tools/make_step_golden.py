#!/usr/bin/env python3
"""Golden fixture for one whole training step: the official DriveSuprimModel (student and EMA
teacher), the official agent's loss methods, torch.optim.Adam with the official parameter
groups (DriveSuprimAgent.get_optimizers) and the official EMA (SSLMetaArch.update_teacher), on a
small configuration, from a scratch checkout of the official repository (never copied here).

    PYTHONPATH=DEPS /usr/bin/python3 tools/make_step_golden.py --official-src OFFICIAL

(DEPS and OFFICIAL as for tools/make_head_golden.py; timm 1.0 or later, whose ResNet takes its
stage widths.) Writes tests/fixtures/training/step.safetensors. The model is the official one at
a small size: d_model 32, a 100-entry vocabulary, top-16, 64x128 images whose 2x4 feature grid
is the anchors' (the official wrapper's pool is then the identity), and timm's own ResNet34
code with narrow stages and one block each in place of the full network (the two 1x1 convs
that read its features sized to match). Every parameter and statistic is redrawn (timm starts
each block's last BatchNorm at zero), student and teacher independently as the official code
builds them. One step: the teacher's forward of the original view (evaluation mode, no
gradient), the student's four views (training mode), the losses as the official Lightning step
adds them, backward, Adam at lr 7.5e-5, then the EMA at epoch 3's momentum 0.992 with the
BatchNorm buffers copied. Stored: student and teacher before (`param.`, `teacher.`), the inputs
(images channels-last with a fourth zero channel), the five loss terms and the total, every
gradient, the student after Adam (`after.`, running statistics moved by four forwards) and the
teacher after the EMA (`teacher_after.`).
"""
import argparse
import json
import os
import pathlib
import pickle
import sys
import tempfile
from types import SimpleNamespace

import numpy as np
import torch

TOOLS = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))
from make_golden import save_safetensors  # noqa: E402
from make_head_golden import METRICS, import_official, small_config  # noqa: E402

ROOT = TOOLS.parent
WIDTHS, BLOCKS = (8, 12, 16, 20), (1, 1, 1, 1)
HEIGHT, WIDTH = 64, 128
BATCH, VIEWS = 2, 4
LR, MOMENTUM = 7.5e-5, 0.992


def build(model_cls, cfg, seed):
    import timm
    from torch import nn

    torch.manual_seed(seed)
    model = model_cls(cfg)
    model._backbone.image_encoder = timm.create_model(
        "resnet34", pretrained=False, features_only=True, channels=WIDTHS, layers=BLOCKS)
    d = cfg.tf_d_model
    model.downscale_layer = nn.Conv2d(WIDTHS[-1], d, kernel_size=1)
    model._trajectory_offset_head.downscale_layers[0] = nn.Conv2d(WIDTHS[-1], d, kernel_size=1)
    gen = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if name.endswith("num_batches_tracked") or name.endswith("vocab"):
                continue
            backbone = name.startswith("_backbone")
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=gen) + 0.5)
            elif name.endswith("running_mean"):
                t.copy_(torch.rand(t.shape, generator=gen) - 0.5)
            elif backbone and t.dim() == 4:
                continue  # timm's kaiming init of the convolutions
            elif ("norm" in name or (backbone and t.dim() == 1)) and name.endswith("weight"):
                t.copy_(torch.rand(t.shape, generator=gen) + 0.5)
            else:
                fan_in = t.shape[1] if t.dim() > 1 else 32
                t.copy_((torch.rand(t.shape, generator=gen) * 2 - 1) * (3.0 / fan_in) ** 0.5)
    return model


def step(agent_cls, model_cls, cfg, data, threads):
    # The official EMA; its module stands in for nothing the loss code needs, so the real one
    # replaces the stand-in the import installed.
    sys.modules.pop("navsim.agents.drivesuprim.ssl_meta_arch", None)
    from navsim.agents.drivesuprim.ssl_meta_arch import SSLMetaArch

    torch.set_num_threads(threads)
    images, status, gts, labels = data
    student, teacher = build(model_cls, cfg, 20), build(model_cls, cfg, 21)
    before = {n: t.detach().clone() for n, t in student.state_dict().items()}
    teacher_before = {n: t.detach().clone() for n, t in teacher.state_dict().items()}
    teacher.eval()
    student.train()
    feats = lambda img: {"camera_feature": [img, img], "status_feature": [status, status]}  # noqa: E731
    with torch.no_grad():
        teacher_pred = teacher(feats(images[0]))
    preds = student.forward_features_list([feats(img) for img in images])
    tokens = [f"token{b}" for b in range(BATCH)]
    with tempfile.TemporaryDirectory() as aug_dir:
        for b, token in enumerate(tokens):
            per_view = [{m: labels[v][m][b].numpy() for m in METRICS} for v in range(1, VIEWS)]
            with open(os.path.join(aug_dir, f"{token}.pkl"), "wb") as f:
                pickle.dump(per_view, f)
        fake = SimpleNamespace(
            _config=cfg, metrics=METRICS, aug_vocab_pdm_score_dir=aug_dir,
            ori_vocab_pdm_score_full={t: {m: labels[0][m][b].numpy() for m in METRICS} for b, t in enumerate(tokens)},
            model=SimpleNamespace(student=SimpleNamespace(model=student)), _lr=LR, backbone_wd=0.0)
        targets = {"ori_trajectory": gts[0].double(), "rotated_trajectories": [g.double() for g in gts[1:]]}
        hard = agent_cls.compute_loss(fake, {}, targets, preds, tokens)
        soft = agent_cls.compute_loss_soft_teacher(fake, teacher_pred, preds[0], targets, tokens)
        refine = agent_cls.compute_loss_multi_stage(fake, {}, targets, preds, tokens)
        optimizer = agent_cls.get_optimizers(fake)
    terms = {"first_ori": hard["ori"][0], "first_aug": hard["aug"][0], "soft": soft[0],
             "refine_ori": refine["ori"][0], "refine_aug": refine["aug"][0]}
    total = terms["first_ori"] + terms["first_aug"] + terms["soft"] + terms["refine_ori"] + terms["refine_aug"]
    optimizer.zero_grad()
    total.backward()
    grads = {n: p.grad.detach().clone() for n, p in student.named_parameters() if p.grad is not None}
    optimizer.step()
    ema = SimpleNamespace(student={"model": student}, teacher={"model": teacher}, cfg=cfg)
    SSLMetaArch.update_teacher(ema, MOMENTUM)
    return before, teacher_before, terms, total, grads, student.state_dict(), teacher.state_dict()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--official-src", required=True)
    ap.add_argument("--vocab", default=str(ROOT.parent / "shared" / "vocab" / "test_8192_kmeans.npy"))
    args = ap.parse_args()
    agent_cls, model_cls = import_official(pathlib.Path(args.official_src).resolve())
    from make_head_golden import TOP_K, VOCAB

    full = np.load(args.vocab)
    vocab = np.ascontiguousarray(full[np.linspace(0, len(full) - 1, VOCAB).astype(int)], dtype=np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        vocab_path = os.path.join(tmp, "vocab.npy")
        np.save(vocab_path, vocab)
        cfg = small_config(vocab_path)
        cfg.camera_width, cfg.camera_height = WIDTH, HEIGHT
        cfg.lr_mult_backbone = 1.0
        gen = torch.Generator().manual_seed(22)
        images = [torch.rand((BATCH, 3, HEIGHT, WIDTH), generator=gen) for _ in range(VIEWS)]
        status = torch.rand((BATCH, 8), generator=gen) * 2 - 1
        gts = []
        for _ in range(VIEWS):
            idx = torch.randint(0, VOCAB, (BATCH,), generator=gen)
            gts.append(torch.from_numpy(vocab)[idx][:, 4::5] + torch.rand((BATCH, 8, 3), generator=gen) * 4 - 2)
        labels = []
        for _ in range(VIEWS):
            per = {}
            for m in METRICS:
                u = torch.rand((BATCH, VOCAB), generator=gen)
                if m in ("no_at_fault_collisions", "driving_direction_compliance"):
                    v = torch.where(u < 0.3, 0.0, torch.where(u < 0.5, 0.5, 1.0))
                elif m == "ego_progress":
                    v = u
                else:
                    v = (u < 0.7).float()
                per[m] = v.half()
            labels.append(per)
        data = (images, status, gts, labels)
        before, teacher_before, terms, total, grads, after, teacher_after = step(agent_cls, model_cls, cfg, data, 1)
        grads2 = step(agent_cls, model_cls, cfg, data, 2)[4]
    skip = lambda n: n.endswith("num_batches_tracked")  # noqa: E731
    tensors = {}
    for prefix, state in [("param", before), ("teacher", teacher_before), ("after", after),
                          ("teacher_after", teacher_after)]:
        for n, t in state.items():
            if not skip(n):
                tensors[f"{prefix}.{n}"] = t.detach().numpy()
    for n, g in grads.items():
        tensors[f"grad.{n}"] = g.numpy()
    nhwc4 = lambda img: torch.nn.functional.pad(img.permute(0, 2, 3, 1), (0, 1)).numpy()  # noqa: E731
    for v in range(VIEWS):
        tensors[f"image.{v}"] = nhwc4(images[v])
        tensors[f"ground_truth.{v}"] = gts[v].numpy()
        tensors[f"labels.{v}"] = np.stack([labels[v][m].float().numpy() for m in METRICS])
    tensors["status"] = status.numpy()
    for k, v in terms.items():
        tensors[f"loss.{k}"] = v.detach().reshape(1).float().numpy()
    tensors["loss.total"] = total.detach().reshape(1).float().numpy()
    self_check = {n: float((g - grads2[n]).norm() / max(g.norm(), 1e-30)) for n, g in grads.items()}
    meta = {"widths": json.dumps(WIDTHS), "blocks": json.dumps(BLOCKS), "image": json.dumps([WIDTH, HEIGHT]),
            "batch": str(BATCH), "top_k": str(TOP_K), "vocab": str(VOCAB), "lr": str(LR), "momentum": str(MOMENTUM),
            "self_check": json.dumps(self_check), "torch": torch.__version__}
    out = ROOT / "tests/fixtures/training/step.safetensors"
    save_safetensors(out, {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in tensors.items()}, meta)
    print(f"wrote {out} ({out.stat().st_size} bytes); loss {total.item():.6f}")
    print({k: round(float(v), 6) for k, v in terms.items()})


if __name__ == "__main__":
    main()
