//! A fresh model's parameters, as the official code draws them: timm's ResNet initialisation
//! for the backbone (Kaiming-normal convolutions over their fan-out, BatchNorm at 1 and 0 with
//! each block's last BatchNorm at 0, statistics at 0 and 1), PyTorch's module defaults for the
//! head (Linear and 1x1 convolutions uniform in ±1/sqrt(fan-in), attention's packed input
//! projection Xavier-uniform with zero biases, LayerNorm at 1 and 0, the embedding standard
//! normal). The distributions are the official ones; the random stream is this crate's own and
//! seeded, so a seed gives the same model everywhere.

use crate::train::layout::{ParamEntry, ParamLayout};

/// A seeded generator (SplitMix64) with uniform and normal draws.
#[derive(Clone, Debug)]
pub struct InitRng(u64);

impl InitRng {
    /// The stream of `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [-bound, bound).
    pub fn uniform(&mut self, bound: f64) -> f32 {
        ((self.unit() * 2.0 - 1.0) * bound) as f32
    }

    /// Normal with mean 0 and standard deviation `std` (Box-Muller).
    pub fn normal(&mut self, std: f64) -> f32 {
        let u1 = self.unit().max(f64::MIN_POSITIVE);
        let u2 = self.unit();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos() * std) as f32
    }
}

/// The initial values of one tensor of a fresh model, from its official name and shape (the
/// vocabulary is not drawn: it comes from its file).
pub fn initial_values(entry: &ParamEntry, layout: &ParamLayout, rng: &mut InitRng) -> Vec<f32> {
    let name = entry.name.as_str();
    let shape = &entry.shape;
    let fill = |v: f32| vec![v; entry.len];
    let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
    if name.ends_with("running_var") {
        return fill(1.0);
    }
    if name.ends_with("running_mean") {
        return fill(0.0);
    }
    if name.starts_with("_backbone.") {
        if shape.len() == 4 {
            // kaiming_normal_(mode="fan_out", nonlinearity="relu")
            let fan_out = shape[0] * shape[2] * shape[3];
            let std = (2.0 / fan_out as f64).sqrt();
            return (0..entry.len).map(|_| rng.normal(std)).collect();
        }
        // BatchNorm affine: 1 and 0, the last of each basic block (bn2) at 0 (zero_init_last).
        let last_of_block = name.contains(".bn2.");
        return if name.ends_with(".weight") && !last_of_block {
            fill(1.0)
        } else {
            fill(0.0)
        };
    }
    if name.contains("norm") && shape.len() == 1 {
        return fill(if name.ends_with(".weight") { 1.0 } else { 0.0 });
    }
    if name.ends_with("in_proj_weight") {
        let bound = (6.0 / (shape[0] + shape[1]) as f64).sqrt();
        return (0..entry.len).map(|_| rng.uniform(bound)).collect();
    }
    if name.ends_with("in_proj_bias") || name.ends_with("out_proj.bias") {
        return fill(0.0);
    }
    if name == "_keyval_embedding.weight" {
        return (0..entry.len).map(|_| rng.normal(1.0)).collect();
    }
    // Linear and 1x1 convolutions: weight and bias uniform in ±1/sqrt(fan-in); a bias's fan-in
    // is its layer's, which sits in the weight beside it: `in` of `[out, in, ...]`.
    let fan_in = if shape.len() == 1 {
        name.strip_suffix(".bias")
            .and_then(|layer| layout.get(&format!("{layer}.weight")))
            .map_or(1, |w| w.shape.iter().skip(1).product::<usize>().max(1))
    } else {
        fan_in
    };
    let bound = 1.0 / (fan_in as f64).sqrt();
    (0..entry.len).map(|_| rng.uniform(bound)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::{BackboneKind, ModelConfig};
    use crate::train::head::head_tensors;
    use crate::train::resnet::ResNetSpec;

    #[test]
    fn fresh_tensors_follow_the_official_distributions() {
        let cfg = ModelConfig::for_backbone(BackboneKind::ResNet34);
        let mut tensors = ResNetSpec::R34.tensors();
        tensors.extend(head_tensors(&cfg, 512));
        let layout = ParamLayout::new(&tensors, 1 << 26).unwrap();
        let mut rng = InitRng::new(7);
        let values =
            |name: &str, rng: &mut InitRng| initial_values(layout.get(name).unwrap(), &layout, rng);
        let std = |v: &[f32]| {
            let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
            (v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        // kaiming_normal_(fan_out): 64 * 3 * 3 outputs per input of layer1's convs.
        let conv = values("_backbone.image_encoder.layer1.0.conv1.weight", &mut rng);
        let want = (2.0f64 / (64.0 * 9.0)).sqrt();
        assert!(
            (std(&conv) / want - 1.0).abs() < 0.02,
            "{} against {want}",
            std(&conv)
        );
        assert!(
            values("_backbone.image_encoder.layer1.0.bn2.weight", &mut rng)
                .iter()
                .all(|&v| v == 0.0)
        );
        assert!(
            values("_backbone.image_encoder.layer1.0.bn1.weight", &mut rng)
                .iter()
                .all(|&v| v == 1.0)
        );
        assert!(values("_backbone.image_encoder.bn1.running_var", &mut rng)
            .iter()
            .all(|&v| v == 1.0));
        // A Linear's bias is bounded by its weight's fan-in.
        let bias = values("_trajectory_head.heads.imi.2.bias", &mut rng);
        let bound = 1.0 / (1024f32).sqrt();
        assert!(
            bias.iter().all(|v| v.abs() <= bound) && bias.iter().any(|v| v.abs() > 0.9 * bound)
        );
        let xavier = values(
            "_trajectory_head.transformer.layers.0.self_attn.in_proj_weight",
            &mut rng,
        );
        let bound = (6.0f32 / (768.0 + 256.0)).sqrt();
        assert!(
            xavier.iter().all(|v| v.abs() <= bound)
                && xavier.iter().any(|v| v.abs() > 0.99 * bound)
        );
        assert!(values(
            "_trajectory_head.transformer.layers.0.self_attn.in_proj_bias",
            &mut rng
        )
        .iter()
        .all(|&v| v == 0.0));
        let emb = values("_keyval_embedding.weight", &mut rng);
        assert!((std(&emb) - 1.0).abs() < 0.02);
        // The same seed gives the same model.
        let a = initial_values(
            layout.get("downscale_layer.weight").unwrap(),
            &layout,
            &mut InitRng::new(3),
        );
        let b = initial_values(
            layout.get("downscale_layer.weight").unwrap(),
            &layout,
            &mut InitRng::new(3),
        );
        assert_eq!(a, b);
    }
}
