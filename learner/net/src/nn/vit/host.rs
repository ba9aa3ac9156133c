//! The ViT's training pass written out for the CPU: the patch embedding, CLS token and
//! position embeddings around the blocks' pass by hand (`transformer::host`), keeping a tape
//! ([`VitTape`]) whose backward turns the embeddings' gradient into the ViT's parameter
//! gradients ([`HostGrads`]).
//!
//! Why: the tactile ViT is 17 tokens of width 32 with 8 heads of width 4. Through autograd each
//! of its operators costs microseconds of dispatch and graph bookkeeping over a few kB of data,
//! and the attention's 8 x 17 x 17 products per image run far below the CPU's rate (attention
//! and reshapes were over a third of the TactileMNIST update's operator time; measurements in
//! `docs/design-decisions.md`, "The ViT's training pass written out by hand").

use super::Vit;
use crate::host::is_host_f32;
use crate::nn::transformer::host::{
    blocks_backward, host_blocks, linear, linear_weight_grads, AttentionShape, BlockTape, HostGrads,
};
use crate::nn::transformer::{Block, BlockWeights};
use tch::{Device, Kind, Tensor};

/// What [`Vit::backward_taped`] needs of a [`Vit::forward_taped`].
pub struct VitTape {
    images: i64,
    /// `[N * patches, patch values]`, the patch embedding's input.
    patches: Tensor,
    blocks: Vec<BlockTape>,
}

