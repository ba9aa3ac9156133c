//! The TAP network, defined once: the per-step observation embedding, the shared causal
//! transformer, and the heads (`docs/reference/official-implementation.md`, "Agent").
//!
//! ```text
//! e_t = concat over fields, in the task's key order: flatten(o_t^k) if it has < 101 values,
//!       else ViT(o_t^k)                                       (u8 images are scaled to [0, 1])
//! h_t = Transformer(e_0..e_t)                                 (causal)
//!       or LSTM(e_t or g_t = Glimpse(e_t), h_{t-1})             (TAP-*-LSTM, HAM)
//! actor:     mean_t, log_std_t = Dense(h_t), Dense(h_t), bounded   (`policy_head`)
//! predictor: p_t = Dense(h_t)
//! critics:   Q_k(h_t, a_t), k = 1, 2                          (see `critic`)
//! ```
//! Parameters live under `encoder/`, `backbone/`, `actor/`, `predictor/` and `critic/` in one
//! `VarStore`; [`TapNetwork::export_weights`] ships everything but the critics to the actors.

use crate::nn::critic::TwinCritic;
use crate::nn::glimpse::{GlimpseConfig, GlimpseNet};
use crate::nn::lstm::{Lstm, LstmCache, LstmConfig};
use crate::nn::norm::CriticNormConfig;
use crate::nn::policy_head::PolicyKind;
use crate::nn::transformer::{HostGrads, KvCache, Transformer, TransformerConfig, TransformerTape};
use crate::nn::vit::{Vit, VitConfig, VitTape};
use tap_proto::{NamedTensor, Weights};
use tch::{nn, Device, Kind, Tensor};

/// Fields with fewer values than this are flattened; larger ones are images for the ViT.
pub const FLATTEN_BELOW: i64 = 101;

/// One observation field as the network sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsField {
    /// Field name.
    pub name: String,
    /// Per-step shape.
    pub shape: Vec<i64>,
    /// Stored as u8 (0..=255 for 0..=1).
    pub is_u8: bool,
}

impl ObsField {
    /// Values per step.
    pub fn len(&self) -> i64 {
        self.shape.iter().product()
    }

    /// Whether the field holds no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether the field is an image for the ViT (else it is flattened).
    pub fn is_image(&self) -> bool {
        self.len() >= FLATTEN_BELOW
    }
}

/// The sequence model over the steps (`network.backbone`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackboneKind {
    /// The causal transformer (TAP).
    #[default]
    Transformer,
    /// An LSTM (the TAP-*-LSTM ablations, PPO-LSTM, HAM).
    Lstm,
}

/// Everything that fixes the network's shape.
#[derive(Clone, Debug, PartialEq)]
pub struct NetworkSpec {
    /// Observation fields, in the task's key order.
    pub fields: Vec<ObsField>,
    /// Action values.
    pub action_dim: i64,
    /// Prediction values (classes or regression dims).
    pub prediction_dim: i64,
    /// The transformer (its `max_steps` must cover the episode's observations; the LSTM
    /// backbone uses `max_steps` as the longest episode too).
    pub transformer: TransformerConfig,
    /// `Some`: an LSTM backbone instead of the transformer (TAP-*-LSTM).
    pub lstm: Option<LstmConfig>,
    /// The image encoder.
    pub vit: VitConfig,
    /// The critics' normalisations.
    pub critic_norm: CriticNormConfig,
    /// `Some`: HAM's glimpse network between the field embeddings and the backbone.
    pub glimpse: Option<GlimpseConfig>,
    /// The actor head's distribution.
    pub policy: PolicyKind,
}

