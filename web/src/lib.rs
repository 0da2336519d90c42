//! dsup-wgpu in a browser: the planner on the page's WebGPU device, driven from JavaScript.
//!
//! Nothing here blocks: the device, the weights and every plan are promises, because a browser
//! runs WebGPU's callbacks on the same event loop that a blocking wait would stall. Images come
//! in as the RGBA pixels a canvas decodes; the plan goes out as the JSON line `dsup-wgpu infer`
//! writes, and as the overlay the CLI draws (`--overlay`).

use std::rc::Rc;
use std::sync::{Arc, Mutex};

use dsup_wgpu::io::output::{to_json, FrameResult};
use dsup_wgpu::io::{frames::parse_ego, overlay};
use dsup_wgpu::{
    AdapterClass, EgoStatus, Engine, Frame, FrameImages, Plan, Planner, PlannerOptions, Precision,
    RgbImage,
};
use wasm_bindgen::prelude::*;

/// The committed demo model, so that the page works without a weight file.
pub const DEMO_WEIGHTS: &[u8] = include_bytes!("../../weights/demo.safetensors");

/// The demo model's bytes (for a page that offers it beside a local file).
#[wasm_bindgen(js_name = demoWeights)]
pub fn demo_weights() -> Vec<u8> {
    DEMO_WEIGHTS.to_vec()
}

/// Milliseconds from the page's clock (`performance.now()`); `std::time` has no clock on wasm.
pub fn now_ms() -> f64 {
    let performance = js_sys::Reflect::get(&js_sys::global(), &"performance".into()).ok();
    let now = performance
        .as_ref()
        .and_then(|p| js_sys::Reflect::get(p, &"now".into()).ok())
        .and_then(|f| f.dyn_into::<js_sys::Function>().ok());
    match (performance, now) {
        (Some(p), Some(f)) => f.call0(&p).ok().and_then(|v| v.as_f64()).unwrap_or(0.0),
        _ => js_sys::Date::now(),
    }
}

fn js_error(context: &str, e: impl std::fmt::Display) -> JsError {
    JsError::new(&format!("{context}: {e}"))
}

/// A WebGPU adapter's name and kind, or why there is none.
async fn webgpu_adapter() -> Result<wgpu::Adapter, JsError> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::BROWSER_WEBGPU,
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    });
    instance
        .request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..Default::default()
        })
        .await
        .map_err(|e| {
            js_error(
                "no WebGPU adapter (this browser has no WebGPU, or it is disabled)",
                e,
            )
        })
}

/// A WebGPU engine on the browser's adapter. Errors the device reports outside the planner's
/// own checks are kept and returned by the next call instead of being lost in the console.
pub async fn browser_engine() -> Result<(Engine, DeviceErrors), JsError> {
    browser_engine_tuned(None).await
}

/// [`browser_engine`] with its kernels tuned for `class` instead of the adapter's own (the GPU
/// kernels on the fallback adapter, to test them).
pub async fn browser_engine_tuned(
    class: Option<AdapterClass>,
) -> Result<(Engine, DeviceErrors), JsError> {
    let adapter = webgpu_adapter().await?;
    let mut engine = Engine::from_adapter(&adapter)
        .await
        .map_err(|e| js_error("creating the WebGPU device", e))?;
    if let Some(class) = class {
        engine = engine
            .tuned_for(class)
            .map_err(|e| js_error("tuning the engine", e))?;
    }
    let errors = DeviceErrors::default();
    let sink = Arc::clone(&errors.0);
    engine
        .device()
        .on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let message = e.to_string();
            web_sys::console::error_1(&format!("dsup-wgpu: WebGPU error: {message}").into());
            let mut first = sink.lock().unwrap_or_else(|p| p.into_inner());
            first.get_or_insert(message);
        }));
    Ok((engine, errors))
}

/// The first error the device reported since the last look.
#[derive(Clone, Default)]
pub struct DeviceErrors(Arc<Mutex<Option<String>>>);

impl DeviceErrors {
    /// `Err` with the device's first error since the last call, if it reported one.
    pub fn check(&self, context: &str) -> Result<(), JsError> {
        let taken = self.0.lock().unwrap_or_else(|p| p.into_inner()).take();
        match taken {
            Some(message) => Err(js_error(context, message)),
            None => Ok(()),
        }
    }
}

/// Load-time figures, milliseconds.
#[derive(Copy, Clone, Debug, Default)]
struct LoadTimes {
    device_ms: f64,
    build_ms: f64,
    gpu_ms: f64,
}

/// The planner on the page's WebGPU device.
#[wasm_bindgen]
pub struct WebPlanner {
    planner: Rc<Planner>,
    errors: DeviceErrors,
    times: LoadTimes,
}

fn rgba_to_rgb(what: &str, rgba: &[u8], width: usize, height: usize) -> Result<RgbImage, JsError> {
    if rgba.len() != width * height * 4 {
        return Err(JsError::new(&format!(
            "{what}: {} bytes for a {width}x{height} RGBA image, expected {}",
            rgba.len(),
            width * height * 4
        )));
    }
    let rgb = rgba
        .chunks_exact(4)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    RgbImage::new(width, height, rgb).map_err(|e| js_error(what, e))
}

