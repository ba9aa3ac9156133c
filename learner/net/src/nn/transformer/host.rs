//! A transformer block's training pass written out for the CPU, and the causal transformer's
//! built on it: a forward that keeps what its backward needs (a tape), and the backward that
//! turns the output's gradient into the parameters' gradients ([`HostGrads`]), each
//! equation's gradient next to it. The ViT's pass (`vit::host`) runs the same blocks.
//!
//! Why: through autograd each operator costs microseconds of dispatch and graph bookkeeping,
//! and the blocks' operators are small (17 tokens of width 32 in the ViT; 8 episodes of up to
//! 65 steps of width 128 in the transformer), so that cost, and the attention's many tiny
//! batched products, were most of their time (measurements in `docs/design-decisions.md`, "The
//! ViT's training pass written out by hand" and "The transformer's training pass written out
//! by hand"). Here the dense products stay libtorch's (one `addmm` or `mm` each, forward and
//! backward), and everything between them (LayerNorm, the attention with its softmax and
//! dropout, ReLU, the residual adds) is one loop over host memory; the attention runs the eight
//! heads at once, a head a vector lane ([`attention`]).
//!
//! The numbers are [`Block::forward`]'s: the same equations, and the same dropout masks, drawn
//! with [`keep_mask`] in the order the autograd pass draws them (attention weights, attention
//! output, MLP hidden, MLP output; block after block), so one seed gives both passes the same
//! masks. The tests hold the two passes' outputs and gradients to each other.

mod attention;

use super::{Block, BlockWeights, Transformer, LAYER_NORM_EPS};
use crate::host::{is_host_f32, values, values_mut};
use crate::nn::dropout::keep_mask;
pub(crate) use attention::AttentionShape;
use attention::{attention_any, attention_backward_any, mask_lanes, Lanes, H, HEAD_WIDTHS};
use tch::{Device, Kind, Tensor};

/// Gradients for parameters, to be added to the parameters' own ([`HostGrads::apply`]).
#[derive(Default)]
pub struct HostGrads {
    pairs: Vec<(Tensor, Tensor)>,
}

impl HostGrads {
    pub(crate) fn push(&mut self, param: &Tensor, grad: Tensor) {
        self.pairs.push((param.shallow_clone(), grad));
    }

    /// Adds every gradient to its parameter's, as autograd's accumulation would: parameters
    /// that do not require grad are left alone, and one with no gradient tensor yet gets one.
    pub fn apply(self) {
        let mut fresh: Vec<Tensor> = Vec::new();
        for (param, grad) in self.pairs {
            if !param.requires_grad() {
                continue;
            }
            let mut current = param.grad();
            if current.defined() {
                tch::no_grad(|| {
                    let _ = current.g_add_(&grad);
                });
            } else {
                fresh.push((param * grad).sum(Kind::Float));
            }
        }
        // d/dp sum(p * g) = g: autograd creates each missing gradient tensor with g in it.
        if let Some(total) = fresh.into_iter().reduce(|a, b| a + b) {
            total.backward();
        }
    }
}

/// One block's saved activations; rows are tokens, `tq` of them per sequence after the
/// attention (all tokens, or the first alone in the ViT's last block).
pub(crate) struct BlockTape {
    shape: AttentionShape,
    /// LayerNorm 1: normalised input and 1/std per row; its output (the qkv product's input).
    xhat1: Tensor,
    rstd1: Vec<f32>,
    ln1: Tensor,
    /// `[N * T, 3 d]`.
    qkv: Tensor,
    /// Softmax outputs `[N, tq, T]` of heads (`attention`'s layout), and their dropout mask
    /// in the same layout.
    probs: Vec<Lanes>,
    att_mask: Option<Vec<Lanes>>,
    /// The heads side by side `[N * tq, d]` (the projection's input), its output's mask.
    heads: Tensor,
    proj_mask: Option<Tensor>,
    xhat2: Tensor,
    rstd2: Vec<f32>,
    ln2: Tensor,
    /// The MLP's hidden layer before ReLU, its mask, and its dropped-out ReLU (fc2's input).
    pre_relu: Tensor,
    hidden_mask: Option<Tensor>,
    hidden: Tensor,
    out_mask: Option<Tensor>,
}