impl NetworkSpec {
    /// Identifies the architecture in [`Weights`], so actors refuse weights they cannot load.
    /// The leading `tap3` is the layout's revision (2: no final LayerNorms, the official
    /// critic layout; 3: the log-std bound's slope 1 at 0), so weights and checkpoints of an
    /// older layout, which would act differently, are refused by name.
    pub fn architecture(&self) -> String {
        let fields: Vec<String> = self
            .fields
            .iter()
            .map(|f| {
                let dims: Vec<String> = f.shape.iter().map(|d| d.to_string()).collect();
                format!("{}:{}", f.name, dims.join("x"))
            })
            .collect();
        let backbone = match &self.lstm {
            Some(l) => {
                let embed: Vec<String> = l.embedding.iter().map(|w| w.to_string()).collect();
                format!("lstm{}e{}", l.width, embed.join("x"))
            }
            None => {
                let t = &self.transformer;
                format!(
                    "d{}l{}h{}m{}{}",
                    t.width,
                    t.layers,
                    t.heads,
                    t.mlp_width,
                    if t.final_layer_norm { "+ln" } else { "" }
                )
            }
        };
        // HAM's additions are suffixes, so the TAP architectures keep their names (and old
        // checkpoints stay loadable).
        let mut extras = String::new();
        if let Some(g) = &self.glimpse {
            extras += &format!(
                "/g{}x{}:{}",
                g.reading,
                g.location,
                g.location_fields.join("+")
            );
        }
        if self.policy != PolicyKind::TanhGaussian {
            extras += &format!("/{}", self.policy.tag());
        }
        if let Some(tag) = self.critic_norm.tag() {
            extras += &format!("/{tag}");
        }
        format!(
            "tap3/{}/{backbone}/a{}p{}{extras}",
            fields.join(","),
            self.action_dim,
            self.prediction_dim
        )
    }

    /// Checks what only the task's fields can show (a glimpse network's location fields).
    pub fn validate(&self) -> Result<(), String> {
        match &self.glimpse {
            Some(g) => g
                .split(&self.field_names(), &self.field_widths())
                .map(|_| ()),
            None => Ok(()),
        }
    }

    fn field_names(&self) -> Vec<&str> {
        self.fields.iter().map(|f| f.name.as_str()).collect()
    }

    /// Each field's embedding width (flattened, or the ViT's).
    fn field_widths(&self) -> Vec<i64> {
        self.fields
            .iter()
            .map(|f| {
                if f.is_image() {
                    self.vit.width
                } else {
                    f.len()
                }
            })
            .collect()
    }
}

/// The shared sequence model: the causal transformer or an LSTM.
#[derive(Debug)]
pub enum Backbone {
    /// The TAP transformer.
    Transformer(Transformer),
    /// The recurrent alternative.
    Lstm(Lstm),
}

/// What acting carries from step to step, per backbone.
#[derive(Debug)]
pub enum BackboneCache {
    /// The transformer's keys and values.
    Transformer(KvCache),
    /// The LSTM's state.
    Lstm(LstmCache),
}

impl BackboneCache {
    /// Sequence `i` starts a new episode.
    pub fn reset(&mut self, i: usize) {
        match self {
            Self::Transformer(c) => c.reset(i),
            Self::Lstm(c) => c.reset(i),
        }
    }
}

impl Backbone {
    /// Feature width (the heads' input).
    pub fn width(&self) -> i64 {
        match self {
            Self::Transformer(t) => t.config().width,
            Self::Lstm(l) => l.width(),
        }
    }

    /// All steps of `x: [B, T, E]`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        match self {
            Self::Transformer(t) => t.forward(x, train),
            Self::Lstm(l) => l.forward(x),
        }
    }

    /// An empty acting state for `batch` sequences.
    pub fn cache(&self, batch: i64, device: Device) -> BackboneCache {
        match self {
            Self::Transformer(t) => BackboneCache::Transformer(t.cache(batch, device)),
            Self::Lstm(l) => BackboneCache::Lstm(l.cache(batch, device)),
        }
    }

    /// The newest step of every sequence, `x: [B, E]` to `[B, width]`.
    pub fn step(&self, x: &Tensor, cache: &mut BackboneCache) -> Tensor {
        match (self, cache) {
            (Self::Transformer(t), BackboneCache::Transformer(c)) => t.step(x, c),
            (Self::Lstm(l), BackboneCache::Lstm(c)) => l.step(x, c),
            _ => panic!("a cache of another backbone"),
        }
    }
}

/// Which of the network's training passes run by hand on the CPU ([`TapNetwork::features_taped`]);
/// each applies only where it is written for the network and device, and autograd runs the rest.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ByHand {
    /// The image encoders (`vit::host`).
    pub vit: bool,
    /// The transformer backbone's blocks (`transformer::host`).
    pub backbone: bool,
}

impl ByHand {
    /// Every pass by hand that applies.
    pub const ALL: Self = Self {
        vit: true,
        backbone: true,
    };

