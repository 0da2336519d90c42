//! A run's configuration from its starting weights: the head's sizes as `infer` resolves them
//! (the file's `dsup_config`, then tensor shapes), the backbone's stages from its tensors, and
//! the image-token grid that training needs (the backbone's own feature grid: only the identity
//! pool trains).

use crate::error::{Error, Result};
use crate::model::config::{check_config, resolve_config, BackboneKind, ModelConfig, Overrides};
use crate::model::weights::WeightFile;
use crate::train::resnet::{ResNetSpec, PREFIX};
use crate::Size;

/// The backbone's overall stride: the feature grid is the image's size over this.
pub const FEATURE_STRIDE: usize = 32;

/// The model and backbone of a weight file (official names), with `image_size` (else the file's
/// image size, else the one its image tokens imply: [`image_for_tokens`]) and the anchor grid
/// set to that image's feature grid, and `top_k` (or the file's) candidates refined.
pub fn from_weights(
    wf: &WeightFile,
    image_size: Option<Size>,
    top_k: Option<usize>,
) -> Result<(ModelConfig, ResNetSpec)> {
    let bad = |detail: String| Error::Weights {
        path: wf.path().to_path_buf(),
        detail,
    };
    let kv = wf.shape("_keyval_embedding.weight")?;
    let tokens = kv.first().copied().unwrap_or(0);
    let image = match image_size {
        Some(size) => size,
        None => match configured_image(wf)? {
            Some(size) => size,
            None => image_for_tokens(tokens).ok_or_else(|| {
                bad(format!(
                    "no image size in the file's dsup_config, and its {tokens} image tokens make no grid of 4:1, 2:1 or 1:1; give the model's image size (--image-size WxH)"
                ))
            })?,
        },
    };
    let grid = Size::new(image.width / FEATURE_STRIDE, image.height / FEATURE_STRIDE);
    if grid.pixels() != tokens {
        return Err(bad(format!(
            "a {image} image gives a {grid} feature grid ({} tokens), but _keyval_embedding.weight has shape {kv:?}; give the image size the model was made for (--image-size WxH)",
            grid.pixels()
        )));
    }
    let overrides = Overrides {
        image_size: Some(image),
        anchors: Some(grid),
        top_k,
        ..Default::default()
    };
    let model = resolve_config(wf, &overrides)?;
    if model.backbone != BackboneKind::ResNet34 {
        return Err(bad(format!(
            "a {} backbone; training runs ResNet backbones so far",
            model.backbone.title()
        )));
    }
    Ok((model, resnet_spec(wf)?))
}

/// The image size of a model with `tokens` image tokens whose file does not say: the
/// feature grid with four times as many columns as rows (the official 2048x512's 16x64), else
/// twice, else square, at the backbone's stride.
pub fn image_for_tokens(tokens: usize) -> Option<Size> {
    [4, 2, 1].into_iter().find_map(|aspect| {
        let rows = (tokens / aspect).isqrt();
        (rows > 0 && rows * rows * aspect == tokens)
            .then(|| Size::new(rows * aspect * FEATURE_STRIDE, rows * FEATURE_STRIDE))
    })
}

/// The image size a file's `dsup_config` names, if it names one.
fn configured_image(wf: &WeightFile) -> Result<Option<Size>> {
    let Some(text) = wf.metadata("dsup_config") else {
        return Ok(None);
    };
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| Error::Weights {
        path: wf.path().to_path_buf(),
        detail: format!("metadata 'dsup_config' is not JSON: {e}"),
    })?;
    let side = |key: &str| v.get(key).and_then(serde_json::Value::as_u64);
    Ok(match (side("image_width"), side("image_height")) {
        (Some(w), Some(h)) => Some(Size::new(w as usize, h as usize)),
        _ => None,
    })
}

/// The stem's width, each stage's width and its number of basic blocks, from the tensors.
pub fn resnet_spec(wf: &WeightFile) -> Result<ResNetSpec> {
    let out_channels = |name: &str| -> Result<usize> {
        let shape = wf.shape(name)?;
        match shape.as_slice() {
            [o, _, _, _] => Ok(*o),
            _ => Err(Error::Tensor {
                name: name.to_string(),
                detail: format!("shape {shape:?}, expected a convolution's [out, in, k, k]"),
            }),
        }
    };
    let mut spec = ResNetSpec {
        stem: out_channels(&format!("{PREFIX}.conv1.weight"))?,
        widths: [0; 4],
        blocks: [0; 4],
    };
    for stage in 0..4 {
        let layer = format!("{PREFIX}.layer{}", stage + 1);
        spec.widths[stage] = out_channels(&format!("{layer}.0.conv1.weight"))?;
        spec.blocks[stage] = (0..)
            .take_while(|b| wf.contains(&format!("{layer}.{b}.conv1.weight")))
            .count();
    }
    Ok(spec)
}

