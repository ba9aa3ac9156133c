//! Dropout with a fast CPU mask.
//!
//! `y = x * m / (1 - p)`, `m_i ~ Bernoulli(1 - p)` independently, in train mode; `y = x`
//! otherwise: libtorch's (inverted) dropout. On the CPU libtorch draws the mask one element at a
//! time from its Mersenne Twister (`bernoulli_`), which made dropout about 70% of a training
//! forward pass of the transformer (`docs/design-decisions.md`); here the mask comes from SplitMix64,
//! two 32-bit draws per 64-bit word, seeded for each mask by one draw from libtorch's default
//! generator, so `tch::manual_seed` still fixes every mask. On other devices libtorch's own
//! dropout runs (its GPU generator is fast, and a host-made mask would cost a copy).
//!
//! A thread that runs part of a pass beside another (the learner's two halves of a batch) takes
//! its masks' seeds from a stream of its own instead ([`with_seed_stream`]): two threads drawing
//! from libtorch's one generator would get their seeds in whichever order they ask.

use crate::host::values_mut;
use std::cell::Cell;
use tch::{Device, Kind, Tensor};

thread_local! {
    /// This thread's seed stream's SplitMix64 state, while [`with_seed_stream`] runs.
    static SEED_STREAM: Cell<Option<u64>> = const { Cell::new(None) };
}

/// Runs `f` with this thread's CPU dropout masks seeded, one after another, from a SplitMix64
/// stream that starts at `seed`, rather than from libtorch's generator.
pub fn with_seed_stream<R>(seed: u64, f: impl FnOnce() -> R) -> R {
    /// Puts back the stream that was there before, also when `f` panics.
    struct Restore(Option<u64>);
    impl Drop for Restore {
        fn drop(&mut self) {
            SEED_STREAM.with(|s| s.set(self.0));
        }
    }
    let _restore = Restore(SEED_STREAM.with(|s| s.replace(Some(seed))));
    f()
}

/// The next mask's seed: from this thread's stream when there is one, else one draw from
/// libtorch's default generator.
pub fn next_seed() -> u64 {
    let from_stream = SEED_STREAM.with(|s| {
        s.get().map(|mut state| {
            let seed = splitmix64(&mut state);
            s.set(Some(state));
            seed
        })
    });
    from_stream.unwrap_or_else(|| {
        Tensor::randint(i64::MAX, [1], (Kind::Int64, Device::Cpu)).int64_value(&[0]) as u64
    })
}

/// Dropout of probability `p` in train mode, the identity otherwise.
pub fn dropout(x: &Tensor, p: f64, train: bool) -> Tensor {
    if !train || p <= 0.0 {
        return x.shallow_clone();
    }
    if x.device() != Device::Cpu || x.kind() != Kind::Float || p >= 1.0 {
        return x.dropout(p, train);
    }
    x * keep_mask(&x.size(), p)
}

/// A CPU dropout mask of shape `size` for `0 < p < 1`: each value `1 / (1 - p)` with
/// probability `1 - p` and 0 otherwise, seeded by [`next_seed`] (one draw per mask, as
/// [`dropout`] draws it, so a pass that makes its masks here gets the same ones in the same order).
pub fn keep_mask(size: &[i64], p: f64) -> Tensor {
    let seed = next_seed();
    let mut mask = Tensor::empty(size, (Kind::Float, Device::Cpu));
    // SAFETY: `mask` is fresh, contiguous and owned here; nothing else sees it yet.
    let values = unsafe { values_mut(&mut mask) }.expect("a fresh host f32 tensor");
    fill_keep_mask(values, p, seed);
    mask
}

