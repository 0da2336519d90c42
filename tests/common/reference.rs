//! CPU references and test helpers that need no GPU, shared by the native kernel tests
//! (tests/kernels) and the browser tests (web/tests/browser.rs includes this file by path).
#![allow(dead_code)]

use dsup_wgpu::kernels::attention::Attention;
use dsup_wgpu::kernels::matmul::{BLayout, Matmul};

/// SplitMix64: small, seeded, and identical on every platform.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
}

/// Asserts `|got - want| <= atol + rtol * |want|` everywhere; equal infinities match, and NaN
/// matches only NaN. On failure reports the worst element and how many failed.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst: Option<(usize, f32)> = None;
    let mut failures = 0usize;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let ok = if w.is_nan() || g.is_nan() {
            w.is_nan() && g.is_nan()
        } else if w.is_infinite() || g.is_infinite() {
            g == w
        } else {
            (g - w).abs() <= atol + rtol * w.abs()
        };
        if !ok {
            failures += 1;
            let excess = if (g - w).is_finite() {
                (g - w).abs() - (atol + rtol * w.abs())
            } else {
                f32::INFINITY
            };
            if worst.is_none_or(|(_, e)| excess > e) {
                worst = Some((i, excess));
            }
        }
    }
    if let Some((i, _)) = worst {
        panic!(
            "{what}: {failures} of {} elements outside atol={atol} rtol={rtol}; worst at {i}: got {} want {}",
            got.len(),
            got[i],
            want[i]
        );
    }
}

/// Exact softmax attention in f64 over the row-major views of `a`.
pub fn attention(a: &Attention, q: &[f32], k: &[f32], v: &[f32]) -> Vec<f32> {
    let (qv, kv, vv) = (a.q, a.k, a.v);
    let width = a.heads * a.head_dim;
    let mut out = vec![0.0f32; a.batch * a.nq * width];
    let scale = 1.0 / (a.head_dim as f64).sqrt();
    for b in 0..a.batch {
        for h in 0..a.heads {
            for i in 0..a.nq {
                let qrow = qv.offset + b * qv.batch_stride + i * qv.stride + h * a.head_dim;
                let scores: Vec<f64> = (0..a.nk)
                    .map(|j| {
                        let krow = kv.offset + b * kv.batch_stride + j * kv.stride + h * a.head_dim;
                        (0..a.head_dim)
                            .map(|d| f64::from(q[qrow + d]) * f64::from(k[krow + d]))
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                let mx = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let w: Vec<f64> = scores.iter().map(|s| (s - mx).exp()).collect();
                let total: f64 = w.iter().sum();
                for d in 0..a.head_dim {
                    let acc: f64 = (0..a.nk)
                        .map(|j| {
                            w[j] * f64::from(
                                v[vv.offset
                                    + b * vv.batch_stride
                                    + j * vv.stride
                                    + h * a.head_dim
                                    + d],
                            )
                        })
                        .sum();
                    out[(b * a.nq + i) * width + h * a.head_dim + d] = (acc / total) as f32;
                }
            }
        }
    }
    out
}

/// f64 reference of `A·B(ᵀ) + bias`, ReLU, over strided views.
pub fn matmul(p: &Matmul, a: &[f32], b: &[f32], bias: Option<&[f32]>, c: &mut [f32]) {
    for z in 0..p.batch {
        for m in 0..p.m {
            for n in 0..p.n {
                let mut acc = 0.0f64;
                for k in 0..p.k {
                    let av = a[p.a_offset + z * p.a_batch + m * p.a_stride + k];
                    let bv = match p.b_layout {
                        BLayout::Transposed => b[z * p.b_batch + n * p.k + k],
                        BLayout::RowMajor => b[z * p.b_batch + k * p.n + n],
                    };
                    acc += f64::from(av) * f64::from(bv);
                }
                let mut v = acc as f32 + bias.map_or(0.0, |b| b[n]);
                if p.relu {
                    v = v.max(0.0);
                }
                if p.gelu {
                    v = gelu(f64::from(v)) as f32;
                }
                c[p.c_offset + z * p.c_batch + m * p.c_stride + n] = v;
            }
        }
    }
}

/// erfc in f64: the Maclaurin series of erf below 3, a continued fraction above.
pub fn erfc(z: f64) -> f64 {
    if z < 0.0 {
        return 2.0 - erfc(-z);
    }
    if z < 3.0 {
        let (mut term, mut sum) = (z, z);
        for n in 1..200 {
            term *= -z * z / n as f64;
            sum += term / (2 * n + 1) as f64;
        }
        return 1.0 - 2.0 / std::f64::consts::PI.sqrt() * sum;
    }
    let mut frac = z;
    for n in (1..80).rev() {
        frac = z + (n as f64 / 2.0) / frac;
    }
    (-z * z).exp() / std::f64::consts::PI.sqrt() / frac
}

/// PyTorch's exact GELU.
pub fn gelu(x: f64) -> f64 {
    0.5 * x * erfc(-x / std::f64::consts::SQRT_2)
}

/// Stable sort by value descending, NaN last, -0 == +0; ties keep index order.
pub fn top_k(v: &[f32], k: usize) -> Vec<u32> {
    let mut idx: Vec<u32> = (0..v.len() as u32).collect();
    idx.sort_by(|&a, &b| {
        let (x, y) = (v[a as usize], v[b as usize]);
        match (x.is_nan(), y.is_nan()) {
            (true, true) => std::cmp::Ordering::Equal,
            (true, false) => std::cmp::Ordering::Greater,
            (false, true) => std::cmp::Ordering::Less,
            _ => y.partial_cmp(&x).unwrap(),
        }
    });
    idx.truncate(k);
    idx
}
