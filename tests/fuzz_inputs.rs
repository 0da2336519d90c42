//! Deterministic fuzzing of everything a user hands in: the demo weight file (bit flips,
//! truncations, header edits: dtypes, shapes, offsets, the config) and frame folders (camera
//! JPEG bytes, ego.json text). Every mutation must give a result or a named error: no panic,
//! no hang. Thousands of cases in well under a minute; a watchdog aborts a hang.

mod common;

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::cli::{copy_frame, root, scratch};
use common::Rng;
use dsup_wgpu::io::frames::{load_frame, FrameEntry};
use dsup_wgpu::model::config::{resolve_config, Overrides};
use dsup_wgpu::model::weights::WeightFile;
use dsup_wgpu::model::{Planner, PlannerOptions};

/// Aborts the process if `f` takes longer than `limit`: a hang is a failure, not a stuck CI.
fn within<T>(limit: Duration, what: &str, f: impl FnOnce() -> T) -> T {
    let done = Arc::new(AtomicBool::new(false));
    let flag = done.clone();
    let what = what.to_string();
    std::thread::spawn(move || {
        std::thread::sleep(limit);
        if !flag.load(Ordering::SeqCst) {
            eprintln!("{what}: still running after {limit:?}, a hang");
            std::process::abort();
        }
    });
    let out = f();
    done.store(true, Ordering::SeqCst);
    out
}

/// One mutation of `bytes`: flipped bits, a cut, inserted or deleted bytes, or (for a
/// safetensors file) an edit of its JSON header.
fn mutate(rng: &mut Rng, bytes: &[u8], header_len: usize) -> Vec<u8> {
    let mut b = bytes.to_vec();
    match rng.below(6) {
        0 => {
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
        }
        1 => b.truncate(rng.below(b.len())),
        2 => {
            let i = rng.below(b.len());
            let n = 1 + rng.below(64);
            b.splice(i..i, (0..n).map(|_| rng.below(256) as u8));
        }
        3 => {
            let i = rng.below(b.len());
            let n = (1 + rng.below(64)).min(b.len() - i);
            b.drain(i..i + n);
        }
        4 if header_len > 0 => {
            // Flip bits inside the header only (names, dtypes, shapes, offsets).
            for _ in 0..1 + rng.below(4) {
                let i = 8 + rng.below(header_len);
                b[i] ^= 1 << rng.below(8);
            }
        }
        _ if header_len > 0 => {
            let header = String::from_utf8_lossy(&b[8..8 + header_len]).into_owned();
            let edits: &[(&str, &str)] = &[
                ("\"F32\"", "\"F16\""),
                ("\"F32\"", "\"I64\""),
                ("\"shape\":[", "\"shape\":[2,"),
                ("\"shape\":[", "\"shape\":[0,"),
                ("\"data_offsets\":[", "\"data_offsets\":[4,"),
                ("\"data_offsets\":[", "\"data_offsets\":[99999999,"),
                ("\\\"top_k\\\": 64", "\\\"top_k\\\": 0"),
                ("\\\"top_k\\\": 64", "\\\"top_k\\\": 100000"),
                ("\\\"heads\\\": 8", "\\\"heads\\\": 3"),
                ("\\\"image_width\\\": 512", "\\\"image_width\\\": 500"),
                ("\\\"anchor_rows\\\": 4", "\\\"anchor_rows\\\": 5"),
            ];
            let (from, to) = edits[rng.below(edits.len())];
            let hits: Vec<usize> = header.match_indices(from).map(|(i, _)| i).collect();
            let edited = match hits.get(rng.below(hits.len().max(1))) {
                Some(&at) => format!("{}{to}{}", &header[..at], &header[at + from.len()..]),
                None => header,
            };
            let mut out = (edited.len() as u64).to_le_bytes().to_vec();
            out.extend_from_slice(edited.as_bytes());
            out.extend_from_slice(&b[8 + header_len..]);
            return out;
        }
        _ => b.truncate(b.len() / 2),
    }
    b
}