/// Fills `mask` with values each `1 / (1 - p)` with probability `1 - p` and 0 otherwise
/// (written in place: a mask built in a `Vec` and copied into a tensor cost a second pass).
/// Element `2k` takes the low half of the stream's `k`-th SplitMix64 word and `2k + 1` its high
/// half; compiled for AVX-512 or AVX2 where the CPU has them (the same values everywhere).
fn fill_keep_mask(mask: &mut [f32], p: f64, seed: u64) {
    // A 32-bit draw `u` drops its element when `u < p * 2^32`: p to within 2^-32.
    let threshold = (p * 4_294_967_296.0).round() as u64;
    let Ok(threshold) = u32::try_from(threshold) else {
        // p within 2^-33 of 1: no 32-bit draw is kept.
        mask.fill(0.0);
        return;
    };
    let keep = (1.0 / (1.0 - p)) as f32;
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512dq") {
            // SAFETY: the CPU has AVX-512 F and DQ (checked just above).
            return unsafe { fill_keep_mask_avx512(mask, threshold, keep, seed) };
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { fill_keep_mask_avx2(mask, threshold, keep, seed) };
        }
    }
    fill_keep_mask_from(mask, threshold, keep, seed)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
unsafe fn fill_keep_mask_avx512(mask: &mut [f32], threshold: u32, keep: f32, seed: u64) {
    fill_keep_mask_from(mask, threshold, keep, seed)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn fill_keep_mask_avx2(mask: &mut [f32], threshold: u32, keep: f32, seed: u64) {
    fill_keep_mask_from(mask, threshold, keep, seed)
}

/// [`fill_keep_mask`]'s loop. SplitMix64's state only ever adds its increment, so word `k` is
/// `mix(seed + (k + 1) * GAMMA)`: the words have no dependence on each other, and the loop
/// vectorises (64-bit multiplies: native on AVX-512 DQ, emulated on AVX2).
#[inline(always)]
fn fill_keep_mask_from(mask: &mut [f32], threshold: u32, keep: f32, seed: u64) {
    let value = |u: u32| if u >= threshold { keep } else { 0.0 };
    let (pairs, last) = mask.as_chunks_mut::<2>();
    for (k, pair) in pairs.iter_mut().enumerate() {
        let word = splitmix64_mix(seed.wrapping_add((k as u64 + 1).wrapping_mul(GAMMA)));
        pair[0] = value(word as u32);
        pair[1] = value((word >> 32) as u32);
    }
    if let [last] = last {
        let k = pairs.len() as u64;
        *last = value(splitmix64_mix(seed.wrapping_add((k + 1).wrapping_mul(GAMMA))) as u32);
    }
}

/// SplitMix64's increment (the golden ratio's fraction in 64 bits).
const GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

/// SplitMix64 (Steele, Lea and Flood 2014): one 64-bit output per call.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(GAMMA);
    splitmix64_mix(*state)
}

