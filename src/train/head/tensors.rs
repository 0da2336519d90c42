//! The head's tensors with their official names, shapes and groups.

use super::losses::HEADS;
use crate::model::config::ModelConfig;
use crate::train::layout::ParamGroup;

/// Every tensor of the head with its official name, shape and group, in module order: the
/// vocabulary and the refinement's encoder (built by the official model, never run) frozen,
/// the rest trained at the base learning rate.
pub fn head_tensors(cfg: &ModelConfig, channels: usize) -> Vec<(String, Vec<usize>, ParamGroup)> {
    let (d, ffn) = (cfg.d_model, cfg.d_ffn);
    let mut out: Vec<(String, Vec<usize>, ParamGroup)> = Vec::new();
    let mut add =
        |name: String, shape: Vec<usize>, group: ParamGroup| out.push((name, shape, group));
    let linear = |add: &mut dyn FnMut(String, Vec<usize>, ParamGroup),
                  p: &str,
                  o: usize,
                  i: usize,
                  bias: bool,
                  g: ParamGroup| {
        add(format!("{p}.weight"), vec![o, i], g);
        if bias {
            add(format!("{p}.bias"), vec![o], g);
        }
    };
    let norm = |add: &mut dyn FnMut(String, Vec<usize>, ParamGroup), p: &str, g: ParamGroup| {
        add(format!("{p}.weight"), vec![d], g);
        add(format!("{p}.bias"), vec![d], g);
    };
    let head = ParamGroup::Head;
    add(
        "_keyval_embedding.weight".into(),
        vec![cfg.tokens(), d],
        head,
    );
    add(
        "downscale_layer.weight".into(),
        vec![d, channels, 1, 1],
        head,
    );
    add("downscale_layer.bias".into(), vec![d], head);
    linear(&mut add, "_status_encoding", d, 8, true, head);
    add(
        "_trajectory_head.vocab".into(),
        vec![cfg.vocab_size, cfg.poses, 3],
        ParamGroup::Frozen,
    );
    let decoder =
        |add: &mut dyn FnMut(String, Vec<usize>, ParamGroup), prefix: &str, layers: usize| {
            for l in 0..layers {
                let p = format!("{prefix}.layers.{l}");
                for attn in ["self_attn", "multihead_attn"] {
                    add(format!("{p}.{attn}.in_proj_weight"), vec![3 * d, d], head);
                    add(format!("{p}.{attn}.in_proj_bias"), vec![3 * d], head);
                    linear(add, &format!("{p}.{attn}.out_proj"), d, d, true, head);
                }
                linear(add, &format!("{p}.linear1"), ffn, d, true, head);
                linear(add, &format!("{p}.linear2"), d, ffn, true, head);
                for n in ["norm1", "norm2", "norm3"] {
                    norm(add, &format!("{p}.{n}"), head);
                }
            }
        };
    let heads = |add: &mut dyn FnMut(String, Vec<usize>, ParamGroup), prefix: &str| {
        for name in HEADS {
            let p = format!("{prefix}.{name}");
            linear(add, &format!("{p}.0"), ffn, d, true, head);
            if name == "imi" {
                linear(add, &format!("{p}.2"), ffn, ffn, true, head);
                linear(add, &format!("{p}.4"), 1, ffn, true, head);
            } else {
                linear(add, &format!("{p}.2"), 1, ffn, true, head);
            }
        }
    };
    let encoder = |add: &mut dyn FnMut(String, Vec<usize>, ParamGroup), p: &str, g: ParamGroup| {
        for proj in ["to_q", "to_k", "to_v", "to_out"] {
            linear(add, &format!("{p}.self_attn.{proj}"), d, d, false, g);
        }
        linear(add, &format!("{p}.linear1"), 4 * d, d, true, g);
        linear(add, &format!("{p}.linear2"), d, 4 * d, true, g);
        norm(add, &format!("{p}.norm1"), g);
        norm(add, &format!("{p}.norm3"), g);
    };
    decoder(&mut add, "_trajectory_head.transformer", cfg.decoder_layers);
    heads(&mut add, "_trajectory_head.heads");
    encoder(&mut add, "_trajectory_head.encoder", head);
    linear(
        &mut add,
        "_trajectory_head.pos_embed.0",
        ffn,
        cfg.pose_floats(),
        true,
        head,
    );
    linear(&mut add, "_trajectory_head.pos_embed.2", d, ffn, true, head);
    add(
        "_trajectory_offset_head.downscale_layers.0.weight".into(),
        vec![d, channels, 1, 1],
        head,
    );
    add(
        "_trajectory_offset_head.downscale_layers.0.bias".into(),
        vec![d],
        head,
    );
    decoder(
        &mut add,
        "_trajectory_offset_head.transformer_blocks.0",
        cfg.refinement_layers,
    );
    heads(&mut add, "_trajectory_offset_head.multi_stage_heads.0");
    encoder(
        &mut add,
        "_trajectory_offset_head.encoder",
        ParamGroup::Frozen,
    );
    out
}
