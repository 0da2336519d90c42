//! Model configuration: from the weight file's `__metadata__` JSON when present, otherwise from
//! tensor shapes plus the paper's ResNet34 defaults, always overridable by the caller.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::kernels::topk::MAX_K;
use crate::model::weights::WeightFile;
use crate::Size;

/// Everything the graph needs that is not a tensor. Field names are the metadata schema
/// (`"dsup_config"` key of the safetensors `__metadata__`, a JSON object; every field optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Backbone input, pixels.
    pub image_width: usize,
    pub image_height: usize,
    /// The adaptive pool's output grid; `anchor_rows * anchor_cols` image tokens.
    pub anchor_rows: usize,
    pub anchor_cols: usize,
    pub d_model: usize,
    pub d_ffn: usize,
    pub heads: usize,
    pub decoder_layers: usize,
    pub refinement_layers: usize,
    /// Candidates kept for refinement.
    pub top_k: usize,
    pub vocab_size: usize,
    pub poses: usize,
    pub layer_norm_eps: f32,
    pub score: ScoreWeights,
    /// `true`: log-sum-exp forms instead of the official two-step fp32 logarithms.
    pub stable_scores: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            image_width: 2048,
            image_height: 512,
            anchor_rows: 16,
            anchor_cols: 64,
            d_model: 256,
            d_ffn: 1024,
            heads: 8,
            decoder_layers: 3,
            refinement_layers: 3,
            top_k: 256,
            vocab_size: 8192,
            poses: 40,
            layer_norm_eps: 1e-5,
            score: ScoreWeights::default(),
            stable_scores: false,
        }
    }
}

impl ModelConfig {
    pub fn image_size(&self) -> Size {
        Size::new(self.image_width, self.image_height)
    }

    /// The image-token grid (`anchor_cols` wide, `anchor_rows` high).
    pub fn anchor_grid(&self) -> Size {
        Size::new(self.anchor_cols, self.anchor_rows)
    }

    pub fn tokens(&self) -> usize {
        self.anchor_rows * self.anchor_cols
    }

    pub fn head_dim(&self) -> usize {
        self.d_model / self.heads
    }

    /// Floats of one trajectory: `(x, y, heading)` per pose.
    pub fn pose_floats(&self) -> usize {
        self.poses * 3
    }
}

/// Coefficients of the official score formula (DriveSuprim's weighted sum of log-probabilities
/// of the imitation softmax and the eight metric sigmoids); `Default` is the official one.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScoreWeights {
    pub imi: f32,
    pub tl: f32,
    pub nc: f32,
    pub dac: f32,
    pub ddc: f32,
    pub group: f32,
    pub ttc: f32,
    pub ep: f32,
    pub lk: f32,
    pub hc: f32,
}

impl Default for ScoreWeights {
    fn default() -> Self {
        Self {
            imi: 0.02,
            tl: 0.1,
            nc: 0.5,
            dac: 0.5,
            ddc: 0.3,
            group: 6.0,
            ttc: 5.0,
            ep: 5.0,
            lk: 2.0,
            hc: 1.0,
        }
    }
}

impl ScoreWeights {
    /// In the order the scoring kernel takes them.
    pub fn coefficients(&self) -> [f32; 10] {
        [
            self.imi, self.tl, self.nc, self.dac, self.ddc, self.group, self.ttc, self.ep, self.lk,
            self.hc,
        ]
    }
}

/// Caller overrides applied after the file's metadata.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    pub image_size: Option<Size>,
    /// The image-token grid (columns x rows).
    pub anchors: Option<Size>,
    pub top_k: Option<usize>,
    pub stable_scores: Option<bool>,
}

const TRAJ: &str = "_trajectory_head";
const REFINE: &str = "_trajectory_offset_head";

fn count_layers(wf: &WeightFile, prefix: &str) -> usize {
    (0..)
        .take_while(|i| wf.contains(&format!("{prefix}.layers.{i}.norm1.weight")))
        .count()
}