/// The status an `ego.json` text gives, or straight at 5 m/s when there is none.
fn status_from(ego_json: Option<String>) -> Result<EgoStatus, JsError> {
    match ego_json {
        Some(text) => parse_ego(&text, "ego.json".as_ref()).map_err(|e| js_error("ego status", e)),
        None => Ok(EgoStatus {
            driving_command: [0.0, 1.0, 0.0, 0.0],
            velocity: [5.0, 0.0],
            acceleration: [0.0, 0.0],
        }),
    }
}

#[wasm_bindgen]
impl WebPlanner {
    /// Creates the WebGPU device and builds the planner from a safetensors file's bytes (every
    /// buffer and pipeline, as the native load does), f32 weights. `name` stands for the file
    /// in errors.
    pub async fn load(weights: Vec<u8>, name: String) -> Result<WebPlanner, JsError> {
        Self::load_as(weights, name, "f32".into(), None).await
    }

    /// As [`WebPlanner::load`], with the GEMM, conv and attention weights stored as
    /// `precision` (`"f32"`, or `"f16"`: half the memory, through `rgba16float` textures, so no
    /// `shader-f16` is needed; arithmetic stays f32; or `"f16-arithmetic"`: f16 weights, and
    /// f16 multiplies in the GEMMs where the adapter is a GPU with `shader-f16`). `tuning`
    /// (`"llvmpipe"`, `"software"` or `"gpu"`; absent: the adapter's own) picks the kernels'
    /// adapter class, e.g. the GPU kernels on the fallback adapter.
    #[wasm_bindgen(js_name = loadAs)]
    pub async fn load_as(
        weights: Vec<u8>,
        name: String,
        precision: String,
        tuning: Option<String>,
    ) -> Result<WebPlanner, JsError> {
        let tuning = tuning
            .map(|t| t.parse::<AdapterClass>())
            .transpose()
            .map_err(|e| js_error("tuning", e))?;
        let precision = match precision.as_str() {
            "f32" => Precision::F32,
            "f16" => Precision::F16,
            "f16-arithmetic" => Precision::F16Arithmetic,
            other => {
                return Err(JsError::new(&format!(
                    "weight precision '{other}': expected \"f32\", \"f16\" or \"f16-arithmetic\""
                )))
            }
        };
        let options = PlannerOptions {
            precision,
            ..PlannerOptions::default()
        };
        let start = now_ms();
        let (engine, errors) = browser_engine_tuned(tuning).await?;
        let device_ms = now_ms() - start;
        let planner = Planner::load_bytes(&engine, &name, weights, &options)
            .map_err(|e| js_error(&name, e))?;
        let built = now_ms();
        // WebGPU compiles pipelines and takes uploads in the GPU process, behind the calls that
        // asked for them; a readback queued after them lands once all of that is done, so the
        // first plan does not carry it.
        let probe = engine.unused_storage().map_err(|e| js_error(&name, e))?;
        engine
            .read_f32_async(&probe)
            .await
            .map_err(|e| js_error(&format!("{name}: compiling the shaders"), e))?;
        errors.check(&name)?;
        Ok(WebPlanner {
            planner: Rc::new(planner),
            errors,
            times: LoadTimes {
                device_ms,
                build_ms: built - start - device_ms,
                gpu_ms: now_ms() - built,
            },
        })
    }

    /// The adapter, as `dsup-wgpu info` names it.
    pub fn adapter(&self) -> String {
        self.planner.engine().adapter_description()
    }

    /// The kernels' tuning, as `dsup-wgpu info` prints it, and the kernels compiled for the
    /// plan: `{"tuning", "kernels": [name, ..]}`.
    pub fn kernels(&self) -> String {
        let engine = self.planner.engine();
        let names: Vec<&str> = engine.pipelines_per_kernel().into_keys().collect();
        serde_json::json!({"tuning": engine.tuning().to_string(), "kernels": names}).to_string()
    }

    /// `{"device_ms", "build_ms", "gpu_ms", "pipelines"}`: creating the device; reading the
    /// weights and asking for every buffer and pipeline; the GPU process compiling those
    /// pipelines and taking the uploads; and how many pipelines there are.
    #[wasm_bindgen(js_name = loadTimes)]
    pub fn load_times(&self) -> String {
        serde_json::json!({
            "device_ms": self.times.device_ms,
            "build_ms": self.times.build_ms,
            "gpu_ms": self.times.gpu_ms,
            "pipelines": self.planner.engine().pipeline_count(),
        })
        .to_string()
    }

    /// The model's input size and vocabulary, as JSON (`{"image_width", "image_height",
    /// "vocab_size", "top_k"}`).
    pub fn config(&self) -> String {
        let c = self.planner.config();
        serde_json::json!({
            "image_width": c.image_width,
            "image_height": c.image_height,
            "vocab_size": c.vocab_size,
            "top_k": c.top_k,
        })
        .to_string()
    }