/// The values of a tensor this pass made or a parameter it checked (contiguous host f32).
pub(crate) fn read(t: &Tensor) -> &[f32] {
    // SAFETY: nothing writes these tensors while the pass reads them: they are this pass's own
    // activations, or parameters, which only the optimiser writes, after the backward.
    unsafe { values(t) }.expect("a contiguous host f32 tensor")
}

/// A fresh `[rows, cols]` host tensor, filled by `fill`.
pub(crate) fn make(rows: usize, cols: usize, fill: impl FnOnce(&mut [f32])) -> Tensor {
    let mut t = Tensor::empty([rows as i64, cols as i64], (Kind::Float, Device::Cpu));
    // SAFETY: `t` is fresh and contiguous; nothing else sees it yet.
    fill(unsafe { values_mut(&mut t) }.expect("a fresh host f32 tensor"));
    t
}

/// `x W^T + b` for a linear layer's `W: [out, in]`.
pub(crate) fn linear(x: &Tensor, (w, b): (&Tensor, &Tensor)) -> Tensor {
    b.addmm(x, &w.tr())
}

/// The gradients of `y = x W^T + b` from `dy`: `(dW = dy^T x, db = sum over rows of dy)`.
pub(crate) fn linear_weight_grads(dy: &Tensor, x: &Tensor) -> (Tensor, Tensor) {
    (dy.tr().mm(x), dy.sum_dim_intlist(0, false, Kind::Float))
}

/// LayerNorm over rows of `d`: `xhat = (x - mean) / sqrt(var + eps)` (biased variance),
/// `y = xhat * gamma + beta`. Returns `(y, xhat, 1 / sqrt(var + eps))`.
fn layer_norm(x: &[f32], d: usize, gamma: &[f32], beta: &[f32]) -> (Tensor, Tensor, Vec<f32>) {
    let rows = x.len() / d;
    let mut rstd = vec![0f32; rows];
    let xhat = make(rows, d, |xhat| {
        for ((row, out), r) in x
            .chunks_exact(d)
            .zip(xhat.chunks_exact_mut(d))
            .zip(&mut rstd)
        {
            let mean = row.iter().sum::<f32>() / d as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
            *r = 1.0 / (var + LAYER_NORM_EPS as f32).sqrt();
            for (o, v) in out.iter_mut().zip(row) {
                *o = (v - mean) * *r;
            }
        }
    });
    let y = make(rows, d, |y| {
        for (out, row) in y.chunks_exact_mut(d).zip(read(&xhat).chunks_exact(d)) {
            for (((o, v), g), b) in out.iter_mut().zip(row).zip(gamma).zip(beta) {
                *o = v * g + b;
            }
        }
    });
    (y, xhat, rstd)
}

/// LayerNorm's backward from `dy`: `dgamma += sum dy xhat`, `dbeta += sum dy`, and, with
/// `g = dy gamma`, `dx += rstd (g - mean(g) - xhat mean(g xhat))` per row, added into `dx` (a
/// tensor of this pass's own, holding what the residual already contributes).
fn layer_norm_backward(
    dy: &Tensor,
    xhat: &Tensor,
    rstd: &[f32],
    gamma: &Tensor,
    dx: &mut Tensor,
) -> (Tensor, Tensor) {
    let (dy, xhat, gamma) = (read(dy), read(xhat), read(gamma));
    // SAFETY: `dx` is this pass's own fresh tensor; nothing else sees it.
    let dx = unsafe { values_mut(dx) }.expect("a fresh host f32 tensor");
    let d = gamma.len();
    let mut dgamma = vec![0f32; d];
    let mut dbeta = vec![0f32; d];
    let mut g = vec![0f32; d];
    let rows = dy.chunks_exact(d).zip(xhat.chunks_exact(d));
    for (((dy, xhat), r), dx) in rows.zip(rstd).zip(dx.chunks_exact_mut(d)) {
        let (mut mean_g, mut mean_gx) = (0f32, 0f32);
        for c in 0..d {
            dgamma[c] += dy[c] * xhat[c];
            dbeta[c] += dy[c];
            g[c] = dy[c] * gamma[c];
            mean_g += g[c];
            mean_gx += g[c] * xhat[c];
        }
        mean_g /= d as f32;
        mean_gx /= d as f32;
        for c in 0..d {
            dx[c] += r * (g[c] - mean_g - xhat[c] * mean_gx);
        }
    }
    (Tensor::from_slice(&dgamma), Tensor::from_slice(&dbeta))
}