/// SplitMix64's output function of its state.
#[inline(always)]
fn splitmix64_mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drops_a_fraction_p_and_scales_the_rest() {
        tch::manual_seed(0);
        let x = Tensor::ones([200, 500], (Kind::Float, Device::Cpu));
        let y = dropout(&x, 0.1, true);
        let dropped = y
            .eq(0.0)
            .to_kind(Kind::Float)
            .mean(Kind::Float)
            .double_value(&[]);
        // 100k Bernoulli(0.1) draws: standard error 0.00095.
        assert!((dropped - 0.1).abs() < 0.004, "dropped {dropped}");
        let kept = y.ne(0.0);
        let kept_values = y.masked_select(&kept);
        let (lo, hi) = (
            kept_values.min().double_value(&[]),
            kept_values.max().double_value(&[]),
        );
        assert!((lo - 1.0 / 0.9).abs() < 1e-6 && (hi - 1.0 / 0.9).abs() < 1e-6);
        let mean = y.mean(Kind::Float).double_value(&[]);
        assert!(
            (mean - 1.0).abs() < 0.005,
            "the expectation is kept: {mean}"
        );
        // Neighbouring elements (the two halves of one draw) are independent.
        let pairs = y.view([-1, 2]);
        let both = pairs
            .eq(0.0)
            .all_dim(1, false)
            .to_kind(Kind::Float)
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(
            (both - 0.01).abs() < 0.003,
            "both of a pair dropped: {both}"
        );
    }

    /// The seed check alone in a child process (a no-op unless the test below starts it):
    /// `tch::manual_seed` sets one generator for the whole process, and the other tests, run on
    /// threads beside this one, draw from it between the seed and the masks.
    #[test]
    fn seeded_masks_in_a_process_of_their_own() {
        if std::env::var("TAP_DROPOUT_SEED_CHECK").is_err() {
            return;
        }
        the_torch_seed_fixes_the_mask();
        println!("SEED CHECK PASSED");
    }

    #[test]
    fn the_torch_seed_fixes_the_mask_in_a_fresh_process() {
        let text = crate::test_process::run_alone(
            "nn::dropout::tests::seeded_masks_in_a_process_of_their_own",
            "TAP_DROPOUT_SEED_CHECK",
        );
        assert!(text.contains("SEED CHECK PASSED"), "{text}");
    }

    fn the_torch_seed_fixes_the_mask() {
        let x = Tensor::randn([37, 11], (Kind::Float, Device::Cpu));
        tch::manual_seed(7);
        let a = dropout(&x, 0.3, true);
        let b = dropout(&x, 0.3, true);
        tch::manual_seed(7);
        let a2 = dropout(&x, 0.3, true);
        assert_eq!((&a - &a2).abs().max().double_value(&[]), 0.0);
        assert!((&a - &b).abs().max().double_value(&[]) > 0.0, "fresh masks");
    }

    #[test]
    fn a_seed_stream_fixes_its_masks_and_ends_with_its_closure() {
        let x = Tensor::ones([40, 7], (Kind::Float, Device::Cpu));
        let masks = |seed| with_seed_stream(seed, || [0, 1].map(|_| dropout(&x, 0.3, true)));
        let (a, b) = (masks(11), masks(11));
        let gap = |x: &Tensor, y: &Tensor| (x - y).abs().max().double_value(&[]);
        assert_eq!(gap(&a[0], &b[0]) + gap(&a[1], &b[1]), 0.0);
        assert!(gap(&a[0], &a[1]) > 0.0, "each mask draws its own seed");
        assert!(gap(&a[0], &masks(12)[0]) > 0.0, "another stream");
        assert_eq!(SEED_STREAM.with(|s| s.get()), None);
    }

    /// The blocked, vectorised fill gives the serial SplitMix64 stream's mask at every length
    /// (whole blocks, a remainder of pairs, an odd last element) and at p near 1.
    #[test]
    fn the_mask_is_the_serial_streams() {
        let serial = |n: usize, p: f64, seed: u64| {
            let threshold = (p * 4_294_967_296.0).round() as u64;
            let keep = (1.0 / (1.0 - p)) as f32;
            let mut state = seed;
            let draws: Vec<u64> = (0..n.div_ceil(2))
                .flat_map(|_| {
                    let word = splitmix64(&mut state);
                    [word & 0xffff_ffff, word >> 32]
                })
                .collect();
            let value = |u: &u64| if *u >= threshold { keep } else { 0.0 };
            draws[..n].iter().map(value).collect::<Vec<f32>>()
        };
        for n in [0, 1, 2, 15, 16, 17, 33, 1000, 4099] {
            for (p, seed) in [(0.1, 3), (0.5, u64::MAX - 5), (1.0 - 1e-12, 8)] {
                let mut mask = vec![f32::NAN; n];
                fill_keep_mask(&mut mask, p, seed);
                assert_eq!(mask, serial(n, p, seed), "n {n}, p {p}");
            }
        }
    }

    #[test]
    fn eval_mode_is_the_identity() {
        let x = Tensor::randn([37, 11], (Kind::Float, Device::Cpu));
        assert_eq!(
            (dropout(&x, 0.3, false) - &x).abs().max().double_value(&[]),
            0.0
        );
    }

    #[test]
    fn the_gradient_is_the_mask() {
        tch::manual_seed(1);
        let x = Tensor::randn([64, 9], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let y = dropout(&x, 0.25, true);
        y.sum(Kind::Float).backward();
        // Where x is nonzero (almost surely everywhere), y / x is the mask value.
        let ratio = &y.detach() / &x.detach();
        assert!((x.grad() - ratio).abs().max().double_value(&[]) < 1e-4);
    }
}
