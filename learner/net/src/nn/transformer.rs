//! The shared causal transformer (`docs/reference/official-implementation.md`, "Agent"): pre-LayerNorm blocks of causal
//! multi-head self-attention and an MLP, over per-step embeddings of one episode.
//!
//! ```text
//! h_0 = Dense(e_t) * sqrt(d) + PE(t)            (then dropout)
//! h   = h + Drop(Attn(LN(h)))   causal: step t attends to steps <= t
//! h   = h + Drop(MLP(LN(h)))    MLP: Dense(mlp) -> ReLU -> Drop -> Dense(d)
//! out = h                        (LN(h) with `final_layer_norm`)
//! ```
//! The MLP's ReLU and the missing final LayerNorm follow the official implementation
//! (`models/transformer.py`: `DefaultMLPBlock` defaults to ReLU, and `TransformerEncoder` returns
//! the last block's residual stream as it is): the heads see the residual stream at its own
//! scale, which the critics' input normalisation then standardises.
//! Shapes: inputs `[B, T, E]`, outputs `[B, T, d]`. [`Transformer::step`] computes the newest
//! step of every sequence from a key/value cache, so acting costs one step of compute per step;
//! it equals the full forward pass in eval mode (tested).

pub(crate) mod host;

pub use host::{HostGrads, TransformerTape};

use crate::nn::dropout::dropout;
use tch::nn;
use tch::{Device, Kind, Tensor};

/// Sizes of the transformer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransformerConfig {
    /// Model width `d` (128).
    pub width: i64,
    /// Blocks (3).
    pub layers: i64,
    /// Attention heads (8).
    pub heads: i64,
    /// MLP hidden width (64).
    pub mlp_width: i64,
    /// Dropout probability (0.1).
    pub dropout: f64,
    /// A LayerNorm on the output (off: the official layout has none; with it CrossQ does not
    /// leave chance on CircleSquare, see the `tap` config's `network.final_layer_norm`).
    pub final_layer_norm: bool,
    /// Longest sequence (the task's step limit + 1).
    pub max_steps: i64,
}

impl Default for TransformerConfig {
    fn default() -> Self {
        Self {
            width: 128,
            layers: 3,
            heads: 8,
            mlp_width: 64,
            dropout: 0.1,
            final_layer_norm: false,
            max_steps: 65,
        }
    }
}

/// Sinusoidal position encoding `[max_steps, width]` (Vaswani et al.).
pub fn sinusoidal_encoding(max_steps: i64, width: i64, device: Device) -> Tensor {
    let mut table = vec![0f32; (max_steps * width) as usize];
    for t in 0..max_steps {
        for i in 0..width / 2 {
            let angle = t as f64 / 10_000f64.powf(2.0 * i as f64 / width as f64);
            table[(t * width + 2 * i) as usize] = angle.sin() as f32;
            table[(t * width + 2 * i + 1) as usize] = angle.cos() as f32;
        }
    }
    Tensor::from_slice(&table)
        .view([max_steps, width])
        .to_device(device)
}

/// The causal attention bias `[T, T]`: 0 where step i may attend to step j (j <= i), -inf where
/// it may not (j > i).
pub fn causal_bias(t: i64, device: Device) -> Tensor {
    let future = Tensor::ones([t, t], (Kind::Bool, device)).triu(1);
    Tensor::zeros([t, t], (Kind::Float, device)).masked_fill(&future, f64::NEG_INFINITY)
}

/// A [`Block`]'s parameters, each `(weight, bias)`; a linear layer's weight is `[out, in]`.
pub(crate) struct BlockWeights<'a> {
    pub ln1: (&'a Tensor, &'a Tensor),
    pub qkv: (&'a Tensor, &'a Tensor),
    pub proj: (&'a Tensor, &'a Tensor),
    pub ln2: (&'a Tensor, &'a Tensor),
    pub fc1: (&'a Tensor, &'a Tensor),
    pub fc2: (&'a Tensor, &'a Tensor),
    pub heads: i64,
    pub dropout: f64,
}

