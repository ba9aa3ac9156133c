//! The ViT's training pass written out for the CPU: a forward that keeps what its backward
//! needs (a [`VitTape`]), and the backward that turns the embeddings' gradient into the ViT's
//! parameter gradients ([`HostGrads`]), each equation's gradient next to it.
//!
//! Why: the tactile ViT is 17 tokens of width 32 with 8 heads of width 4. Through autograd each
//! of its operators costs microseconds of dispatch and graph bookkeeping over a few kB of data,
//! and the attention's 8 x 17 x 17 products per image run far below the CPU's rate (attention
//! and reshapes were over a third of the TactileMNIST update's operator time; measurements in
//! `docs/design-decisions.md`, "The ViT's training pass written out by hand"). Here the dense
//! products stay libtorch's (one `addmm` or `mm` each, forward and backward), and everything
//! between them (LayerNorm, the attention with its softmax and dropout, ReLU, the residual
//! adds) is one loop over host memory. The attention runs the eight heads at once, a head a
//! vector lane ([`Lanes`]).
//!
//! The numbers are [`Vit::forward`]'s: the same equations, and the same dropout masks, drawn
//! with [`keep_mask`] in the order the autograd pass draws them (attention weights, attention
//! output, MLP hidden, MLP output; block after block), so one seed gives both passes the same
//! masks. The tests hold the two passes' outputs and gradients to each other.

use super::Vit;
use crate::host::{is_host_f32, values, values_mut};
use crate::nn::dropout::keep_mask;
use crate::nn::transformer::{Block, BlockWeights, LAYER_NORM_EPS};
use tch::{Device, Kind, Tensor};

/// What [`Vit::backward_taped`] needs of a [`Vit::forward_taped`].
pub struct VitTape {
    images: i64,
    /// `[N * patches, patch values]`, the patch embedding's input.
    patches: Tensor,
    blocks: Vec<BlockTape>,
}

