//! A run's state on disk, in its run folder: the student and the EMA teacher as weight files
//! with the official names (BatchNorm's running statistics and step counters included, so the
//! teacher is what `infer` loads), and Adam's moments with the run's counters. Each save goes
//! into its own `checkpoints/step-N` folder, and `checkpoint.json` moves to it in one rename,
//! so an interrupted save never damages the checkpoint before it. Each file is written
//! through an exclusive temporary renamed into place and carries its step; loading refuses
//! files from different steps.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, Result};
use crate::files::{read_regular, write_atomically};
use crate::gpu::Engine;
use crate::train::layout::ParamEntry;
use crate::train::step::Trainer;

/// The student's weights in a run folder.
pub const STUDENT_FILE: &str = "student.safetensors";
/// The EMA teacher's weights, what `infer` loads.
pub const TEACHER_FILE: &str = "teacher.safetensors";
/// Adam's moments and the run's counters.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// Metadata key of the step a file was written after.
const STEP_KEY: &str = "dsup_wgpu.step";
/// Metadata key of the caller's state (JSON), in the optimiser file.
const STATE_KEY: &str = "dsup_wgpu.state";
/// Metadata key of the model's configuration, as `infer` reads it.
const CONFIG_KEY: &str = "dsup_config";
/// Largest checkpoint file read back (a full model's moments are a few hundred MB).
const MAX_FILE_BYTES: u64 = 8 << 30;

/// A tensor to write: its name, shape and floats.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// What a run needs beyond the buffers to go on: the steps done, and whatever the caller keeps
/// (the data order, the epoch), as JSON.
#[derive(Clone, Debug, PartialEq)]
pub struct RunState {
    /// Steps finished.
    pub step: u64,
    /// The caller's own state.
    pub extra: serde_json::Value,
}

/// Key of [`RunState::extra`] holding the starting weights' BatchNorm step counter
/// (`num_batches_tracked`), which the saved counters continue from (0 when absent).
pub const TRACKED_AT_START: &str = "batches_tracked_at_start";

/// The file naming the run's current checkpoint folder.
pub const POINTER_FILE: &str = "checkpoint.json";
/// The folder of the run's checkpoints, one per saved step.
pub const CHECKPOINTS_DIR: &str = "checkpoints";

/// Saves the run into `dir` (which must exist). The three files go into a new folder
/// `checkpoints/step-N`; then `checkpoint.json` moves to it in one rename; then the student and
/// the teacher are copied to the top of `dir`, where `infer` finds them; then checkpoints older
/// than the previous one are removed. A kill or a full disk before the pointer moves leaves the
/// previous checkpoint the current one, whole.
pub fn save(engine: &Engine, trainer: &Trainer, dir: &Path, state: &RunState) -> Result<()> {
    let step = state.step.to_string();
    let folder_name = format!("step-{:09}", state.step);
    let folder = dir.join(CHECKPOINTS_DIR).join(&folder_name);
    std::fs::create_dir_all(&folder).map_err(|e| Error::File {
        path: folder.clone(),
        detail: format!("cannot create the checkpoint folder: {e}"),
    })?;
    let mut meta = HashMap::from([(STEP_KEY.to_owned(), step.clone())]);
    meta.insert(STATE_KEY.to_owned(), state.extra.to_string());
    let moments = moments(engine, trainer)?;
    write_atomically(&folder.join(OPTIMIZER_FILE), &serialize(&moments, meta)?)?;
    // A training-mode forward counts itself in each BatchNorm: four student views a step, on
    // top of the starting weights' count. The teacher's copy of the buffers carries the same.
    let start = state
        .extra
        .get(TRACKED_AT_START)
        .and_then(serde_json::Value::as_i64)
        .unwrap_or(0);
    let tracked = start + (state.step * 4) as i64;
    // What `infer` needs beyond the tensors (image size, grid, heads, top-k, score weights).
    let config = serde_json::to_string(&trainer.config().model)
        .map_err(|e| Error::shape("checkpoint", e.to_string()))?;
    let mut weights = Vec::with_capacity(2);
    for (file, pages) in [
        (TEACHER_FILE, &trainer.teacher),
        (STUDENT_FILE, &trainer.params),
    ] {
        let values = trainer.download(engine, pages)?;
        let meta = HashMap::from([
            (STEP_KEY.to_owned(), step.clone()),
            (CONFIG_KEY.to_owned(), config.clone()),
        ]);
        let bytes = weights_bytes(&values, tracked, meta)?;
        write_atomically(&folder.join(file), &bytes)?;
        weights.push((file, bytes));
    }
    let pointer = serde_json::json!({
        "step": state.step,
        "folder": format!("{CHECKPOINTS_DIR}/{folder_name}"),
    });
    write_atomically(&dir.join(POINTER_FILE), pointer.to_string().as_bytes())?;
    for (file, bytes) in &weights {
        write_atomically(&dir.join(file), bytes)?;
    }
    remove_old_checkpoints(&dir.join(CHECKPOINTS_DIR), state.step)
}