/// Opens, resolves the config of and takes every tensor of a weight file as the planner
/// would (the checks before any GPU work).
fn read_weights(bytes: Vec<u8>) -> dsup_wgpu::Result<usize> {
    let wf = WeightFile::from_bytes("fuzzed.safetensors", bytes)?;
    resolve_config(&wf, &Overrides::default())?;
    let mut n = 0;
    for name in wf.names() {
        let shape = wf.shape(&name)?;
        if name.ends_with("num_batches_tracked") {
            continue;
        }
        n += wf.take(&name, &shape)?.len();
    }
    Ok(n)
}

#[test]
fn mutated_weight_files_give_a_named_error_or_load() {
    let bytes = std::fs::read(root().join("weights/demo.safetensors")).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut rng = Rng::new(1);
    let mut outcomes = [0usize; 2];
    let mut survivors = Vec::new();
    within(Duration::from_secs(120), "weights fuzz", || {
        for case in 0..3000 {
            let m = mutate(&mut rng, &bytes, header_len);
            match read_weights(m.clone()) {
                Ok(_) => {
                    outcomes[0] += 1;
                    if survivors.len() < 12 && case % 3 == 0 {
                        survivors.push(m);
                    }
                }
                Err(e) => {
                    outcomes[1] += 1;
                    let message = e.to_string();
                    assert!(message.contains("fuzzed.safetensors"), "{message}");
                }
            }
        }
    });
    eprintln!(
        "weights: {} of 3000 mutations loaded, the rest refused",
        outcomes[0]
    );
    assert!(
        outcomes[1] > 1000,
        "most mutations must be refused: {outcomes:?}"
    );
    // Mutations the file checks let through go all the way to the GPU.
    let dir = scratch("fuzz-weights");
    within(
        Duration::from_secs(240),
        "planner loads of fuzzed weights",
        || {
            for (i, m) in survivors.iter().enumerate() {
                let path = dir.join(format!("{i}.safetensors"));
                std::fs::write(&path, m).unwrap();
                let _ = Planner::load(common::engine(), &path, &PlannerOptions::default());
            }
        },
    );
}

fn write_frame(dir: &Path, camera: &[u8], ego: &[u8]) {
    std::fs::write(dir.join("CAM_F0.jpg"), camera).unwrap();
    std::fs::write(dir.join("ego.json"), ego).unwrap();
}

#[test]
fn mutated_frames_give_a_named_error_or_a_frame() {
    let dir = scratch("fuzz-frames");
    let frame = dir.join("f");
    copy_frame(&root().join("examples/frames/0001"), &frame);
    let camera = std::fs::read(frame.join("CAM_F0.jpg")).unwrap();
    let ego = std::fs::read(frame.join("ego.json")).unwrap();
    let entry = FrameEntry {
        id: "f".into(),
        dir: frame.clone(),
    };
    let mut rng = Rng::new(2);
    let mut loaded = 0;
    within(Duration::from_secs(150), "frame fuzz", || {
        for case in 0..1500 {
            let (c, e) = if case % 2 == 0 {
                (mutate(&mut rng, &camera, 0), ego.clone())
            } else {
                (camera.clone(), mutate(&mut rng, &ego, 0))
            };
            write_frame(&frame, &c, &e);
            match load_frame(&entry, None) {
                Ok(_) => loaded += 1,
                Err(err) => {
                    let message = err.to_string();
                    let named = if case % 2 == 0 {
                        "CAM_F0.jpg"
                    } else {
                        "ego.json"
                    };
                    assert!(message.contains(named), "{message}");
                }
            }
        }
    });
    eprintln!("frames: {loaded} of 1500 mutations loaded, the rest refused");
    // Some mutations are harmless (a flipped bit in the entropy data).
    assert!(loaded > 0 && loaded < 1500, "{loaded} loaded");
}

