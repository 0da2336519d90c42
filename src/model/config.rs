//! Model configuration: the backbone's defaults (from the paper's configurations), then the
//! weight file's `__metadata__` JSON when present, then tensor shapes, always overridable by
//! the caller.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::kernels::topk::MAX_K;
use crate::model::weights::WeightFile;
use crate::Size;

/// The image encoder: the three DriveSuprim released.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackboneKind {
    /// ResNet34 (timm naming), 2048x512 input.
    #[serde(rename = "resnet34")]
    ResNet34,
    /// V2-99: VoVNet-99 with effective squeeze-excitation, 2048x512 input, BGR.
    Vov,
    /// ViT-L/16 (DINOv2-style, LayerScale), 1024x256 input.
    Vit,
}

impl BackboneKind {
    /// Every backbone, in `dsup_config` order.
    pub const ALL: [BackboneKind; 3] =
        [BackboneKind::ResNet34, BackboneKind::Vov, BackboneKind::Vit];

    /// The name in `dsup_config`.
    pub fn name(self) -> &'static str {
        match self {
            BackboneKind::ResNet34 => "resnet34",
            BackboneKind::Vov => "vov",
            BackboneKind::Vit => "vit",
        }
    }

    /// How people call it.
    pub fn title(self) -> &'static str {
        match self {
            BackboneKind::ResNet34 => "ResNet34",
            BackboneKind::Vov => "V2-99 (VoVNet-99-eSE)",
            BackboneKind::Vit => "ViT-L/16",
        }
    }

    /// A tensor only this backbone's weight files have.
    fn marker(self) -> &'static str {
        match self {
            BackboneKind::ResNet34 => "_backbone.image_encoder.conv1.weight",
            BackboneKind::Vov => "_backbone.image_encoder.stem.stem_1/conv.weight",
            BackboneKind::Vit => "_backbone.image_encoder.pretrained.patch_embed.proj.weight",
        }
    }

    /// The backbone whose tensors `wf` holds, if any.
    pub fn detect(wf: &WeightFile) -> Option<Self> {
        Self::ALL.into_iter().find(|k| wf.contains(k.marker()))
    }
}

/// Everything the graph needs that is not a tensor. Field names are the metadata schema
/// (`"dsup_config"` key of the safetensors `__metadata__`, a JSON object; every field optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// The image encoder.
    pub backbone: BackboneKind,
    /// Backbone input width, pixels.
    pub image_width: usize,
    /// Backbone input height, pixels.
    pub image_height: usize,
    /// The adaptive pool's output grid; `anchor_rows * anchor_cols` image tokens.
    pub anchor_rows: usize,
    /// See `anchor_rows`.
    pub anchor_cols: usize,
    /// Width of the decoders' tokens.
    pub d_model: usize,
    /// Width of the decoders' feed-forward layers.
    pub d_ffn: usize,
    /// Attention heads of the decoders.
    pub heads: usize,
    /// Layers of the decoder over the whole vocabulary.
    pub decoder_layers: usize,
    /// Layers of the refinement decoder over the top-k candidates.
    pub refinement_layers: usize,
    /// Candidates kept for refinement.
    pub top_k: usize,
    /// Trajectories in the vocabulary.
    pub vocab_size: usize,
    /// Poses per trajectory (40: 4 s at 10 Hz).
    pub poses: usize,
    /// The decoders' LayerNorm epsilon.
    pub layer_norm_eps: f32,
    /// The score formula's weights.
    pub score: ScoreWeights,
    /// `true`: log-sum-exp forms instead of the official two-step fp32 logarithms.
    pub stable_scores: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            backbone: BackboneKind::ResNet34,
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
    /// The paper's configuration for `backbone`: ResNet34 and V2-99 see 2048x512 and make a
    /// 16x64 token grid, ViT-L sees 1024x256 and pools to 8x32.
    pub fn for_backbone(backbone: BackboneKind) -> Self {
        let base = Self {
            backbone,
            ..Self::default()
        };
        match backbone {
            BackboneKind::ResNet34 | BackboneKind::Vov => base,
            BackboneKind::Vit => Self {
                image_width: 1024,
                image_height: 256,
                anchor_rows: 8,
                anchor_cols: 32,
                ..base
            },
        }
    }

    /// The backbone input size.
    pub fn image_size(&self) -> Size {
        Size::new(self.image_width, self.image_height)
    }

    /// The image-token grid (`anchor_cols` wide, `anchor_rows` high).
    pub fn anchor_grid(&self) -> Size {
        Size::new(self.anchor_cols, self.anchor_rows)
    }

    /// Image tokens per frame.
    pub fn tokens(&self) -> usize {
        self.anchor_rows * self.anchor_cols
    }

    /// Width of one decoder attention head.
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
    /// Weight of the imitation log-softmax.
    pub imi: f32,
    /// Weight of log(traffic-light compliance).
    pub tl: f32,
    /// Weight of log(no at-fault collision).
    pub nc: f32,
    /// Weight of log(drivable-area compliance).
    pub dac: f32,
    /// Weight of log(driving-direction compliance).
    pub ddc: f32,
    /// Weight of the log of the weighted sum of the four metrics below.
    pub group: f32,
    /// Time to collision, inside the group.
    pub ttc: f32,
    /// Ego progress, inside the group.
    pub ep: f32,
    /// Lane keeping, inside the group.
    pub lk: f32,
    /// History comfort, inside the group.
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
    /// The backbone input size.
    pub image_size: Option<Size>,
    /// The image-token grid (columns x rows).
    pub anchors: Option<Size>,
    /// Candidates kept for refinement.
    pub top_k: Option<usize>,
    /// See [`ModelConfig::stable_scores`].
    pub stable_scores: Option<bool>,
}

