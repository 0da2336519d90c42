//! The DriveSuprim weights on the GPU, loaded strictly from the official state_dict names.

use crate::error::{Error, Result};
use crate::gpu::GpuTensor;
use crate::model::backbone::Backbone;
use crate::model::config::ModelConfig;
use crate::model::frame::EgoStatus;
use crate::model::heads::Heads;
use crate::model::layers::{DecoderLayer, FeedForwardBlock, Linear, Norm, SelfAttentionBlock};
use crate::model::weights::Loader;

const TRAJ: &str = "_trajectory_head";
const REFINE: &str = "_trajectory_offset_head";
/// Built by the official model but never used in its forward pass.
const UNUSED_PREFIX: &str = "_trajectory_offset_head.encoder.";

/// The vocabulary encoder (`MemoryEffTransformer`): bias-free attention projections.
pub struct VocabEncoder {
    /// `self_attn.to_q`, `to_k` and `to_v` stacked: one bias-free projection, `d -> 3d`.
    pub qkv: Linear,
    /// `self_attn.to_out`, bias-free, `d -> d`.
    pub out: Linear,
    /// `linear1`: the feed-forward expansion, `d -> ffn`.
    pub linear1: Linear,
    /// `linear2`: the feed-forward projection back, `ffn -> d`.
    pub linear2: Linear,
    /// `norm1`, over the attention residual.
    pub norm1: Norm,
    /// `norm3`, over the feed-forward residual (the encoder has no `norm2`).
    pub norm3: Norm,
}

impl VocabEncoder {
    /// The attention sub-block: `qkv`, `out`, `norm1`.
    pub fn self_attention(&self) -> SelfAttentionBlock<'_> {
        SelfAttentionBlock {
            qkv: &self.qkv,
            out: &self.out,
            norm: &self.norm1,
        }
    }

    /// The feed-forward sub-block: `linear1`, `linear2`, `norm3`.
    pub fn feed_forward(&self) -> FeedForwardBlock<'_> {
        FeedForwardBlock {
            linear1: &self.linear1,
            linear2: &self.linear2,
            norm: &self.norm3,
        }
    }
}

/// Every weight the model's forward pass uses, on the GPU.
pub struct Graph {
    /// The image encoder, `_backbone.image_encoder`.
    pub backbone: Backbone,
    /// `downscale_layer`: the 1x1 conv from backbone channels to `d`, as a Linear; it gives the
    /// stage-1 memory.
    pub downscale: Linear,
    /// `_keyval_embedding.weight`, `[tokens, d]`: the learned positional embedding added to the
    /// stage-1 memory.
    pub keyval: GpuTensor,
    /// `_status_encoding` with the last stage-1 LayerNorm's beta added to its bias.
    pub status: Linear,
    /// `_trajectory_head.vocab`, the trajectory vocabulary, `[n, poses * 3]`.
    pub vocab: GpuTensor,
    /// `_trajectory_head.pos_embed.0`: the vocabulary embedding's first layer,
    /// `poses * 3 -> hidden` (a ReLU follows).
    pub pos_embed0: Linear,
    /// `_trajectory_head.pos_embed.2`: the vocabulary embedding's second layer, `hidden -> d`.
    pub pos_embed2: Linear,
    /// `_trajectory_head.encoder`, run over the embedded vocabulary.
    pub encoder: VocabEncoder,
    /// `_trajectory_head.transformer.layers.{i}`: the stage-1 decoder over every vocabulary
    /// entry.
    pub decoder: Vec<DecoderLayer>,
    /// `_trajectory_head.heads`: the stage-1 scores that pick the top-k candidates.
    pub heads: Heads,
    /// `_trajectory_offset_head.downscale_layers.0`: the refinement memory's own 1x1 conv (no
    /// positional embedding is added to it).
    pub refine_downscale: Linear,
    /// `_trajectory_offset_head.transformer_blocks.0.layers.{i}`: the refinement decoder over the
    /// top-k candidates.
    pub refine_decoder: Vec<DecoderLayer>,
    /// `_trajectory_offset_head.multi_stage_heads.0`: the refinement scores that pick the plan.
    pub refine_heads: Heads,
    /// CPU copy of the vocabulary, `[n, poses * 3]`.
    pub vocab_host: Vec<f32>,
}

