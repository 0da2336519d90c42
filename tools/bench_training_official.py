#!/usr/bin/env python3
"""The official training step, timed on the CPU: the peer of `cargo run --release --example
train_step` (docs/src/internals/performance.md). The official DriveSuprimModel (student and EMA
teacher, R34 from timm at the official sizes), the official agent's loss methods, torch's Adam
with the official parameter groups and the official EMA update (SSLMetaArch.update_teacher),
from a scratch checkout of the official repository (never copied here), on random inputs and
labels: the teacher's forward of the original view, the student's four views, the five loss
terms, backward, Adam, EMA.

    PYTHONPATH=DEPS /usr/bin/python3 tools/bench_training_official.py --official-src OFFICIAL \
        [--batch 1] [--steps 3] [--size 2048x512] [--threads 2]

(DEPS and OFFICIAL as for tools/make_head_golden.py.) Prints seconds per step after the first and
the process's peak resident memory.
"""
import argparse
import os
import pathlib
import pickle
import resource
import sys
import tempfile
import time
from types import SimpleNamespace

import numpy as np
import torch

TOOLS = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))
from bench_official import official_config  # noqa: E402
from make_head_golden import METRICS, import_official  # noqa: E402

ROOT = TOOLS.parent
VIEWS = 4


def config(vocab_path, width, height):
    """The official R34 training configuration (drivesuprim_agent_r34.yaml and the agent's loss
    settings), at `width` x `height`."""
    cfg = official_config("resnet34", width, height, vocab_path)
    cfg.training = True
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
    cfg.lr_mult_backbone = 1.0
    return cfg


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--official-src", required=True)
    ap.add_argument("--vocab", default=str(ROOT.parent / "shared" / "vocab" / "test_8192_kmeans.npy"))
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--size", default="2048x512")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args()
    width, height = map(int, args.size.split("x"))
    agent_cls, model_cls = import_official(pathlib.Path(args.official_src).resolve())
    sys.modules.pop("navsim.agents.drivesuprim.ssl_meta_arch", None)
    from navsim.agents.drivesuprim.ssl_meta_arch import SSLMetaArch

    torch.set_num_threads(args.threads)
    cfg = config(args.vocab, width, height)
    n, b = cfg.vocab_size, args.batch
    torch.manual_seed(0)
    student, teacher = model_cls(cfg), model_cls(cfg)
    teacher.eval()
    student.train()
    gen = torch.Generator().manual_seed(1)
    images = [torch.rand((b, 3, height, width), generator=gen) for _ in range(VIEWS)]
    status = torch.rand((b, 8), generator=gen)
    vocab = torch.from_numpy(np.load(args.vocab))
    gts = [vocab[torch.randint(0, n, (b,), generator=gen)][:, 4::5].double() for _ in range(VIEWS)]
    labels = [{m: (torch.rand((b, n), generator=gen) < 0.7).half() for m in METRICS} for _ in range(VIEWS)]
    tokens = [f"token{i}" for i in range(b)]
    feats = lambda img: {"camera_feature": [img, img], "status_feature": [status, status]}  # noqa: E731
    times = []
    with tempfile.TemporaryDirectory() as aug_dir:
        for i, token in enumerate(tokens):
            with open(os.path.join(aug_dir, f"{token}.pkl"), "wb") as f:
                pickle.dump([{m: labels[v][m][i].numpy() for m in METRICS} for v in range(1, VIEWS)], f)
        agent = SimpleNamespace(
            _config=cfg, metrics=METRICS, aug_vocab_pdm_score_dir=aug_dir,
            ori_vocab_pdm_score_full={t: {m: labels[0][m][i].numpy() for m in METRICS} for i, t in enumerate(tokens)},
            model=SimpleNamespace(student=SimpleNamespace(model=student)), _lr=7.5e-5, backbone_wd=0.0)
        targets = {"ori_trajectory": gts[0], "rotated_trajectories": gts[1:]}
        optimizer = agent_cls.get_optimizers(agent)
        ema = SimpleNamespace(student={"model": student}, teacher={"model": teacher}, cfg=cfg)
        for step in range(args.steps):
            t = time.time()
            with torch.no_grad():
                teacher_pred = teacher(feats(images[0]))
            preds = student.forward_features_list([feats(img) for img in images])
            hard = agent_cls.compute_loss(agent, {}, targets, preds, tokens)
            soft = agent_cls.compute_loss_soft_teacher(agent, teacher_pred, preds[0], targets, tokens)
            refine = agent_cls.compute_loss_multi_stage(agent, {}, targets, preds, tokens)
            total = hard["ori"][0] + hard["aug"][0] + soft[0] + refine["ori"][0] + refine["aug"][0]
            optimizer.zero_grad()
            total.backward()
            optimizer.step()
            SSLMetaArch.update_teacher(ema, 0.992)
            times.append(time.time() - t)
            print(f"step {step + 1}: {times[-1]:.2f} s, loss {total.item():.4f}", flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    later = sorted(times[1:]) or times
    print(f"official step, R34 {width}x{height}, batch {b}, torch {torch.__version__}, {args.threads} threads: "
          f"median {later[len(later) // 2]:.2f} s per step after the first; peak RSS {peak:.2f} GiB")


if __name__ == "__main__":
    main()
