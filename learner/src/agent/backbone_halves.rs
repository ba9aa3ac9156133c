//! The backbone's forward and backward over a batch of episodes in two halves, one a thread
//! (`agent.parallel_backbone`): the first half of the episodes on the update thread, the second
//! at the same time on the learner's second thread (`second_thread`).
//!
//! The encoders and the transformer see each episode on its own (attention runs within an
//! episode, LayerNorm within a token, the ViT within an image; no batch statistics), so the
//! halves' features are the whole batch's, row for row. The halves differ from one pass in two
//! ways only: the weight gradients are summed over the episodes in two parts (a float sum in
//! another order), and the dropout masks come from two seed streams drawn on the update thread
//! (`tap_net::nn::dropout::with_seed_stream`), so that a seed still fixes every mask whichever
//! half finishes first.
//!
//! Each half's features get a leaf copy, and the losses are built on the two leaves joined
//! ([`Features::joint`]); once the losses' backward has filled the leaves' gradients,
//! [`BackboneHalves::backward`] runs each half's backward from its leaf's gradient on its own
//! thread. Both halves' backward passes add into the same parameters' gradients; libtorch's
//! gradient accumulation holds a lock per parameter, and as every backbone gradient of a step
//! comes from the halves alone and starts at zero, the sum `0 + a + b` is the same in either
//! order.

use super::second_thread::SecondThread;
use std::sync::Arc;
use tap_net::nn::dropout::{next_seed, with_seed_stream};
use tap_net::nn::network::{ByHand, HandTape, TapNetwork};
use tap_net::nn::transformer::HostGrads;
use tch::{Device, Kind, Tensor};

/// Where the backbone's passes run.
pub struct BackboneHalves {
    thread: Arc<SecondThread>,
    split: bool,
    /// The passes written out by hand (`TapNetwork::features_taped`) rather than autograd's.
    by_hand: ByHand,
}

/// Backbone features of a batch, `[B, T, d]`, and what the backward of its halves needs.
pub struct Features {
    joint: Tensor,
    /// Each half's features (attached to the backbone's graph, or the leaf its blocks by hand
    /// handed out) and the leaf copy of it that
    /// `joint` is made of, with the tape of its passes by hand; none where the batch was not split.
    halves: Option<[(Tensor, Tensor, HandTape); 2]>,
    /// The tape of the passes by hand of the unsplit batch.
    whole: Option<HandTape>,
}

impl Features {
    /// The features to build losses on.
    pub fn joint(&self) -> Tensor {
        self.joint.shallow_clone()
    }
}

/// A shared borrow of the network for the second half's forward pass.
struct Shared<'a>(&'a TapNetwork);

impl<'a> Shared<'a> {
    /// The network. A method, so that a closure calling it captures the whole `Shared` (which
    /// is `Send`) and not its field.
    fn net(&self) -> &'a TapNetwork {
        self.0
    }
}

// SAFETY: tch's `Tensor` is `Send` but not `Sync`, so `&TapNetwork` cannot cross threads on its
// own. The second half's forward pass only reads the network's tensors (its parameters and
// constant buffers) while the update thread's half reads the same ones; libtorch allows
// concurrent reads of a tensor, and the autograd bookkeeping they share (each parameter's
// gradient accumulator) is created and run under libtorch's own per-tensor locks. Nothing
// writes a parameter while both halves run: `BackboneHalves::features` and `backward` return
// only after both have finished.
unsafe impl Send for Shared<'_> {}

impl BackboneHalves {
    /// Split on `thread` when `split` (both halves on the calling thread where `thread` has
    /// none, the same numbers as with it); one pass over the whole batch otherwise.
    /// The ViT and the transformer run by hand where that applies (see
    /// [`BackboneHalves::by_hand`]).
    pub fn new(thread: Arc<SecondThread>, split: bool) -> Self {
        Self {
            thread,
            split,
            by_hand: ByHand::ALL,
        }
    }

    /// The training passes to run by hand (`agent.vit_by_hand`, `agent.backbone_by_hand`);
    /// the others through autograd.
    pub fn by_hand(mut self, by_hand: ByHand) -> Self {
        self.by_hand = by_hand;
        self
    }

