//! The training losses and their gradients against f64 transcriptions of
//! F.binary_cross_entropy_with_logits and F.cross_entropy with probability targets (their
//! autograd gradients written out), on awkward sizes and extreme logits.

use dsup_wgpu::kernels::loss::{
    BceIo, BceLoss, LogitsView, ReduceSum, SoftCrossEntropy, SoftCrossEntropyIo, LOSS_WG,
};

use crate::common::{assert_close, engine, Rng};

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The official target: the soft label toward the teacher, then 0.5 -> 0 where asked.
fn bce_target(y: f32, teacher: Option<f32>, shift: f32, three_to_two: bool) -> f32 {
    let mut y = y;
    if let Some(t) = teacher {
        let toward = (1.0 / (1.0 + (-t).exp()) - y).clamp(-shift, shift);
        y += toward;
    }
    if three_to_two && y == 0.5 {
        0.0
    } else {
        y
    }
}

#[test]
fn bce_with_logits_gives_pytorchs_loss_and_gradient() {
    let e = engine();
    let mut rng = Rng::new(3);
    for &(count, with_teacher, three_to_two) in &[
        (1, false, false),
        (255, false, true),
        (257, true, false),
        (8192 * 2 + 5, true, true),
    ] {
        // Logits far into both tails, where the naive formula overflows.
        let logits: Vec<f32> = rng
            .vec(count, -1.0, 1.0)
            .iter()
            .map(|x| x * x * x * 40.0)
            .collect();
        let targets: Vec<f32> = (0..count)
            .map(|i| match i % 4 {
                0 => 0.0,
                1 => 0.5,
                2 => 1.0,
                _ => rng.vec(1, 0.0, 1.0)[0],
            })
            .collect();
        let teacher = rng.vec(count, -6.0, 6.0);
        let (weight, shift) = (3.0f32, 0.15f32);
        let head = BceLoss {
            count,
            weight,
            shift,
            three_to_two,
            partial_offset: 3,
            logits: LogitsView::packed(count),
            targets_offset: 0,
            accumulate: false,
        };
        let tl = e.upload_f32("logits", &logits, &[count]).unwrap();
        let ty = e.upload_f32("targets", &targets, &[count]).unwrap();
        let tt = e.upload_f32("teacher", &teacher, &[count]).unwrap();
        let tg = e.tensor("grad", &[count]).unwrap();
        let parts = 3 + head.partials();
        let tp = e.tensor("partials", &[parts]).unwrap();
        let tout = e.tensor("loss", &[2]).unwrap();
        let io = BceIo {
            logits: &tl,
            targets: &ty,
            teacher: with_teacher.then_some(&tt),
            grad: &tg,
            partials: &tp,
        };
        let sum = ReduceSum {
            len: parts,
            slot: 1,
        };
        e.run(&[
            &head.build(e, io).unwrap(),
            &sum.build(e, &tp, &tout).unwrap(),
        ])
        .unwrap();
        let mut want_loss = 0.0f64;
        let mut want_grad = Vec::with_capacity(count);
        for i in 0..count {
            let y = bce_target(
                targets[i],
                with_teacher.then_some(teacher[i]),
                shift,
                three_to_two,
            );
            let (x, y) = (logits[i] as f64, y as f64);
            // max(x, 0) - x y + log(1 + exp(-|x|)): PyTorch's stable form, in f64.
            want_loss += x.max(0.0) - x * y + (-x.abs()).exp().ln_1p();
            want_grad.push(((sigmoid(x) - y) * weight as f64 / count as f64) as f32);
        }
        want_loss *= weight as f64 / count as f64;
        let what = format!("bce count {count}");
        // Where sigmoid(x) and y nearly cancel, f32's rounding of sigmoid(x) is what is left.
        let atol = 2e-7 * weight / count as f32;
        assert_close(
            &format!("{what} grad"),
            &e.read_f32(&tg).unwrap(),
            &want_grad,
            atol,
            2e-5,
        );
        let got = e.read_f32(&tout).unwrap()[1] as f64;
        assert!(
            (got - want_loss).abs() <= 1e-5 * want_loss.abs() + 1e-7 * weight as f64,
            "{what} loss {got} against {want_loss}"
        );
    }
}

