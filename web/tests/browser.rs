//! Kernels and the demo model on the browser's WebGPU adapter (headless Chromium through
//! `wasm-bindgen-test-runner`; see tools/test_web.sh): each kernel against a CPU reference on
//! awkward shapes, and the demo model's plans on the sample frames against the native build's.
#![cfg(target_arch = "wasm32")]

use dsup_wgpu::kernels::attention::{Attention, AttentionIo, View};
use dsup_wgpu::kernels::matmul::{BLayout, Matmul, MatmulIo};
use dsup_wgpu::kernels::topk::{SplitScratch, TopK, TopKIo};
use dsup_wgpu::{Engine, GpuTensor};
use dsup_wgpu_web::{browser_engine, WebPlanner, DEMO_WEIGHTS};
use wasm_bindgen::prelude::*;
use wasm_bindgen_test::*;

wasm_bindgen_test_configure!(run_in_browser);

// The CPU references (and generator, tolerance check) of the native kernel tests.
#[path = "../../tests/common/reference.rs"]
mod reference;

use reference::{assert_close, Rng};

#[wasm_bindgen(module = "/decode.js")]
extern "C" {
    #[wasm_bindgen(js_name = decodeRgba)]
    async fn decode_rgba(bytes: &[u8]) -> JsValue;
}

async fn engine() -> Engine {
    browser_engine().await.expect("a WebGPU adapter").0
}

async fn read(e: &Engine, t: &GpuTensor) -> Vec<f32> {
    e.read_f32_async(t).await.expect("readback")
}

#[wasm_bindgen_test]
async fn matmul_matches_the_cpu_on_awkward_shapes() {
    let e = engine().await;
    let shapes = [
        (1, 1, 1),
        (3, 5, 7),
        (33, 17, 64),
        (129, 31, 100),
        (5, 300, 257),
    ];
    for (i, &(m, n, k)) in shapes.iter().enumerate() {
        for layout in [BLayout::Transposed, BLayout::RowMajor] {
            let mut rng = Rng::new(0x9E37_79B9 + i as u64);
            let a = rng.vec(m * k, -1.0, 1.0);
            let b = rng.vec(n * k, -1.0, 1.0);
            let bias = rng.vec(n, -1.0, 1.0);
            let ta = e.upload_f32("a", &a, &[a.len()]).unwrap();
            let tb = e.upload_f32("b", &b, &[b.len()]).unwrap();
            let tbias = e.upload_f32("bias", &bias, &[n]).unwrap();
            let tc = e.tensor("c", &[m * n]).unwrap();
            let p = Matmul::new(m, n, k).b_layout(layout).relu(true);
            let d = p
                .build(&e, MatmulIo::new(&ta, &tb, &tc).bias(Some(&tbias)))
                .unwrap();
            e.run(&[&d]).unwrap();
            let got = read(&e, &tc).await;
            let mut want = vec![0.0f32; m * n];
            reference::matmul(&p, &a, &b, Some(&bias), &mut want);
            assert_close(
                &format!("{p:?}"),
                &got,
                &want,
                1e-5 * (k as f32).sqrt(),
                1e-5,
            );
        }
    }
}

#[wasm_bindgen_test]
async fn attention_matches_the_cpu() {
    let e = engine().await;
    for (i, &(nq, nk, heads, dim)) in [(19, 23, 3, 8), (41, 77, 8, 32), (64, 64, 8, 4)]
        .iter()
        .enumerate()
    {
        let mut rng = Rng::new(77 + i as u64);
        let width = heads * dim;
        let q = rng.vec(nq * width, -1.0, 1.0);
        let kv = rng.vec(nk * 2 * width, -1.0, 1.0);
        let tq = e.upload_f32("q", &q, &[q.len()]).unwrap();
        let tkv = e.upload_f32("kv", &kv, &[kv.len()]).unwrap();
        let to = e.tensor("o", &[nq * width]).unwrap();
        let kview = View::rows(2 * width).batched(nk * 2 * width);
        let a = Attention::new(nq, nk, heads, dim).views(
            View::rows(width).batched(nq * width),
            kview,
            kview.at(width),
            View::rows(width).batched(nq * width),
        );
        let io = AttentionIo {
            q: &tq,
            k: &tkv,
            v: &tkv,
            o: &to,
        };
        e.run(&[&a.build(&e, io).unwrap()]).unwrap();
        let got = read(&e, &to).await;
        let want = reference::attention(&a, &q, &kv, &kv);
        assert_close(&format!("{a:?}"), &got, &want, 2e-5, 1e-4);
    }
}

#[wasm_bindgen_test]
async fn top_k_whole_and_split_match_the_sort() {
    let e = engine().await;
    for (i, &(n, k)) in [(1000, 64), (8192, 256), (4099, 17)].iter().enumerate() {
        let mut rng = Rng::new(5 + i as u64);
        // Coarse values, so that ties are common.
        let v: Vec<f32> = (0..n).map(|_| (rng.uniform(0.0, 50.0)).floor()).collect();
        let tv = e.upload_f32("v", &v, &[n]).unwrap();
        let ti = e.tensor("i", &[k]).unwrap();
        let to = e.tensor("o", &[k]).unwrap();
        let top = TopK {
            n,
            k,
            batch: 1,
            in_batch: n,
        };
        let io = TopKIo {
            values: &tv,
            indices: &ti,
            top_values: &to,
        };
        let want = reference::top_k(&v, k);
        e.run(&[&top.build(&e, io).unwrap()]).unwrap();
        let whole = e.read_u32_async(&ti).await.unwrap();
        assert_eq!(whole, want, "one workgroup, n {n} k {k}");
        let parts = top.parts();
        let si = e.tensor("split i", &[parts * k]).unwrap();
        let sv = e.tensor("split v", &[parts * k]).unwrap();
        let scratch = SplitScratch {
            indices: &si,
            values: &sv,
        };
        let [a, b] = top.build_split(&e, io, scratch).unwrap();
        e.run(&[&a, &b]).unwrap();
        let split = e.read_u32_async(&ti).await.unwrap();
        assert_eq!(split, want, "{parts} parts, n {n} k {k}");
    }
}