impl Vit {
    /// Every block's weights, or None where the pass by hand does not apply to this ViT
    /// ([`host_blocks`], or embeddings off the CPU or not f32).
    fn host_weights(&self) -> Option<Vec<BlockWeights<'_>>> {
        let weights = host_blocks(&self.blocks, self.config.width)?;
        let bias = self.patch_embed.bs.as_ref()?;
        [&self.patch_embed.ws, bias, &self.cls, &self.position]
            .into_iter()
            .all(is_host_f32)
            .then_some(weights)
    }

    /// [`Vit::forward`] written out by hand, keeping its tape: the `[N, width]` embeddings as a
    /// fresh leaf that requires grad, for [`Vit::backward_taped`] once the leaf's gradient is
    /// in. None where the pass does not apply (images or parameters off the CPU or not f32, no
    /// blocks, a LayerNorm without weights, dropout of 1); [`Vit::forward`] applies everywhere.
    pub fn forward_taped(&self, images: &Tensor, train: bool) -> Option<(Tensor, VitTape)> {
        let weights = self.host_weights()?;
        if images.device() != Device::Cpu || images.kind() != Kind::Float {
            return None;
        }
        let c = self.config;
        let n = images.size()[0];
        let per_side = c.image / c.patch;
        let (patches_per_image, tokens) = (per_side * per_side, per_side * per_side + 1);
        tch::no_grad(|| {
            let patches = images
                .view([n, per_side, c.patch, per_side, c.patch, c.channels])
                .permute([0, 1, 3, 2, 4, 5])
                .contiguous()
                .view([n * patches_per_image, c.patch * c.patch * c.channels]);
            let bias = self.patch_embed.bs.as_ref()?;
            let embedded = linear(&patches, (&self.patch_embed.ws, bias)).view([
                n,
                patches_per_image,
                c.width,
            ]);
            let mut h = (Tensor::cat(&[self.cls.expand([n, 1, c.width], false), embedded], 1)
                + &self.position)
                .contiguous()
                .view([n * tokens, c.width]);
            let mut blocks = Vec::with_capacity(weights.len());
            let last = weights.len() - 1;
            for (l, w) in weights.iter().enumerate() {
                let shape = AttentionShape {
                    n: n as usize,
                    t: tokens as usize,
                    tq: if l == last { 1 } else { tokens as usize },
                    d: c.width as usize,
                    heads: w.heads as usize,
                    causal: false,
                };
                let (next, tape) = Block::forward_taped(w, &h, shape, train);
                h = next;
                blocks.push(tape);
            }
            let tape = VitTape {
                images: n,
                patches,
                blocks,
            };
            Some((h.detach().set_requires_grad(true), tape))
        })
    }

    /// The backward of [`Vit::forward_taped`] from its embeddings' gradient `grad: [N, width]`:
    /// every parameter's gradient, for [`HostGrads::apply`].
    pub fn backward_taped(&self, tape: VitTape, grad: &Tensor) -> HostGrads {
        let mut grads = HostGrads::default();
        let c = self.config;
        let per_side = c.image / c.patch;
        let (patches_per_image, tokens) = (per_side * per_side, per_side * per_side + 1);
        tch::no_grad(|| {
            let d_h = grad.to_kind(Kind::Float).contiguous();
            let d_h = blocks_backward(&self.blocks, &tape.blocks, d_h, &mut grads);
            // tokens = [cls; patches W^T + b] + position.
            let d_tokens = d_h.view([tape.images, tokens, c.width]);
            let d_position = d_tokens.sum_dim_intlist(0, true, Kind::Float);
            let d_cls = d_tokens
                .narrow(1, 0, 1)
                .sum_dim_intlist(0, true, Kind::Float);
            let d_embedded = d_tokens
                .narrow(1, 1, patches_per_image)
                .reshape([tape.images * patches_per_image, c.width]);
            let (d_patch_w, d_patch_b) = linear_weight_grads(&d_embedded, &tape.patches);
            grads.push(&self.patch_embed.ws, d_patch_w);
            if let Some(bias) = self.patch_embed.bs.as_ref() {
                grads.push(bias, d_patch_b);
            }
            grads.push(&self.cls, d_cls);
            grads.push(&self.position, d_position);
        });
        grads
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::dropout::with_seed_stream;
    use crate::nn::transformer::host::tests::{grads_of, relative_gap};
    use crate::nn::vit::VitConfig;
    use tch::nn;

    /// The pass by hand against autograd's: the same embeddings and the same parameter
    /// gradients, with dropout on (so with the same masks) and off.
    #[test]
    fn matches_the_autograd_pass_value_for_value() {
        for train in [true, false] {
            tch::manual_seed(11);
            let config = VitConfig {
                dropout: 0.25,
                ..VitConfig::default()
            };
            let by_hand = nn::VarStore::new(Device::Cpu);
            let vit_hand = Vit::new(&by_hand.root(), config);
            let mut by_autograd = nn::VarStore::new(Device::Cpu);
            let vit_autograd = Vit::new(&by_autograd.root(), config);
            by_autograd.copy(&by_hand).expect("the same parameters");
            let images = Tensor::rand([5, 32, 32, 3], (Kind::Float, Device::Cpu));
            let upstream = Tensor::randn([5, 32], (Kind::Float, Device::Cpu));

            // The masks' seeds from this thread's own stream: tests on other threads draw
            // from libtorch's generator at the same time.
            let expected = with_seed_stream(5, || vit_autograd.forward(&images, train));
            (&expected * &upstream).sum(Kind::Float).backward();

            let (got, tape) =
                with_seed_stream(5, || vit_hand.forward_taped(&images, train)).expect("a CPU ViT");
            assert!(got.requires_grad() && got.is_leaf());
            let gap = relative_gap(&expected, &got);
            assert!(gap < 1e-5, "train {train}: embeddings differ by {gap}");
            // The parameters have no gradient yet: `apply` creates them.
            vit_hand.backward_taped(tape, &upstream).apply();

            let (want, have) = (grads_of(&by_autograd), grads_of(&by_hand));
            assert_eq!(want.len(), have.len());
            for ((name, w), (_, h)) in want.iter().zip(&have) {
                assert!(h.defined(), "{name} got no gradient");
                let gap = relative_gap(w, h);
                assert!(
                    gap < 1e-4,
                    "train {train}: {name}'s gradient differs by {gap}"
                );
            }
        }
    }

    /// Gradients add to what the parameters hold, as autograd's accumulation does.
    #[test]
    fn gradients_add_to_the_parameters_own() {
        tch::manual_seed(2);
        let vs = nn::VarStore::new(Device::Cpu);
        let vit = Vit::new(&vs.root(), VitConfig::default());
        let images = Tensor::rand([3, 32, 32, 3], (Kind::Float, Device::Cpu));
        let upstream = Tensor::randn([3, 32], (Kind::Float, Device::Cpu));
        let (_, tape) = vit.forward_taped(&images, false).expect("a CPU ViT");
        vit.backward_taped(tape, &upstream).apply();
        let once = grads_of(&vs);
        let (_, tape) = vit.forward_taped(&images, false).expect("a CPU ViT");
        vit.backward_taped(tape, &upstream).apply();
        for ((name, g1), (_, g2)) in once.iter().zip(&grads_of(&vs)) {
            let gap = relative_gap(&(g1 * 2.0), g2);
            assert!(gap < 1e-6, "{name}: twice the gradient is off by {gap}");
            assert!(
                g1.abs().max().double_value(&[]) > 0.0,
                "{name} got a zero gradient"
            );
        }
    }
}
