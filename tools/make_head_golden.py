#!/usr/bin/env python3
"""Golden fixture for the training head: the official DriveSuprim modules and the official loss
code on a small configuration, from a scratch checkout of the official repository (never copied
here).

    # the official .py files at commit 80fe792 in OFFICIAL (git archive, or a clone)
    pip install --no-deps --target DEPS timm einops      # timm imports torchvision: Debian's is enough
    PYTHONPATH=DEPS /usr/bin/python3 tools/make_head_golden.py --official-src OFFICIAL

Writes tests/fixtures/training/head.safetensors. What runs is the official model minus its
backbone: the backbone's features are inputs (random, channels-last in the fixture), and the
eight lines of DriveSuprimModel.forward that follow the backbone are repeated here around the
official submodules (downscale_layer, _keyval_embedding, _status_encoding, HydraTrajHead with
its MemoryEffTransformer, RefineTrajHead). The losses are the official agent's own methods
(compute_loss, compute_loss_soft_teacher, compute_loss_multi_stage, called on a stand-in
`self` holding the labels) added up as the official Lightning step adds them. A teacher (a
second model, its own initialisation, evaluation mode, no gradient) gives the soft labels, as
in the official step. Four student views: the original and three rotated ones with their own
features, ground truths and labels. Stored: every head parameter (`param.`, the vocabulary
included), the inputs, the teacher's stage-1 logits and plan, the five loss terms and their
total, every trained parameter's gradient (`grad.`), each view's feature gradient and top-k,
and in the metadata each gradient's relative L2 difference between one and two threads.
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
from bench_official import NeverBuilt, install_stubs, official_config, stub_module  # noqa: E402
from make_golden import save_safetensors  # noqa: E402

ROOT = TOOLS.parent
METRICS = ["no_at_fault_collisions", "drivable_area_compliance", "time_to_collision_within_bound",
           "ego_progress", "driving_direction_compliance", "lane_keeping", "traffic_light_compliance",
           "history_comfort"]
HEADS = METRICS + ["imi"]
D_MODEL, HEADS_N, FFN = 32, 8, 64
VOCAB, TOP_K = 100, 16
ANCHORS = (2, 4)
CHANNELS = 512  # ResNet34's last stage
BATCH, VIEWS = 2, 4


class AbstractAgent(torch.nn.Module):
    def __init__(self, trajectory_sampling=None):
        super().__init__()


def import_official(src):
    sys.path.insert(0, str(src))
    install_stubs()
    if not hasattr(torch.optim.lr_scheduler, "LRScheduler"):  # torch < 2.0
        torch.optim.lr_scheduler.LRScheduler = torch.optim.lr_scheduler._LRScheduler
    stub_module("pytorch_lightning", LightningModule=object, Callback=object).__path__ = []
    stub_module("pytorch_lightning.callbacks", ModelCheckpoint=NeverBuilt)
    stub_module("navsim.agents.abstract_agent", AbstractAgent=AbstractAgent)
    stub_module("navsim.agents.drivesuprim.drivesuprim_features",
                DriveSuprimFeatureBuilder=NeverBuilt, DriveSuprimTargetBuilder=NeverBuilt)
    stub_module("navsim.agents.drivesuprim.ssl_meta_arch", SSLMetaArch=NeverBuilt)
    stub_module("navsim.common.dataclasses", SensorConfig=NeverBuilt)
    stub_module("navsim.planning.training.abstract_feature_target_builder",
                AbstractFeatureBuilder=object, AbstractTargetBuilder=object)
    from navsim.agents.drivesuprim.drivesuprim_agent import DriveSuprimAgent
    from navsim.agents.drivesuprim.drivesuprim_model import DriveSuprimModel
    return DriveSuprimAgent, DriveSuprimModel


def small_config(vocab_path):
    cfg = official_config("resnet34", 128, 64, vocab_path, anchors=ANCHORS)
    cfg.tf_d_model, cfg.tf_d_ffn, cfg.vadv2_head_nhead = D_MODEL, FFN, HEADS_N
    cfg.vocab_size = VOCAB
    cfg.refinement.topks = str(TOP_K)
    cfg.training = True
    # What the agent's loss methods read (drivesuprim_config.py and the r34 yaml).
    cfg.trajectory_imi_weight = 1.0
    cfg.trajectory_pdm_weight = {"no_at_fault_collisions": 3.0, "drivable_area_compliance": 3.0,
                                 "time_to_collision_within_bound": 4.0, "ego_progress": 2.0,
                                 "driving_direction_compliance": 1.0, "lane_keeping": 2.0,
                                 "traffic_light_compliance": 3.0, "history_comfort": 1.0}
    cfg.only_ori_input = False
    cfg.ego_perturb = SimpleNamespace(n_student_rotation_ensemble=VIEWS - 1)
    cfg.soft_label_traj = "first"
    cfg.soft_label_imi_diff_thresh = 1.0
    cfg.soft_label_score_diff_thresh = 0.15
    return cfg


def randomise(model, seed):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("_backbone") or name.endswith("vocab"):
                continue
            if ("norm" in name) and name.endswith("weight"):
                p.copy_(torch.rand(p.shape, generator=gen) + 0.5)
            else:
                fan_in = p.shape[-1] if p.dim() > 1 else 32
                if p.dim() == 4:
                    fan_in = p.shape[1]
                p.copy_((torch.rand(p.shape, generator=gen) * 2 - 1) * (3.0 / fan_in) ** 0.5)


def head_forward(model, patch, status):
    """DriveSuprimModel.forward after its backbone call, on the backbone's features `patch`."""
    output = {}
    img_feat_dict = {"patch_token": patch}
    img_features = model.downscale_layer(patch).flatten(-2, -1).permute(0, 2, 1)
    status_encoding = model._status_encoding(status)
    keyval = img_features
    keyval += model._keyval_embedding.weight[None, ...]
    output.update(img_feat_dict)
    trajectory = model._trajectory_head(keyval, status_encoding)
    trajectory["final_traj"] = model._trajectory_offset_head(patch, trajectory["refinement"])
    output.update(trajectory)
    return output