/// The sample frames' plans on the native build (lavapipe), checked there by
/// tests/demo_drives.rs.
const NATIVE_PLANS: &str = include_str!("native_plans.json");

const SAMPLE_FRAMES: [(&str, [&[u8]; 3], &str); 3] = [
    (
        "0001",
        [
            include_bytes!("../../examples/frames/0001/CAM_L0.jpg"),
            include_bytes!("../../examples/frames/0001/CAM_F0.jpg"),
            include_bytes!("../../examples/frames/0001/CAM_R0.jpg"),
        ],
        include_str!("../../examples/frames/0001/ego.json"),
    ),
    (
        "0002",
        [
            include_bytes!("../../examples/frames/0002/CAM_L0.jpg"),
            include_bytes!("../../examples/frames/0002/CAM_F0.jpg"),
            include_bytes!("../../examples/frames/0002/CAM_R0.jpg"),
        ],
        include_str!("../../examples/frames/0002/ego.json"),
    ),
    (
        "0003",
        [
            include_bytes!("../../examples/frames/0003/CAM_L0.jpg"),
            include_bytes!("../../examples/frames/0003/CAM_F0.jpg"),
            include_bytes!("../../examples/frames/0003/CAM_R0.jpg"),
        ],
        include_str!("../../examples/frames/0003/ego.json"),
    ),
];

async fn decoded(bytes: &[u8]) -> (usize, usize, Vec<u8>) {
    let image = decode_rgba(bytes).await;
    let get = |k: &str| js_sys::Reflect::get(&image, &k.into()).unwrap();
    let width = get("width").as_f64().unwrap() as usize;
    let height = get("height").as_f64().unwrap() as usize;
    let data = js_sys::Uint8Array::new(&get("data")).to_vec();
    (width, height, data)
}

#[wasm_bindgen_test]
async fn the_demo_model_plans_as_the_native_build() {
    plans_as_the_native_build("f32", None, 1e-3).await;
}

/// The kernels a browser with a hardware GPU gets (workgroup-memory GEMMs, convs and attention,
/// activations from storage buffers), compiled by the browser's own WGSL compiler and run on
/// the fallback adapter: the native entries.
#[wasm_bindgen_test]
async fn the_gpu_kernels_plan_as_the_native_build() {
    plans_as_the_native_build("f32", Some("gpu"), 1e-3).await;
}

/// f16 weight textures (no `shader-f16` on SwiftShader): the same entries; the scores move by
/// the rounding of the weights (native f16 on lavapipe: 12.7557 / 12.8364 / 12.9014 against
/// f32's 12.7586 / 12.8335 / 12.9012).
#[wasm_bindgen_test]
async fn the_demo_model_with_f16_weights_plans_as_the_native_build() {
    plans_as_the_native_build("f16", None, 5e-3).await;
}

async fn plans_as_the_native_build(precision: &str, tuning: Option<&str>, score_rtol: f64) {
    let planner = WebPlanner::load_as(
        DEMO_WEIGHTS.to_vec(),
        "demo.safetensors".into(),
        precision.into(),
        tuning.map(String::from),
    )
    .await
    .unwrap_or_else(|e| panic!("{:?}", JsValue::from(e)));
    let kernels: serde_json::Value = serde_json::from_str(&planner.kernels()).unwrap();
    let staged = kernels["kernels"]
        .as_array()
        .is_some_and(|k| k.iter().any(|n| n == "matmul_staged"));
    assert_eq!(staged, tuning == Some("gpu"), "{kernels}");
    let native: serde_json::Value = serde_json::from_str(NATIVE_PLANS).unwrap();
    for (id, cams, ego) in SAMPLE_FRAMES {
        let mut pixels = Vec::new();
        let mut size = (0, 0);
        for cam in cams {
            let (w, h, data) = decoded(cam).await;
            size = (w, h);
            pixels.extend(data);
        }
        let promise = planner.plan(id.into(), pixels, size.0, size.1, Some(ego.into()));
        let line = wasm_bindgen_futures::JsFuture::from(promise)
            .await
            .unwrap_or_else(|e| panic!("frame {id}: {e:?}"));
        let plan: serde_json::Value = serde_json::from_str(&line.as_string().unwrap()).unwrap();
        let want = &native[id];
        assert_eq!(
            plan["vocab_index"], want["vocab_index"],
            "frame {id} ({precision}): the browser's plan {} is not the native build's {}",
            plan["vocab_index"], want["vocab_index"]
        );
        let (got, expected) = (plan["score"].as_f64(), want["score"].as_f64());
        assert!(
            matches!((got, expected), (Some(g), Some(w)) if (g - w).abs() <= score_rtol * w.abs().max(1.0)),
            "frame {id} ({precision}): score {got:?}, native f32 {expected:?}"
        );
    }
}