impl<'a> BlockWeights<'a> {
    /// The twelve parameters in one order (LayerNorm 1, qkv, projection, LayerNorm 2, fc1,
    /// fc2; weight before bias), the order a pass by hand returns their gradients in.
    pub fn params(&self) -> [&'a Tensor; 12] {
        let [a, b, c, d, e, f] = [self.ln1, self.qkv, self.proj, self.ln2, self.fc1, self.fc2];
        [a.0, a.1, b.0, b.1, c.0, c.1, d.0, d.1, e.0, e.1, f.0, f.1]
    }
}

/// The epsilon of the blocks' LayerNorms (tch's default), shared with the pass by hand.
pub(crate) const LAYER_NORM_EPS: f64 = 1e-5;

/// A block's LayerNorm over `width` channels.
fn block_layer_norm(path: nn::Path<'_>, width: i64) -> nn::LayerNorm {
    let config = nn::LayerNormConfig {
        eps: LAYER_NORM_EPS,
        ..Default::default()
    };
    nn::layer_norm(path, vec![width], config)
}

/// One pre-LayerNorm block: multi-head self-attention and an MLP, each with a residual.
#[derive(Debug)]
pub struct Block {
    ln1: nn::LayerNorm,
    qkv: nn::Linear,
    proj: nn::Linear,
    ln2: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    width: i64,
    heads: i64,
    dropout: f64,
}

impl Block {
    /// A block of `width` channels, `heads` heads and an MLP of `mlp_width`, under `path`.
    pub fn new(path: &nn::Path, width: i64, heads: i64, mlp_width: i64, dropout: f64) -> Self {
        assert_eq!(width % heads, 0, "width must be a multiple of heads");
        Self {
            ln1: block_layer_norm(path / "ln1", width),
            qkv: nn::linear(path / "qkv", width, 3 * width, Default::default()),
            proj: nn::linear(path / "proj", width, width, Default::default()),
            ln2: block_layer_norm(path / "ln2", width),
            fc1: nn::linear(path / "fc1", width, mlp_width, Default::default()),
            fc2: nn::linear(path / "fc2", mlp_width, width, Default::default()),
            width,
            heads,
            dropout,
        }
    }

