//! The CPU's own matrix-product rate at given shapes, measured with libtorch on the current
//! thread setting: what `tap bench learner` divides an update's achieved FLOP rate by to get
//! its model-FLOP utilisation.
//!
//! Each product is timed in the three orientations an update runs it in: the forward
//! `A[r, i] B[i, c]`, the input gradient `G[r, c] B^T` and the weight gradient `A^T G`, in
//! f32 (what the update computes in) or another kind (bf16: what lower precision would give
//! the products, on a CPU whose libtorch has fast kernels for it).

use std::time::Instant;
use tap_net::nn::flops::Gemm;
use tch::{Device, Kind, Tensor};

/// Seconds each orientation of each shape is timed for, at least.
const MIN_SECONDS: f64 = 0.02;

/// Waits for `device`'s queued work (CUDA runs products asynchronously).
fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Seconds per call of `f` on `device`, timed over at least [`MIN_SECONDS`] after one warm-up
/// call.
fn seconds_per_call(device: Device, mut f: impl FnMut() -> Tensor) -> f64 {
    let _ = f();
    sync(device);
    let start = Instant::now();
    let mut calls = 0u32;
    while start.elapsed().as_secs_f64() < MIN_SECONDS || calls < 3 {
        let _ = f();
        calls += 1;
        sync(device);
    }
    start.elapsed().as_secs_f64() / f64::from(calls)
}

/// Seconds for one product of `g` in each of its three orientations, summed, in `kind`.
fn seconds(g: &Gemm, device: Device, kind: Kind) -> f64 {
    let opts = (kind, device);
    let (r, i, c) = (g.rows, g.inner, g.cols);
    let shape = |a: i64, b: i64| {
        if g.count == 1 {
            vec![a, b]
        } else {
            vec![g.count, a, b]
        }
    };
    let a = Tensor::randn(shape(r, i), opts);
    let b = Tensor::randn(shape(i, c), opts);
    let grad = Tensor::randn(shape(r, c), opts);
    let t = |x: &Tensor| x.transpose(-2, -1);
    seconds_per_call(device, || a.matmul(&b))
        + seconds_per_call(device, || grad.matmul(&t(&b)))
        + seconds_per_call(device, || t(&a).matmul(&grad))
}

/// FLOP/s over `gemms` in `kind`: their FLOPs in all three orientations over the time they
/// take.
pub fn at_shapes(gemms: &[Gemm], device: Device, kind: Kind) -> f64 {
    let _guard = tch::no_grad_guard();
    let mut distinct: Vec<(Gemm, usize)> = Vec::new();
    for g in gemms {
        match distinct.iter_mut().find(|(d, _)| d == g) {
            Some((_, n)) => *n += 1,
            None => distinct.push((*g, 1)),
        }
    }
    let (mut flops, mut secs) = (0.0, 0.0);
    for (g, n) in &distinct {
        flops += 3.0 * g.flops() * *n as f64;
        secs += seconds(g, device, kind) * *n as f64;
    }
    flops / secs
}

/// FLOP/s of one large square product (`side` cubed) in `kind`, the rate the CPU reaches when
/// a product is big enough to hide every overhead.
pub fn peak(side: i64, device: Device, kind: Kind) -> f64 {
    let _guard = tch::no_grad_guard();
    let a = Tensor::randn([side, side], (kind, device));
    let b = Tensor::randn([side, side], (kind, device));
    2.0 * (side as f64).powi(3) / seconds_per_call(device, || a.matmul(&b))
}
