//! The recurrent alternative to the transformer (issue "comparison systems": TAP-*-LSTM): a
//! small ReLU embedding network and one LSTM over the per-step embeddings, as the official
//! implementation's `RNNSequenceEncoder` with its `lstm` agent config (embedding 64-64, LSTM
//! 64; HAM's LSTM is 256 wide, a config value).
//!
//! ```text
//! x_t = ReLU(Dense_k(... ReLU(Dense_1(e_t))))
//! (h_t, c_t) = LSTM(x_t, (h_{t-1}, c_{t-1})),   (h_{-1}, c_{-1}) = 0 at every episode start
//! out_t = h_t
//! ```
//! Shapes: `[B, T, E]` to `[B, T, width]`; [`Lstm::step`] advances every sequence by one step
//! from its carried state, and equals the full pass (tested).

use tch::nn::{self, RNN};
use tch::{Device, Kind, Tensor};

/// Sizes of the recurrent backbone.
#[derive(Clone, Debug, PartialEq)]
pub struct LstmConfig {
    /// LSTM state width (the heads' input).
    pub width: i64,
    /// Widths of the ReLU embedding layers before the LSTM (empty: none).
    pub embedding: Vec<i64>,
}

impl Default for LstmConfig {
    fn default() -> Self {
        Self {
            width: 64,
            embedding: vec![64, 64],
        }
    }
}

/// The carried `(h, c)` of a batch of sequences being acted on, `[1, B, width]` each.
#[derive(Debug)]
pub struct LstmCache {
    h: Tensor,
    c: Tensor,
}

impl LstmCache {
    /// Sequence `i` starts again from the zero state.
    pub fn reset(&mut self, i: usize) {
        let _ = self.h.narrow(1, i as i64, 1).zero_();
        let _ = self.c.narrow(1, i as i64, 1).zero_();
    }
}

/// The recurrent backbone.
#[derive(Debug)]
pub struct Lstm {
    config: LstmConfig,
    embed: Vec<nn::Linear>,
    lstm: nn::LSTM,
}

impl Lstm {
    /// An LSTM backbone over `input`-wide step embeddings, parameters under `path`.
    pub fn new(path: &nn::Path, input: i64, config: LstmConfig) -> Self {
        let mut width = input;
        let embed = config
            .embedding
            .iter()
            .enumerate()
            .map(|(i, &w)| {
                let layer = nn::linear(path / format!("embed{i}"), width, w, Default::default());
                width = w;
                layer
            })
            .collect();
        let lstm = nn::lstm(path / "lstm", width, config.width, Default::default());
        Self {
            config,
            embed,
            lstm,
        }
    }

    /// The output width.
    pub fn width(&self) -> i64 {
        self.config.width
    }

    fn embed(&self, x: &Tensor) -> Tensor {
        self.embed
            .iter()
            .fold(x.shallow_clone(), |h, layer| h.apply(layer).relu())
    }

    /// All steps of `x: [B, T, E]`, each sequence from the zero state.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.lstm.seq(&self.embed(x)).0
    }

    /// A zero state for `batch` sequences.
    pub fn cache(&self, batch: i64, device: Device) -> LstmCache {
        let zeros = || Tensor::zeros([1, batch, self.config.width], (Kind::Float, device));
        LstmCache {
            h: zeros(),
            c: zeros(),
        }
    }

    /// The next step of every sequence: `x: [B, E]`; returns `[B, width]` and advances `cache`.
    pub fn step(&self, x: &Tensor, cache: &mut LstmCache) -> Tensor {
        let _guard = tch::no_grad_guard();
        let state = nn::LSTMState((cache.h.shallow_clone(), cache.c.shallow_clone()));
        let next = self.lstm.step(&self.embed(x), &state);
        cache.h = next.h();
        cache.c = next.c();
        cache.h.squeeze_dim(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn incremental_steps_equal_the_full_pass() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Lstm::new(&vs.root(), 5, LstmConfig::default());
        let x = Tensor::randn([3, 7, 5], (Kind::Float, Device::Cpu));
        let full = net.forward(&x);
        assert_eq!(full.size(), [3, 7, 64]);
        let mut cache = net.cache(3, Device::Cpu);
        for t in 0..7 {
            let y = net.step(&x.select(1, t), &mut cache);
            let gap = (y - full.select(1, t)).abs().max().double_value(&[]);
            assert!(gap < 1e-5, "step {t}: {gap}");
        }
        // Restarting one sequence: it matches step 0 of the full pass again.
        cache.reset(1);
        let y = net.step(&x.select(1, 0), &mut cache);
        let gap = (y.get(1) - full.get(1).get(0))
            .abs()
            .max()
            .double_value(&[]);
        assert!(gap < 1e-5, "after reset: {gap}");
        // The past matters: a changed first step changes later outputs.
        let changed = x.copy();
        let _ = changed.narrow(1, 0, 1).fill_(3.0);
        let later = net.forward(&changed).select(1, 6);
        assert!((later - full.select(1, 6)).abs().max().double_value(&[]) > 1e-4);
    }
}