    /// The block's parameters and sizes, for a pass written over them by hand ([`host`]);
    /// None where a LayerNorm has no affine weights.
    pub(crate) fn weights(&self) -> Option<BlockWeights<'_>> {
        fn affine(ln: &nn::LayerNorm) -> Option<(&Tensor, &Tensor)> {
            Some((ln.ws.as_ref()?, ln.bs.as_ref()?))
        }
        fn linear(l: &nn::Linear) -> Option<(&Tensor, &Tensor)> {
            Some((&l.ws, l.bs.as_ref()?))
        }
        Some(BlockWeights {
            ln1: affine(&self.ln1)?,
            qkv: linear(&self.qkv)?,
            proj: linear(&self.proj)?,
            ln2: affine(&self.ln2)?,
            fc1: linear(&self.fc1)?,
            fc2: linear(&self.fc2)?,
            heads: self.heads,
            dropout: self.dropout,
        })
    }

    fn merge_heads(&self, x: &Tensor) -> Tensor {
        let (b, _, t, _) = x.size4().expect("[B, H, T, dh]");
        x.transpose(1, 2).contiguous().view([b, t, self.width])
    }

    /// Queries, keys and values `[B, H, T, dh]`, each contiguous: one copy of the projection
    /// laid out `[3, B, H, T, dh]`, so the attention's batched matmuls need no copies of their
    /// own (three per pass, and three more in backward, when each head was a strided view).
    fn qkv(&self, h: &Tensor) -> (Tensor, Tensor, Tensor) {
        let (b, t, _) = h.size3().expect("[B, T, d]");
        let dh = self.width / self.heads;
        let qkv = h
            .apply(&self.ln1)
            .apply(&self.qkv)
            .view([b, t, 3, self.heads, dh])
            .permute([2, 0, 3, 1, 4])
            .contiguous();
        // `unbind`, not three `get`s: its backward stacks the three gradients in one op, where
        // each select's backward writes its slice into a zeroed copy of the whole projection.
        let [q, k, v]: [Tensor; 3] = qkv.unbind(0).try_into().expect("three parts");
        (q, k, v)
    }

    /// Attention of `q: [B, H, Tq, dh]` over `k, v: [B, H, Tk, dh]`; `bias` (0 where allowed,
    /// -inf where not) broadcasts against `[B * H, Tq, Tk]`, None allows everything.
    fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: Option<&Tensor>,
        train: bool,
    ) -> Tensor {
        let (b, h, tq, dh) = q.size4().expect("[B, H, T, dh]");
        let tk = k.size()[2];
        let scale = 1.0 / (dh as f64).sqrt();
        let q = q.reshape([b * h, tq, dh]);
        let k_t = k.reshape([b * h, tk, dh]).transpose(1, 2);
        // scale * q k^T + bias in one kernel.
        let scores = match bias {
            Some(bias) => bias.baddbmm(&q, &k_t, 1.0, scale),
            None => q.bmm(&k_t) * scale,
        };
        let att = dropout(&scores.softmax(-1, Kind::Float), self.dropout, train);
        let heads = att.bmm(&v.reshape([b * h, tk, dh])).view([b, h, tq, dh]);
        let out = self.merge_heads(&heads).apply(&self.proj);
        dropout(&out, self.dropout, train)
    }

    fn mlp(&self, h: &Tensor, train: bool) -> Tensor {
        let hidden = h.apply(&self.ln2).apply(&self.fc1).relu();
        // The official `DefaultMLPBlock` drops out both the hidden layer and the output.
        let out = dropout(&hidden, self.dropout, train).apply(&self.fc2);
        dropout(&out, self.dropout, train)
    }

    /// `h: [B, T, width]`; `bias: [T, T]` 0 where attention is allowed and -inf where not
    /// (None: all allowed; see [`causal_bias`]).
    pub fn forward(&self, h: &Tensor, bias: Option<&Tensor>, train: bool) -> Tensor {
        let (q, k, v) = self.qkv(h);
        let h = h + self.attend(&q, &k, &v, bias, train);
        &h + self.mlp(&h, train)
    }

    /// [`Block::forward`] without a bias, for the first token alone: `h: [B, T, width]` to
    /// `[B, width]`. Every token's keys and values still enter, but only the first token's
    /// query, attention, projection and MLP are computed: a block whose other outputs nobody
    /// reads (the ViT's last, whose CLS token is the embedding) skips 16 of 17 tokens' rows.
    pub fn forward_first(&self, h: &Tensor, train: bool) -> Tensor {
        let (q, k, v) = self.qkv(h);
        let first = h.narrow(1, 0, 1) + self.attend(&q.narrow(2, 0, 1), &k, &v, None, train);
        (&first + self.mlp(&first, train)).squeeze_dim(1)
    }
}

/// Keys and values of every block for a batch of sequences being acted on.
#[derive(Debug)]
pub struct KvCache {
    keys: Vec<Tensor>,
    values: Vec<Tensor>,
    /// Steps cached per sequence.
    lengths: Vec<i64>,
}

impl KvCache {
    /// Forgets sequence `i` (its episode ended); its next step is step 0.
    pub fn reset(&mut self, i: usize) {
        self.lengths[i] = 0;
    }

    /// Steps cached for sequence `i`.
    pub fn len(&self, i: usize) -> i64 {
        self.lengths[i]
    }
}

/// The causal transformer.
#[derive(Debug)]
pub struct Transformer {
    config: TransformerConfig,
    input: nn::Linear,
    blocks: Vec<Block>,
    ln_out: Option<nn::LayerNorm>,
    position: Tensor,
    /// [`causal_bias`] of `max_steps`; a forward pass over `T` steps uses its `[T, T]` corner.
    causal: Tensor,
}

