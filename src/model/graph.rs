//! The DriveSuprim weights on the GPU, loaded strictly from the official state_dict names.

use crate::error::{Error, Result};
use crate::gpu::{Engine, GpuTensor};
use crate::model::backbone::ResNet34;
use crate::model::config::{ModelConfig, Overrides};
use crate::model::heads::Heads;
use crate::model::layers::{DecoderLayer, Linear, Norm};
use crate::model::weights::WeightFile;

const TRAJ: &str = "_trajectory_head";
const REFINE: &str = "_trajectory_offset_head";
/// Built by the official model but never used in its forward pass.
const UNUSED_PREFIX: &str = "_trajectory_offset_head.encoder.";

/// The vocabulary encoder (`MemoryEffTransformer`): bias-free attention projections.
pub struct VocabEncoder {
    pub qkv: Linear,
    pub out: Linear,
    pub linear1: Linear,
    pub linear2: Linear,
    pub norm1: Norm,
    pub norm3: Norm,
}

pub struct Graph {
    pub backbone: ResNet34,
    pub downscale: Linear,
    pub keyval: GpuTensor,
    /// `_status_encoding` with the last stage-1 LayerNorm's beta added to its bias.
    pub status: Linear,
    pub vocab: GpuTensor,
    pub pos_embed0: Linear,
    pub pos_embed2: Linear,
    pub encoder: VocabEncoder,
    pub decoder: Vec<DecoderLayer>,
    pub heads: Heads,
    pub refine_downscale: Linear,
    pub refine_decoder: Vec<DecoderLayer>,
    pub refine_heads: Heads,
    /// CPU copy of the vocabulary, `[n, poses * 3]`.
    pub vocab_host: Vec<f32>,
    pub params: usize,
}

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
    if let Some((h, w)) = overrides.image_size {
        cfg.image_height = h;
        cfg.image_width = w;
    }
    if let Some((r, c)) = overrides.anchors {
        cfg.anchor_rows = r;
        cfg.anchor_cols = c;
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
    if cfg.top_k == 0 || cfg.top_k > cfg.vocab_size || cfg.top_k > crate::kernels::topk::MAX_K {
        return Err(bad(format!(
            "top_k {} must be in 1..=min(vocabulary {}, {})",
            cfg.top_k,
            cfg.vocab_size,
            crate::kernels::topk::MAX_K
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
            "image size {}x{} must be a positive multiple of 32",
            cfg.image_width, cfg.image_height
        )));
    }
    Ok(cfg)
}

