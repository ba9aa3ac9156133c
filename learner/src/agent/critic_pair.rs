//! The twin critics' passes, one critic a thread: with `agent.parallel_critics` critic 0's
//! forward and backward run on the calling thread (the learner's update thread) and critic 1's
//! at the same time on the learner's second thread (`second_thread`), with one libtorch thread;
//! without it, both one after the other on the calling thread. Where that thread runs one
//! libtorch thread too (`tap train`), both give the same numbers: the critics carry no dropout,
//! and each pass is the same sequence of one-thread kernels wherever it runs.
//!
//! Measured on EPYC-Z5, one critic's forward and backward over 272 rows (272 x 130 into two
//! 256-wide layers): 3.1-3.3 ms alone, both critics 6.2-6.7 ms one after the other and 3.1-3.4
//! ms on two kept threads.
//!
//! Each critic gets its own leaf copy of whichever input needs a gradient (the features in the
//! critic step, the sampled action in the actor step), so its backward stops at that leaf and
//! the two backward passes never write the same tensor; the caller sends the summed leaf
//! gradients on into the backbone ([`CriticPair::backward`]).

use super::second_thread::SecondThread;
use std::sync::Arc;
use tap_net::nn::critic::{Critic, TwinCritic};
use tch::{Kind, Tensor};

/// One critic's pass: its value, a leaf copy of it for the loss, and the leaf copies of the
/// inputs it saw.
pub struct CriticPass {
    /// `Q_k(s, a)`, `[N]`, attached to the critic's graph down to the leaves.
    pub q: Tensor,
    /// A leaf copy of `q`: a loss built on it gives `dL/dq` without running the critic's
    /// backward ([`CriticPair::backward`] runs that).
    value: Tensor,
    /// The leaf copy of the state input, when the input needed a gradient.
    state: Option<Tensor>,
    /// The leaf copy of the action input, when the input needed a gradient.
    action: Option<Tensor>,
}

impl CriticPass {
    /// The value to build a loss on: the leaf copy of `q`.
    pub fn value(&self) -> Tensor {
        self.value.shallow_clone()
    }
}

/// Where the two critics' passes run.
pub struct CriticPair {
    thread: Arc<SecondThread>,
}

impl CriticPair {
    /// A thread of its own for critic 1 when `parallel`, else none.
    pub fn new(parallel: bool) -> Self {
        Self::on(SecondThread::new(parallel))
    }

    /// Critic 1 on `thread` (on the calling thread where `thread` has none).
    pub fn on(thread: Arc<SecondThread>) -> Self {
        Self { thread }
    }

    /// Both critics' values for `state: [N, S]`, `action: [N, A]` (`train` as
    /// [`Critic::forward`]).
    pub fn forward(
        &self,
        twin: &mut TwinCritic,
        state: &Tensor,
        action: &Tensor,
        train: bool,
    ) -> [CriticPass; 2] {
        let inputs = [0, 1].map(|_| (state.shallow_clone(), action.shallow_clone()));
        self.each(twin, inputs, move |critic, (state, action)| {
            let state_leaf = leaf_if_needed(&state);
            let action_leaf = leaf_if_needed(&action);
            let q = critic.forward(
                state_leaf.as_ref().unwrap_or(&state),
                action_leaf.as_ref().unwrap_or(&action),
                train,
            );
            CriticPass {
                value: q.detach().set_requires_grad(true),
                q,
                state: state_leaf,
                action: action_leaf,
            }
        })
    }

    /// Runs both critics' backward passes for a loss built on their values
    /// ([`CriticPass::value`]), and returns the gradients that reached the
    /// input leaves, summed over the critics: `(dL/ds, dL/da)`, each `None` where the input
    /// needed none. The caller sends those on into whatever made the inputs.
    ///
    /// `dL/dq_k` comes first, from the loss's own small graph down to the values (kept for a
    /// later backward when `keep_graph`); then critic k runs its backward from
    /// `sum_n dL/dq_k[n] q_k[n]`, the chain rule's product, on its own thread.
    pub fn backward(
        &self,
        twin: &mut TwinCritic,
        passes: [CriticPass; 2],
        loss: &Tensor,
        keep_graph: bool,
    ) -> (Option<Tensor>, Option<Tensor>) {
        let values = [&passes[0].value, &passes[1].value];
        let upstream = Tensor::run_backward(&[loss], &values, keep_graph, false);
        let jobs = {
            let [p0, p1] = passes;
            let mut upstream = upstream.into_iter();
            let (u0, u1) = (upstream.next(), upstream.next());
            [(p0, u0), (p1, u1)]
        };
        let [g0, g1] = self.each(twin, jobs, |_, (pass, upstream)| {
            if let Some(upstream) = upstream {
                (pass.q * upstream).sum(Kind::Float).backward();
            }
            (pass.state.map(|s| s.grad()), pass.action.map(|a| a.grad()))
        });
        let sum = |a: Option<Tensor>, b: Option<Tensor>| a.zip(b).map(|(a, b)| a + b);
        (sum(g0.0, g1.0), sum(g0.1, g1.1))
    }

