//! Kernel benchmarks at DriveSuprim's real shapes. Time is GPU time from timestamp queries when
//! the adapter has them (wall clock around submit + wait otherwise); throughput is reported as
//! FLOP/s (criterion prints it as "elem/s") or elements/s.

use std::time::{Duration, Instant};

use criterion::{
    criterion_group, criterion_main, BenchmarkId, Criterion, SamplingMode, Throughput,
};
use dsup_wgpu::gpu::{encode, Dispatch, Profiler};
use dsup_wgpu::kernels::attention::{Attention, AttentionIo, View};
use dsup_wgpu::kernels::conv2d::{Conv2d, ConvIo};
use dsup_wgpu::kernels::layernorm::{LayerNorm, LayerNormIo};
use dsup_wgpu::kernels::matmul::{BLayout, Matmul, MatmulIo, Staging, Tiles};
use dsup_wgpu::kernels::scoring::{Score, ScoreIo};
use dsup_wgpu::kernels::topk::{SplitScratch, TopK, TopKIo};
use dsup_wgpu::model::ScoreWeights;
use dsup_wgpu::{Engine, EngineOptions, GpuTensor, Precision, Size};

fn engine() -> Engine {
    let e = Engine::new(&EngineOptions::default()).expect("a wgpu adapter");
    eprintln!(
        "adapter: {} (timestamps: {})",
        e.adapter_description(),
        e.has_timestamps()
    );
    e
}

fn filled(e: &Engine, n: usize, seed: u32) -> GpuTensor {
    let v: Vec<f32> = (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32
                / (1u32 << 24) as f32
                - 0.5
        })
        .collect();
    e.upload_f32("bench", &v, &[n]).expect("upload")
}

/// GPU time of `iters` back-to-back runs of the dispatches `ds`, in order.
fn time(e: &Engine, ds: &[&Dispatch], iters: u64) -> Duration {
    let n = iters as u32 * ds.len() as u32;
    if let Some(mut prof) = Profiler::new(e, n) {
        let mut enc = e.device().create_command_encoder(&Default::default());
        let all = (0..iters).flat_map(|_| ds.iter().copied());
        encode(e, &mut enc, all, Some(&mut prof)).expect("encode");
        e.queue().submit([enc.finish()]);
        let t = prof.finish(e).expect("timestamps");
        Duration::from_nanos(t.iter().map(|t| t.nanos).sum::<f64>() as u64)
    } else {
        let start = Instant::now();
        let all: Vec<&Dispatch> = (0..iters).flat_map(|_| ds.iter().copied()).collect();
        e.run(&all).expect("run");
        start.elapsed()
    }
}

/// The adapter's f32 peak in GFLOP/s, given from outside: `DSUP_PEAK_GFLOPS` (a GPU's data
/// sheet figure), or for lavapipe `DSUP_CPU_PEAK_GFLOPS`, the CPU's practical peak measured
/// by `tools/cpu_peak.py` (numpy / OpenBLAS sgemm on the same cores).
fn adapter_peak() -> Option<(f64, &'static str)> {
    let read = |var| std::env::var(var).ok()?.parse::<f64>().ok();
    read("DSUP_PEAK_GFLOPS")
        .map(|p| (p, "adapter's"))
        .or_else(|| read("DSUP_CPU_PEAK_GFLOPS").map(|p| (p, "CPU's sgemm")))
}

fn bench_one(c: &mut Criterion, group: &str, id: &str, e: &Engine, d: &Dispatch, work: u64) {
    bench_sequence(c, group, id, e, &[d], work)
}