impl Graph {
    pub fn load(engine: &Engine, wf: &WeightFile, cfg: &ModelConfig) -> Result<Self> {
        let (d, f) = (cfg.d_model, cfg.d_ffn);
        let backbone = ResNet34::load(engine, wf, (cfg.image_height, cfg.image_width))?;
        let c = backbone.out_channels;
        let conv1x1 = |name: &str| -> Result<Linear> {
            let w = wf.take(&format!("{name}.weight"), &[d, c, 1, 1])?;
            let b = wf.take(&format!("{name}.bias"), &[d])?;
            Linear::from_data(engine, name, &w, Some(&b), d, c)
        };
        let downscale = conv1x1("downscale_layer")?;
        let refine_downscale = conv1x1(&format!("{REFINE}.downscale_layers.0"))?;
        let keyval = wf.take("_keyval_embedding.weight", &[cfg.tokens(), d])?;
        let status_w = wf.take("_status_encoding.weight", &[d, 8])?;
        let status_bias = wf.take("_status_encoding.bias", &[d])?;
        // tr_out + status: the status encoding is added to the last stage-1 LayerNorm's output,
        // so it folds into that norm's beta (one row per batch item, computed per frame).
        let last_beta = wf.take(
            &format!(
                "{TRAJ}.transformer.layers.{}.norm3.bias",
                cfg.decoder_layers - 1
            ),
            &[d],
        )?;
        let fused_bias: Vec<f32> = status_bias
            .iter()
            .zip(&last_beta)
            .map(|(a, b)| a + b)
            .collect();
        let status = Linear::from_data(
            engine,
            "_status_encoding",
            &status_w,
            Some(&fused_bias),
            d,
            8,
        )?;
        let pc = cfg.poses * 3;
        let vocab_host = wf.take(&format!("{TRAJ}.vocab"), &[cfg.vocab_size, cfg.poses, 3])?;
        let enc = format!("{TRAJ}.encoder");
        let mut qkv = Vec::with_capacity(3 * d * d);
        for p in ["to_q", "to_k", "to_v"] {
            qkv.extend(wf.take(&format!("{enc}.self_attn.{p}.weight"), &[d, d])?);
        }
        let encoder = VocabEncoder {
            qkv: Linear::from_data(engine, &enc, &qkv, None, 3 * d, d)?,
            out: Linear::load(engine, wf, &format!("{enc}.self_attn.to_out"), d, d, false)?,
            linear1: Linear::load(engine, wf, &format!("{enc}.linear1"), f, d, true)?,
            linear2: Linear::load(engine, wf, &format!("{enc}.linear2"), d, f, true)?,
            norm1: Norm::load(engine, wf, &format!("{enc}.norm1"), d)?,
            norm3: Norm::load(engine, wf, &format!("{enc}.norm3"), d)?,
        };
        let pos_hidden = wf
            .shape(&format!("{TRAJ}.pos_embed.0.weight"))?
            .first()
            .copied()
            .unwrap_or(0);
        let decoder = (0..cfg.decoder_layers)
            .map(|i| {
                DecoderLayer::load(engine, wf, &format!("{TRAJ}.transformer.layers.{i}"), d, f)
            })
            .collect::<Result<Vec<_>>>()?;
        let refine_decoder = (0..cfg.refinement_layers)
            .map(|i| {
                DecoderLayer::load(
                    engine,
                    wf,
                    &format!("{REFINE}.transformer_blocks.0.layers.{i}"),
                    d,
                    f,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let graph = Self {
            backbone,
            downscale,
            keyval: engine.upload_f32("_keyval_embedding", &keyval, &[cfg.tokens(), d])?,
            status,
            vocab: engine.upload_f32("vocabulary", &vocab_host, &[cfg.vocab_size, pc])?,
            pos_embed0: Linear::load(
                engine,
                wf,
                &format!("{TRAJ}.pos_embed.0"),
                pos_hidden,
                pc,
                true,
            )?,
            pos_embed2: Linear::load(
                engine,
                wf,
                &format!("{TRAJ}.pos_embed.2"),
                d,
                pos_hidden,
                true,
            )?,
            encoder,
            decoder,
            heads: Heads::load(engine, wf, &format!("{TRAJ}.heads"), d)?,
            refine_downscale,
            refine_decoder,
            refine_heads: Heads::load(engine, wf, &format!("{REFINE}.multi_stage_heads.0"), d)?,
            vocab_host,
            params: 0,
        };
        let unexpected: Vec<String> = wf
            .unused()
            .into_iter()
            .filter(|n| !n.starts_with(UNUSED_PREFIX) && !n.ends_with("num_batches_tracked"))
            .collect();
        if !unexpected.is_empty() {
            let shown: Vec<&str> = unexpected.iter().take(8).map(String::as_str).collect();
            return Err(Error::Weights {
                path: wf.path().to_path_buf(),
                detail: format!(
                    "{} tensor(s) the model does not use (wrong variant or misnamed?): {}{}",
                    unexpected.len(),
                    shown.join(", "),
                    if unexpected.len() > 8 { ", ..." } else { "" }
                ),
            });
        }
        let params = wf
            .names()
            .iter()
            .filter(|n| !n.starts_with(UNUSED_PREFIX))
            .filter_map(|n| wf.shape(n).ok())
            .map(|s| s.iter().product::<usize>())
            .sum();
        Ok(Self { params, ..graph })
    }
}