#[test]
fn soft_cross_entropy_gives_pytorchs_loss_and_gradient() {
    let e = engine();
    let mut rng = Rng::new(11);
    for &(rows, n, target_n, indexed) in &[
        (1, 1, 1, false),
        (2, 7, 7, false),
        (3, 1000, 1000, false),
        (2, 8192, 8192, false),
        (2, 256, 8192, true),
        (1, 300, 301, true),
    ] {
        let logits = rng.vec(rows * n, -8.0, 8.0);
        // -dist^2 / sigma over a vocabulary: from 0 (the nearest entry) down to -4000.
        let mut targets: Vec<f32> = rng.vec(rows * target_n, 0.0, 1.0);
        for r in 0..rows {
            let row = &mut targets[r * target_n..(r + 1) * target_n];
            for v in row.iter_mut() {
                *v = -(*v * *v * 4000.0);
            }
            let best = rng.below(target_n);
            row[best] = 0.0;
        }
        let indices: Vec<u32> = (0..rows * n).map(|_| rng.below(target_n) as u32).collect();
        let weight = 1.0f32;
        let loss = SoftCrossEntropy {
            rows,
            n,
            target_n,
            weight,
            partial_offset: 1,
            logits_offset: 0,
            logits_stride: n,
            accumulate: false,
        };
        let tl = e.upload_f32("logits", &logits, &[rows * n]).unwrap();
        let tt = e
            .upload_f32("targets", &targets, &[rows * target_n])
            .unwrap();
        let ti = e.upload_u32("indices", &indices, &[rows * n]).unwrap();
        let tg = e.tensor("grad", &[rows * n]).unwrap();
        let tp = e.tensor("partials", &[1 + rows]).unwrap();
        let tout = e.tensor("loss", &[1]).unwrap();
        let io = SoftCrossEntropyIo {
            logits: &tl,
            target_logits: &tt,
            indices: indexed.then_some(&ti),
            grad: &tg,
            partials: &tp,
        };
        let sum = ReduceSum {
            len: 1 + rows,
            slot: 0,
        };
        e.run(&[
            &loss.build(e, io).unwrap(),
            &sum.build(e, &tp, &tout).unwrap(),
        ])
        .unwrap();
        let mut want_loss = 0.0f64;
        let mut want_grad = Vec::with_capacity(rows * n);
        for r in 0..rows {
            let z: Vec<f64> = logits[r * n..(r + 1) * n]
                .iter()
                .map(|&v| v as f64)
                .collect();
            let l: Vec<f64> = (0..n)
                .map(|j| {
                    let k = if indexed {
                        indices[r * n + j] as usize
                    } else {
                        j
                    };
                    targets[r * target_n + k] as f64
                })
                .collect();
            let softmax = |v: &[f64]| {
                let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let s: f64 = v.iter().map(|x| (x - m).exp()).sum();
                v.iter().map(|x| (x - m).exp() / s).collect::<Vec<f64>>()
            };
            let (q, p) = (softmax(&z), softmax(&l));
            let psum: f64 = p.iter().sum();
            for j in 0..n {
                want_loss -= p[j] * q[j].ln() * weight as f64 / rows as f64;
                want_grad.push(((q[j] * psum - p[j]) * weight as f64 / rows as f64) as f32);
            }
        }
        let what = format!("soft ce {rows}x{n} of {target_n}");
        assert_close(
            &format!("{what} grad"),
            &e.read_f32(&tg).unwrap(),
            &want_grad,
            2e-7,
            1e-4,
        );
        let got = e.read_f32(&tout).unwrap()[0] as f64;
        assert!(
            (got - want_loss).abs() <= 1e-5 * want_loss.abs() + 1e-6,
            "{what} loss {got} against {want_loss}"
        );
    }
}