    /// Features of whole episodes `fields[k]: [B, T, ...]`, keeping the graph for
    /// [`BackboneHalves::backward`].
    pub fn features(&self, net: &TapNetwork, fields: &[Tensor], train: bool) -> Features {
        let Some(halves) = self.halves_of(fields) else {
            let (joint, tape) = net.features_taped(fields, train, self.by_hand);
            return Features {
                joint,
                halves: None,
                whole: Some(tape),
            };
        };
        let [(h0, tape0), (h1, tape1)] = self.run_halves(net, halves, train, false);
        let leaves = [&h0, &h1].map(|h| h.detach().set_requires_grad(true));
        Features {
            joint: Tensor::cat(&leaves, 0),
            halves: Some([
                (h0, leaves[0].shallow_clone(), tape0),
                (h1, leaves[1].shallow_clone(), tape1),
            ]),
            whole: None,
        }
    }

    /// Features of whole episodes without a graph (a target network's pass).
    pub fn features_no_grad(&self, net: &TapNetwork, fields: &[Tensor], train: bool) -> Tensor {
        match self.halves_of(fields) {
            None => tch::no_grad(|| net.features_taped(fields, train, self.by_hand).0),
            Some(halves) => {
                let [(h0, _), (h1, _)] = self.run_halves(net, halves, train, true);
                Tensor::cat(&[h0, h1], 0)
            }
        }
    }

    /// Sends the gradient that the losses' backward left on the features' leaves on into the
    /// backbone, each half on its thread, and on through the passes run by hand
    /// (`TapNetwork::features_taped`). Where the batch was not split the losses' backward has
    /// already gone as far as autograd's graph reaches, and only the passes by hand are left.
    pub fn backward(&self, net: &TapNetwork, features: Features) {
        if let Some(tape) = features.whole {
            tape.backward(net).into_iter().for_each(HostGrads::apply);
        }
        let Some([half0, half1]) = features.halves else {
            return;
        };
        let backward = |net: &TapNetwork, (h, leaf, tape): (Tensor, Tensor, HandTape)| {
            let grad = leaf.grad();
            if grad.defined() {
                (h * grad).sum(Kind::Float).backward();
            }
            tape.backward(net)
        };
        let shared = Shared(net);
        let (grads0, grads1) = self.thread.join(
            || backward(net, half0),
            move || backward(shared.net(), half1),
        );
        // The halves' gradients by hand are added here, first half first, so the sum's order
        // does not depend on which thread finished first.
        grads0.into_iter().chain(grads1).for_each(HostGrads::apply);
    }

    /// The two halves of every field, by episodes, or none where the batch stays whole.
    fn halves_of(&self, fields: &[Tensor]) -> Option<[Vec<Tensor>; 2]> {
        let b = fields.first()?.size().first().copied()?;
        let on_cpu = fields.iter().all(|f| f.device() == Device::Cpu);
        if !self.split || b < 2 || !on_cpu {
            return None;
        }
        let first = (b + 1) / 2;
        let part = |from: i64, len: i64| fields.iter().map(|f| f.narrow(0, from, len)).collect();
        Some([part(0, first), part(first, b - first)])
    }

    /// Both halves' features and tapes of the passes by hand, the second on the second thread, each
    /// half's dropout masks from a seed stream of its own drawn here; with `no_grad`, no
    /// graph and empty tapes.
    fn run_halves(
        &self,
        net: &TapNetwork,
        [fields0, fields1]: [Vec<Tensor>; 2],
        train: bool,
        no_grad: bool,
    ) -> [(Tensor, HandTape); 2] {
        let (seed0, seed1) = (next_seed(), next_seed());
        let by_hand = self.by_hand;
        let pass = move |net: &TapNetwork, fields: Vec<Tensor>, seed: u64| {
            with_seed_stream(seed, || {
                if no_grad {
                    // The passes by hand are faster without a graph too; the tape is dropped.
                    let (h, _) = tch::no_grad(|| net.features_taped(&fields, train, by_hand));
                    (h, HandTape::default())
                } else {
                    net.features_taped(&fields, train, by_hand)
                }
            })
        };
        let shared = Shared(net);
        let (h0, h1) = self.thread.join(
            || pass(net, fields0, seed0),
            move || pass(shared.net(), fields1, seed1),
        );
        [h0, h1]
    }
}