/// The longest side of a backbone input any configuration may ask for.
pub const MAX_INPUT_SIDE: usize = 16384;
/// The most backbone input pixels any configuration may ask for (a 4096 x 4096 image; the
/// paper's inputs have a million). Larger sizes are refused before anything is allocated.
pub const MAX_INPUT_PIXELS: usize = 4096 * 4096;
/// The most image tokens (anchor rows x columns) a configuration may ask for.
pub const MAX_TOKENS: usize = 1 << 16;

const TRAJ: &str = "_trajectory_head";
const REFINE: &str = "_trajectory_offset_head";

fn count_layers(wf: &WeightFile, prefix: &str) -> usize {
    (0..)
        .take_while(|i| wf.contains(&format!("{prefix}.layers.{i}.norm1.weight")))
        .count()
}

/// The ranges of the real-valued settings, each error naming its key: LayerNorm's epsilon in
/// (0, 0.1] (the official 1e-5; a negative one takes the square root of a negative variance, a
/// huge one flattens every token to the same value) and the score weights finite and not
/// negative (a negative weight rewards what the metric penalises), the group's not all zero.
fn check_values(cfg: &ModelConfig) -> std::result::Result<(), String> {
    let eps = cfg.layer_norm_eps;
    if !(eps.is_finite() && eps > 0.0 && eps <= 0.1) {
        return Err(format!(
            "dsup_config 'layer_norm_eps' is {eps}; it must be in (0, 0.1] (the official value is 1e-5)"
        ));
    }
    let s = &cfg.score;
    let named = [
        ("imi", s.imi),
        ("tl", s.tl),
        ("nc", s.nc),
        ("dac", s.dac),
        ("ddc", s.ddc),
        ("group", s.group),
        ("ttc", s.ttc),
        ("ep", s.ep),
        ("lk", s.lk),
        ("hc", s.hc),
    ];
    if let Some((key, v)) = named.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
        return Err(format!(
            "dsup_config 'score.{key}' is {v}; score weights must be finite and not negative"
        ));
    }
    if s.ttc + s.ep + s.lk + s.hc <= 0.0 {
        return Err(
            "dsup_config 'score': ttc, ep, lk and hc are all 0; the group's weighted sum needs one"
                .into(),
        );
    }
    Ok(())
}

