//! The network's matrix products, listed from its shapes: what one forward pass of each part
//! multiplies, so that an update's FLOPs can be counted and the CPU's matrix-product rate can be
//! measured at exactly those shapes (`tap bench learner`).
//!
//! Only matrix products count (2 FLOPs per multiply-add, the convention of model-FLOP
//! utilisation): the dense layers, the ViT's patch embedding and the attention's two batched
//! products. Normalisations, activations, softmax and dropout are element-wise and left out;
//! their time shows up as time outside the products.
//!
//! Transformer backbones only: the LSTM ablations and HAM's glimpse network are not listed.

use crate::nn::critic::HIDDEN;
use crate::nn::network::NetworkSpec;

/// `count` independent products `[rows, inner] x [inner, cols]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Gemm {
    /// Rows of the left operand (tokens, batch rows).
    pub rows: i64,
    /// The shared dimension.
    pub inner: i64,
    /// Columns of the right operand (output features).
    pub cols: i64,
    /// Batched copies (attention: batch x heads; 1 for a dense layer).
    pub count: i64,
}

impl Gemm {
    /// A dense layer `in -> out` over `rows` rows.
    pub fn dense(rows: i64, inner: i64, cols: i64) -> Self {
        Self {
            rows,
            inner,
            cols,
            count: 1,
        }
    }

    /// FLOPs of the forward product: 2 per multiply-add.
    pub fn flops(&self) -> f64 {
        2.0 * self.rows as f64 * self.inner as f64 * self.cols as f64 * self.count as f64
    }
}

/// The forward products of each part of the network, for `b` sequences of `t` steps.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ForwardGemms {
    /// Field encoders: the ViT of each image field (per image), then the transformer's input
    /// layer over the concatenated embeddings.
    pub encoder: Vec<Gemm>,
    /// The transformer's blocks.
    pub backbone: Vec<Gemm>,
    /// The actor head (mean and log-std layers).
    pub policy: Vec<Gemm>,
    /// The predictor head.
    pub predictor: Vec<Gemm>,
    /// Both critics, per row of (features, action) they score.
    pub critic_row: Vec<Gemm>,
}

/// Sum of the forward FLOPs of `gemms`.
pub fn total(gemms: &[Gemm]) -> f64 {
    gemms.iter().map(Gemm::flops).sum()
}

/// The products of one pre-LayerNorm transformer block of `width` with `heads` heads and an
/// MLP of `mlp`, over `b` sequences of `t` tokens of which the first `queries` are computed:
/// `t` for a whole block, 1 for `Block::forward_first` (the ViT's last block, whose keys and
/// values still cover every token).
fn block(b: i64, t: i64, queries: i64, width: i64, heads: i64, mlp: i64) -> [Gemm; 6] {
    let rows = b * queries;
    let dh = width / heads;
    [
        // One projection gives q, k and v for every token.
        Gemm::dense(b * t, width, 3 * width),
        // q k^T and att v, one product per sequence and head.
        Gemm {
            rows: queries,
            inner: dh,
            cols: t,
            count: b * heads,
        },
        Gemm {
            rows: queries,
            inner: t,
            cols: dh,
            count: b * heads,
        },
        Gemm::dense(rows, width, width),
        Gemm::dense(rows, width, mlp),
        Gemm::dense(rows, mlp, width),
    ]
}

impl ForwardGemms {
    /// The forward products of `spec` over `b` sequences of `t` observations; `None` for the
    /// LSTM and glimpse variants, which are not listed.
    pub fn of(spec: &NetworkSpec, b: i64, t: i64) -> Option<Self> {
        if spec.lstm.is_some() || spec.glimpse.is_some() {
            return None;
        }
        let rows = b * t;
        let vit = spec.vit;
        let patches = (vit.image / vit.patch) * (vit.image / vit.patch);
        let mut encoder = Vec::new();
        let mut embedding = 0;
        for field in &spec.fields {
            if !field.is_image() {
                embedding += field.len();
                continue;
            }
            embedding += vit.width;
            encoder.push(Gemm::dense(
                rows * patches,
                vit.patch * vit.patch * vit.channels,
                vit.width,
            ));
            let tokens = patches + 1;
            for layer in 0..vit.layers {
                // The last block computes the CLS token's row alone.
                let queries = if layer + 1 == vit.layers { 1 } else { tokens };
                encoder.extend(block(
                    rows,
                    tokens,
                    queries,
                    vit.width,
                    vit.heads,
                    vit.mlp_width,
                ));
            }
        }
        let tr = spec.transformer;
        encoder.push(Gemm::dense(rows, embedding, tr.width));
        let backbone = (0..tr.layers)
            .flat_map(|_| block(b, t, t, tr.width, tr.heads, tr.mlp_width))
            .collect();
        let d = tr.width;
        let critic_one = [
            Gemm::dense(1, d + spec.action_dim, HIDDEN),
            Gemm::dense(1, HIDDEN, HIDDEN),
            Gemm::dense(1, HIDDEN, 1),
        ];
        Some(Self {
            encoder,
            backbone,
            policy: vec![Gemm::dense(rows, d, spec.action_dim); 2],
            predictor: vec![Gemm::dense(rows, d, spec.prediction_dim)],
            critic_row: critic_one.iter().chain(&critic_one).copied().collect(),
        })
    }

