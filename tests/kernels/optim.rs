//! The optimiser's passes against a CPU transcription of `torch.optim.Adam`'s single-tensor
//! step and of the official EMA update, in f32 and PyTorch's order of operations.

use dsup_wgpu::kernels::optim::{ema_momentum, AdamConfig, AdamIo, AdamStep, Ema};

use crate::common::{assert_close, engine, Rng};

/// One Adam step as PyTorch computes it (lerp for the first moment, addcmul for the second,
/// the bias corrections in f64), on `[0, trained)` of the buffers.
#[allow(clippy::too_many_arguments)]
fn adam_reference(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    backbone_end: usize,
    trained_end: usize,
    config: AdamConfig,
    step: i32,
) {
    let (beta1, beta2) = config.betas;
    let bc1 = 1.0 - beta1.powi(step);
    let bc2_sqrt = (1.0 - beta2.powi(step)).sqrt() as f32;
    for i in 0..trained_end {
        let lr = if i < backbone_end {
            config.backbone_lr
        } else {
            config.lr
        };
        let step_size = (lr / bc1) as f32;
        m[i] += (1.0 - beta1) as f32 * (g[i] - m[i]);
        v[i] = v[i] * beta2 as f32 + (1.0 - beta2) as f32 * g[i] * g[i];
        let denom = v[i].sqrt() / bc2_sqrt + config.eps as f32;
        p[i] -= step_size * (m[i] / denom);
    }
}

#[test]
fn adam_steps_match_pytorchs_arithmetic_in_both_groups_and_leave_frozen_tensors() {
    let e = engine();
    let mut rng = Rng::new(41);
    for &(len, backbone_end, trained_end) in &[
        (4, 0, 4),
        (4, 4, 4),
        (192, 64, 128),
        (1028, 516, 1024),
        (4096, 0, 0),
    ] {
        let mut p = rng.vec(len, -2.0, 2.0);
        let mut m = vec![0.0f32; len];
        let mut v = vec![0.0f32; len];
        let tp = e.upload_f32("p", &p, &[len]).unwrap();
        let tm = e.tensor("m", &[len]).unwrap();
        let tv = e.tensor("v", &[len]).unwrap();
        let config = AdamConfig {
            lr: 7.5e-5,
            backbone_lr: 7.5e-6,
            ..AdamConfig::new(7.5e-5)
        };
        let before = p.clone();
        for step in 1..=4 {
            // Gradients of every scale, exact zeros included (their moments still decay).
            let scale = [1e-6, 1.0, 30.0, 0.0][step as usize - 1];
            let g: Vec<f32> = rng.vec(len, -1.0, 1.0).iter().map(|x| x * scale).collect();
            let tg = e.upload_f32("g", &g, &[len]).unwrap();
            let adam = AdamStep {
                backbone_end,
                trained_end,
                config,
                step,
            };
            let io = AdamIo {
                params: &tp,
                grads: &tg,
                moment1: &tm,
                moment2: &tv,
            };
            e.run(&[&adam.build(e, io).unwrap()]).unwrap();
            adam_reference(
                &mut p,
                &g,
                &mut m,
                &mut v,
                backbone_end,
                trained_end,
                config,
                step as i32,
            );
            let what = format!("adam len {len} step {step}");
            assert_close(
                &format!("{what} m"),
                &e.read_f32(&tm).unwrap(),
                &m,
                1e-30,
                1e-6,
            );
            assert_close(
                &format!("{what} v"),
                &e.read_f32(&tv).unwrap(),
                &v,
                1e-30,
                1e-6,
            );
            // The update is tiny beside the parameter: compare the change itself.
            let got = e.read_f32(&tp).unwrap();
            let got_delta: Vec<f32> = got.iter().zip(&before).map(|(a, b)| a - b).collect();
            let want_delta: Vec<f32> = p.iter().zip(&before).map(|(a, b)| a - b).collect();
            assert_close(
                &format!("{what} update"),
                &got_delta,
                &want_delta,
                1e-9,
                1e-3,
            );
            assert_eq!(
                &got[trained_end..],
                &before[trained_end..],
                "{what}: frozen tail"
            );
        }
        // The backbone's steps are its learning rate's: a tenth of the others' at the first step.
        if backbone_end > 0 && trained_end > backbone_end {
            let delta = |i: usize| (p[i] - before[i]).abs();
            let backbone: f32 = (0..backbone_end).map(delta).sum::<f32>() / backbone_end as f32;
            let head: f32 = (backbone_end..trained_end).map(delta).sum::<f32>()
                / (trained_end - backbone_end) as f32;
            assert!(backbone < head / 5.0, "backbone {backbone} head {head}");
        }
    }
}

