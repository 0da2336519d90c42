// The page: gathers a frame from dropped or chosen files, runs the planner (the wasm module
// built by tools/build_web.sh into pkg/) and draws the plan. The page's state is also written to
// document.body.dataset.state ("loading", "ready", "planning", "done", "error") and the plan's
// JSON line to #plan-json, which is what tools/web_page_test.py reads back. The planner is
// loaded on the first plan, and again when the model or the weight precision changes (the
// previous one is freed: one device and one copy of the weights at a time).
import init, { WebPlanner, demoWeights } from "./pkg/dsup_wgpu_web.js";
import { decodeRgba } from "./decode.js";

const $ = (id) => document.getElementById(id);
const planners = new Map();

function show(message, { error = false, busy = false } = {}) {
  $("status").textContent = message;
  console.log(`dsup-wgpu page: ${message}`);
  $("status").className = error ? "error" : "";
  $("busy").hidden = !busy;
}

function setState(state) {
  document.body.dataset.state = state;
}

async function chosenWeights() {
  const choice = document.querySelector('input[name="model"]:checked').value;
  if (choice === "demo") {
    return { key: "demo", name: "demo.safetensors", bytes: () => demoWeights() };
  }
  const file = $("weights").files[0];
  if (!file) {
    throw new Error("choose a .safetensors weight file, or pick the demo model");
  }
  return {
    key: `file:${file.name}:${file.size}:${file.lastModified}`,
    name: file.name,
    bytes: async () => new Uint8Array(await file.arrayBuffer()),
  };
}

async function planner() {
  const weights = await chosenWeights();
  const precision = $("half").checked ? "f16" : "f32";
  const key = `${weights.key}:${precision}`;
  if (planners.has(key)) {
    return planners.get(key);
  }
  for (const old of planners.values()) {
    old.free();
  }
  planners.clear();
  setState("loading");
  show(`reading ${weights.name}`, { busy: true });
  const bytes = await weights.bytes();
  show(`creating the WebGPU device, uploading ${(bytes.length / 1e6).toFixed(1)} MB of weights and compiling the shaders`, { busy: true });
  const started = performance.now();
  const loaded = await WebPlanner.loadAs(bytes, weights.name, precision);
  const times = JSON.parse(loaded.loadTimes());
  $("adapter").textContent = await adapterName(loaded.adapter());
  $("load").textContent = `${(performance.now() - started).toFixed(0)} ms (device ${times.device_ms.toFixed(0)} ms, weights and ${times.pipelines} pipelines ${times.build_ms.toFixed(0)} ms, shader compilation and uploads on the GPU ${times.gpu_ms.toFixed(0)} ms)`;
  planners.set(key, loaded);
  return loaded;
}

/// The browser's own words for an adapter of the same request, then the engine's (wgpu's web
/// backend names the adapter by its description, which browsers often leave empty).
async function adapterName(fromEngine) {
  try {
    const adapter = await navigator.gpu.requestAdapter({ powerPreference: "high-performance" });
    const info = adapter && adapter.info;
    if (info) {
      const name = [info.vendor, info.architecture, info.device, info.description].filter(Boolean).join(" ");
      const fallback = (info.isFallbackAdapter ?? adapter.isFallbackAdapter) ? ", fallback adapter" : "";
      return `${name || "unnamed adapter"}${fallback}; engine: ${fromEngine.trim()}`;
    }
  } catch (_) {
    // No details: the engine's description stands alone.
  }
  return fromEngine;
}

/// Files of a drop, folders walked (one level of frame folder is enough, but any depth works).
async function droppedFiles(items) {
  const files = [];
  const walk = async (entry) => {
    if (entry.isFile) {
      files.push(await new Promise((ok, fail) => entry.file(ok, fail)));
    } else if (entry.isDirectory) {
      const reader = entry.createReader();
      for (;;) {
        const batch = await new Promise((ok, fail) => reader.readEntries(ok, fail));
        if (batch.length === 0) break;
        for (const e of batch) await walk(e);
      }
    }
  };
  for (const entry of [...items].map((i) => i.webkitGetAsEntry && i.webkitGetAsEntry()).filter(Boolean)) {
    await walk(entry);
  }
  return files;
}