/// A dropout mask for `numel` values in train mode with `0 < p`, else none.
fn mask_for(numel: usize, p: f64, train: bool) -> Option<Tensor> {
    (train && p > 0.0).then(|| keep_mask(&[numel as i64], p))
}

/// `a + b * mask` (or `a + b`), element by element.
fn add_masked(a: &[f32], b: &Tensor, mask: Option<&Tensor>) -> Tensor {
    let b = read(b);
    make(1, a.len(), |out| match mask.map(read) {
        Some(m) => {
            for (((o, a), b), m) in out.iter_mut().zip(a).zip(b).zip(m) {
                *o = a + b * m;
            }
        }
        None => {
            for ((o, a), b) in out.iter_mut().zip(a).zip(b) {
                *o = a + b;
            }
        }
    })
}

/// `g * mask` (or `g` itself).
fn masked(g: &Tensor, mask: Option<&Tensor>) -> Tensor {
    match mask {
        Some(m) => g * m.view_as(g),
        None => g.shallow_clone(),
    }
}

impl Block {
    /// The block's forward over `x: [n t, d]`; with `tq = 1`, only the first token of each
    /// sequence past the keys and values ([`Block::forward_first`]), giving `[n, d]`.
    pub(crate) fn forward_taped(
        w: &BlockWeights<'_>,
        x: &Tensor,
        s: AttentionShape,
        train: bool,
    ) -> (Tensor, BlockTape) {
        let (n, t, tq, d) = (s.n, s.t, s.tq, s.d);
        let (ln1, xhat1, rstd1) = layer_norm(read(x), d, read(w.ln1.0), read(w.ln1.1));
        let qkv = linear(&ln1, w.qkv);
        let att_mask =
            mask_for(n * s.heads * tq * t, w.dropout, train).map(|m| mask_lanes(read(&m), s));
        let mut probs = vec![[0f32; H]; n * tq * t];
        let heads = make(n * tq, d, |out| {
            attention_any(read(&qkv), s, att_mask.as_deref(), &mut probs, out)
        });
        let proj = linear(&heads, w.proj);
        let proj_mask = mask_for(n * tq * d, w.dropout, train);
        // The residual stream of the query tokens: every row, or each sequence's first.
        let x_rows = if tq == t {
            x.shallow_clone()
        } else {
            x.view([n as i64, t as i64, d as i64])
                .narrow(1, 0, tq as i64)
                .contiguous()
        };
        let x1 =
            add_masked(read(&x_rows), &proj, proj_mask.as_ref()).view([(n * tq) as i64, d as i64]);
        let (ln2, xhat2, rstd2) = layer_norm(read(&x1), d, read(w.ln2.0), read(w.ln2.1));
        let pre_relu = linear(&ln2, w.fc1);
        let m = read(&pre_relu).len() / (n * tq);
        let hidden_mask = mask_for(n * tq * m, w.dropout, train);
        let hidden = make(n * tq, m, |out| {
            let u = read(&pre_relu);
            match hidden_mask.as_ref().map(read) {
                Some(mask) => {
                    for ((o, u), k) in out.iter_mut().zip(u).zip(mask) {
                        *o = u.max(0.0) * k;
                    }
                }
                None => {
                    for (o, u) in out.iter_mut().zip(u) {
                        *o = u.max(0.0);
                    }
                }
            }
        });
        let out = linear(&hidden, w.fc2);
        let out_mask = mask_for(n * tq * d, w.dropout, train);
        let x2 = add_masked(read(&x1), &out, out_mask.as_ref()).view([(n * tq) as i64, d as i64]);
        let tape = BlockTape {
            shape: s,
            xhat1,
            rstd1,
            ln1,
            qkv,
            probs,
            att_mask,
            heads,
            proj_mask,
            xhat2,
            rstd2,
            ln2,
            pre_relu,
            hidden_mask,
            hidden,
            out_mask,
        };
        (x2, tape)
    }