#[test]
fn the_sum_runs_in_one_fixed_order() {
    let e = engine();
    let mut rng = Rng::new(5);
    for &len in &[0, 1, LOSS_WG - 1, LOSS_WG + 1, 70_001] {
        let values = rng.vec(len.max(1), -1.0, 1.0);
        let tv = e.upload_f32("values", &values, &[len.max(1)]).unwrap();
        let tout = e.upload_f32("out", &[9.0, 9.0], &[2]).unwrap();
        let sum = ReduceSum { len, slot: 1 };
        let d = sum.build(e, &tv, &tout).unwrap();
        e.run(&[&d]).unwrap();
        let first = e.read_f32(&tout).unwrap();
        e.run(&[&d]).unwrap();
        let again = e.read_f32(&tout).unwrap();
        let want: f64 = values[..len].iter().map(|&v| v as f64).sum();
        assert_eq!(first[0], 9.0, "other slots untouched");
        assert!(
            (first[1] as f64 - want).abs() <= 1e-4,
            "len {len}: {} against {want}",
            first[1]
        );
        assert_eq!(
            first[1].to_bits(),
            again[1].to_bits(),
            "len {len}: the same bits twice"
        );
    }
}

#[test]
fn losses_refuse_mismatched_tensors() {
    let e = engine();
    let t = e.tensor("t", &[8]).unwrap();
    let head = BceLoss {
        count: 16,
        weight: 1.0,
        shift: 0.15,
        three_to_two: false,
        partial_offset: 0,
        logits: LogitsView::packed(16),
        targets_offset: 0,
        accumulate: false,
    };
    let io = BceIo {
        logits: &t,
        targets: &t,
        teacher: None,
        grad: &t,
        partials: &t,
    };
    let err = head.build(e, io).err().unwrap().to_string();
    assert!(err.contains("bce logits"), "{err}");
    let ce = SoftCrossEntropy {
        rows: 1,
        n: 4,
        target_n: 8,
        weight: 1.0,
        partial_offset: 0,
        logits_offset: 0,
        logits_stride: 4,
        accumulate: false,
    };
    let io = SoftCrossEntropyIo {
        logits: &t,
        target_logits: &t,
        indices: None,
        grad: &t,
        partials: &t,
    };
    assert!(
        ce.build(e, io).is_err(),
        "8 target logits for 4 candidates, not indexed"
    );
}

/// One head's logits read out of `[batch, heads, n]` give what the packed copy gives, for BCE
/// (teacher logits viewed alike) and for the imitation cross-entropy.
#[test]
fn losses_read_one_heads_rows_of_batched_logits() {
    use dsup_wgpu::kernels::loss::{BceIo, SoftCrossEntropyIo};
    let e = engine();
    let mut rng = Rng::new(8);
    let (batch, heads, n, h) = (3, 9, 301, 4);
    let all = rng.vec(batch * heads * n, -4.0, 4.0);
    let teacher_all = rng.vec(batch * heads * n, -4.0, 4.0);
    let pick = |v: &[f32]| -> Vec<f32> {
        (0..batch)
            .flat_map(|b| v[(b * heads + h) * n..(b * heads + h + 1) * n].to_vec())
            .collect()
    };
    let (packed, teacher_packed) = (pick(&all), pick(&teacher_all));
    let targets = rng.vec(batch * n, 0.0, 1.0);
    let up = |name: &str, v: &[f32]| e.upload_f32(name, v, &[v.len()]).unwrap();
    let (t_all, t_teacher_all, t_packed, t_teacher, t_targets) = (
        up("all", &all),
        up("teacher all", &teacher_all),
        up("packed", &packed),
        up("teacher packed", &teacher_packed),
        up("targets", &targets),
    );
    let run_bce = |logits: &dsup_wgpu::GpuTensor, teacher, view| {
        let head = BceLoss {
            count: batch * n,
            weight: 3.0,
            shift: 0.15,
            three_to_two: true,
            partial_offset: 0,
            logits: view,
            targets_offset: 0,
            accumulate: false,
        };
        let grad = e.tensor("grad", &[batch * n]).unwrap();
        let partials = e.tensor("partials", &[head.partials()]).unwrap();
        let io = BceIo {
            logits,
            targets: &t_targets,
            teacher: Some(teacher),
            grad: &grad,
            partials: &partials,
        };
        e.run(&[&head.build(e, io).unwrap()]).unwrap();
        (e.read_f32(&grad).unwrap(), e.read_f32(&partials).unwrap())
    };
    let strided = LogitsView {
        offset: h * n,
        row_len: n,
        row_stride: heads * n,
    };
    assert_eq!(
        run_bce(&t_all, &t_teacher_all, strided),
        run_bce(&t_packed, &t_teacher, LogitsView::packed(batch * n))
    );
    let target_logits = up("target logits", &rng.vec(batch * n, -30.0, 0.0));
    let run_ce = |logits: &dsup_wgpu::GpuTensor, offset, stride| {
        let ce = SoftCrossEntropy {
            rows: batch,
            n,
            target_n: n,
            weight: 1.0,
            partial_offset: 0,
            logits_offset: offset,
            logits_stride: stride,
            accumulate: false,
        };
        let grad = e.tensor("grad", &[batch * n]).unwrap();
        let partials = e.tensor("partials", &[batch]).unwrap();
        let io = SoftCrossEntropyIo {
            logits,
            target_logits: &target_logits,
            indices: None,
            grad: &grad,
            partials: &partials,
        };
        e.run(&[&ce.build(e, io).unwrap()]).unwrap();
        (e.read_f32(&grad).unwrap(), e.read_f32(&partials).unwrap())
    };
    assert_eq!(run_ce(&t_all, h * n, heads * n), run_ce(&t_packed, 0, n));
}

