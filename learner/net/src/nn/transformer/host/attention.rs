//! Scaled dot-product attention and its backward as loops over host memory, for the blocks'
//! passes by hand ([`super`]): all eight heads at once, a head a vector lane ([`Lanes`]), with a
//! compile-time head width, compiled for AVX2 where the CPU has it.
//!
//! Why lanes: a head is 4 (ViT) or 16 (transformer) values wide, too narrow to vectorise on its
//! own, and eight heads fill one AVX2 register exactly.

/// The attention's sizes: `n` sequences of `t` tokens, the first `tq` of them as queries, width
/// `d` in `heads` heads; with `causal`, token `i` attends to tokens `j <= i` only (then `tq = t`).
#[derive(Clone, Copy)]
pub(crate) struct AttentionShape {
    pub n: usize,
    pub t: usize,
    pub tq: usize,
    pub d: usize,
    pub heads: usize,
    pub causal: bool,
}

impl AttentionShape {
    /// How many keys query `i` sees: all `t`, or `i + 1` when causal.
    #[inline(always)]
    fn keys_seen(&self, i: usize) -> usize {
        if self.causal {
            i + 1
        } else {
            self.t
        }
    }
}

/// The heads the attention is written for, a vector lane each (eight: one AVX2 register);
/// other head counts run through autograd.
pub(super) const H: usize = 8;

/// One value per head: the attention runs every head at once, a head a vector lane.
pub(super) type Lanes = [f32; H];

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
            let seen = s.keys_seen(i);
            let e = &mut e[..seen];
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
            for e in e.iter() {
                for h in 0..H {
                    sum[h] += e[h];
                }
            }
            let mut inv_sum = [0f32; H];
            for h in 0..H {
                inv_sum[h] = 1.0 / sum[h];
            }
            let at = (img * tq + i) * t;
            let (p_row, unseen) = probs[at..at + t].split_at_mut(seen);
            unseen.fill([0.0; H]);
            let keep_row = mask.map(|m| &m[at..at + seen]);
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
            let seen = s.keys_seen(i);
            let p_row = &probs[at..at + seen];
            let keep_row = mask.map(|m| &m[at..at + seen]);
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
pub(super) fn mask_lanes(mask: &[f32], s: AttentionShape) -> Vec<Lanes> {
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
pub(super) const HEAD_WIDTHS: [usize; 4] = [4, 8, 16, 32];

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
pub(super) fn attention_any(
    qkv: &[f32],
    s: AttentionShape,
    mask: Option<&[Lanes]>,
    probs: &mut [Lanes],
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { attention_avx2(qkv, s, mask, probs, out) };
    }
    at_head_width!(s, attention(qkv, s, mask, probs, out))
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
pub(super) fn attention_backward_any(
    qkv: &[f32],
    s: AttentionShape,
    mask: Option<&[Lanes]>,
    probs: &[Lanes],
    d_out: &[f32],
    d_qkv: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { attention_backward_avx2(qkv, s, mask, probs, d_out, d_qkv) };
    }
    at_head_width!(s, attention_backward(qkv, s, mask, probs, d_out, d_qkv))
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