    /// `f(critic_k, inputs_k)` for k = 0, 1: critic 0 here and critic 1 on the second thread
    /// at the same time when there is one, else both here, critic 0 first.
    fn each<I: Send, R: Send>(
        &self,
        twin: &mut TwinCritic,
        inputs: [I; 2],
        f: impl Fn(&mut Critic, I) -> R + Sync,
    ) -> [R; 2] {
        let [c0, c1] = &mut twin.critics;
        let [i0, i1] = inputs;
        let f = &f;
        let (r0, r1) = self.thread.join(|| f(c0, i0), || f(c1, i1));
        [r0, r1]
    }
}

/// A leaf copy of `x` that records its own gradient, when `x` needs one.
fn leaf_if_needed(x: &Tensor) -> Option<Tensor> {
    x.requires_grad()
        .then(|| x.detach().set_requires_grad(true))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tap_net::nn::norm::CriticNormConfig;
    use tch::{nn, Device};

    fn max_diff(x: &Tensor, y: &Tensor) -> f64 {
        (x - y).abs().max().double_value(&[])
    }

    /// A loss of both critics' values: a squared error of each and their minimum.
    fn loss_of(q0: &Tensor, q1: &Tensor) -> Tensor {
        (q0 - 0.3).square().mean(Kind::Float)
            + (q1 + 0.2).square().mean(Kind::Float)
            + q0.minimum(q1).sum(Kind::Float)
    }

    /// The gradients that the pair's backward gives (on the pool or here) equal plain autograd
    /// over the same loss, in the critics' weights and in what made each input.
    #[test]
    fn the_pair_gives_plain_autograds_gradients() {
        let opts = (Kind::Float, Device::Cpu);
        for parallel in [false, true] {
            for state_needs_grad in [true, false] {
                tch::manual_seed(3);
                let vs = nn::VarStore::new(Device::Cpu);
                let mut twin = TwinCritic::new(&vs.root(), 6, 2, CriticNormConfig::batch_norm());
                let source = Tensor::randn([10, 6], opts).set_requires_grad(state_needs_grad);
                let action_source =
                    Tensor::randn([10, 2], opts).set_requires_grad(!state_needs_grad);
                // The inputs are made by an op, as the backbone and the policy make them.
                let inputs = || (source.tanh(), action_source.sin());
                let grads = |vs: &nn::VarStore| {
                    let mut vars: Vec<_> = vs.variables().into_iter().collect();
                    vars.sort_by(|a, b| a.0.cmp(&b.0));
                    let mut out: Vec<Tensor> = vars
                        .iter()
                        .filter(|(_, t)| t.requires_grad())
                        .map(|(_, t)| t.grad())
                        .collect();
                    out.push(if state_needs_grad {
                        source.grad()
                    } else {
                        action_source.grad()
                    });
                    out.iter().map(|g| g.copy()).collect::<Vec<_>>()
                };
                // Plain autograd, a copy of the critics at the same weights and statistics.
                let mut plain_vs = nn::VarStore::new(Device::Cpu);
                let mut plain =
                    TwinCritic::new(&plain_vs.root(), 6, 2, CriticNormConfig::batch_norm());
                plain_vs.copy(&vs).expect("same layout");
                let (state, action) = inputs();
                let q = plain.forward(&state, &action, true);
                loss_of(&q.get(0), &q.get(1)).backward();
                let expected = grads(&plain_vs);
                // The sources are shared: their gradients start again from zero for the pair.
                for t in [&source, &action_source] {
                    if t.grad().defined() {
                        let _ = t.grad().zero_();
                    }
                }
                // Through the pair.
                let pair = CriticPair::new(parallel);
                let (state, action) = inputs();
                let passes = pair.forward(&mut twin, &state, &action, true);
                let loss = loss_of(&passes[0].value(), &passes[1].value());
                let (d_state, d_action) = pair.backward(&mut twin, passes, &loss, false);
                assert_eq!(d_state.is_some(), state_needs_grad);
                assert_eq!(d_action.is_some(), !state_needs_grad);
                let (input, d_input) = if state_needs_grad {
                    (&state, d_state)
                } else {
                    (&action, d_action)
                };
                if let Some(d) = d_input {
                    (input * d).sum(Kind::Float).backward();
                }
                let got = grads(&vs);
                assert_eq!(got.len(), expected.len());
                // The pool's threads run one libtorch thread, this test's thread libtorch's
                // default, so a reduction may sum in another order.
                for (g, e) in got.iter().zip(&expected) {
                    let scale = 1.0 + e.abs().max().double_value(&[]);
                    assert!(
                        max_diff(g, e) < 1e-5 * scale,
                        "parallel {parallel}, state leaf {state_needs_grad}: {}",
                        max_diff(g, e)
                    );
                }
                assert!(
                    got.last()
                        .map(|g| g.abs().sum(Kind::Float).double_value(&[]) > 0.0)
                        == Some(true)
                );
            }
        }
    }
}