impl Graph {
    /// Loads every tensor the model uses for `cfg`; a tensor left over is an error, except the
    /// unused refinement encoder and BatchNorm's `num_batches_tracked`.
    pub fn load(l: &Loader<'_>, cfg: &ModelConfig) -> Result<Self> {
        let (d, f) = (cfg.d_model, cfg.d_ffn);
        let backbone = Backbone::load(l, cfg)?;
        let c = backbone.out_channels();
        let conv1x1 = |name: &str| -> Result<Linear> {
            let w = l.take(&format!("{name}.weight"), &[d, c, 1, 1])?;
            let b = l.take(&format!("{name}.bias"), &[d])?;
            Linear::from_data(l, name, &w, Some(&b), d, c)
        };
        let downscale = conv1x1("downscale_layer")?;
        let refine_downscale = conv1x1(&format!("{REFINE}.downscale_layers.0"))?;
        let keyval = l.take("_keyval_embedding.weight", &[cfg.tokens(), d])?;
        let status_w = l.take("_status_encoding.weight", &[d, EgoStatus::FEATURES])?;
        let status_bias = l.take("_status_encoding.bias", &[d])?;
        // tr_out + status: the status encoding is added to the last stage-1 LayerNorm's output,
        // so it folds into that norm's beta (one row per batch item, computed per frame).
        let last_beta = l.take(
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
            l,
            "_status_encoding",
            &status_w,
            Some(&fused_bias),
            d,
            EgoStatus::FEATURES,
        )?;
        let pc = cfg.pose_floats();
        let vocab_host = l.take(&format!("{TRAJ}.vocab"), &[cfg.vocab_size, cfg.poses, 3])?;
        let enc = format!("{TRAJ}.encoder");
        let mut qkv = Vec::with_capacity(3 * d * d);
        for p in ["to_q", "to_k", "to_v"] {
            qkv.extend(l.take(&format!("{enc}.self_attn.{p}.weight"), &[d, d])?);
        }
        let encoder = VocabEncoder {
            qkv: Linear::from_data(l, &enc, &qkv, None, 3 * d, d)?,
            out: Linear::load(l, &format!("{enc}.self_attn.to_out"), d, d, false)?,
            linear1: Linear::load(l, &format!("{enc}.linear1"), f, d, true)?,
            linear2: Linear::load(l, &format!("{enc}.linear2"), d, f, true)?,
            norm1: Norm::load(l, &format!("{enc}.norm1"), d)?,
            norm3: Norm::load(l, &format!("{enc}.norm3"), d)?,
        };
        let pos_hidden = l
            .file
            .shape(&format!("{TRAJ}.pos_embed.0.weight"))?
            .first()
            .copied()
            .unwrap_or(0);
        let decoder = (0..cfg.decoder_layers)
            .map(|i| DecoderLayer::load(l, &format!("{TRAJ}.transformer.layers.{i}"), d, f))
            .collect::<Result<Vec<_>>>()?;
        let refine_decoder = (0..cfg.refinement_layers)
            .map(|i| {
                DecoderLayer::load(
                    l,
                    &format!("{REFINE}.transformer_blocks.0.layers.{i}"),
                    d,
                    f,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let graph = Self {
            backbone,
            downscale,
            keyval: l.f32("_keyval_embedding", &keyval, &[cfg.tokens(), d])?,
            status,
            vocab: l.f32("vocabulary", &vocab_host, &[cfg.vocab_size, pc])?,
            pos_embed0: Linear::load(l, &format!("{TRAJ}.pos_embed.0"), pos_hidden, pc, true)?,
            pos_embed2: Linear::load(l, &format!("{TRAJ}.pos_embed.2"), d, pos_hidden, true)?,
            encoder,
            decoder,
            heads: Heads::load(l, &format!("{TRAJ}.heads"), d)?,
            refine_downscale,
            refine_decoder,
            refine_heads: Heads::load(l, &format!("{REFINE}.multi_stage_heads.0"), d)?,
            vocab_host,
        };
        let unexpected: Vec<String> = l
            .file
            .unused()
            .into_iter()
            .filter(|n| !n.starts_with(UNUSED_PREFIX) && !n.ends_with("num_batches_tracked"))
            .collect();
        if !unexpected.is_empty() {
            let shown: Vec<&str> = unexpected.iter().take(8).map(String::as_str).collect();
            return Err(Error::Weights {
                path: l.file.path().to_path_buf(),
                detail: format!(
                    "{} tensor(s) the model does not use (wrong variant or misnamed?): {}{}",
                    unexpected.len(),
                    shown.join(", "),
                    if unexpected.len() > 8 { ", ..." } else { "" }
                ),
            });
        }
        Ok(graph)
    }
}

/// Parameters in the weight file that the model uses.
pub fn parameter_count(file: &crate::model::weights::WeightFile) -> usize {
    file.names()
        .iter()
        .filter(|n| !n.starts_with(UNUSED_PREFIX))
        .filter_map(|n| file.shape(n).ok())
        .map(|s| s.iter().product::<usize>())
        .sum()
}
