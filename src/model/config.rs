//! Model configuration: from the weight file's `__metadata__` JSON when present, otherwise from
//! tensor shapes plus the paper's ResNet34 defaults, always overridable by the caller.

use serde::{Deserialize, Serialize};

use crate::kernels::scoring::{LogMode, ScoreWeights};

/// Everything the graph needs that is not a tensor. Field names are the metadata schema
/// (`"dsup_config"` key of the safetensors `__metadata__`, a JSON object; every field optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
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
    pub fn tokens(&self) -> usize {
        self.anchor_rows * self.anchor_cols
    }

    pub fn head_dim(&self) -> usize {
        self.d_model / self.heads
    }

    pub fn log_mode(&self) -> LogMode {
        if self.stable_scores {
            LogMode::Stable
        } else {
            LogMode::Official
        }
    }
}

/// Caller overrides applied after the file's metadata.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    pub image_size: Option<(usize, usize)>,
    pub anchors: Option<(usize, usize)>,
    pub top_k: Option<usize>,
    pub stable_scores: Option<bool>,
}
