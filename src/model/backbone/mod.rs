//! The image encoders DriveSuprim was released with, under their official state_dict names:
//! ResNet34 (`resnet.rs`), V2-99 (`vovnet.rs`) and ViT-L/16 (`vit.rs`). Each loads strictly
//! through a [`Loader`], folding what can be folded, and builds its dispatches from the
//! backbone input `[batch, h, w, 4]` to its last feature map; everything after the map (the
//! pool to the anchor grid, the memory tokens) is shared.

mod conv_bn;
pub mod pos_embed;
mod resnet;
mod vit;
mod vovnet;

pub use resnet::ResNet34;
pub use vit::Vit;
pub use vovnet::VoVNet;

use crate::error::Result;
use crate::gpu::{Arena, Dispatch, Engine, GpuTensor};
use crate::model::config::{BackboneKind, ModelConfig};
use crate::model::weights::Loader;
use crate::Size;

/// A backbone's last feature map: `batch` channels-last images of `size` pixels. Image `b`
/// starts at float `offset + b * image_stride` of `tensor` (packed: offset 0, stride
/// `size.pixels() * channels`; a ViT's patch tokens follow its class token).
pub struct FeatureMap {
    /// The buffer holding the map.
    pub tensor: GpuTensor,
    /// The map's size in pixels, per image.
    pub size: Size,
    /// Floats per pixel.
    pub channels: usize,
    /// Float index of image 0's first pixel.
    pub offset: usize,
    /// Floats from one image's start to the next's.
    pub image_stride: usize,
}

impl FeatureMap {
    /// A map whose images lie back to back from the start of `tensor`.
    pub fn packed(tensor: GpuTensor, size: Size, channels: usize) -> Self {
        Self {
            tensor,
            size,
            channels,
            offset: 0,
            image_stride: size.pixels() * channels,
        }
    }

    /// Whether the images lie back to back from the start, so the map can be read as
    /// `[batch, h, w, channels]`.
    pub fn is_packed(&self) -> bool {
        self.offset == 0 && self.image_stride == self.size.pixels() * self.channels
    }
}

/// The loaded image encoder, one of the three DriveSuprim was released with.
pub enum Backbone {
    /// ResNet34.
    ResNet34(ResNet34),
    /// V2-99 (VoVNet-99 with eSE).
    VoVNet(VoVNet),
    /// ViT-L/16 in DINOv2's layout.
    Vit(Vit),
}

impl Backbone {
    /// The configured backbone for `cfg.image_size()` inputs (the size decides which convs run
    /// as Winograd, and a ViT's positional table is resized for it here).
    pub fn load(l: &Loader<'_>, cfg: &ModelConfig) -> Result<Self> {
        let input = cfg.image_size();
        Ok(match cfg.backbone {
            BackboneKind::ResNet34 => Backbone::ResNet34(ResNet34::load(l, input)?),
            BackboneKind::Vov => Backbone::VoVNet(VoVNet::load(l, input)?),
            BackboneKind::Vit => Backbone::Vit(Vit::load(l, input)?),
        })
    }

    /// Which of the three this is.
    pub fn kind(&self) -> BackboneKind {
        match self {
            Backbone::ResNet34(_) => BackboneKind::ResNet34,
            Backbone::VoVNet(_) => BackboneKind::Vov,
            Backbone::Vit(_) => BackboneKind::Vit,
        }
    }

    /// One line on what was loaded.
    pub fn summary(&self) -> String {
        let detail = match self {
            Backbone::ResNet34(b) => format!("{} output channels", b.out_channels),
            Backbone::VoVNet(b) => b.summary(),
            Backbone::Vit(b) => b.summary(),
        };
        format!("{} ({}): {detail}", self.kind().title(), self.kind().name())
    }

    /// Channels of the last feature map (a ViT's embedding width).
    pub fn out_channels(&self) -> usize {
        match self {
            Backbone::ResNet34(b) => b.out_channels,
            Backbone::VoVNet(b) => b.out_channels,
            Backbone::Vit(b) => b.dim,
        }
    }

    /// Size of the last feature map for an `input`-sized image.
    pub fn output_size(&self, input: Size) -> Size {
        match self {
            Backbone::ResNet34(b) => b.output_size(input),
            Backbone::VoVNet(b) => b.output_size(input),
            Backbone::Vit(b) => b.output_size(input),
        }
    }

    /// The dispatches from `input` (`[batch, h, w, 4]`, `size` pixels) to the last feature map;
    /// intermediates come from `arena`.
    pub fn build(
        &self,
        engine: &Engine,
        arena: &mut Arena,
        (batch, size): (usize, Size),
        input: &GpuTensor,
    ) -> Result<(Vec<Dispatch>, FeatureMap)> {
        match self {
            Backbone::ResNet34(b) => {
                let bufs = b.buffers(engine, arena, batch, size);
                let (work, last) = b.build(engine, &bufs, batch, size, input)?;
                let map = FeatureMap::packed(last.clone(), b.output_size(size), b.out_channels);
                Ok((work, map))
            }
            Backbone::VoVNet(b) => b.build(engine, arena, (batch, size), input),
            Backbone::Vit(b) => b.build(engine, arena, (batch, size), input),
        }
    }
}