/// The configuration: defaults, then the file's `dsup_config` metadata, then tensor shapes for
/// what shapes determine, then the caller's overrides.
pub fn resolve_config(wf: &WeightFile, overrides: &Overrides) -> Result<ModelConfig> {
    let mut cfg = match wf.metadata("dsup_config") {
        Some(json) => serde_json::from_str::<ModelConfig>(json).map_err(|e| Error::Weights {
            path: wf.path().to_path_buf(),
            detail: format!("metadata 'dsup_config' is not a valid config: {e}"),
        })?,
        None => ModelConfig::default(),
    };
    let shape = |name: &str, rank: usize| -> Result<Vec<usize>> {
        let s = wf.shape(name)?;
        if s.len() != rank {
            return Err(Error::Tensor {
                name: name.to_string(),
                detail: format!("shape {s:?}, expected rank {rank}"),
            });
        }
        Ok(s)
    };
    let vocab = shape(&format!("{TRAJ}.vocab"), 3)?;
    if vocab[2] != 3 {
        return Err(Error::Tensor {
            name: format!("{TRAJ}.vocab"),
            detail: format!("shape {vocab:?}, expected [n, poses, 3]"),
        });
    }
    cfg.vocab_size = vocab[0];
    cfg.poses = vocab[1];
    let kv = shape("_keyval_embedding.weight", 2)?;
    cfg.d_model = kv[1];
    cfg.d_ffn = shape(&format!("{TRAJ}.transformer.layers.0.linear1.weight"), 2)?[0];
    cfg.decoder_layers = count_layers(wf, &format!("{TRAJ}.transformer"));
    cfg.refinement_layers = count_layers(wf, &format!("{REFINE}.transformer_blocks.0"));
    if let Some(size) = overrides.image_size {
        cfg.image_width = size.width;
        cfg.image_height = size.height;
    }
    if let Some(grid) = overrides.anchors {
        cfg.anchor_rows = grid.height;
        cfg.anchor_cols = grid.width;
    }
    if let Some(k) = overrides.top_k {
        cfg.top_k = k;
    }
    if let Some(s) = overrides.stable_scores {
        cfg.stable_scores = s;
    }
    let bad = |detail: String| Error::Weights {
        path: wf.path().to_path_buf(),
        detail,
    };
    if cfg.tokens() != kv[0] {
        return Err(bad(format!(
            "anchor grid {}x{} = {} tokens, but _keyval_embedding.weight has {} rows",
            cfg.anchor_rows,
            cfg.anchor_cols,
            cfg.tokens(),
            kv[0]
        )));
    }
    if cfg.heads == 0 || cfg.d_model % cfg.heads != 0 || cfg.head_dim() % 4 != 0 {
        return Err(bad(format!(
            "d_model {} with {} heads: head_dim must be a multiple of 4",
            cfg.d_model, cfg.heads
        )));
    }
    if cfg.top_k == 0 || cfg.top_k > cfg.vocab_size || cfg.top_k > MAX_K {
        return Err(bad(format!(
            "top_k {} must be in 1..=min(vocabulary {}, {MAX_K})",
            cfg.top_k, cfg.vocab_size
        )));
    }
    if cfg.decoder_layers == 0 || cfg.refinement_layers == 0 {
        return Err(bad("no decoder layers found".into()));
    }
    if cfg.image_width % 32 != 0
        || cfg.image_height % 32 != 0
        || cfg.image_width == 0
        || cfg.image_height == 0
    {
        return Err(bad(format!(
            "image size {} must be a positive multiple of 32",
            cfg.image_size()
        )));
    }
    if !cfg.pose_floats().is_multiple_of(4) {
        return Err(bad(format!(
            "{} poses x 3 must be a multiple of 4",
            cfg.poses
        )));
    }
    Ok(cfg)
}