/// [`bench_one`] for work that takes several dispatches (a split top-k).
fn bench_sequence(
    c: &mut Criterion,
    group: &str,
    id: &str,
    e: &Engine,
    ds: &[&Dispatch],
    work: u64,
) {
    // Warm-up outside the measurement: the first dispatch JIT-compiles on lavapipe.
    let once = time(e, ds, 1);
    let second = time(e, ds, 1);
    let rate = work as f64 / second.as_secs_f64() / 1e9;
    let flops: f64 = ds.iter().map(|d| d.flops()).sum();
    // Only arithmetic kernels: top-k, scoring and LayerNorm are bound by memory, not FLOPs.
    let share = match (adapter_peak(), flops > 1e8) {
        (Some((peak, whose)), true) => format!(
            ", {:.1}% of the {whose} {peak} GFLOP/s",
            100.0 * rate / peak
        ),
        _ => String::new(),
    };
    eprintln!(
        "{group}/{id}: first run {:.2} ms (JIT included), second {:.2} ms, {rate:.2} G/s{share}",
        once.as_secs_f64() * 1e3,
        second.as_secs_f64() * 1e3,
    );
    let mut g = c.benchmark_group(group);
    // Flat sampling: ten samples of equal iteration counts, so a kernel that takes seconds on a
    // software adapter costs ten runs rather than fifty-five.
    g.sample_size(10)
        .sampling_mode(SamplingMode::Flat)
        .warm_up_time(Duration::from_millis(200))
        .measurement_time(Duration::from_secs(3))
        .throughput(Throughput::Elements(work));
    g.bench_function(BenchmarkId::from_parameter(id), |b| {
        b.iter_custom(|iters| time(e, ds, iters))
    });
    g.finish();
}

fn linear(c: &mut Criterion) {
    let e = engine();
    let (m, k, n) = (8192, 256, 1024);
    let a = filled(&e, m * k, 1);
    let w = filled(&e, n * k, 2);
    let bias = filled(&e, n, 3);
    let out = e.tensor("c", &[m, n]).expect("alloc");
    // The model's path: B = Wᵀ as [K, N], both operands through texture mirrors.
    let wt = filled(&e, k * n, 4);
    let tile = |tm, tn| Tiles {
        tm,
        tn,
        wg_x: 8,
        wg_y: 4,
    };
    for (name, t) in [
        ("texture_default", None),
        ("texture_16x8", Some(tile(16, 8))),
        ("texture_8x8", Some(tile(8, 8))),
    ] {
        let mut p = Matmul::new(m, n, k).b_layout(BLayout::RowMajor).relu(true);
        p.tiles = t;
        let io = MatmulIo::new(&a, &wt, &out).bias(Some(&bias));
        let d = p.build(&e, io).expect("build");
        bench_one(c, "linear_8192x256to1024", name, &e, &d, p.flops() as u64);
    }
    // The GPU class's workgroup-memory kernel at the GPU policy's tiles, in f32 and with f16
    // arithmetic on f16 weights (where the device has SHADER_F16).
    let gpu_tiles = Tiles {
        tm: 8,
        tn: 8,
        wg_x: 16,
        wg_y: 16,
    };
    let data: Vec<f32> = e.read_f32(&wt).expect("read back");
    for (name, f16) in [("staged_f32", false), ("staged_f16", true)] {
        if f16 && !e.features().contains(wgpu::Features::SHADER_F16) {
            continue;
        }
        let precision = if f16 {
            Precision::F16Arithmetic
        } else {
            Precision::F32
        };
        let weights = e
            .upload_weights("w", &data, &[k, n], precision)
            .expect("weights");
        let staging = Staging::Workgroup {
            bk4: Staging::depth_for(gpu_tiles),
            f16,
        };
        let p = Matmul::new(m, n, k)
            .b_layout(BLayout::RowMajor)
            .relu(true)
            .with_tiles(gpu_tiles)
            .with_staging(staging);
        let d = p
            .build(&e, MatmulIo::new(&a, &weights, &out).bias(Some(&bias)))
            .expect("build");
        bench_one(c, "linear_8192x256to1024", name, &e, &d, p.flops() as u64);
    }
    // PyTorch's [N, K] weight read from storage buffers, for comparison.
    let p = Matmul::new(m, n, k).relu(true);
    let d = p
        .build(&e, MatmulIo::new(&a, &w, &out).bias(Some(&bias)))
        .expect("build");
    bench_one(
        c,
        "linear_8192x256to1024",
        "storage_a_wt",
        &e,
        &d,
        p.flops() as u64,
    );
}