    /// Everything through autograd.
    pub const NONE: Self = Self {
        vit: false,
        backbone: false,
    };
}

/// What the backward of the passes run by hand needs ([`TapNetwork::features_taped`]).
#[derive(Default)]
pub struct HandTape {
    /// The transformer's tape, where its blocks ran by hand.
    backbone: Option<TransformerTape>,
    /// Per encoder run by hand: its index, its embeddings' leaf and its tape.
    encoders: Vec<(usize, Tensor, VitTape)>,
}

impl HandTape {
    /// The parameter gradients of the passes run by hand, from the gradients the losses'
    /// backward left on their outputs (none for an output no loss reached), for
    /// [`HostGrads::apply`] in the order given. The backbone's comes first: its backward sends
    /// the step embeddings' gradient on through autograd, down to the encoders' leaves. Reads
    /// the network only (and adds to autograd's gradients), so two halves of a batch can run it
    /// at once.
    pub fn backward(self, net: &TapNetwork) -> Vec<HostGrads> {
        let mut grads = Vec::with_capacity(1 + self.encoders.len());
        if let (Some(tape), Backbone::Transformer(transformer)) = (self.backbone, &net.backbone) {
            grads.push(transformer.backward_taped(tape));
        }
        grads.extend(self.encoders.into_iter().filter_map(|(index, leaf, tape)| {
            let grad = leaf.grad();
            match (&net.encoders[index], grad.defined()) {
                (FieldEncoder::Image(vit), true) => Some(vit.backward_taped(tape, &grad)),
                _ => None,
            }
        }));
        grads
    }
}

#[derive(Debug)]
enum FieldEncoder {
    Flatten,
    Image(Box<Vit>),
}

/// The network.
#[derive(Debug)]
pub struct TapNetwork {
    spec: NetworkSpec,
    encoders: Vec<FieldEncoder>,
    glimpse: Option<GlimpseNet>,
    /// The shared sequence model.
    pub backbone: Backbone,
    actor_mean: nn::Linear,
    actor_log_std: nn::Linear,
    predictor: nn::Linear,
    /// The twin critics.
    pub critic: TwinCritic,
}

/// Path prefixes of the parameters the actors need.
const ACTOR_SIDE: [&str; 4] = ["encoder", "backbone", "actor", "predictor"];

impl TapNetwork {
    /// A network for `spec` with its parameters in `vs`.
    ///
    /// # Panics
    /// If [`NetworkSpec::validate`] fails (the configuration layer checks it first).
    pub fn new(vs: &nn::VarStore, spec: NetworkSpec) -> Self {
        let root = vs.root();
        let mut widths = Vec::new();
        let encoders = spec
            .fields
            .iter()
            .map(|f| {
                if f.is_image() {
                    let vit = Vit::new(&(&root / "encoder" / f.name.as_str()), spec.vit);
                    widths.push(vit.width());
                    FieldEncoder::Image(Box::new(vit))
                } else {
                    widths.push(f.len());
                    FieldEncoder::Flatten
                }
            })
            .collect();
        let glimpse = spec.glimpse.as_ref().map(|g| {
            GlimpseNet::new(
                &(&root / "encoder" / "glimpse"),
                &spec.field_names(),
                &widths,
                g,
            )
            .unwrap_or_else(|e| panic!("{e}"))
        });
        let embedding = match &glimpse {
            Some(g) => g.width(),
            None => widths.iter().sum(),
        };
        let backbone = match &spec.lstm {
            Some(config) => {
                Backbone::Lstm(Lstm::new(&(&root / "backbone"), embedding, config.clone()))
            }
            None => Backbone::Transformer(Transformer::new(
                &(&root / "backbone"),
                embedding,
                spec.transformer,
            )),
        };
        let d = backbone.width();
        let a = spec.action_dim;
        let network = Self {
            backbone,
            actor_mean: nn::linear(&root / "actor" / "mean", d, a, Default::default()),
            actor_log_std: nn::linear(&root / "actor" / "log_std", d, a, Default::default()),
            predictor: nn::linear(
                &root / "predictor",
                d,
                spec.prediction_dim,
                Default::default(),
            ),
            critic: TwinCritic::new(&(&root / "critic"), d, a, spec.critic_norm),
            encoders,
            glimpse,
            spec,
        };
        init_dense_like_flax(vs);
        network
    }