/// The demo file with its header rebuilt from `header` (a JSON object), the data unchanged.
fn with_header(bytes: &[u8], header: &str) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// One mutation of the config and dimensions a file declares: a `dsup_config` key set to an
/// extreme value (huge, zero, negative, non-finite, fractional), or a tensor's header entry
/// written twice.
fn mutate_config(rng: &mut Rng, bytes: &[u8]) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap().trim_end();
    let mut parsed: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(header).unwrap();
    if rng.below(5) == 0 {
        let names: Vec<String> = parsed
            .keys()
            .filter(|k| *k != "__metadata__")
            .cloned()
            .collect();
        let name = &names[rng.below(names.len())];
        let entry = parsed[name].to_string();
        let doubled = format!(
            "{},{}:{entry}}}",
            header.strip_suffix('}').unwrap(),
            serde_json::Value::from(name.as_str())
        );
        return with_header(bytes, &doubled);
    }
    let keys = [
        "image_width",
        "image_height",
        "anchor_rows",
        "anchor_cols",
        "heads",
        "top_k",
        "layer_norm_eps",
        "score.imi",
        "score.dac",
        "score.group",
        "score.ttc",
        "d_model",
    ];
    let values = [
        serde_json::json!(0),
        serde_json::json!(1),
        serde_json::json!(-1),
        serde_json::json!(3),
        serde_json::json!(1u64 << 32),
        serde_json::json!(1u64 << 62),
        serde_json::json!(u64::MAX),
        serde_json::json!(-10.0),
        serde_json::json!(1e30),
        serde_json::json!(1e-30),
        serde_json::json!(0.5),
        serde_json::json!("NaN"),
    ];
    let mut cfg: serde_json::Value =
        serde_json::from_str(parsed["__metadata__"]["dsup_config"].as_str().unwrap()).unwrap();
    for _ in 0..1 + rng.below(3) {
        let key = keys[rng.below(keys.len())];
        let value = values[rng.below(values.len())].clone();
        match key.split_once('.') {
            Some((outer, inner)) => cfg[outer][inner] = value,
            None => cfg[key] = value,
        }
    }
    parsed["__metadata__"]["dsup_config"] = cfg.to_string().into();
    with_header(bytes, &serde_json::Value::Object(parsed).to_string())
}

#[test]
fn config_and_dimension_mutations_are_refused_or_stay_bounded() {
    let bytes = std::fs::read(root().join("weights/demo.safetensors")).unwrap();
    let mut rng = Rng::new(7);
    let (mut loaded, mut refused) = (0, 0);
    let mut sample = Vec::new();
    within(Duration::from_secs(120), "config fuzz", || {
        for case in 0..2000 {
            let m = mutate_config(&mut rng, &bytes);
            match read_weights(m.clone()) {
                Ok(_) => loaded += 1,
                Err(e) => {
                    refused += 1;
                    let message = e.to_string();
                    assert!(message.contains("fuzzed.safetensors"), "{message}");
                }
            }
            if case % 125 == 0 {
                sample.push(m);
            }
        }
    });
    eprintln!("config mutations: {loaded} of 2000 loaded, {refused} refused");
    assert!(refused > 1000, "most must be refused: {loaded} loaded");
    // A sample all the way through the binary's load, under an address-space cap: each loads
    // or is refused with exit 2, none is killed by an allocation.
    let dir = scratch("fuzz-config");
    for (i, m) in sample.iter().enumerate() {
        let path = dir.join(format!("{i}.safetensors"));
        std::fs::write(&path, m).unwrap();
        let o = common::cli::dsup_capped(&["info", "--weights", path.to_str().unwrap()], 8 << 30);
        assert!(
            matches!(o.status.code(), Some(0 | 2)),
            "case {i}: {:?}\n{}",
            o.status,
            common::cli::text(&o.stderr)
        );
    }
}
