//! Attention's flash-style backward against the gradients of softmax attention written out in
//! f64 (dV = Pᵀ dO, dS = P * (dO Vᵀ - rowsum(dO * O)), dQ = scale dS K, dK = scale dSᵀ Q), on
//! awkward sizes, peaked scores, ViT-wide heads and packed QKV views.

use dsup_wgpu::kernels::attention::{AttentionBackward, AttentionBackwardIo, View};

use dsup_wgpu::{Engine, GpuTensor};

use crate::common::{assert_close, both_engines, engine, Rng};

/// Element (b, r, h, c) of a view.
fn at(v: View, b: usize, r: usize, h: usize, hd: usize, c: usize) -> usize {
    v.offset + b * v.batch_stride + r * v.stride + h * hd + c
}

struct Grads {
    o: Vec<f64>,
    dq: Vec<f64>,
    dk: Vec<f64>,
    dv: Vec<f64>,
}

/// The forward output and the three gradients, packed `[batch, rows, heads * hd]`.
fn reference(
    a: &AttentionBackward,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    d_o: &[f32],
    o_from: impl Fn(usize, usize, usize, usize) -> usize,
) -> Grads {
    let (nq, nk, heads, hd, batch) = (a.nq, a.nk, a.heads, a.head_dim, a.batch);
    let scale = 1.0 / (hd as f64).sqrt();
    let w = heads * hd;
    let mut g = Grads {
        o: vec![0.0; batch * nq * w],
        dq: vec![0.0; batch * nq * w],
        dk: vec![0.0; batch * nk * w],
        dv: vec![0.0; batch * nk * w],
    };
    for b in 0..batch {
        for h in 0..heads {
            let qv = |i: usize, c: usize| q[at(a.q, b, i, h, hd, c)] as f64;
            let kv = |j: usize, c: usize| k[at(a.k, b, j, h, hd, c)] as f64;
            let vv = |j: usize, c: usize| v[at(a.v, b, j, h, hd, c)] as f64;
            let dov = |i: usize, c: usize| d_o[o_from(b, i, h, c)] as f64;
            for i in 0..nq {
                let s: Vec<f64> = (0..nk)
                    .map(|j| scale * (0..hd).map(|c| qv(i, c) * kv(j, c)).sum::<f64>())
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let sum: f64 = s.iter().map(|x| (x - m).exp()).sum();
                let p: Vec<f64> = s.iter().map(|x| (x - m).exp() / sum).collect();
                let o: Vec<f64> = (0..hd)
                    .map(|c| (0..nk).map(|j| p[j] * vv(j, c)).sum())
                    .collect();
                let d: f64 = (0..hd).map(|c| dov(i, c) * o[c]).sum();
                for (j, &pj) in p.iter().enumerate() {
                    let dp: f64 = (0..hd).map(|c| dov(i, c) * vv(j, c)).sum();
                    let ds = pj * (dp - d);
                    for c in 0..hd {
                        g.dq[(b * nq + i) * w + h * hd + c] += scale * ds * kv(j, c);
                        g.dk[(b * nk + j) * w + h * hd + c] += scale * ds * qv(i, c);
                        g.dv[(b * nk + j) * w + h * hd + c] += pj * dov(i, c);
                    }
                }
                let at_o = (b * nq + i) * w + h * hd;
                g.o[at_o..at_o + hd].copy_from_slice(&o);
            }
        }
    }
    g
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Both streaming variants: the lanes' broadcasts (llvmpipe's tuning) and workgroup tiles (a
/// GPU's), on the same shapes.
#[test]
fn packed_operands_any_lengths() {
    for e in both_engines() {
        packed_operands_on(e);
    }
}

fn packed_operands_on(e: &Engine) {
    let mut rng = Rng::new(31);
    // (nq, nk, heads, head_dim, batch, score scale): one key, ragged lengths, the decoders'
    // 8 heads of 32, ViT-L's heads of 64, peaked softmaxes.
    for &(nq, nk, heads, hd, batch, spread) in &[
        (1, 1, 1, 4, 1, 1.0f32),
        (37, 29, 3, 8, 2, 1.0),
        (130, 67, 8, 32, 1, 4.0),
        (20, 33, 2, 64, 2, 1.0),
        // Streams of whole subgroup steps (llvmpipe then compiles the masks out).
        (48, 64, 2, 16, 1, 1.0),
        // Streams as long as the vocabulary's: a per-channel loop inside them would pass the
        // 65535 iterations llvmpipe allows one loop statement.
        (3, 8200, 1, 32, 1, 1.0),
        (8200, 3, 1, 32, 1, 1.0),
    ] {
        let a = AttentionBackward::packed(nq, nk, heads, hd, batch);
        let w = heads * hd;
        let q = rng.vec(batch * nq * w, -spread, spread);
        let k = rng.vec(batch * nk * w, -spread, spread);
        let v = rng.vec(batch * nk * w, -1.0, 1.0);
        let d_o = rng.vec(batch * nq * w, -1.0, 1.0);
        let want = reference(&a, &q, &k, &v, &d_o, |b, i, h, c| {
            (b * nq + i) * w + h * hd + c
        });
        let o = f32s(&want.o);
        let up = |name, data: &[f32]| e.upload_f32(name, data, &[data.len()]).unwrap();
        let (tq, tk, tv, to, tdo) = (
            up("q", &q),
            up("k", &k),
            up("v", &v),
            up("o", &o),
            up("dO", &d_o),
        );
        // The engine's own choice of rows per invocation, and on the short streams every
        // other the tuner may pick and an odd count that leaves the last invocation's rows
        // ragged; fresh outputs for each, so that no variant passes on another's results.
        let mut owned = AttentionBackward::candidates(e, &a.tune_shape());
        if nq.max(nk) > 1000 {
            owned.truncate(1);
        } else {
            owned.push(3);
        }
        for rows in owned {
            let nan = |name, len| up(name, &vec![f32::NAN; len]);
            let tstats = nan("stats", 2 * batch * heads * nq);
            let (tdq, tdk, tdv) = (nan("dQ", q.len()), nan("dK", k.len()), nan("dV", v.len()));
            let io = AttentionBackwardIo {
                q: &tq,
                k: &tk,
                v: &tv,
                o: &to,
                d_o: &tdo,
                stats: &tstats,
                d_q: &tdq,
                d_k: &tdk,
                d_v: &tdv,
            };
            let passes = a.build_owning(e, io, rows).unwrap();
            e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
            let what = format!(
                "attention backward {batch}x{heads}x{nq}x{nk}x{hd}, {rows} rows ({:?})",
                e.tuning().class
            );
            check(e, &what, [&tdq, &tdk, &tdv], &want, spread);
        }
    }
}

/// dQ, dK and dV against the reference, the score gradients' tolerance growing with the
/// scores' spread.
fn check(e: &Engine, what: &str, [tdq, tdk, tdv]: [&GpuTensor; 3], want: &Grads, spread: f32) {
    let tol = 2e-5 * spread * spread;
    assert_close(
        &format!("{what} dQ"),
        &e.read_f32(tdq).unwrap(),
        &f32s(&want.dq),
        tol,
        1e-3,
    );
    assert_close(
        &format!("{what} dK"),
        &e.read_f32(tdk).unwrap(),
        &f32s(&want.dk),
        tol,
        1e-3,
    );
    assert_close(
        &format!("{what} dV"),
        &e.read_f32(tdv).unwrap(),
        &f32s(&want.dv),
        2e-5,
        1e-3,
    );
}

/// Self-attention read from one packed `[rows, 3 * width]` QKV buffer (the in-projection's
/// output) and its gradient written back packed the same way, which the in-projection's weight
/// gradient then reads whole.
#[test]
fn packed_qkv_views_in_and_out() {
    let e = engine();
    let mut rng = Rng::new(32);
    let (n, heads, hd, batch) = (45, 4, 8, 2);
    let w = heads * hd;
    let row = View::rows(3 * w).batched(n * 3 * w);
    let mut a = AttentionBackward::packed(n, n, heads, hd, batch);
    a.q = row;
    a.k = row.at(w);
    a.v = row.at(2 * w);
    a.d_q = row;
    a.d_k = row.at(w);
    a.d_v = row.at(2 * w);
    let qkv = rng.vec(batch * n * 3 * w, -1.0, 1.0);
    let d_o = rng.vec(batch * n * w, -1.0, 1.0);
    let want = reference(&a, &qkv, &qkv, &qkv, &d_o, |b, i, h, c| {
        (b * n + i) * w + h * hd + c
    });
    let o = f32s(&want.o);
    let tqkv = e.upload_f32("qkv", &qkv, &[qkv.len()]).unwrap();
    let to = e.upload_f32("o", &o, &[o.len()]).unwrap();
    let tdo = e.upload_f32("dO", &d_o, &[d_o.len()]).unwrap();
    let tstats = e.tensor("stats", &[2 * batch * heads * n]).unwrap();
    let tdq = e.tensor("dQ", &[qkv.len()]).unwrap();
    let tdkv = e.tensor("dKV", &[qkv.len()]).unwrap();
    let io = AttentionBackwardIo {
        q: &tqkv,
        k: &tqkv,
        v: &tqkv,
        o: &to,
        d_o: &tdo,
        stats: &tstats,
        d_q: &tdq,
        d_k: &tdkv,
        d_v: &tdkv,
    };
    let passes = a.build(e, io).unwrap();
    e.run(&passes.iter().collect::<Vec<_>>()).unwrap();
    let (dq, dkv) = (e.read_f32(&tdq).unwrap(), e.read_f32(&tdkv).unwrap());
    let mut got = (Vec::new(), Vec::new(), Vec::new());
    for r in 0..batch * n {
        got.0.extend_from_slice(&dq[r * 3 * w..r * 3 * w + w]);
        got.1
            .extend_from_slice(&dkv[r * 3 * w + w..r * 3 * w + 2 * w]);
        got.2
            .extend_from_slice(&dkv[r * 3 * w + 2 * w..r * 3 * w + 3 * w]);
    }
    assert_close("packed dQ", &got.0, &f32s(&want.dq), 2e-5, 1e-3);
    assert_close("packed dK", &got.1, &f32s(&want.dk), 2e-5, 1e-3);
    assert_close("packed dV", &got.2, &f32s(&want.dv), 2e-5, 1e-3);
}

#[test]
fn misshaped_views_are_refused_by_name() {
    let e = engine();
    let t = e.tensor("t", &[64]).unwrap();
    let io = AttentionBackwardIo {
        q: &t,
        k: &t,
        v: &t,
        o: &t,
        d_o: &t,
        stats: &t,
        d_q: &t,
        d_k: &t,
        d_v: &t,
    };
    let wide = AttentionBackward::packed(1, 1, 1, 68, 1);
    assert!(wide
        .build(e, io)
        .err()
        .unwrap()
        .to_string()
        .contains("head width 68"));
    let long = AttentionBackward::packed(4, 5, 2, 8, 1);
    let err = long.build(e, io).err().unwrap().to_string();
    assert!(err.contains("attention backward k"), "{err}");
}