/// Removes every `step-N` folder but the newest two (this step's and the one before): only
/// folders this module names, never anything else in the run folder.
fn remove_old_checkpoints(checkpoints: &Path, newest: u64) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(checkpoints) else {
        return Ok(());
    };
    let mut steps: Vec<u64> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter_map(|e| e.file_name().to_str()?.strip_prefix("step-")?.parse().ok())
        .filter(|&s| s <= newest)
        .collect();
    steps.sort_unstable();
    let keep = steps.len().saturating_sub(2);
    for s in &steps[..keep] {
        let old = checkpoints.join(format!("step-{s:09}"));
        for file in [STUDENT_FILE, TEACHER_FILE, OPTIMIZER_FILE] {
            let _ = std::fs::remove_file(old.join(file));
        }
        // Only an emptied folder goes: anything else left in it stays.
        let _ = std::fs::remove_dir(&old);
    }
    Ok(())
}

/// The current checkpoint folder of the run in `dir`, from its `checkpoint.json`.
pub fn current_folder(dir: &Path) -> Result<PathBuf> {
    let path = dir.join(POINTER_FILE);
    let bytes = read_regular(&path, 1 << 16)?;
    let v: serde_json::Value = serde_json::from_slice(&bytes).map_err(|e| Error::File {
        path: path.clone(),
        detail: format!("not the pointer a save writes: {e}"),
    })?;
    let folder = v
        .get("folder")
        .and_then(serde_json::Value::as_str)
        .filter(|f| f.starts_with(&format!("{CHECKPOINTS_DIR}/step-")) && !f.contains(".."))
        .ok_or_else(|| Error::File {
            path: path.clone(),
            detail: format!("expected {{\"step\": N, \"folder\": \"{CHECKPOINTS_DIR}/step-N\"}}"),
        })?;
    Ok(dir.join(folder))
}