impl Transformer {
    /// A transformer over `embedding`-wide step embeddings, parameters under `path`.
    pub fn new(path: &nn::Path, embedding: i64, config: TransformerConfig) -> Self {
        let d = config.width;
        let blocks = (0..config.layers)
            .map(|l| {
                let p = path / format!("block{l}");
                Block::new(&p, d, config.heads, config.mlp_width, config.dropout)
            })
            .collect();
        Self {
            config,
            input: nn::linear(path / "input", embedding, d, Default::default()),
            blocks,
            ln_out: config
                .final_layer_norm
                .then(|| nn::layer_norm(path / "ln_out", vec![d], Default::default())),
            position: sinusoidal_encoding(config.max_steps, d, path.device()),
            causal: causal_bias(config.max_steps, path.device()),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &TransformerConfig {
        &self.config
    }

    /// `Dense(x) * sqrt(d) + pe`, then dropout; `pe` broadcasts against `[B, T, d]`.
    fn embed(&self, x: &Tensor, pe: &Tensor, train: bool) -> Tensor {
        let d = self.config.width;
        let h = x.apply(&self.input) * (d as f64).sqrt() + pe;
        dropout(&h, self.config.dropout, train)
    }

    /// All steps of `x: [B, T, E]` at once (training, evaluation of whole episodes).
    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let (_, t, _) = x.size3().expect("[B, T, E]");
        let mut h = self.embed(x, &self.position.narrow(0, 0, t), train);
        // One small copy keeps the bias contiguous, as it was when built per pass (whether a
        // strided corner costs `baddbmm` more was within this machine's noise).
        let bias = self.causal.narrow(0, 0, t).narrow(1, 0, t).contiguous();
        for block in &self.blocks {
            h = block.forward(&h, Some(&bias), train);
        }
        self.output(h)
    }

    fn output(&self, h: Tensor) -> Tensor {
        match &self.ln_out {
            Some(ln) => h.apply(ln),
            None => h,
        }
    }

    /// An empty cache for `batch` sequences.
    pub fn cache(&self, batch: i64, device: Device) -> KvCache {
        let h = self.config.heads;
        let shape = [batch, h, self.config.max_steps, self.config.width / h];
        let zeros = || Tensor::zeros(shape, (Kind::Float, device));
        KvCache {
            keys: (0..self.config.layers).map(|_| zeros()).collect(),
            values: (0..self.config.layers).map(|_| zeros()).collect(),
            lengths: vec![0; batch as usize],
        }
    }

    /// The next step of every sequence: `x: [B, E]` is each sequence's newest step embedding;
    /// returns `[B, d]` and appends to the cache. Eval mode (no dropout).
    pub fn step(&self, x: &Tensor, cache: &mut KvCache) -> Tensor {
        let _guard = tch::no_grad_guard();
        let (b, _) = x.size2().expect("[B, E]");
        let device = x.device();
        let max = self.config.max_steps;
        assert!(
            cache.lengths.iter().all(|&l| l < max),
            "a sequence is longer than max_steps = {max}"
        );
        let positions = Tensor::from_slice(&cache.lengths).to_device(device);
        let pe = self.position.index_select(0, &positions).unsqueeze(1);
        let mut h = self.embed(&x.unsqueeze(1), &pe, false);
        let heads = self.config.heads;
        let dh = self.config.width / heads;
        let index = positions
            .view([b, 1, 1, 1])
            .expand([b, heads, 1, dh], false);
        // Slot t of sequence i is visible when t <= length_i: row length_i of the causal bias.
        let bias = self
            .causal
            .index_select(0, &positions)
            .view([b, 1, 1, max])
            .expand([b, heads, 1, max], false)
            .reshape([b * heads, 1, max]);
        for (l, block) in self.blocks.iter().enumerate() {
            let (q, k, v) = block.qkv(&h);
            let _ = cache.keys[l].scatter_(2, &index, &k);
            let _ = cache.values[l].scatter_(2, &index, &v);
            h = &h + block.attend(&q, &cache.keys[l], &cache.values[l], Some(&bias), false);
            h = &h + block.mlp(&h, false);
        }
        for l in cache.lengths.iter_mut() {
            *l += 1;
        }
        self.output(h).view([b, self.config.width])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> TransformerConfig {
        TransformerConfig {
            width: 16,
            layers: 2,
            heads: 4,
            mlp_width: 8,
            dropout: 0.1,
            final_layer_norm: false,
            max_steps: 8,
        }
    }

    fn max_abs(t: &Tensor) -> f64 {
        t.abs().max().double_value(&[])
    }

    #[test]
    fn future_steps_do_not_change_the_past() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Transformer::new(&vs.root(), 5, small());
        let x = Tensor::randn([2, 6, 5], (Kind::Float, Device::Cpu));
        let y = net.forward(&x, false);
        assert_eq!(y.size(), [2, 6, 16]);
        let changed = x.copy();
        let _ = changed.narrow(1, 4, 2).fill_(7.0);
        let y2 = net.forward(&changed, false);
        assert!(max_abs(&(y.narrow(1, 0, 4) - y2.narrow(1, 0, 4))) < 1e-6);
        assert!(max_abs(&(y.narrow(1, 4, 2) - y2.narrow(1, 4, 2))) > 1e-3);
    }

    #[test]
    fn incremental_steps_equal_the_full_pass() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Transformer::new(&vs.root(), 5, small());
        let x = Tensor::randn([3, 7, 5], (Kind::Float, Device::Cpu));
        let full = net.forward(&x, false);
        let mut cache = net.cache(3, Device::Cpu);
        for t in 0..7 {
            let y = net.step(&x.select(1, t), &mut cache);
            assert!(max_abs(&(y - full.select(1, t))) < 1e-5, "step {t}");
        }
        // Sequences at different lengths in one batch: restart sequence 1 only.
        let seq = x.get(0);
        let mut cache = net.cache(2, Device::Cpu);
        let _ = net.step(&Tensor::stack(&[seq.get(0), seq.get(0)], 0), &mut cache);
        cache.reset(1);
        let y = net.step(&Tensor::stack(&[seq.get(1), seq.get(0)], 0), &mut cache);
        assert!(
            max_abs(&(y.get(0) - full.get(0).get(1))) < 1e-5,
            "sequence 0 at step 1"
        );
        assert!(
            max_abs(&(y.get(1) - full.get(0).get(0))) < 1e-5,
            "sequence 1 at step 0"
        );
        assert_eq!((cache.len(0), cache.len(1)), (2, 1));
    }