    /// The block's backward from `d_x2: [n tq, d]`: its parameters' gradients into `grads`
    /// (in [`BlockWeights::params`]' order) and the input's gradient `[n t, d]`.
    pub(crate) fn backward_taped(
        w: &BlockWeights<'_>,
        tape: &BlockTape,
        d_x2: &Tensor,
        grads: &mut Vec<Tensor>,
    ) -> Tensor {
        let s = tape.shape;
        let (n, t, tq, d) = (s.n, s.t, s.tq, s.d);
        // x2 = x1 + Drop(fc2(hidden)), hidden = Drop(ReLU(fc1(LN2(x1)))).
        let d_out = masked(d_x2, tape.out_mask.as_ref());
        let (d_fc2_w, d_fc2_b) = linear_weight_grads(&d_out, &tape.hidden);
        let d_hidden = d_out.mm(w.fc2.0);
        let m = read(&tape.pre_relu).len() / (n * tq);
        let d_pre = make(n * tq, m, |out| {
            let (dh, u) = (read(&d_hidden), read(&tape.pre_relu));
            let keep = tape.hidden_mask.as_ref().map(read);
            for (k, ((o, g), u)) in out.iter_mut().zip(dh).zip(u).enumerate() {
                let kept = keep.map_or(1.0, |m| m[k]);
                *o = if *u > 0.0 { g * kept } else { 0.0 };
            }
        });
        let (d_fc1_w, d_fc1_b) = linear_weight_grads(&d_pre, &tape.ln2);
        let d_ln2 = d_pre.mm(w.fc1.0);
        let mut d_x1 = d_x2.copy();
        let (d_ln2_w, d_ln2_b) =
            layer_norm_backward(&d_ln2, &tape.xhat2, &tape.rstd2, w.ln2.0, &mut d_x1);
        // x1 = x + Drop(proj(Attn(LN1(x)))).
        let d_proj = masked(&d_x1, tape.proj_mask.as_ref());
        let (d_proj_w, d_proj_b) = linear_weight_grads(&d_proj, &tape.heads);
        let d_heads = d_proj.mm(w.proj.0);
        let d_qkv = make(n * t, 3 * d, |d_qkv| {
            let (qkv, d_heads) = (read(&tape.qkv), read(&d_heads));
            attention_backward_any(
                qkv,
                s,
                tape.att_mask.as_deref(),
                &tape.probs,
                d_heads,
                d_qkv,
            )
        });
        let (d_qkv_w, d_qkv_b) = linear_weight_grads(&d_qkv, &tape.ln1);
        let d_ln1 = d_qkv.mm(w.qkv.0);
        // The residual: d_x1 into each query token's row, then LN1's backward over all rows.
        let mut d_x = if tq == t {
            d_x1.copy()
        } else {
            let d_x = Tensor::zeros([n as i64, t as i64, d as i64], (Kind::Float, Device::Cpu));
            d_x.narrow(1, 0, tq as i64)
                .copy_(&d_x1.view([n as i64, tq as i64, d as i64]));
            d_x.view([(n * t) as i64, d as i64])
        };
        let (d_ln1_w, d_ln1_b) =
            layer_norm_backward(&d_ln1, &tape.xhat1, &tape.rstd1, w.ln1.0, &mut d_x);
        grads.extend([
            d_ln1_w, d_ln1_b, d_qkv_w, d_qkv_b, d_proj_w, d_proj_b, d_ln2_w, d_ln2_b, d_fc1_w,
            d_fc1_b, d_fc2_w, d_fc2_b,
        ]);
        d_x
    }
}

/// Every block's weights, or None where the pass by hand does not apply to them: a LayerNorm
/// without weights, a parameter off the CPU or not f32, dropout of 1, other than eight heads or
/// a head width the attention is not written for, or no blocks.
pub(crate) fn host_blocks(blocks: &[Block], width: i64) -> Option<Vec<BlockWeights<'_>>> {
    let weights: Vec<BlockWeights<'_>> =
        blocks.iter().map(Block::weights).collect::<Option<_>>()?;
    let all_host = weights
        .iter()
        .flat_map(BlockWeights::params)
        .all(is_host_f32);
    let dropout_ok = weights.iter().all(|w| (0.0..1.0).contains(&w.dropout));
    // `Block::new` asserts that the heads divide the width.
    let head_width = |w: &BlockWeights<'_>| (width / w.heads) as usize;
    let heads_ok = weights
        .iter()
        .all(|w| w.heads == H as i64 && HEAD_WIDTHS.contains(&head_width(w)));
    (all_host && dropout_ok && heads_ok && !weights.is_empty()).then_some(weights)
}

