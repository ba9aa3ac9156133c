//! The vision transformer for tactile images (`docs/reference/official-implementation.md`, "ViT for tactile images"): 32x32 RGB
//! input, 8x8 patches (16 of them), width 32, 4 blocks of 8 heads with MLP 32, a CLS token and
//! learned position embeddings; the CLS output is the image embedding, taken from the residual
//! stream without a final LayerNorm (the official configuration's `add_final_layer_norm: false`).
//! As in the official `ViTEmbeddings`, the embeddings start small ([`official_init`]) and are
//! not dropped out; the blocks' dropout is the transformer's.
//! The last block computes the CLS token's row alone ([`Block::forward_first`]): the other 16
//! rows of its output are never read.
//!
//! Shapes: `[N, 32, 32, 3]` images with values in [0, 1] to `[N, 32]` embeddings.

mod host;

pub use host::VitTape;

use crate::nn::transformer::Block;
use tch::{nn, Kind, Tensor};

/// Sizes of the ViT.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VitConfig {
    /// Image side (32).
    pub image: i64,
    /// Channels (3).
    pub channels: i64,
    /// Patch side (8).
    pub patch: i64,
    /// Width (32).
    pub width: i64,
    /// Blocks (4).
    pub layers: i64,
    /// Heads (8).
    pub heads: i64,
    /// MLP width (32).
    pub mlp_width: i64,
    /// Dropout.
    pub dropout: f64,
}

impl Default for VitConfig {
    fn default() -> Self {
        Self {
            image: 32,
            channels: 3,
            patch: 8,
            width: 32,
            layers: 4,
            heads: 8,
            mlp_width: 32,
            dropout: 0.1,
        }
    }
}

/// The image encoder.
#[derive(Debug)]
pub struct Vit {
    config: VitConfig,
    patch_embed: nn::Linear,
    cls: Tensor,
    position: Tensor,
    blocks: Vec<Block>,
}

/// The official ViT's initialisation of its patch embedding, CLS token and position
/// embeddings: variance scaling by 0.02^2 over the fan-in (`fan_in` values feed each output),
/// so a standard deviation of 0.02 / sqrt(fan_in); the official draws it truncated at two
/// deviations, this the plain normal of the same deviation. The patch embedding's bias starts
/// at 0, as a flax `Dense`'s does.
fn official_init(fan_in: i64) -> nn::Init {
    nn::Init::Randn {
        mean: 0.0,
        stdev: 0.02 / (fan_in as f64).sqrt(),
    }
}

impl Vit {
    /// A ViT under `path`.
    pub fn new(path: &nn::Path, config: VitConfig) -> Self {
        let per_side = config.image / config.patch;
        let patch_values = config.patch * config.patch * config.channels;
        let tokens = per_side * per_side + 1;
        Self {
            config,
            patch_embed: nn::linear(
                path / "patch",
                patch_values,
                config.width,
                nn::LinearConfig {
                    ws_init: official_init(patch_values),
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                },
            ),
            cls: path.var("cls", &[1, 1, config.width], official_init(1)),
            position: path.var(
                "position",
                &[1, tokens, config.width],
                official_init(tokens),
            ),
            blocks: (0..config.layers)
                .map(|l| {
                    Block::new(
                        &(path / format!("block{l}")),
                        config.width,
                        config.heads,
                        config.mlp_width,
                        config.dropout,
                    )
                })
                .collect(),
        }
    }

    /// Embedding width.
    pub fn width(&self) -> i64 {
        self.config.width
    }

    /// `[N, H, W, C]` images to `[N, width]` CLS embeddings.
    pub fn forward(&self, images: &Tensor, train: bool) -> Tensor {
        let c = self.config;
        let n = images.size()[0];
        let per_side = c.image / c.patch;
        // [N, H, W, C] -> [N, ph, p, pw, p, C] -> [N, ph, pw, p, p, C] -> [N, patches, p*p*C]
        let patches = images
            .to_kind(Kind::Float)
            .view([n, per_side, c.patch, per_side, c.patch, c.channels])
            .permute([0, 1, 3, 2, 4, 5])
            .contiguous()
            .view([n, per_side * per_side, c.patch * c.patch * c.channels]);
        let tokens = Tensor::cat(
            &[
                self.cls.expand([n, 1, c.width], false),
                patches.apply(&self.patch_embed),
            ],
            1,
        ) + &self.position;
        // No dropout on the embeddings: the official `ViTEmbeddings` has a `dropout_prob` of 0
        // (its default; the image encoder's config does not set it).
        let mut h = tokens;
        let Some((last, rest)) = self.blocks.split_last() else {
            return h.select(1, 0);
        };
        for block in rest {
            h = block.forward(&h, None, train);
        }
        // Only the CLS token's output is read: the last block computes that row alone.
        last.forward_first(&h, train)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// The official scales: 0.02 / sqrt(fan-in) for the patch kernel (192), the position
    /// embeddings (17) and the CLS token (1); the patch bias at 0.
    #[test]
    fn the_embeddings_start_at_the_official_scale() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let vit = Vit::new(&vs.root(), VitConfig::default());
        let std = |t: &Tensor| t.std(true).double_value(&[]);
        let near = |got: f64, want: f64, within: f64| (got / want - 1.0).abs() < within;
        let patch = std(&vit.patch_embed.ws);
        assert!(
            near(patch, 0.02 / 192f64.sqrt(), 0.05),
            "patch kernel {patch}"
        );
        let position = std(&vit.position);
        assert!(
            near(position, 0.02 / 17f64.sqrt(), 0.1),
            "position {position}"
        );
        let cls = std(&vit.cls);
        assert!(near(cls, 0.02, 0.4), "cls {cls}");
        let bias = vit.patch_embed.bs.as_ref().expect("a bias");
        assert_eq!(bias.abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn embeds_images_and_sees_every_patch() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let vit = Vit::new(&vs.root(), VitConfig::default());
        let images = Tensor::rand([3, 32, 32, 3], (Kind::Float, Device::Cpu));
        let e = vit.forward(&images, false);
        assert_eq!(e.size(), [3, 32]);
        // Changing only the bottom-right patch changes the embedding.
        let changed = images.copy();
        let _ = changed.narrow(1, 24, 8).narrow(2, 24, 8).fill_(0.0);
        let e2 = vit.forward(&changed, false);
        assert!((e.get(0) - e2.get(0)).abs().max().double_value(&[]) > 1e-5);
        // Images are independent of each other in eval mode.
        let e3 = vit.forward(&images.narrow(0, 1, 1), false);
        assert!((e3.get(0) - e.get(1)).abs().max().double_value(&[]) < 1e-5);
    }
}