    /// Encoder and backbone together: the shared features.
    pub fn features(&self) -> f64 {
        total(&self.encoder) + total(&self.backbone)
    }

    /// Every product of the parts, for measuring the CPU's rate at these shapes.
    pub fn all(&self) -> Vec<Gemm> {
        self.encoder
            .iter()
            .chain(&self.backbone)
            .chain(&self.policy)
            .chain(&self.predictor)
            .chain(&self.critic_row)
            .copied()
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::network::ObsField;

    fn spec(fields: Vec<ObsField>) -> NetworkSpec {
        NetworkSpec {
            fields,
            action_dim: 2,
            prediction_dim: 10,
            transformer: Default::default(),
            lstm: None,
            vit: Default::default(),
            critic_norm: crate::nn::norm::CriticNormConfig::batch_norm(),
            glimpse: None,
            policy: Default::default(),
        }
    }

    /// The count, by hand, for CircleSquare's network (a 25-value glimpse and a 2-value
    /// position, no image) over one sequence of 17 observations.
    #[test]
    fn a_flat_field_network_is_counted_layer_by_layer() {
        let s = spec(vec![
            ObsField {
                name: "glimpse".into(),
                shape: vec![5, 5],
                is_u8: false,
            },
            ObsField {
                name: "pos".into(),
                shape: vec![2],
                is_u8: false,
            },
        ]);
        let g = ForwardGemms::of(&s, 1, 17).expect("a transformer network");
        let t = 17.0;
        assert_eq!(total(&g.encoder), 2.0 * t * 27.0 * 128.0);
        // Per block: qkv 3 d^2, proj d^2, MLP 2 d m per token, attention 2 t d per token.
        let per_block = 2.0 * t * (4.0 * 128.0 * 128.0 + 2.0 * 128.0 * 64.0 + 2.0 * t * 128.0);
        assert_eq!(total(&g.backbone), 3.0 * per_block);
        assert_eq!(total(&g.policy), 2.0 * 2.0 * t * 128.0 * 2.0);
        assert_eq!(total(&g.predictor), 2.0 * t * 128.0 * 10.0);
        let critic = 2.0 * (130.0 * 256.0 + 256.0 * 256.0 + 256.0);
        assert_eq!(total(&g.critic_row), 2.0 * critic);
    }

    /// An image field goes through the ViT once per image: 16 patches of 8 x 8 x 3, three
    /// blocks over 17 tokens of width 32 and a last one over the CLS token's row (keys and
    /// values of all 17), and adds 32 values to the input layer.
    #[test]
    fn an_image_field_adds_the_vit_per_image() {
        let image = ObsField {
            name: "sensor_img".into(),
            shape: vec![32, 32, 3],
            is_u8: true,
        };
        let pos = ObsField {
            name: "sensor_pos".into(),
            shape: vec![3],
            is_u8: false,
        };
        let flat = ForwardGemms::of(&spec(vec![pos.clone()]), 8, 17).expect("counted");
        let with_image = ForwardGemms::of(&spec(vec![image, pos]), 8, 17).expect("counted");
        let images = 8.0 * 17.0;
        let vit_block = 2.0 * 17.0 * (4.0 * 32.0 * 32.0 + 2.0 * 32.0 * 32.0 + 2.0 * 17.0 * 32.0);
        let last_block = 2.0 * (17.0 * 3.0 * 32.0 * 32.0 + 3.0 * 32.0 * 32.0 + 2.0 * 17.0 * 32.0);
        let vit = images * (2.0 * 16.0 * 192.0 * 32.0 + 3.0 * vit_block + last_block);
        let input_growth = 2.0 * images * 32.0 * 128.0;
        let grown = total(&with_image.encoder) - total(&flat.encoder);
        assert!(
            (grown - (vit + input_growth)).abs() < 1e-6 * grown,
            "{grown} vs {}",
            vit + input_growth
        );
        assert_eq!(total(&with_image.backbone), total(&flat.backbone));
    }
}