fn conv(c: &mut Criterion) {
    let e = engine();
    // ResNet34 layer3 at a 512x2048 input: 32x128 pixels, 256 -> 256 channels, 3x3, with the
    // block's residual and ReLU.
    let cv = Conv2d {
        batch: 1,
        input: Size::new(128, 32),
        in_c: 256,
        out_c: 256,
        kernel: 3,
        stride: 1,
        pad: 1,
        relu: true,
        tiles: None,
        staging: Default::default(),
    };
    let x = filled(&e, 32 * 128 * 256, 1);
    let w = filled(&e, cv.weight_len(), 2);
    let b = filled(&e, 256, 3);
    let r = filled(&e, 32 * 128 * 256, 4);
    let out = e.tensor("o", &cv.output_shape()).expect("alloc");
    let io = ConvIo {
        input: &x,
        weight: &w,
        bias: &b,
        residual: Some(&r),
        output: &out,
    };
    let d = cv.build(&e, io).expect("build");
    bench_one(
        c,
        "conv3x3_layer3_32x128x256",
        "default",
        &e,
        &d,
        cv.flops() as u64,
    );
}

fn attention(c: &mut Criterion) {
    let e = engine();
    let n = 8192;
    let qkv = filled(&e, n * 768, 1);
    let out = e.tensor("o", &[n, 256]).expect("alloc");
    let base = View::rows(768);
    let a = Attention::new(n, n, 8, 32).views(base, base.at(256), base.at(512), View::rows(256));
    let io = AttentionIo {
        q: &qkv,
        k: &qkv,
        v: &qkv,
        o: &out,
    };
    let d = a.build(&e, io).expect("build");
    bench_one(
        c,
        "attention_self_8192x8192x8x32",
        "default",
        &e,
        &d,
        a.flops() as u64,
    );
    let mem = filled(&e, 1024 * 512, 2);
    let q = filled(&e, n * 256, 3);
    let kv = View::rows(512);
    let a = Attention::new(n, 1024, 8, 32).views(View::rows(256), kv, kv.at(256), View::rows(256));
    let io = AttentionIo {
        q: &q,
        k: &mem,
        v: &mem,
        o: &out,
    };
    let d = a.build(&e, io).expect("build");
    bench_one(
        c,
        "attention_cross_8192x1024x8x32",
        "default",
        &e,
        &d,
        a.flops() as u64,
    );
}

fn small_kernels(c: &mut Criterion) {
    let e = engine();
    let n = 8192;
    let scores = filled(&e, n, 1);
    let idx = e.tensor("i", &[256]).expect("alloc");
    let vals = e.tensor("v", &[256]).expect("alloc");
    let top = TopK {
        n,
        k: 256,
        batch: 1,
        in_batch: n,
    };
    let io = TopKIo {
        values: &scores,
        indices: &idx,
        top_values: &vals,
    };
    let d = top.build(&e, io).expect("build");
    bench_one(c, "topk_256_of_8192", "one_workgroup", &e, &d, n as u64);
    let parts = top.parts();
    let part_idx = e.tensor("part i", &[parts * 256]).expect("alloc");
    let part_val = e.tensor("part v", &[parts * 256]).expect("alloc");
    let scratch = SplitScratch {
        indices: &part_idx,
        values: &part_val,
    };
    let [first, merge] = top.build_split(&e, io, scratch).expect("build");
    let id = format!("split_{parts}_parts");
    bench_sequence(c, "topk_256_of_8192", &id, &e, &[&first, &merge], n as u64);

    let logits = filled(&e, 9 * n, 2);
    let out = e.tensor("s", &[n]).expect("alloc");
    let scoring = Score {
        n,
        batch: 1,
        in_batch: 9 * n,
        out_batch: n,
        coefficients: ScoreWeights::default().coefficients(),
        stable: false,
    };
    let io = ScoreIo {
        logits: &logits,
        scores: &out,
    };
    let d = scoring.build(&e, io).expect("build");
    let id = format!("{}_workgroups", scoring.parts());
    bench_one(c, "scoring_8192", &id, &e, &d, n as u64);

    let x = filled(&e, n * 256, 3);
    let y = filled(&e, n * 256, 4);
    let g = filled(&e, 256, 5);
    let o = e.tensor("o", &[n, 256]).expect("alloc");
    let io = LayerNormIo {
        x: &x,
        y: Some(&y),
        gamma: &g,
        beta: &g,
        out: &o,
    };
    let d = LayerNorm::new(n, 256, 1e-5).build(&e, io).expect("build");
    bench_one(
        c,
        "layernorm_residual_8192x256",
        "elements",
        &e,
        &d,
        (n * 256) as u64,
    );
}

criterion_group!(benches, linear, conv, attention, small_kernels);
criterion_main!(benches);