    /// The spec.
    pub fn spec(&self) -> &NetworkSpec {
        &self.spec
    }

    /// Width of the backbone features the heads and critics see.
    pub fn feature_width(&self) -> i64 {
        self.backbone.width()
    }

    /// An empty acting state for `batch` sequences (see [`TapNetwork::step`]).
    pub fn cache(&self, batch: i64, device: Device) -> BackboneCache {
        self.backbone.cache(batch, device)
    }

    /// Per-step embeddings `[B, T, E]` of `fields[k]: [B, T, shape_k...]` (u8 or float).
    pub fn embed(&self, fields: &[Tensor], train: bool) -> Tensor {
        self.embed_into(fields, train, None)
    }

    /// [`TapNetwork::features`] for a training pass with the passes `by_hand` names written out
    /// for the CPU (`vit::host`, `transformer::host`): their parameters get no gradient from the
    /// losses' backward, but from [`HandTape::backward`] once it has run. Where a pass by hand
    /// does not apply (off the CPU, an LSTM backbone) autograd runs it as in
    /// [`TapNetwork::features`].
    pub fn features_taped(
        &self,
        fields: &[Tensor],
        train: bool,
        by_hand: ByHand,
    ) -> (Tensor, HandTape) {
        let mut tape = HandTape::default();
        let encoders = by_hand.vit.then_some(&mut tape.encoders);
        let embedded = self.embed_into(fields, train, encoders);
        let backbone = match (&self.backbone, by_hand.backbone) {
            (Backbone::Transformer(t), true) => t.forward_taped(&embedded, train),
            _ => None,
        };
        let features = match backbone {
            Some((features, backbone)) => {
                tape.backbone = Some(backbone);
                features
            }
            None => self.backbone.forward(&embedded, train),
        };
        (features, tape)
    }

    /// [`TapNetwork::embed`], with the image encoders by hand where `tape` is given.
    fn embed_into(
        &self,
        fields: &[Tensor],
        train: bool,
        mut tape: Option<&mut Vec<(usize, Tensor, VitTape)>>,
    ) -> Tensor {
        let parts: Vec<Tensor> = self
            .spec
            .fields
            .iter()
            .zip(&self.encoders)
            .zip(fields)
            .enumerate()
            .map(|(index, ((field, encoder), x))| {
                let size = x.size();
                let (b, t) = (size[0], size[1]);
                let mut x = x.to_kind(Kind::Float);
                if field.is_u8 {
                    x /= 255.0;
                }
                match encoder {
                    FieldEncoder::Flatten => x.view([b, t, field.len()]),
                    FieldEncoder::Image(vit) => {
                        let mut shape = vec![b * t];
                        shape.extend_from_slice(&field.shape);
                        let images = x.view(shape.as_slice());
                        let taped = tape.as_mut().and_then(|tape| {
                            let (leaf, vit_tape) = vit.forward_taped(&images, train)?;
                            tape.push((index, leaf.shallow_clone(), vit_tape));
                            Some(leaf)
                        });
                        taped.unwrap_or_else(|| vit.forward(&images, train)).view([
                            b,
                            t,
                            vit.width(),
                        ])
                    }
                }
            })
            .collect();
        match &self.glimpse {
            Some(g) => g.forward(&parts),
            None => Tensor::cat(&parts, -1),
        }
    }

    /// Backbone features `[B, T, d]` of whole episodes.
    pub fn features(&self, fields: &[Tensor], train: bool) -> Tensor {
        self.backbone.forward(&self.embed(fields, train), train)
    }

    /// The actor head: `(mean, log_std)`, each `[..., A]`, bounded as the spec's
    /// [`PolicyKind`] says (TAP: log-std in [-5, 2]).
    pub fn policy(&self, h: &Tensor) -> (Tensor, Tensor) {
        self.spec
            .policy
            .parameters(&h.apply(&self.actor_mean), &h.apply(&self.actor_log_std))
    }

    /// The actor head's distribution.
    pub fn policy_kind(&self) -> PolicyKind {
        self.spec.policy
    }

    /// The predictor head: `[..., P]` logits or regression values.
    pub fn predict(&self, h: &Tensor) -> Tensor {
        h.apply(&self.predictor)
    }