/// One block's saved activations; rows are tokens, `tq` of them per image after the attention
/// (all tokens, or the first alone in the last block).
struct BlockTape {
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

/// Gradients for parameters, to be added to the parameters' own ([`HostGrads::apply`]).
#[derive(Default)]
pub struct HostGrads {
    pairs: Vec<(Tensor, Tensor)>,
}

impl HostGrads {
    fn push(&mut self, param: &Tensor, grad: Tensor) {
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

/// The attention's sizes: `n` images of `t` tokens, the first `tq` of them as queries, width
/// `d` in `heads` heads.
#[derive(Clone, Copy)]
struct AttentionShape {
    n: usize,
    t: usize,
    tq: usize,
    d: usize,
    heads: usize,
}

/// The values of a tensor this pass made or a parameter it checked (contiguous host f32).
fn read(t: &Tensor) -> &[f32] {
    // SAFETY: nothing writes these tensors while the pass reads them: they are this pass's own
    // activations, or parameters, which only the optimiser writes, after the backward.
    unsafe { values(t) }.expect("a contiguous host f32 tensor")
}

/// A fresh `[rows, cols]` host tensor, filled by `fill`.
fn make(rows: usize, cols: usize, fill: impl FnOnce(&mut [f32])) -> Tensor {
    let mut t = Tensor::empty([rows as i64, cols as i64], (Kind::Float, Device::Cpu));
    // SAFETY: `t` is fresh and contiguous; nothing else sees it yet.
    fill(unsafe { values_mut(&mut t) }.expect("a fresh host f32 tensor"));
    t
}

/// `x W^T + b` for a linear layer's `W: [out, in]`.
fn linear(x: &Tensor, (w, b): (&Tensor, &Tensor)) -> Tensor {
    b.addmm(x, &w.tr())
}

/// The gradients of `y = x W^T + b` from `dy`: `(dW = dy^T x, db = sum over rows of dy)`.
fn linear_weight_grads(dy: &Tensor, x: &Tensor) -> (Tensor, Tensor) {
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

/// The heads the attention is written for, a vector lane each (eight: one AVX2 register);
/// other head counts run through autograd.
const H: usize = 8;

/// One value per head: the attention runs every head at once, a head a vector lane.
type Lanes = [f32; H];

/// Token `j`'s query, key or value (`part` 0, 1, 2) of `rows: [t, 3 d]`, a head a lane:
/// `out[c][h] = rows[j][part d + h DH + c]`.
#[inline(always)]
fn gather<const DH: usize>(rows: &[f32], d: usize, j: usize, part: usize) -> [Lanes; DH] {
    let row = &rows[j * 3 * d + part * d..][..H * DH];
    let mut out = [[0f32; H]; DH];
    for h in 0..H {
        for c in 0..DH {
            out[c][h] = row[h * DH + c];
        }
    }
    out
}

/// `e^x`, as arithmetic that vectorises (Cephes' `expf`: `2^n e^r`, `r = x - n ln 2` in
/// `[-ln 2 / 2, ln 2 / 2]`, a degree-6 polynomial for `e^r`; within 2 ulp of `f32::exp` on the
/// softmax's arguments, which are at most 0).
#[inline(always)]
fn exp(x: f32) -> f32 {
    let x = if x < -87.0 { -87.0 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    // Round to nearest by the 1.5 * 2^23 trick: exact for |v| < 2^22.
    let n = (x * std::f32::consts::LOG2_E + 12_582_912.0) - 12_582_912.0;
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 0.166_666_65)
        * r
        + 0.5;
    let e_r = p * r * r + r + 1.0;
    e_r * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

/// Scaled dot-product attention of every head over `qkv: [n t, 3 d]` (queries, keys and values
/// side by side; head `h` at columns `h dh..(h + 1) dh` of each), the first `tq` tokens of each
/// image as queries: `p = softmax(q k^T / sqrt(dh))`, `o = (p * mask) v`. Writes
/// `probs` (`[n, tq, t]` of [`Lanes`], this module's own layout) and `out: [n tq, d]`, the
/// heads side by side. `mask` is in `probs`' layout ([`mask_lanes`]).
/// Written for `H` heads of width `DH` known at compile time: every step is one vector
/// operation over the heads.
#[inline(always)]
fn attention<const DH: usize>(
    qkv: &[f32],
    s: AttentionShape,
    mask: Option<&[Lanes]>,
    probs: &mut [Lanes],
    out: &mut [f32],
) {
    let (t, d, tq) = (s.t, s.d, s.tq);
    let scale = 1.0 / (DH as f32).sqrt();
    let mut keys = vec![[[0f32; H]; DH]; t];
    let mut vals = vec![[[0f32; H]; DH]; t];
    let mut e = vec![[0f32; H]; t];
    for img in 0..s.n {
        let rows = &qkv[img * t * 3 * d..(img + 1) * t * 3 * d];
        for j in 0..t {
            keys[j] = gather::<DH>(rows, d, j, 1);
            vals[j] = gather::<DH>(rows, d, j, 2);
        }
        for i in 0..tq {
            let q = gather::<DH>(rows, d, i, 0);
            let mut max = [f32::NEG_INFINITY; H];
            for (e, k) in e.iter_mut().zip(&keys) {
                let mut score = [0f32; H];
                for c in 0..DH {
                    mul_add(&mut score, &q[c], &k[c]);
                }
                for h in 0..H {
                    e[h] = score[h] * scale;
                }
                for h in 0..H {
                    max[h] = if e[h] > max[h] { e[h] } else { max[h] };
                }
            }
            for e in e.iter_mut() {
                for h in 0..H {
                    e[h] -= max[h];
                }
            }
            // One loop over all of the row's values, which the compiler vectorises whole.
            for x in e.as_flattened_mut() {
                *x = exp(*x);
            }
            let mut sum = [0f32; H];
            for e in &e {
                for h in 0..H {
                    sum[h] += e[h];
                }
            }
            let mut inv_sum = [0f32; H];
            for h in 0..H {
                inv_sum[h] = 1.0 / sum[h];
            }
            let at = (img * tq + i) * t;
            let p_row = &mut probs[at..at + t];
            let keep_row = mask.map(|m| &m[at..at + t]);
            let mut o = [[0f32; H]; DH];
            for (j, ((e, v), p)) in e.iter().zip(&vals).zip(p_row.iter_mut()).enumerate() {
                for h in 0..H {
                    p[h] = e[h] * inv_sum[h];
                }
                let mut w = *p;
                if let Some(keep) = keep_row {
                    for h in 0..H {
                        w[h] *= keep[j][h];
                    }
                }
                for c in 0..DH {
                    mul_add(&mut o[c], &w, &v[c]);
                }
            }
            let row = &mut out[(img * tq + i) * d..][..H * DH];
            for h in 0..H {
                for c in 0..DH {
                    row[h * DH + c] = o[c][h];
                }
            }
        }
    }
}

/// The attention's backward from `d_out: [n tq, d]`, with `pd = p * mask`:
/// `dv_j = sum_i pd_ij do_i`, `dp_ij = mask_ij (do_i . v_j)`,
/// `ds_ij = p_ij (dp_ij - sum_j' p_ij' dp_ij') / sqrt(dh)` (softmax's backward and the scale),
/// `dq_i = sum_j ds_ij k_j`, `dk_j = sum_i ds_ij q_i`. Writes `d_qkv: [n t, 3 d]` (zero for
/// the queries of tokens past `tq`). Every head at once, as in [`attention`].
#[inline(always)]
fn attention_backward<const DH: usize>(
    qkv: &[f32],
    s: AttentionShape,
    mask: Option<&[Lanes]>,
    probs: &[Lanes],
    d_out: &[f32],
    d_qkv: &mut [f32],
) {
    let (t, d, tq) = (s.t, s.d, s.tq);
    let scale = 1.0 / (DH as f32).sqrt();
    let mut keys = vec![[[0f32; H]; DH]; t];
    let mut vals = vec![[[0f32; H]; DH]; t];
    let mut d_keys = vec![[[0f32; H]; DH]; t];
    let mut d_vals = vec![[[0f32; H]; DH]; t];
    let mut dp = vec![[0f32; H]; t];
    d_qkv.fill(0.0);
    for img in 0..s.n {
        let base = img * t * 3 * d;
        let rows = &qkv[base..base + t * 3 * d];
        for j in 0..t {
            keys[j] = gather::<DH>(rows, d, j, 1);
            vals[j] = gather::<DH>(rows, d, j, 2);
        }
        d_keys.fill([[0.0; H]; DH]);
        d_vals.fill([[0.0; H]; DH]);
        for i in 0..tq {
            let q = gather::<DH>(rows, d, i, 0);
            let d_o_row = &d_out[(img * tq + i) * d..][..H * DH];
            let mut d_o = [[0f32; H]; DH];
            for h in 0..H {
                for c in 0..DH {
                    d_o[c][h] = d_o_row[h * DH + c];
                }
            }
            let at = (img * tq + i) * t;
            let p_row = &probs[at..at + t];
            let keep_row = mask.map(|m| &m[at..at + t]);
            // dp_j = mask_j (do . v_j); dv_j += p_j mask_j do; and p . dp.
            let mut dot = [0f32; H];
            let per_token = p_row.iter().zip(&vals).zip(&mut d_vals).zip(&mut dp);
            for (j, (((p, v), dv), dp)) in per_token.enumerate() {
                let keep = keep_row.map_or([1f32; H], |k| k[j]);
                let mut w = [0f32; H];
                for h in 0..H {
                    w[h] = p[h] * keep[h];
                }
                let mut d_pd = [0f32; H];
                for c in 0..DH {
                    mul_add(&mut d_pd, &d_o[c], &v[c]);
                    mul_add(&mut dv[c], &w, &d_o[c]);
                }
                for h in 0..H {
                    dp[h] = d_pd[h] * keep[h];
                    dot[h] += p[h] * dp[h];
                }
            }
            // ds_j = p_j (dp_j - p . dp) / sqrt(dh); dq = sum_j ds_j k_j; dk_j += ds_j q.
            let mut dq = [[0f32; H]; DH];
            let per_token = p_row.iter().zip(&dp).zip(&keys).zip(&mut d_keys);
            for (((p, dp), k), dk) in per_token {
                let mut ds = [0f32; H];
                for h in 0..H {
                    ds[h] = p[h] * (dp[h] - dot[h]) * scale;
                }
                for c in 0..DH {
                    mul_add(&mut dq[c], &ds, &k[c]);
                    mul_add(&mut dk[c], &ds, &q[c]);
                }
            }
            scatter(d_qkv, base + i * 3 * d, &dq);
        }
        for j in 0..t {
            scatter(d_qkv, base + j * 3 * d + d, &d_keys[j]);
            scatter(d_qkv, base + j * 3 * d + 2 * d, &d_vals[j]);
        }
    }
}

/// A dropout mask drawn `[n, heads, tq, t]` (the autograd pass's layout) laid out as
/// [`attention`]'s `probs`, `[n, tq, t]` of heads.
fn mask_lanes(mask: &[f32], s: AttentionShape) -> Vec<Lanes> {
    let per_image = s.tq * s.t;
    let mut out = vec![[0f32; H]; mask.len() / H];
    // Per image, `[heads][tq t]` to `[tq t][heads]`.
    for (mask, out) in mask
        .chunks_exact(H * per_image)
        .zip(out.chunks_exact_mut(per_image))
    {
        for (h, per_head) in mask.chunks_exact(per_image).enumerate() {
            for (o, m) in out.iter_mut().zip(per_head) {
                o[h] = *m;
            }
        }
    }
    out
}

/// `acc += a * b`, lane by lane: one loop a statement, which the compiler makes one vector
/// operation (two statements in one loop over the lanes it left scalar).
#[inline(always)]
fn mul_add(acc: &mut Lanes, a: &Lanes, b: &Lanes) {
    for h in 0..H {
        acc[h] += a[h] * b[h];
    }
}

/// The inverse of [`gather`]: `rows[at + h DH + c] = x[c][h]`.
#[inline(always)]
fn scatter<const DH: usize>(rows: &mut [f32], at: usize, x: &[Lanes; DH]) {
    let row = &mut rows[at..at + H * DH];
    for h in 0..H {
        for c in 0..DH {
            row[h * DH + c] = x[c][h];
        }
    }
}

/// The head widths the attention is written for ([`attention`]); others run through autograd.
const HEAD_WIDTHS: [usize; 4] = [4, 8, 16, 32];

/// `$kernel::<DH>($args)` at the shape's head width `DH`, one of [`HEAD_WIDTHS`].
macro_rules! at_head_width {
    ($shape:expr, $kernel:ident($($arg:expr),*)) => {
        match $shape.d / $shape.heads {
            4 => $kernel::<4>($($arg),*),
            8 => $kernel::<8>($($arg),*),
            16 => $kernel::<16>($($arg),*),
            32 => $kernel::<32>($($arg),*),
            other => unreachable!("head width {other} is checked by `host_weights`"),
        }
    };
}

/// [`attention`] at the shape's head width, compiled for AVX2 where the CPU has it (the
/// portable build's SSE2 vectors are half as wide as the eight heads).
fn attention_any(
    qkv: &[f32],
    s: AttentionShape,
    mask: Option<&[Lanes]>,
    probs: &mut [Lanes],
) -> Tensor {
    make(s.n * s.tq, s.d, |out| {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { attention_avx2(qkv, s, mask, probs, out) };
        }
        at_head_width!(s, attention(qkv, s, mask, probs, out))
    })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn attention_avx2(
    qkv: &[f32],
    s: AttentionShape,
    mask: Option<&[Lanes]>,
    probs: &mut [Lanes],
    out: &mut [f32],
) {
    at_head_width!(s, attention(qkv, s, mask, probs, out))
}

/// [`attention_backward`] at the shape's head width, compiled for AVX2 where the CPU has it.
fn attention_backward_any(
    qkv: &[f32],
    s: AttentionShape,
    mask: Option<&[Lanes]>,
    probs: &[Lanes],
    d_out: &[f32],
) -> Tensor {
    make(s.n * s.t, 3 * s.d, |d_qkv| {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { attention_backward_avx2(qkv, s, mask, probs, d_out, d_qkv) };
        }
        at_head_width!(s, attention_backward(qkv, s, mask, probs, d_out, d_qkv))
    })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn attention_backward_avx2(
    qkv: &[f32],
    s: AttentionShape,
    mask: Option<&[Lanes]>,
    probs: &[Lanes],
    d_out: &[f32],
    d_qkv: &mut [f32],
) {
    at_head_width!(s, attention_backward(qkv, s, mask, probs, d_out, d_qkv))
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
    /// The block's forward over `x: [n t, d]`; with `first`, only the first token of each image
    /// past the keys and values ([`Block::forward_first`]), giving `[n, d]`.
    fn forward_taped(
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
        let heads = attention_any(read(&qkv), s, att_mask.as_deref(), &mut probs);
        let proj = linear(&heads, w.proj);
        let proj_mask = mask_for(n * tq * d, w.dropout, train);
        // The residual stream of the query tokens: every row, or each image's first.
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
    fn backward_taped(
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
        let d_qkv = attention_backward_any(
            read(&tape.qkv),
            s,
            tape.att_mask.as_deref(),
            &tape.probs,
            read(&d_heads),
        );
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

impl Vit {
    /// Every block's weights, or None where the pass by hand does not apply to this ViT.
    fn host_weights(&self) -> Option<Vec<BlockWeights<'_>>> {
        let weights: Vec<BlockWeights<'_>> = self
            .blocks
            .iter()
            .map(Block::weights)
            .collect::<Option<_>>()?;
        let params = weights.iter().flat_map(BlockWeights::params);
        let bias = self.patch_embed.bs.as_ref()?;
        let all_host = params
            .chain([&self.patch_embed.ws, bias, &self.cls, &self.position])
            .all(is_host_f32);
        let dropout_ok = weights.iter().all(|w| (0.0..1.0).contains(&w.dropout));
        // `Block::new` asserts that the heads divide the width.
        let head_width = |w: &BlockWeights<'_>| (self.config.width / w.heads) as usize;
        let heads_ok = weights
            .iter()
            .all(|w| w.heads == H as i64 && HEAD_WIDTHS.contains(&head_width(w)));
        (all_host && dropout_ok && heads_ok && !weights.is_empty()).then_some(weights)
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
        let Some(weights) = self.host_weights() else {
            return grads;
        };
        let c = self.config;
        let per_side = c.image / c.patch;
        let (patches_per_image, tokens) = (per_side * per_side, per_side * per_side + 1);
        tch::no_grad(|| {
            let mut d_h = grad.to_kind(Kind::Float).contiguous();
            let mut block_grads: Vec<Vec<Tensor>> = Vec::with_capacity(weights.len());
            for (w, block) in weights.iter().zip(&tape.blocks).rev() {
                let mut g = Vec::with_capacity(12);
                d_h = Block::backward_taped(w, block, &d_h, &mut g);
                block_grads.push(g);
            }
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
            for (w, g) in weights.iter().zip(block_grads.into_iter().rev()) {
                for (param, g) in w.params().into_iter().zip(g) {
                    grads.push(param, g.view_as(param));
                }
            }
        });
        grads
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::dropout::with_seed_stream;
    use crate::nn::vit::VitConfig;
    use tch::nn;

    /// The largest difference between two tensors, over the larger of their scales.
    fn relative_gap(a: &Tensor, b: &Tensor) -> f64 {
        let gap = (a - b).abs().max().double_value(&[]);
        let scale = a.abs().max().double_value(&[]).max(1e-12);
        gap / scale
    }

    /// The ViT's parameters by name with their gradients.
    fn grads_of(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
        let mut grads: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .map(|(name, t)| (name, t.grad().copy()))
            .collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        grads
    }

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

    /// The vectorising `exp` against the standard library's over the softmax's arguments.
    #[test]
    fn exp_is_within_two_ulp_of_the_standard_one() {
        let mut worst = 0f64;
        for k in 0..=200_000 {
            let x = -87.0 + 87.0 * k as f32 / 200_000.0;
            let (got, want) = (exp(x), x.exp());
            let ulp = (want.to_bits() as i64 - got.to_bits() as i64).abs() as f64;
            worst = worst.max(ulp);
        }
        assert!(worst <= 2.0, "{worst} ulp");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1e30) >= 0.0 && exp(-1e30) < 1e-37);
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