/// Loads the run in `dir` (its current checkpoint) into `trainer`'s buffers (student, teacher,
/// Adam's moments) and returns its state. Every tensor of the layout must be there with its
/// shape, and the three files must come from one step.
pub fn load(engine: &Engine, trainer: &Trainer, dir: &Path) -> Result<RunState> {
    let folder = current_folder(dir)?;
    let read = |name: &str| -> Result<(PathBuf, Vec<u8>)> {
        let path = folder.join(name);
        let bytes = read_regular(&path, MAX_FILE_BYTES)?;
        Ok((path, bytes))
    };
    let files = [
        read(STUDENT_FILE)?,
        read(TEACHER_FILE)?,
        read(OPTIMIZER_FILE)?,
    ];
    let parsed = files
        .iter()
        .map(|(path, bytes)| {
            let (_, meta) = SafeTensors::read_metadata(bytes)
                .map_err(|e| weights_error(path, e.to_string()))?;
            let meta = meta.metadata().clone().unwrap_or_default();
            let st =
                SafeTensors::deserialize(bytes).map_err(|e| weights_error(path, e.to_string()))?;
            Ok((path, st, meta))
        })
        .collect::<Result<Vec<_>>>()?;
    let steps: Vec<Option<&String>> = parsed.iter().map(|(_, _, m)| m.get(STEP_KEY)).collect();
    let step = steps[0]
        .and_then(|s| s.parse::<u64>().ok())
        .ok_or_else(|| {
            weights_error(
                parsed[0].0,
                format!("no {STEP_KEY} in its metadata: not a checkpoint of a run"),
            )
        })?;
    if steps
        .iter()
        .any(|s| s.and_then(|s| s.parse::<u64>().ok()) != Some(step))
    {
        return Err(Error::File {
            path: folder.clone(),
            detail: format!(
                "the checkpoint's files come from different steps ({}): they were changed after the save",
                parsed
                    .iter()
                    .zip(&steps)
                    .map(|((p, _, _), s)| format!("{} at {}", p.display(), s.map_or("?", |s| s.as_str())))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        });
    }
    let take = |(path, st, _): &(&PathBuf, SafeTensors<'_>, HashMap<String, String>),
                name: &str,
                entry: &ParamEntry|
     -> Result<Vec<f32>> {
        let t = st
            .tensor(name)
            .map_err(|_| weights_error(path, format!("no tensor {name}")))?;
        if t.dtype() != Dtype::F32 || t.shape() != entry.shape.as_slice() {
            return Err(weights_error(
                path,
                format!(
                    "{name} is {:?} {:?}, the run needs F32 {:?}",
                    t.dtype(),
                    t.shape(),
                    entry.shape
                ),
            ));
        }
        Ok(bytemuck::pod_collect_to_vec(t.data()))
    };
    trainer.upload(engine, &trainer.params, |e| take(&parsed[0], &e.name, e))?;
    trainer.upload(engine, &trainer.teacher, |e| take(&parsed[1], &e.name, e))?;
    for (prefix, pages) in [
        ("exp_avg", &trainer.moment1),
        ("exp_avg_sq", &trainer.moment2),
    ] {
        trainer.upload(engine, pages, |e| {
            if e.group.is_trained() {
                take(&parsed[2], &format!("{prefix}.{}", e.name), e)
            } else {
                Ok(vec![0.0; e.len])
            }
        })?;
    }
    let extra = parsed[2]
        .2
        .get(STATE_KEY)
        .map(|s| serde_json::from_str(s))
        .transpose()
        .map_err(|e| weights_error(parsed[2].0, format!("{STATE_KEY} is not JSON: {e}")))?
        .unwrap_or(serde_json::Value::Null);
    Ok(RunState { step, extra })
}

fn weights_error(path: &Path, detail: impl Into<String>) -> Error {
    Error::Weights {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

/// Adam's moments of every trained tensor, as `exp_avg.<name>` and `exp_avg_sq.<name>`.
fn moments(engine: &Engine, trainer: &Trainer) -> Result<Vec<NamedTensor>> {
    let mut out = Vec::new();
    for (prefix, pages) in [
        ("exp_avg", &trainer.moment1),
        ("exp_avg_sq", &trainer.moment2),
    ] {
        for (e, v) in trainer.download(engine, pages)? {
            if e.group.is_trained() {
                out.push((format!("{prefix}.{}", e.name), e.shape.clone(), v));
            }
        }
    }
    Ok(out)
}

/// A weights file of `values` with the official names, each BatchNorm's `num_batches_tracked`
/// (int64, as PyTorch keeps it) set to `tracked`.
pub fn weights_bytes(
    values: &[(ParamEntry, Vec<f32>)],
    tracked: i64,
    meta: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let mut tensors: Vec<NamedTensor> = values
        .iter()
        .map(|(e, v)| (e.name.clone(), e.shape.clone(), v.clone()))
        .collect();
    let counters: Vec<String> = values
        .iter()
        .filter_map(|(e, _)| e.name.strip_suffix(".running_mean"))
        .map(|module| format!("{module}.num_batches_tracked"))
        .collect();
    let tracked_bytes = tracked.to_le_bytes();
    let mut views: Vec<(String, TensorView<'_>)> = Vec::new();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, shape, data) in &tensors {
        views.push((
            name.clone(),
            view(Dtype::F32, shape.clone(), bytemuck::cast_slice(data))?,
        ));
    }
    for name in &counters {
        views.push((name.clone(), view(Dtype::I64, Vec::new(), &tracked_bytes)?));
    }
    let bytes = safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::shape("checkpoint", e.to_string()))?;
    sorted_metadata(bytes)
}

/// A safetensors file of f32 `tensors`, its metadata keys in sorted order.
pub fn serialize(tensors: &[NamedTensor], meta: HashMap<String, String>) -> Result<Vec<u8>> {
    let views = tensors
        .iter()
        .map(|(name, shape, data)| {
            Ok((
                name.clone(),
                view(Dtype::F32, shape.clone(), bytemuck::cast_slice(data))?,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes = safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::shape("checkpoint", e.to_string()))?;
    sorted_metadata(bytes)
}

/// `bytes` (a safetensors file) with its metadata's keys in sorted order: the serializer writes
/// them in a hash map's order, which differs between processes, and a resumed run must write
/// the uninterrupted run's bytes.
fn sorted_metadata(bytes: Vec<u8>) -> Result<Vec<u8>> {
    let bad = |detail: &str| Error::shape("checkpoint", detail.to_string());
    let len = bytes
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .map(u64::from_le_bytes)
        .ok_or_else(|| bad("a file without its header"))? as usize;
    let header = bytes.get(8..8 + len).ok_or_else(|| bad("a short header"))?;
    let mut json: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|e| bad(&e.to_string()))?;
    if let Some(serde_json::Value::Object(meta)) = json.get_mut("__metadata__") {
        let mut entries: Vec<_> = std::mem::take(meta).into_iter().collect();
        entries.sort_by(|a, b| a.0.cmp(&b.0));
        meta.extend(entries);
    }
    let mut text = serde_json::to_vec(&json).map_err(|e| bad(&e.to_string()))?;
    // The data stays aligned: the header is padded with spaces to a multiple of 8 bytes.
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - len);
    out.extend((text.len() as u64).to_le_bytes());
    out.extend(&text);
    out.extend(&bytes[8 + len..]);
    Ok(out)
}

fn view(dtype: Dtype, shape: Vec<usize>, data: &[u8]) -> Result<TensorView<'_>> {
    TensorView::new(dtype, shape, data).map_err(|e| Error::shape("checkpoint", e.to_string()))
}