/// A fresh model's configuration: `json` (the `dsup_config` keys, and `"resnet": {"stem",
/// "widths", "blocks"}`; default the official ResNet34 DriveSuprim) for the vocabulary of
/// `vocab_shape` (`[n, poses, 3]`), then `image_size` and `top_k` where given; the anchor grid
/// is the image's feature grid.
pub fn fresh(
    json: Option<&str>,
    vocab_shape: &[usize],
    image_size: Option<Size>,
    top_k: Option<usize>,
) -> Result<(ModelConfig, ResNetSpec)> {
    let what = "model configuration";
    let mut map = match json {
        Some(text) => match serde_json::from_str(text) {
            Ok(serde_json::Value::Object(m)) => m,
            Ok(_) => return Err(Error::shape(what, "expected a JSON object")),
            Err(e) => return Err(Error::shape(what, format!("not JSON: {e}"))),
        },
        None => serde_json::Map::new(),
    };
    let resnet = match map.remove("resnet") {
        Some(v) => {
            let stages = |key: &str| -> Result<[usize; 4]> {
                serde_json::from_value(v.get(key).cloned().unwrap_or_default()).map_err(|e| {
                    Error::shape(what, format!("resnet.{key} must be four sizes: {e}"))
                })
            };
            let stem = v
                .get("stem")
                .and_then(serde_json::Value::as_u64)
                .ok_or_else(|| Error::shape(what, "resnet.stem must be a size"))?;
            ResNetSpec {
                stem: stem as usize,
                widths: stages("widths")?,
                blocks: stages("blocks")?,
            }
        }
        None => ResNetSpec::R34,
    };
    let mut merged = match serde_json::to_value(ModelConfig::for_backbone(BackboneKind::ResNet34)) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => return Err(Error::shape(what, "the default configuration")),
    };
    merged.extend(map);
    let mut model: ModelConfig = serde_json::from_value(serde_json::Value::Object(merged))
        .map_err(|e| Error::shape(what, e.to_string()))?;
    let [n, poses, 3] = vocab_shape else {
        return Err(Error::shape(
            "vocabulary",
            format!("shape {vocab_shape:?}, expected [n, poses, 3]"),
        ));
    };
    (model.vocab_size, model.poses) = (*n, *poses);
    if let Some(size) = image_size {
        (model.image_width, model.image_height) = (size.width, size.height);
    }
    (model.anchor_rows, model.anchor_cols) = (
        model.image_height / FEATURE_STRIDE,
        model.image_width / FEATURE_STRIDE,
    );
    if let Some(k) = top_k {
        model.top_k = k;
    }
    if model.anchor_rows == 0 || model.anchor_cols == 0 {
        return Err(Error::shape(
            what,
            format!(
                "a {}x{} image has no {FEATURE_STRIDE}-pixel feature grid",
                model.image_width, model.image_height
            ),
        ));
    }
    check_config(&model).map_err(|detail| Error::shape(what, detail))?;
    if resnet.stem == 0 || resnet.widths.contains(&0) || resnet.blocks.contains(&0) {
        return Err(Error::shape(
            what,
            format!("resnet {resnet:?} has an empty stage"),
        ));
    }
    Ok((model, resnet))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_counts_give_the_official_grids() {
        assert_eq!(image_for_tokens(1024), Some(Size::new(2048, 512)));
        assert_eq!(image_for_tokens(16), Some(Size::new(256, 64)));
        assert_eq!(image_for_tokens(8), Some(Size::new(128, 64)));
        assert_eq!(image_for_tokens(9), Some(Size::new(96, 96)));
        assert_eq!(image_for_tokens(6), None);
    }

    #[test]
    fn fresh_models_pass_the_checks_of_a_file() {
        let vocab = [100, 40, 3];
        let demo = include_str!("../../tools/demo_model.json");
        let (model, resnet) = fresh(Some(demo), &[1024, 40, 3], None, None).unwrap();
        assert_eq!(
            (model.anchor_rows, model.anchor_cols, model.top_k),
            (4, 16, 64)
        );
        assert_eq!(resnet.widths, [8, 16, 32, 64]);
        let huge = fresh(Some(r#"{"image_width": 65536}"#), &vocab, None, Some(16));
        assert!(huge
            .unwrap_err()
            .to_string()
            .contains("beyond the supported"));
        let eps = fresh(Some(r#"{"layer_norm_eps": -1.0}"#), &vocab, None, Some(16));
        assert!(eps.unwrap_err().to_string().contains("layer_norm_eps"));
        let k = fresh(None, &vocab, None, None).unwrap_err().to_string();
        assert!(k.contains("top_k 256"), "{k}");
        assert!(fresh(None, &vocab, None, Some(16)).is_ok());
    }
}
