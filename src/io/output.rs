//! Plans as JSON Lines or CSV, written atomically (temporary file, then rename).

use std::path::Path;

use serde_json::{json, Value};

use crate::error::Result;
use crate::model::Plan;

/// How plans are written.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Format {
    /// One JSON object per frame and line (see [`to_json`]).
    Jsonl,
    /// A flat table with one row per pose (see [`CSV_HEADER`]); top-k candidates are not
    /// written.
    Csv,
}

/// The outcome for one frame.
#[derive(Clone, Debug)]
pub struct FrameResult {
    /// The frame's id.
    pub frame: String,
    /// The plan, or the message saying why the frame has none.
    pub outcome: std::result::Result<Plan, String>,
    /// The view rotation the plan was made on, if any: the trajectory is then in the rotated
    /// frame, and JSON adds it rotated back as `trajectory_original`.
    pub rotation_deg: Option<f64>,
    /// What made the plan, written into a planned JSON record as `made_by`.
    pub made_by: Option<MadeBy>,
}

impl FrameResult {
    /// A result for a plan made on the unrotated view.
    pub fn new(frame: String, outcome: std::result::Result<Plan, String>) -> Self {
        Self {
            frame,
            outcome,
            rotation_deg: None,
            made_by: None,
        }
    }
}

/// What made a run's plans: the weight file's content and every option that changes a plan or
/// its record's fields. Planned JSON Lines records carry it as `made_by`, and `--resume` keeps
/// only records made the same way (see [`MadeBy::mismatch`]).
#[derive(Clone, Debug, PartialEq)]
pub struct MadeBy {
    /// [`content_hash`] of the weight file's bytes.
    pub weights: u64,
    /// The backbone input size.
    pub image_size: crate::Size,
    /// Candidates refined.
    pub top_k: usize,
    /// `f32`, `f16` or `f16-arithmetic`.
    pub precision: String,
    /// How frames became the model input: `cameras`, `stitched`, or `rotated N degrees` (the
    /// crop-and-shift view).
    pub input: String,
    /// Whether records list the top-k candidates.
    pub with_top_k: bool,
}

impl MadeBy {
    /// As written in records.
    pub fn to_json(&self) -> Value {
        json!({
            "weights": format!("fnv64:{:016x}", self.weights),
            "image_size": self.image_size.to_string(),
            "top_k": self.top_k,
            "precision": self.precision,
            "input": self.input,
            "with_top_k": self.with_top_k,
        })
    }

    /// How a record's `made_by` (`None`: the record has none) differs from this run's, naming
    /// the first setting that does; `None` when they agree.
    pub fn mismatch(&self, theirs: Option<&Value>) -> Option<String> {
        let Some(Value::Object(theirs)) = theirs else {
            return Some(
                "records without 'made_by' (written by an earlier version, or edited)".into(),
            );
        };
        let ours = match self.to_json() {
            Value::Object(m) => m,
            _ => unreachable!("made_by is an object"),
        };
        let keys = ours
            .keys()
            .chain(theirs.keys().filter(|k| !ours.contains_key(*k)));
        keys.map(String::as_str).find_map(|key| {
            let (mine, other) = (ours.get(key), theirs.get(key));
            let spell = |v: Option<&Value>| v.map_or("nothing".to_string(), Value::to_string);
            (mine != other).then(|| {
                format!(
                    "records made with {key} {}, this run's is {}",
                    spell(other),
                    spell(mine)
                )
            })
        })
    }
}

/// Which weights made a plan: see [`crate::files::content_hash`].
pub use crate::files::content_hash;

/// Seconds between poses of the official trajectory sampling.
const POSE_INTERVAL_S: f32 = 0.1;

/// One JSON object: the plan (`score` is `null` when it is not finite, which JSON cannot hold),
/// or `{"frame", "error"}`.
pub fn to_json(r: &FrameResult, with_top_k: bool) -> Value {
    match &r.outcome {
        Ok(p) => {
            let mut v = json!({
                "frame": r.frame,
                "vocab_index": p.vocab_index,
                "score": p.score,
                "trajectory": p.trajectory,
            });
            if let Some(theta) = r.rotation_deg {
                v["rotation_deg"] = json!(theta);
                v["trajectory_original"] = json!(crate::augment::rotation::into_original_frame(
                    &p.trajectory,
                    theta
                ));
            }
            if let Some(made_by) = &r.made_by {
                v["made_by"] = made_by.to_json();
            }
            if with_top_k {
                v["top_k"] = p
                    .top_k
                    .iter()
                    .map(|c| {
                        json!({"vocab_index": c.vocab_index, "stage1_score": c.stage1_score,
                               "refinement_score": c.refinement_score})
                    })
                    .collect();
            }
            v
        }
        Err(e) => json!({"frame": r.frame, "error": e}),
    }
}

/// A field quoted as RFC 4180 asks wherever it holds a separator, a quote or a line break (a
/// lone carriage return included: readers end a row there too).
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// The CSV header: a flat table, one row per pose of each plan, one row per failed frame.
pub const CSV_HEADER: &str = "frame,vocab_index,score,pose,time_s,x,y,heading,error\n";

/// One frame's CSV rows.
pub fn csv_rows(r: &FrameResult) -> String {
    let id = csv_field(&r.frame);
    let mut out = String::new();
    match &r.outcome {
        Ok(p) => {
            for (i, [x, y, h]) in p.trajectory.iter().enumerate() {
                let t = (i + 1) as f32 * POSE_INTERVAL_S;
                out += &format!(
                    "{id},{},{},{i},{t:.1},{x},{y},{h},\n",
                    p.vocab_index, p.score
                );
            }
        }
        Err(e) => out += &format!("{id},,,,,,,,{}\n", csv_field(e)),
    }
    out
}

/// The whole table.
pub fn to_csv(results: &[FrameResult]) -> String {
    CSV_HEADER.to_string() + &results.iter().map(csv_rows).collect::<String>()
}

/// One frame's record: a JSON line, or its CSV rows.
pub fn record(r: &FrameResult, format: Format, with_top_k: bool) -> String {
    match format {
        Format::Csv => csv_rows(r),
        Format::Jsonl => to_json(r, with_top_k).to_string() + "\n",
    }
}

/// All frames' records as one text: a header and rows for CSV, one line per frame for JSON
/// Lines.
pub fn render(results: &[FrameResult], format: Format, with_top_k: bool) -> String {
    match format {
        Format::Csv => to_csv(results),
        Format::Jsonl => results
            .iter()
            .map(|r| record(r, format, with_top_k))
            .collect(),
    }
}

/// Writes `text` to `path` atomically (see [`crate::files::AtomicFile`]).
pub fn write_atomically(path: &Path, text: &str) -> Result<()> {
    crate::files::write_atomically(path, text.as_bytes())
}