/// {id, cameras: [L0, F0, R0] | null, stitched: file | null, ego: text | null} from named files.
async function frameFrom(files) {
  const named = (stem) => files.find((f) => f.name.replace(/\.[^.]+$/, "") === stem);
  const cameras = ["CAM_L0", "CAM_F0", "CAM_R0"].map(named);
  const egoFile = files.find((f) => f.name === "ego.json");
  const ego = egoFile ? await egoFile.text() : null;
  const images = files.filter((f) => f.type.startsWith("image/") || /\.(jpe?g|png)$/i.test(f.name));
  const path = (files[0] && files[0].webkitRelativePath) || "";
  const id = path.split("/").slice(-2, -1)[0] || "dropped";
  if (cameras.every(Boolean)) {
    return { id, cameras, stitched: null, ego };
  }
  if (images.length === 1) {
    return { id, cameras: null, stitched: images[0], ego };
  }
  const missing = ["CAM_L0", "CAM_F0", "CAM_R0"].filter((_, i) => !cameras[i]);
  throw new Error(`a frame needs CAM_L0, CAM_F0 and CAM_R0 (missing ${missing.join(", ")}), or one stitched image at the model's input size`);
}

async function plan(frame) {
  try {
    const p = await planner();
    setState("planning");
    show(`decoding ${frame.id}`, { busy: true });
    const sources = frame.cameras || [frame.stitched];
    const decoded = [];
    for (const s of sources) {
      decoded.push(await decodeRgba(new Uint8Array(await s.arrayBuffer())));
    }
    const { width, height } = decoded[0];
    if (decoded.some((d) => d.width !== width || d.height !== height)) {
      throw new Error("the three cameras must have the same size");
    }
    const pixels = new Uint8Array(decoded.reduce((n, d) => n + d.data.length, 0));
    let at = 0;
    for (const d of decoded) {
      pixels.set(d.data, at);
      at += d.data.length;
    }
    show(`planning ${frame.id}`, { busy: true });
    const line = await p.plan(frame.id, pixels, width, height, frame.ego ?? undefined);
    const result = JSON.parse(line);
    console.log(`dsup-wgpu page: plan back in ${result.ms.toFixed(0)} ms; drawing`);
    if (result.error) {
      throw new Error(`${frame.id}: ${result.error}`);
    }
    const front = frame.cameras ? decoded[1] : null;
    const picture = p.overlay(line, front ? front.data : new Uint8Array(), front ? width : 0, front ? height : 0);
    const pictureWidth = new DataView(picture.buffer, picture.byteOffset, 4).getUint32(0, true);
    const rgba = new Uint8ClampedArray(picture.buffer, picture.byteOffset + 4, picture.length - 4);
    const canvas = $("overlay");
    canvas.width = pictureWidth;
    canvas.height = rgba.length / 4 / pictureWidth;
    canvas.getContext("2d").putImageData(new ImageData(rgba, pictureWidth), 0, 0);
    canvas.style.display = "block";
    $("plan-time").textContent = `${result.ms.toFixed(1)} ms (submit to plans back)`;
    $("chosen").textContent = `vocabulary entry ${result.vocab_index}, score ${result.score === null ? "not finite" : result.score.toFixed(4)}, ${result.top_k.length} candidates`;
    $("facts").hidden = false;
    $("plan-json").textContent = line;
    $("plan-json").hidden = false;
    show(`planned ${frame.id}`);
    setState("done");
  } catch (e) {
    show(String(e && e.message ? e.message : e), { error: true });
    setState("error");
  }
}

async function sampleFrame() {
  const fetched = async (name) => {
    const r = await fetch(`pkg/sample/${name}`);
    if (!r.ok) throw new Error(`pkg/sample/${name}: ${r.status} (run tools/build_web.sh)`);
    return new File([await r.blob()], name);
  };
  const files = await Promise.all(["CAM_L0.jpg", "CAM_F0.jpg", "CAM_R0.jpg", "ego.json"].map(fetched));
  const frame = await frameFrom(files);
  frame.id = "sample 0002";
  return frame;
}

async function main() {
  setState("loading");
  show("loading the engine", { busy: true });
  await init();
  if (!navigator.gpu) {
    show("this browser has no WebGPU (navigator.gpu is missing)", { error: true });
    setState("error");
    return;
  }
  show("drop a frame, or plan the sample frame");
  setState("ready");
  const drop = $("drop");
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", async (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    try {
      await plan(await frameFrom(await droppedFiles(e.dataTransfer.items)));
    } catch (err) {
      show(String(err.message || err), { error: true });
      setState("error");
    }
  });
  $("images").addEventListener("change", async (e) => {
    try {
      await plan(await frameFrom([...e.target.files]));
    } catch (err) {
      show(String(err.message || err), { error: true });
      setState("error");
    }
  });
  const planSample = async () => {
    try {
      await plan(await sampleFrame());
    } catch (err) {
      show(String(err.message || err), { error: true });
      setState("error");
    }
  };
  $("sample").addEventListener("click", planSample);
  // `?sample` plans the sample frame on load (what the page test does).
  if (new URLSearchParams(location.search).has("sample")) {
    await planSample();
  }
}

main();