    /// One acting step for `B` sequences: `fields[k]: [B, shape_k...]` is each sequence's newest
    /// observation. Returns backbone features `[B, d]`.
    pub fn step(&self, fields: &[Tensor], cache: &mut BackboneCache) -> Tensor {
        let _guard = tch::no_grad_guard();
        let with_time: Vec<Tensor> = fields.iter().map(|f| f.unsqueeze(1)).collect();
        let e = self.embed(&with_time, false);
        self.backbone.step(&e.squeeze_dim(1), cache)
    }

    /// The actor-side parameters (everything but the critics) as versioned weights.
    pub fn export_weights(vs: &nn::VarStore, spec: &NetworkSpec, version: u64) -> Weights {
        let mut variables: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(name, _)| ACTOR_SIDE.iter().any(|p| name.starts_with(p)))
            .collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        let tensors = variables
            .into_iter()
            .map(|(name, t)| {
                let t = t.detach().to_device(Device::Cpu).to_kind(Kind::Float);
                NamedTensor {
                    name,
                    shape: t.size().iter().map(|&d| d as u32).collect(),
                    data: Vec::<f32>::try_from(t.flatten(0, -1)).unwrap_or_default(),
                }
            })
            .collect();
        Weights {
            version,
            architecture: spec.architecture(),
            tensors,
        }
    }

    /// Loads weights made by [`TapNetwork::export_weights`] for the same architecture; every
    /// actor-side parameter must be present with its shape, or nothing is changed.
    pub fn import_weights(
        vs: &nn::VarStore,
        spec: &NetworkSpec,
        weights: &Weights,
    ) -> Result<(), String> {
        if weights.architecture != spec.architecture() {
            return Err(format!(
                "weights for `{}`, this network is `{}`",
                weights.architecture,
                spec.architecture()
            ));
        }
        let by_name: std::collections::HashMap<&str, &NamedTensor> = weights
            .tensors
            .iter()
            .map(|t| (t.name.as_str(), t))
            .collect();
        let variables = vs.variables();
        let mut updates = Vec::new();
        for (name, var) in &variables {
            if !ACTOR_SIDE.iter().any(|p| name.starts_with(p)) {
                continue;
            }
            let t = by_name
                .get(name.as_str())
                .ok_or_else(|| format!("weights lack `{name}`"))?;
            let shape: Vec<i64> = t.shape.iter().map(|&d| i64::from(d)).collect();
            if shape != var.size() {
                return Err(format!(
                    "`{name}` has shape {shape:?}, expected {:?}",
                    var.size()
                ));
            }
            updates.push((var, Tensor::from_slice(&t.data).view(shape.as_slice())));
        }
        tch::no_grad(|| {
            for (var, value) in updates {
                let mut var = var.shallow_clone();
                var.copy_(&value.to_device(var.device()));
            }
        });
        Ok(())
    }
}