    #[test]
    fn a_block_matches_attention_written_out_head_by_head() {
        tch::manual_seed(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let block = Block::new(&(vs.root() / "b"), 16, 4, 8, 0.1);
        let (b, t, d, heads) = (2, 5, 16, 4);
        let dh = d / heads;
        let x = Tensor::randn([b, t, d], (Kind::Float, Device::Cpu));
        let got = block.forward(&x, Some(&causal_bias(t, Device::Cpu)), false);
        // The textbook layout: q, k, v as the thirds of one projection, head i the i-th dh
        // columns of each, softmax(q k^T / sqrt(dh)) over steps j <= i.
        let qkv = x.apply(&block.ln1).apply(&block.qkv);
        let mut outputs = Vec::new();
        for head in 0..heads {
            let cols = |part: i64| qkv.narrow(2, part * d + head * dh, dh);
            let (q, k, v) = (cols(0), cols(1), cols(2));
            let scores = q.matmul(&k.transpose(1, 2)) / (dh as f64).sqrt();
            let future = Tensor::ones([t, t], (Kind::Bool, Device::Cpu)).triu(1);
            let att = scores
                .masked_fill(&future, f64::NEG_INFINITY)
                .softmax(-1, Kind::Float);
            outputs.push(att.matmul(&v));
        }
        let h = &x + Tensor::cat(&outputs, 2).apply(&block.proj);
        let mlp = h
            .apply(&block.ln2)
            .apply(&block.fc1)
            .relu()
            .apply(&block.fc2);
        let expected = &h + mlp;
        assert!(max_abs(&(got - expected)) < 1e-5);
    }

    #[test]
    fn the_first_token_alone_equals_its_row_of_the_whole_block() {
        tch::manual_seed(5);
        let vs = nn::VarStore::new(Device::Cpu);
        let block = Block::new(&(vs.root() / "b"), 16, 4, 8, 0.1);
        let x = Tensor::randn([3, 6, 16], (Kind::Float, Device::Cpu));
        let first = block.forward_first(&x, false);
        assert_eq!(first.size(), [3, 16]);
        let whole = block.forward(&x, None, false).select(1, 0);
        assert!(max_abs(&(&first - whole)) < 1e-6);
        // The other tokens' keys and values enter: changing the last token changes it.
        let changed = x.copy();
        let _ = changed.narrow(1, 5, 1).fill_(3.0);
        assert!(max_abs(&(block.forward_first(&changed, false) - first)) > 1e-3);
    }

    #[test]
    fn dropout_only_in_train_mode() {
        tch::manual_seed(2);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Transformer::new(&vs.root(), 5, small());
        let x = Tensor::randn([2, 4, 5], (Kind::Float, Device::Cpu));
        assert!(max_abs(&(net.forward(&x, false) - net.forward(&x, false))) == 0.0);
        assert!(max_abs(&(net.forward(&x, true) - net.forward(&x, true))) > 0.0);
    }
}