#[test]
fn adam_refuses_unaligned_spans_and_step_zero() {
    let e = engine();
    let t = e.tensor("t", &[16]).unwrap();
    let io = AdamIo {
        params: &t,
        grads: &t,
        moment1: &t,
        moment2: &t,
    };
    let step = |backbone_end, trained_end, step| AdamStep {
        backbone_end,
        trained_end,
        config: AdamConfig::new(1e-3),
        step,
    };
    assert!(step(2, 8, 1).build(e, io).is_err());
    assert!(step(8, 4, 1).build(e, io).is_err());
    assert!(step(0, 8, 0).build(e, io).is_err());
    let err = step(0, 32, 1).build(e, io).err().unwrap().to_string();
    assert!(err.contains("adam params"), "{err}");
}

#[test]
fn ema_follows_the_official_update() {
    let e = engine();
    let mut rng = Rng::new(7);
    // (start, len, momentum): a span inside the page too (a ResNet teacher's statistics).
    for &(start, len, momentum) in &[(0, 4, 0.0), (8, 260, 0.992), (0, 1024, 0.998), (4, 64, 1.0)] {
        let teacher = rng.vec(start + len + 8, -3.0, 3.0);
        let student = rng.vec(start + len + 8, -3.0, 3.0);
        let tt = e.upload_f32("teacher", &teacher, &[teacher.len()]).unwrap();
        let ts = e.upload_f32("student", &student, &[student.len()]).unwrap();
        let ema = Ema {
            start,
            len,
            momentum,
        };
        e.run(&[&ema.build(e, &tt, &ts).unwrap()]).unwrap();
        let all = e.read_f32(&tt).unwrap();
        assert_eq!(
            &all[..start],
            &teacher[..start],
            "before the span: untouched"
        );
        let got = &all[start..];
        let (teacher, student) = (&teacher[start..], &student[start..]);
        let (m, a) = (momentum as f32, (1.0 - momentum) as f32);
        let want: Vec<f32> = (0..len).map(|i| teacher[i] * m + student[i] * a).collect();
        assert_close(&format!("ema {momentum}"), &got[..len], &want, 1e-7, 1e-6);
        assert_eq!(&got[len..], &teacher[len..], "past the span: untouched");
        if momentum == 0.0 {
            assert_eq!(
                &got[..len],
                &student[..len],
                "momentum 0 copies the student"
            );
        }
    }
    let t = e.tensor("t", &[8]).unwrap();
    assert!(Ema {
        start: 0,
        len: 6,
        momentum: 0.5
    }
    .build(e, &t, &t)
    .is_err());
    assert!(Ema {
        start: 0,
        len: 8,
        momentum: 1.5
    }
    .build(e, &t, &t)
    .is_err());
}

#[test]
fn ema_momentum_follows_the_official_schedule() {
    let resnet: Vec<f64> = (0..8).map(|epoch| ema_momentum(epoch, true)).collect();
    assert_eq!(resnet[..3], [0.0, 0.0, 0.0]);
    // The official expressions' f64 values, not the decimals they stand for.
    assert_eq!(resnet[3], 0.992);
    assert_eq!(resnet[4], 0.992 + 0.002);
    assert_eq!(resnet[5], 0.992 + 2.0 * 0.002);
    assert_eq!(resnet[6..], [0.998, 0.998]);
    let other: Vec<f64> = (0..5).map(|epoch| ema_momentum(epoch, false)).collect();
    assert_eq!(
        other,
        [0.992, 0.992 + 0.002, 0.992 + 2.0 * 0.002, 0.998, 0.998]
    );
}