def inputs(gen):
    def rand(*shape):
        return torch.rand(shape, generator=gen)

    patches = [(rand(BATCH, CHANNELS, *ANCHORS) * 2 - 1) for _ in range(VIEWS)]
    status = rand(BATCH, 8) * 2 - 1
    # Ground truths near vocabulary entries, so the targets' softmax is not one-hot.
    gts = [(rand(BATCH, 8, 3) * 4 - 2) for _ in range(VIEWS)]
    labels = []
    for _ in range(VIEWS):
        per = {}
        for m in METRICS:
            u = rand(BATCH, VOCAB)
            if m in ("no_at_fault_collisions", "driving_direction_compliance"):
                v = torch.where(u < 0.3, 0.0, torch.where(u < 0.5, 0.5, 1.0))
            elif m == "ego_progress":
                v = u
            else:
                v = (u < 0.7).float()
            per[m] = v.half()  # the official pickles hold float16
        labels.append(per)
    return patches, status, gts, labels


def run(agent_cls, model_cls, cfg, data, threads):
    torch.set_num_threads(threads)
    patches, status, gts, labels = data
    torch.manual_seed(10)
    student = model_cls(cfg)
    teacher = model_cls(cfg)
    randomise(student, 11)
    randomise(teacher, 12)
    teacher.eval()
    student.train()
    with torch.no_grad():
        teacher_pred = head_forward(teacher, patches[0], status)
    patches = [p.clone().requires_grad_() for p in patches]
    preds = [head_forward(student, p, status) for p in patches]
    tokens = [f"token{b}" for b in range(BATCH)]
    with tempfile.TemporaryDirectory() as aug_dir:
        for b, token in enumerate(tokens):
            per_view = [{m: labels[v][m][b].numpy() for m in METRICS} for v in range(1, VIEWS)]
            with open(os.path.join(aug_dir, f"{token}.pkl"), "wb") as f:
                pickle.dump(per_view, f)
        fake = SimpleNamespace(
            _config=cfg, metrics=METRICS, aug_vocab_pdm_score_dir=aug_dir,
            ori_vocab_pdm_score_full={t: {m: labels[0][m][b].numpy() for m in METRICS} for b, t in enumerate(tokens)})
        targets = {"ori_trajectory": gts[0].double(), "rotated_trajectories": [g.double() for g in gts[1:]]}
        features = {}
        hard = agent_cls.compute_loss(fake, features, targets, preds, tokens)
        soft = agent_cls.compute_loss_soft_teacher(fake, teacher_pred, preds[0], targets, tokens)
        refine = agent_cls.compute_loss_multi_stage(fake, features, targets, preds, tokens)
    # As the official Lightning step adds them.
    terms = {"first_ori": hard["ori"][0], "first_aug": hard["aug"][0], "soft": soft[0],
             "refine_ori": refine["ori"][0], "refine_aug": refine["aug"][0]}
    total = terms["first_ori"] + terms["first_aug"] + terms["soft"] + terms["refine_ori"] + terms["refine_aug"]
    total.backward()
    grads = {n: p.grad.detach().clone() for n, p in student.named_parameters()
             if p.grad is not None and not n.startswith("_backbone")}
    return student, teacher_pred, preds, terms, total, grads, patches


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--official-src", required=True)
    ap.add_argument("--vocab", default=str(ROOT.parent / "shared" / "vocab" / "test_8192_kmeans.npy"))
    args = ap.parse_args()
    agent_cls, model_cls = import_official(pathlib.Path(args.official_src).resolve())
    full = np.load(args.vocab)
    vocab = np.ascontiguousarray(full[np.linspace(0, len(full) - 1, VOCAB).astype(int)], dtype=np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        vocab_path = os.path.join(tmp, "vocab.npy")
        np.save(vocab_path, vocab)
        cfg = small_config(vocab_path)
        data = inputs(torch.Generator().manual_seed(13))
        # The ground truths sit near real vocabulary entries (a few metres off at most).
        patches, status, gts, labels = data
        pick = torch.Generator().manual_seed(14)
        for g in gts:
            idx = torch.randint(0, VOCAB, (BATCH,), generator=pick)
            g += torch.from_numpy(vocab)[idx][:, 4::5]
        student, teacher_pred, preds, terms, total, grads, grad_patches = run(agent_cls, model_cls, cfg, data, 1)
        *_, grads2, _ = run(agent_cls, model_cls, cfg, data, 2)
    tensors = {}
    for n, p in student.named_parameters():
        if not n.startswith("_backbone"):
            tensors[f"param.{n}"] = p.detach().numpy()
    for n, g in grads.items():
        tensors[f"grad.{n}"] = g.numpy()
    channels_last = lambda t: t.permute(0, 2, 3, 1).reshape(BATCH * ANCHORS[0] * ANCHORS[1], CHANNELS)  # noqa: E731
    for v in range(VIEWS):
        tensors[f"features.{v}"] = channels_last(patches[v]).numpy()
        tensors[f"d_features.{v}"] = channels_last(grad_patches[v].grad).numpy()
        tensors[f"ground_truth.{v}"] = gts[v].numpy()
        tensors[f"labels.{v}"] = np.stack([labels[v][m].float().numpy() for m in METRICS])
        tensors[f"top_k.{v}"] = preds[v]["refinement"][0]["indices_absolute"].numpy().astype(np.int32)
    tensors["status"] = status.numpy()
    tensors["teacher.logits"] = torch.stack([teacher_pred[h] for h in HEADS], 1).numpy()
    tensors["teacher.plan"] = teacher_pred["selected_indices"].numpy().astype(np.int32)
    for k, v in terms.items():
        tensors[f"loss.{k}"] = v.detach().reshape(1).float().numpy()
    tensors["loss.total"] = total.detach().reshape(1).float().numpy()
    self_check = {n: float((g - grads2[n]).norm() / max(g.norm(), 1e-30)) for n, g in grads.items()}
    meta = {"d_model": str(D_MODEL), "heads": str(HEADS_N), "ffn": str(FFN), "vocab": str(VOCAB),
            "top_k": str(TOP_K), "anchors": json.dumps(ANCHORS), "channels": str(CHANNELS),
            "views": str(VIEWS), "self_check": json.dumps(self_check), "torch": torch.__version__}
    out = ROOT / "tests/fixtures/training/head.safetensors"
    tensors = {k: np.ascontiguousarray(v) if v.dtype == np.int32 else np.ascontiguousarray(v, dtype=np.float32)
               for k, v in tensors.items()}
    save_safetensors(out, tensors, meta)
    print(f"wrote {out} ({out.stat().st_size} bytes); loss {total.item():.6f}; "
          f"worst self-disagreement {max(self_check.values()):.2e}")
    print({k: round(float(v), 6) for k, v in terms.items()})


if __name__ == "__main__":
    main()