/// The backward of blocks run one after the other by [`Block::forward_taped`] (which
/// [`host_blocks`] admitted, so not checked again), from the last one's output gradient `d_h`:
/// their parameters' gradients into `grads` and the first one's input gradient.
pub(crate) fn blocks_backward(
    blocks: &[Block],
    tapes: &[BlockTape],
    mut d_h: Tensor,
    grads: &mut HostGrads,
) -> Tensor {
    for (block, tape) in blocks.iter().zip(tapes).rev() {
        let w = block
            .weights()
            .expect("a block that ran by hand has its weights");
        let mut g = Vec::with_capacity(12);
        d_h = Block::backward_taped(&w, tape, &d_h, &mut g);
        for (param, g) in w.params().into_iter().zip(g) {
            grads.push(param, g.view_as(param));
        }
    }
    d_h
}

/// What [`Transformer::backward_taped`] needs of a [`Transformer::forward_taped`].
pub struct TransformerTape {
    /// The embedded input `[B, T, d]`, attached to autograd's graph (the input layer, the
    /// position encoding and the embedding dropout run there).
    embedded: Tensor,
    /// The blocks' output `[B, T, d]` as the leaf the heads' losses reach.
    leaf: Tensor,
    blocks: Vec<BlockTape>,
}

impl Transformer {
    /// [`Transformer::forward`] with the blocks written out by hand, keeping their tape: the
    /// output (through the final LayerNorm, if any) is built on a fresh leaf, which requires
    /// grad where the input's graph does, for [`Transformer::backward_taped`] once the leaf's gradient is in. The input layer runs
    /// through autograd, which carries the gradient on to the step embeddings. None where the
    /// pass does not apply ([`host_blocks`], or `x` off the CPU).
    pub fn forward_taped(&self, x: &Tensor, train: bool) -> Option<(Tensor, TransformerTape)> {
        let weights = host_blocks(&self.blocks, self.config.width)?;
        if x.device() != Device::Cpu {
            return None;
        }
        let (b, t, _) = x.size3().ok()?;
        let d = self.config.width;
        let embedded = self.embed(x, &self.position.narrow(0, 0, t), train);
        let (h, blocks) = tch::no_grad(|| {
            let mut h = embedded.to_kind(Kind::Float).contiguous().view([b * t, d]);
            let mut blocks = Vec::with_capacity(weights.len());
            for w in &weights {
                let shape = AttentionShape {
                    n: b as usize,
                    t: t as usize,
                    tq: t as usize,
                    d: d as usize,
                    heads: w.heads as usize,
                    causal: true,
                };
                let (next, tape) = Block::forward_taped(w, &h, shape, train);
                h = next;
                blocks.push(tape);
            }
            (h.view([b, t, d]), blocks)
        });
        // A leaf wants a gradient where autograd's graph (the input layer's) can carry it on:
        // not in a pass without one (a target network's, under `no_grad`).
        let leaf = h.set_requires_grad(embedded.requires_grad());
        let out = self.output(leaf.shallow_clone());
        Some((
            out,
            TransformerTape {
                embedded,
                leaf,
                blocks,
            },
        ))
    }