#[test]
fn imitation_targets_are_minus_squared_distances_over_sigma() {
    use dsup_wgpu::kernels::loss::{ImitationTargets, ImitationTargetsIo};
    let e = engine();
    let mut rng = Rng::new(9);
    let (n, batch, poses, offset) = (53, 3, 40, 64);
    let mut vocab = rng.vec(offset, 0.0, 0.0);
    vocab.extend(rng.vec(n * poses * 3, -20.0, 20.0));
    let gt = rng.vec(batch * 24, -20.0, 20.0);
    let teacher: Vec<u32> = (0..batch).map(|_| rng.below(n) as u32).collect();
    let tv = e.upload_f32("vocab", &vocab, &[vocab.len()]).unwrap();
    let tg = e.upload_f32("gt", &gt, &[gt.len()]).unwrap();
    let tt = e.upload_u32("teacher", &teacher, &[batch]).unwrap();
    let v = |j: usize, t: usize, c: usize| vocab[offset + (j * poses + 5 * t + 4) * 3 + c] as f64;
    for with_teacher in [false, true] {
        let targets = ImitationTargets {
            n,
            poses,
            batch,
            sigma: 0.5,
            shift: 1.0,
            vocab_offset: offset,
        };
        let out = e.tensor("logits", &[batch * n]).unwrap();
        let io = ImitationTargetsIo {
            vocab: &tv,
            ground_truth: &tg,
            teacher: with_teacher.then_some(&tt),
            logits: &out,
        };
        e.run(&[&targets.build(e, io).unwrap()]).unwrap();
        let mut want = vec![0.0f32; batch * n];
        for b in 0..batch {
            for j in 0..n {
                let mut sum = 0.0;
                for t in 0..8 {
                    for c in 0..3 {
                        let mut g = gt[(b * 8 + t) * 3 + c] as f64;
                        if with_teacher {
                            g += (v(teacher[b] as usize, t, c) - g).clamp(-1.0, 1.0);
                        }
                        sum += (v(j, t, c) - g).powi(2);
                    }
                }
                want[b * n + j] = (-sum / 0.5) as f32;
            }
        }
        assert_close(
            &format!("imitation targets, teacher {with_teacher}"),
            &e.read_f32(&out).unwrap(),
            &want,
            1e-3,
            1e-5,
        );
    }
}