/// The configuration: defaults, then the file's `dsup_config` metadata, then tensor shapes for
/// what shapes determine, then the caller's overrides.
pub fn resolve_config(wf: &WeightFile, overrides: &Overrides) -> Result<ModelConfig> {
    let bad = |detail: String| Error::Weights {
        path: wf.path().to_path_buf(),
        detail,
    };
    let metadata: serde_json::Map<String, serde_json::Value> = match wf.metadata("dsup_config") {
        Some(json) => serde_json::from_str(json)
            .map_err(|e| bad(format!("metadata 'dsup_config' is not a JSON object: {e}")))?,
        None => serde_json::Map::new(),
    };
    let detected = BackboneKind::detect(wf);
    let named = match metadata.get("backbone") {
        Some(v) => Some(
            serde_json::from_value::<BackboneKind>(v.clone())
                .map_err(|e| bad(format!("metadata 'dsup_config' has backbone {v}: {e}")))?,
        ),
        None => None,
    };
    let backbone = match (named, detected) {
        (Some(n), Some(d)) if n != d => {
            return Err(bad(format!(
                "dsup_config names the {} backbone, but the tensors are a {}'s",
                n.title(),
                d.title()
            )))
        }
        (Some(k), _) | (None, Some(k)) => k,
        (None, None) => {
            return Err(bad(format!(
                "no backbone tensors: expected one of {}",
                BackboneKind::ALL.map(BackboneKind::marker).join(", ")
            )))
        }
    };
    // The file's keys over the backbone's defaults; a key the schema does not know is an error.
    let mut merged = match serde_json::to_value(ModelConfig::for_backbone(backbone)) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => unreachable!("a config serialises to an object"),
    };
    merged.extend(metadata);
    let mut cfg: ModelConfig = serde_json::from_value(serde_json::Value::Object(merged))
        .map_err(|e| bad(format!("metadata 'dsup_config' is not a valid config: {e}")))?;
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
    check_config(&cfg).map_err(bad)?;
    if cfg.tokens() != kv[0] {
        return Err(bad(format!(
            "anchor grid {}x{} = {} tokens, but _keyval_embedding.weight has {} rows",
            cfg.anchor_rows,
            cfg.anchor_cols,
            cfg.tokens(),
            kv[0]
        )));
    }
    Ok(cfg)
}

/// The checks every configuration passes, whether read from a file or described for a fresh
/// model: sizes bounded (with checked products) before anything is sized from them, the real
/// values in range, heads that divide the width, a top-k within the vocabulary, decoder layers,
/// an image size the backbone takes and whole vec4s of poses.
pub fn check_config(cfg: &ModelConfig) -> std::result::Result<(), String> {
    // Sizes from the metadata or the caller, bounded (with checked products) before anything
    // is sized from them.
    let (w, h) = (cfg.image_width, cfg.image_height);
    if w > MAX_INPUT_SIDE
        || h > MAX_INPUT_SIDE
        || w.checked_mul(h).is_none_or(|p| p > MAX_INPUT_PIXELS)
    {
        return Err(format!(
            "image size {w}x{h} (dsup_config image_width and image_height, or the image size asked for) is beyond the supported {MAX_INPUT_SIDE} pixels a side and {MAX_INPUT_PIXELS} pixels"
        ));
    }
    if cfg
        .anchor_rows
        .checked_mul(cfg.anchor_cols)
        .is_none_or(|t| t == 0 || t > MAX_TOKENS)
    {
        return Err(format!(
            "anchor grid {}x{} must hold 1 to {MAX_TOKENS} tokens (anchor_rows, anchor_cols)",
            cfg.anchor_rows, cfg.anchor_cols
        ));
    }
    check_values(cfg)?;
    if cfg.heads == 0 || !cfg.d_model.is_multiple_of(cfg.heads) || !cfg.head_dim().is_multiple_of(4)
    {
        return Err(format!(
            "d_model {} with {} heads: head_dim must be a multiple of 4",
            cfg.d_model, cfg.heads
        ));
    }
    if cfg.top_k == 0 || cfg.top_k > cfg.vocab_size || cfg.top_k > MAX_K {
        return Err(format!(
            "top_k {} must be in 1..=min(vocabulary {}, {MAX_K})",
            cfg.top_k, cfg.vocab_size
        ));
    }
    if cfg.decoder_layers == 0 || cfg.refinement_layers == 0 {
        return Err("no decoder layers found".into());
    }
    let (w, h) = (cfg.image_width, cfg.image_height);
    let (ok, rule) = match cfg.backbone {
        BackboneKind::ResNet34 => (
            w % 32 == 0 && h % 32 == 0 && w > 0 && h > 0,
            "a positive multiple of 32",
        ),
        // Ceil-mode pools take any size; below 32 the last stages would have nothing to see.
        BackboneKind::Vov => (w >= 32 && h >= 32, "at least 32x32"),
        // The patch size is checked against the weights at load.
        BackboneKind::Vit => (w >= 16 && h >= 16, "at least 16x16"),
    };
    if !ok {
        return Err(format!(
            "image size {} must be {rule} for the {} backbone",
            cfg.image_size(),
            cfg.backbone.title()
        ));
    }
    if !cfg.pose_floats().is_multiple_of(4) {
        return Err(format!("{} poses x 3 must be a multiple of 4", cfg.poses));
    }
    Ok(())
}