    /// The backward of [`Transformer::forward_taped`] from the gradient the losses left on its
    /// leaf: the blocks' parameter gradients, for [`HostGrads::apply`], after sending the
    /// embedded input's gradient on through autograd (into the input layer and whatever made
    /// the step embeddings). Nothing where no loss reached the leaf.
    pub fn backward_taped(&self, tape: TransformerTape) -> HostGrads {
        let mut grads = HostGrads::default();
        let grad = tape.leaf.grad();
        if !grad.defined() {
            return grads;
        }
        let size = tape.embedded.size();
        let d_embedded = tch::no_grad(|| {
            let d_h = grad
                .to_kind(Kind::Float)
                .contiguous()
                .view([-1, self.config.width]);
            blocks_backward(&self.blocks, &tape.blocks, d_h, &mut grads).view(size.as_slice())
        });
        // d/dx sum(x * g) = g: autograd carries the embedded input's gradient on.
        if tape.embedded.requires_grad() {
            (&tape.embedded * d_embedded).sum(Kind::Float).backward();
        }
        grads
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::nn::dropout::with_seed_stream;
    use crate::nn::transformer::TransformerConfig;
    use tch::nn;

    /// The largest difference between two tensors, over the larger of their scales.
    pub(crate) fn relative_gap(a: &Tensor, b: &Tensor) -> f64 {
        let gap = (a - b).abs().max().double_value(&[]);
        let scale = a.abs().max().double_value(&[]).max(1e-12);
        gap / scale
    }

    /// The parameters by name with their gradients.
    pub(crate) fn grads_of(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
        let mut grads: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .map(|(name, t)| (name, t.grad().copy()))
            .collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        grads
    }

    /// The causal transformer's pass by hand against autograd's, at the CircleSquare sizes
    /// (width 128, 8 heads of 16) and with the final LayerNorm, dropout on (the same masks)
    /// and off: the same features, the same gradients for every parameter and for the input.
    #[test]
    fn matches_the_autograd_pass_value_for_value() {
        let layouts = [(128, 64, false), (32, 32, true)];
        for (width, mlp_width, final_layer_norm) in layouts {
            for train in [true, false] {
                tch::manual_seed(12);
                let config = TransformerConfig {
                    width,
                    layers: 2,
                    heads: 8,
                    mlp_width,
                    dropout: 0.25,
                    final_layer_norm,
                    max_steps: 20,
                };
                let by_hand = nn::VarStore::new(Device::Cpu);
                let hand = Transformer::new(&by_hand.root(), 6, config);
                let mut by_autograd = nn::VarStore::new(Device::Cpu);
                let autograd = Transformer::new(&by_autograd.root(), 6, config);
                by_autograd.copy(&by_hand).expect("the same parameters");
                let (b, t) = (3, 11);
                let x = Tensor::randn([b, t, 6], (Kind::Float, Device::Cpu));
                let (x_hand, x_autograd) = (
                    x.copy().set_requires_grad(true),
                    x.copy().set_requires_grad(true),
                );
                let upstream = Tensor::randn([b, t, width], (Kind::Float, Device::Cpu));
                let at = format!("width {width}, final LN {final_layer_norm}, train {train}");

                let expected = with_seed_stream(7, || autograd.forward(&x_autograd, train));
                (&expected * &upstream).sum(Kind::Float).backward();

                let (got, tape) = with_seed_stream(7, || hand.forward_taped(&x_hand, train))
                    .expect("a CPU transformer");
                let gap = relative_gap(&expected, &got);
                assert!(gap < 1e-5, "{at}: features differ by {gap}");
                (&got * &upstream).sum(Kind::Float).backward();
                hand.backward_taped(tape).apply();

                let gap = relative_gap(&x_autograd.grad(), &x_hand.grad());
                assert!(gap < 1e-4, "{at}: the input's gradient differs by {gap}");
                let (want, have) = (grads_of(&by_autograd), grads_of(&by_hand));
                assert_eq!(want.len(), have.len());
                for ((name, w), (_, h)) in want.iter().zip(&have) {
                    assert!(h.defined(), "{at}: {name} got no gradient");
                    let gap = relative_gap(w, h);
                    assert!(gap < 1e-4, "{at}: {name}'s gradient differs by {gap}");
                }
            }
        }
    }

    /// Step `t` of the pass by hand does not depend on later steps: the attention is causal.
    #[test]
    fn later_steps_do_not_change_earlier_ones() {
        tch::manual_seed(13);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Transformer::new(&vs.root(), 5, TransformerConfig::default());
        let x = Tensor::randn([2, 9, 5], (Kind::Float, Device::Cpu));
        let (y, _) = net.forward_taped(&x, false).expect("a CPU transformer");
        let changed = x.copy();
        let _ = changed.narrow(1, 6, 3).fill_(4.0);
        let (y2, _) = net
            .forward_taped(&changed, false)
            .expect("a CPU transformer");
        let past = (y.narrow(1, 0, 6) - y2.narrow(1, 0, 6)).abs().max();
        assert!(past.double_value(&[]) < 1e-6);
        let future = (y.narrow(1, 6, 3) - y2.narrow(1, 6, 3)).abs().max();
        assert!(future.double_value(&[]) > 1e-3);
    }
}