    /// Plans one frame. `images` holds the RGBA pixels of CAM_L0, CAM_F0 and CAM_R0 one after
    /// the other (each `width x height`), or of one stitched image at the model's input size;
    /// `ego_json` is an `ego.json` text (none: straight on at 5 m/s). Resolves to the JSON
    /// line `dsup-wgpu infer` writes for the frame, with `"ms"` (submit to plans back) added.
    pub fn plan(
        &self,
        frame_id: String,
        images: Vec<u8>,
        width: usize,
        height: usize,
        ego_json: Option<String>,
    ) -> js_sys::Promise {
        let planner = Rc::clone(&self.planner);
        let errors = self.errors.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let frame = frame_from(images, width, height, ego_json)?;
            let start = now_ms();
            let pending = planner
                .submit(std::slice::from_ref(&frame))
                .map_err(|e| js_error(&frame_id, e))?;
            let plans = pending.await.map_err(|e| js_error(&frame_id, e))?;
            let ms = now_ms() - start;
            errors.check(&frame_id)?;
            let plan = plans
                .into_iter()
                .next()
                .ok_or_else(|| JsError::new("the planner returned no plan"))?;
            let outcome = match plan.unusable() {
                Some(why) => Err(why),
                None => Ok(plan),
            };
            let mut line = to_json(&FrameResult::new(frame_id, outcome), true);
            line["ms"] = serde_json::json!(ms);
            Ok(JsValue::from_str(&line.to_string()))
        })
    }

    /// The picture `--overlay` draws for a plan (a JSON line from [`WebPlanner::plan`]) beside
    /// the front camera (RGBA, `width x height`; empty for none): RGBA pixels, the picture's
    /// width first as four little-endian bytes.
    pub fn overlay(
        &self,
        plan_json: &str,
        front: Vec<u8>,
        width: usize,
        height: usize,
    ) -> Result<Vec<u8>, JsError> {
        let (frame_id, plan) = plan_from_json(plan_json)?;
        let front = if front.is_empty() {
            None
        } else {
            Some(rgba_to_rgb("front camera", &front, width, height)?)
        };
        let picture = overlay::render(
            &plan,
            |i| self.planner.vocabulary_entry(i),
            front.as_ref(),
            &frame_id,
        );
        let mut out = picture.width().to_le_bytes().to_vec();
        out.extend(picture.pixels().flat_map(|p| [p[0], p[1], p[2], 255]));
        Ok(out)
    }
}

fn frame_from(
    images: Vec<u8>,
    width: usize,
    height: usize,
    ego_json: Option<String>,
) -> Result<Frame, JsError> {
    let status = status_from(ego_json)?;
    let one = width * height * 4;
    let images = if images.len() == 3 * one && one > 0 {
        let mut cams = images.chunks_exact(one);
        let mut next = |name| match cams.next() {
            Some(c) => rgba_to_rgb(name, c, width, height),
            None => Err(JsError::new("missing camera")),
        };
        FrameImages::Cameras {
            left: next("CAM_L0")?,
            front: next("CAM_F0")?,
            right: next("CAM_R0")?,
        }
    } else {
        FrameImages::Stitched(rgba_to_rgb("stitched image", &images, width, height)?)
    };
    Ok(Frame { images, status })
}

/// The frame id and plan of a JSON line as [`WebPlanner::plan`] returns it.
fn plan_from_json(text: &str) -> Result<(String, Plan), JsError> {
    let bad = |what: &str| JsError::new(&format!("plan JSON: {what}"));
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| js_error("plan JSON", e))?;
    let frame = v["frame"].as_str().unwrap_or("").to_string();
    let index = v["vocab_index"]
        .as_u64()
        .ok_or_else(|| bad("no vocab_index"))? as usize;
    let trajectory = v["trajectory"]
        .as_array()
        .ok_or_else(|| bad("no trajectory"))?
        .iter()
        .map(|p| {
            let f = |i: usize| p[i].as_f64().map(|x| x as f32);
            match (f(0), f(1), f(2)) {
                (Some(x), Some(y), Some(h)) => Ok([x, y, h]),
                _ => Err(bad("a pose is not [x, y, heading]")),
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    let top_k = v["top_k"]
        .as_array()
        .map(|c| {
            c.iter()
                .filter_map(|c| {
                    Some(dsup_wgpu::model::Candidate {
                        vocab_index: c["vocab_index"].as_u64()? as usize,
                        stage1_score: c["stage1_score"].as_f64().unwrap_or(0.0) as f32,
                        refinement_score: c["refinement_score"].as_f64().unwrap_or(0.0) as f32,
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    Ok((
        frame,
        Plan {
            vocab_index: index,
            score: v["score"].as_f64().unwrap_or(f64::NAN) as f32,
            trajectory,
            top_k,
        },
    ))
}