/// Re-initialises every dense layer as flax's `nn.Dense` does, which is what the official
/// implementation trained with: kernels from lecun-normal (a normal of variance 1 / fan_in,
/// truncated at two standard deviations and rescaled to keep that variance), biases zero.
/// tch's default (uniform kernels and biases of bound 1 / sqrt(fan_in)) has a third of that
/// variance and random biases. Dense layers are the two-dimensional `weight`s; norms, the ViT's
/// CLS token and position embeddings keep their own initialisation.
fn init_dense_like_flax(vs: &nn::VarStore) {
    // The standard deviation of a unit normal truncated to [-2, 2].
    const TRUNCATED_STD: f64 = 0.879_625_661_034_239_8;
    let variables = vs.variables();
    // In name order: `variables()` is a HashMap, whose order changes from process to process,
    // and the draws must go to the same layers for a seed to give the same network every run.
    let mut names: Vec<&String> = variables.keys().collect();
    names.sort();
    tch::no_grad(|| {
        for name in names {
            let weight = &variables[name];
            let Some(layer) = name.strip_suffix(".weight") else {
                continue;
            };
            let size = weight.size();
            if size.len() != 2 {
                continue;
            }
            let std = (1.0 / size[1] as f64).sqrt() / TRUNCATED_STD;
            let mut z = Tensor::randn(size.as_slice(), (Kind::Float, weight.device()));
            for _ in 0..64 {
                let outside = z.abs().gt(2.0);
                if outside.any().int64_value(&[]) == 0 {
                    break;
                }
                let fresh = Tensor::randn(size.as_slice(), (Kind::Float, weight.device()));
                z = fresh.where_self(&outside, &z);
            }
            let mut weight = weight.shallow_clone();
            weight.copy_(&(z.clamp(-2.0, 2.0) * std));
            if let Some(bias) = variables.get(&format!("{layer}.bias")) {
                let _ = bias.shallow_clone().zero_();
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle_square_spec() -> NetworkSpec {
        NetworkSpec {
            fields: vec![
                ObsField {
                    name: "glimpse".into(),
                    shape: vec![5, 5, 1],
                    is_u8: false,
                },
                ObsField {
                    name: "glimpse_pos".into(),
                    shape: vec![2],
                    is_u8: false,
                },
                ObsField {
                    name: "time_step".into(),
                    shape: vec![1],
                    is_u8: false,
                },
            ],
            action_dim: 2,
            prediction_dim: 2,
            transformer: TransformerConfig {
                max_steps: 17,
                ..TransformerConfig::default()
            },
            vit: VitConfig::default(),
            critic_norm: CriticNormConfig::batch_norm(),
            lstm: None,
            glimpse: None,
            policy: PolicyKind::TanhGaussian,
        }
    }

    fn episode_fields(b: i64, t: i64) -> Vec<Tensor> {
        let opts = (Kind::Float, Device::Cpu);
        vec![
            Tensor::rand([b, t, 5, 5, 1], opts),
            Tensor::rand([b, t, 2], opts) * 2 - 1,
            Tensor::rand([b, t, 1], opts),
        ]
    }

    #[test]
    fn shapes_and_incremental_acting() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TapNetwork::new(&vs, circle_square_spec());
        let fields = episode_fields(3, 17);
        let h = net.features(&fields, false);
        assert_eq!(h.size(), [3, 17, 128]);
        let (mean, log_std) = net.policy(&h);
        assert_eq!(mean.size(), [3, 17, 2]);
        assert!(log_std.max().double_value(&[]) <= 2.0 && log_std.min().double_value(&[]) >= -5.0);
        assert_eq!(net.predict(&h).size(), [3, 17, 2]);
        let mut cache = net.cache(3, Device::Cpu);
        for t in 0..17 {
            let now: Vec<Tensor> = fields.iter().map(|f| f.select(1, t)).collect();
            let step = net.step(&now, &mut cache);
            let gap = (step - h.select(1, t)).abs().max().double_value(&[]);
            assert!(gap < 1e-4, "step {t}: {gap}");
        }
    }

    #[test]
    fn the_lstm_backbone_acts_incrementally_and_names_its_architecture() {
        tch::manual_seed(5);
        let mut spec = circle_square_spec();
        spec.lstm = Some(LstmConfig::default());
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TapNetwork::new(&vs, spec.clone());
        assert!(spec.architecture().contains("/lstm64e64x64/"));
        assert_ne!(spec.architecture(), circle_square_spec().architecture());
        let fields = episode_fields(2, 17);
        let h = net.features(&fields, false);
        assert_eq!(h.size(), [2, 17, 64]);
        assert_eq!(net.predict(&h).size(), [2, 17, 2]);
        let mut cache = net.cache(2, Device::Cpu);
        for t in 0..17 {
            let now: Vec<Tensor> = fields.iter().map(|f| f.select(1, t)).collect();
            let gap = (net.step(&now, &mut cache) - h.select(1, t))
                .abs()
                .max()
                .double_value(&[]);
            assert!(gap < 1e-4, "step {t}: {gap}");
        }
        assert!(vs
            .variables()
            .keys()
            .any(|k| k.starts_with("backbone.lstm")));
    }

    /// Prints a seeded network's parameters, summarised (run in child processes by the test
    /// below; a no-op otherwise).
    #[test]
    fn seeded_network_fingerprint() {
        if std::env::var("TAP_NETWORK_FINGERPRINT").is_err() {
            return;
        }
        tch::manual_seed(11);
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = TapNetwork::new(&vs, circle_square_spec());
        let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, t) in variables {
            let first = t.flatten(0, -1).get(0).double_value(&[]);
            println!(
                "FINGERPRINT {name} {first:.7} {:.5}",
                t.sum(Kind::Float).double_value(&[])
            );
        }
    }

    #[test]
    fn a_seed_gives_the_same_network_in_every_process() {
        // Each process hashes `variables()` in its own order; the initialisation must not
        // follow it. Two fresh processes, the same seed: the same parameters.
        let fingerprint = || {
            let text = crate::test_process::run_alone(
                "nn::network::tests::seeded_network_fingerprint",
                "TAP_NETWORK_FINGERPRINT",
            );
            let lines: Vec<String> = text
                .lines()
                .filter(|l| l.starts_with("FINGERPRINT"))
                .map(str::to_owned)
                .collect();
            assert!(lines.len() > 10, "{text}");
            lines
        };
        assert_eq!(fingerprint(), fingerprint());
    }

    #[test]
    fn dense_layers_start_as_in_flax() {
        tch::manual_seed(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = TapNetwork::new(&vs, circle_square_spec());
        let variables = vs.variables();
        // The backbone's first block's MLP: 128 inputs, so variance 1/128, no value past 2 std.
        let w = &variables["backbone.block0.fc1.weight"];
        let std = w.std(true).double_value(&[]);
        assert!((std - (1.0f64 / 128.0).sqrt()).abs() < 0.01, "std {std}");
        let bound = 2.0 * (1.0f64 / 128.0).sqrt() / 0.879_625_661;
        assert!(w.abs().max().double_value(&[]) <= bound + 1e-6);
        assert_eq!(
            variables["backbone.block0.fc1.bias"]
                .abs()
                .sum(Kind::Float)
                .double_value(&[]),
            0.0
        );
        // Norm layers are untouched: LayerNorm scales stay 1.
        let ln = &variables["backbone.block0.ln1.weight"];
        assert_eq!(ln.min().double_value(&[]), 1.0);
    }

    #[test]
    fn tactile_images_go_through_the_vit() {
        tch::manual_seed(1);
        let mut spec = circle_square_spec();
        spec.fields[0] = ObsField {
            name: "sensor_img".into(),
            shape: vec![32, 32, 3],
            is_u8: true,
        };
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TapNetwork::new(&vs, spec);
        let images = Tensor::randint(256, [2, 4, 32, 32, 3], (Kind::Uint8, Device::Cpu));
        let mut fields = episode_fields(2, 4);
        fields[0] = images;
        assert_eq!(net.features(&fields, true).size(), [2, 4, 128]);
        assert!(vs
            .variables()
            .keys()
            .any(|k| k.starts_with("encoder.sensor_img")));
    }

    #[test]
    fn exported_weights_reproduce_the_policy() {
        tch::manual_seed(2);
        let spec = circle_square_spec();
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TapNetwork::new(&vs, spec.clone());
        tch::manual_seed(3);
        let vs2 = nn::VarStore::new(Device::Cpu);
        let other = TapNetwork::new(&vs2, spec.clone());
        let fields = episode_fields(2, 9);
        let before = other.features(&fields, false);
        let weights = TapNetwork::export_weights(&vs, &spec, 7);
        assert_eq!(weights.version, 7);
        assert!(weights
            .tensors
            .iter()
            .all(|t| !t.name.starts_with("critic")));
        // The message is valid on the wire.
        let bytes = tap_proto::encode(&weights);
        let weights: Weights = tap_proto::decode(&bytes, tap_proto::MAX_MESSAGE_BYTES).unwrap();
        TapNetwork::import_weights(&vs2, &spec, &weights).unwrap();
        let (h1, h2) = (net.features(&fields, false), other.features(&fields, false));
        assert!((&h1 - &h2).abs().max().double_value(&[]) < 1e-6);
        assert!((&before - &h2).abs().max().double_value(&[]) > 1e-3);
        let (m1, _) = net.policy(&h1);
        let (m2, _) = other.policy(&h2);
        assert!((m1 - m2).abs().max().double_value(&[]) < 1e-6);
        // Weights of another architecture are refused, and nothing changes.
        let mut wrong = weights.clone();
        wrong.architecture = "tap/other".into();
        assert!(TapNetwork::import_weights(&vs2, &spec, &wrong).is_err());
        let mut missing = weights;
        missing.tensors.pop();
        assert!(TapNetwork::import_weights(&vs2, &spec, &missing)
            .unwrap_err()
            .contains("lack"));
    }
}
