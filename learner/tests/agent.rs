//! The update math on tiny batches: rewards, the CrossQ joint pass, where gradients go,
//! checkpoints (and a failed checkpoint write), that perception learns, and the update thread
//! that runs them in a learner.

use std::collections::BTreeMap;
use tap_learner::agent::*;
use tap_learner::batch::{BatchTargets, EpisodeBatch};
use tap_learner::optim::AdamWConfig;
use tap_net::nn::critic::TwinCritic;
use tap_net::nn::glimpse::GlimpseConfig;
use tap_net::nn::lstm::LstmConfig;
use tap_net::nn::network::{ByHand, NetworkSpec, ObsField};
use tap_net::nn::norm::{CriticNormConfig, NormConfig, RenormConfig};
use tap_net::nn::policy_head::PolicyKind;
use tap_net::nn::transformer::TransformerConfig;
use tap_net::nn::vit::VitConfig;
use tap_proto::{Episode, ObsColumn, ObsData, Targets};
use tch::{nn, Device, Kind, Tensor};

/// libtorch's random generator and its thread count are global to the process: tests that
/// seed it and compare random draws, or set or read the count, must not interleave.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|p| p.into_inner())
}

fn spec(norm: RenormConfig) -> NetworkSpec {
    spec_with(CriticNormConfig {
        inputs: NormConfig::Batch(norm),
        hidden: NormConfig::Batch(norm),
    })
}

fn spec_with(critic_norm: CriticNormConfig) -> NetworkSpec {
    NetworkSpec {
        fields: vec![
            ObsField {
                name: "glimpse".into(),
                shape: vec![5, 5, 1],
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
            width: 32,
            layers: 1,
            heads: 4,
            mlp_width: 16,
            dropout: 0.0,
            final_layer_norm: true,
            max_steps: 9,
        },
        vit: VitConfig::default(),
        critic_norm,
        lstm: None,
        glimpse: None,
        policy: PolicyKind::TanhGaussian,
    }
}

fn config(algorithm: Algorithm) -> AgentConfig {
    AgentConfig {
        algorithm,
        gamma: 0.99,
        lr_actor: 1e-3,
        lr_critic: 1e-3,
        lr_alpha: 1e-3,
        lr_schedule: LrSchedule::Constant,
        policy_delay: 1,
        policy_updates: 1,
        tau: 0.005,
        critic_norm: match algorithm {
            Algorithm::Sac => CriticNorm::BatchRenorm,
            _ => CriticNorm::BatchNorm,
        },
        critic_input_norm: None,
        max_grad_norm: None,
        renorm_warmup: 100_000,
        prediction_loss_weight: 1.0,
        policy_gradient_to_backbone: true,
        normalize_loss: false,
        parallel_critics: false,
        parallel_backbone: false,
        vit_by_hand: true,
        backbone_by_hand: true,
        blind_guess_loss: 1.0,
        batch_episodes: 8,
        utd_start: 1.0,
        utd_end: 1.0,
        utd_ramp: 0.0,
        weights_every: 50,
        checkpoint_every: 5000,
        initial_log_alpha: 0.0,
        adamw: AdamWConfig::default(),
        ppo: Default::default(),
        ham: Default::default(),
    }
}

/// An episode whose glimpses say its label (all 1 for label 1, all 0 for label 0) from step 2 on.
fn episode(id: u64, label: u32) -> Episode {
    let t = 8usize;
    let glimpse: Vec<f32> = (0..=t)
        .flat_map(|s| std::iter::repeat_n(if s >= 2 { label as f32 } else { 0.5 }, 25))
        .collect();
    Episode {
        actor_id: "a".into(),
        episode_id: id,
        incarnation: 1,
        policy_version: 0,
        task: "test".into(),
        steps: t as u32,
        observations: vec![
            ObsColumn {
                name: "glimpse".into(),
                shape: vec![5, 5, 1],
                data: ObsData::F32(glimpse),
            },
            ObsColumn {
                name: "time_step".into(),
                shape: vec![1],
                data: ObsData::F32((0..=t).map(|s| s as f32 / 4.0 - 1.0).collect()),
            },
        ],
        action_dim: 2,
        actions: (0..t * 2)
            .map(|i| ((i * 7 % 11) as f32 / 5.5) - 1.0)
            .collect(),
        raw_actions: vec![],
        base_rewards: vec![-1e-3; t],
        targets: Targets::Class {
            num_classes: 2,
            labels: vec![label; t],
        },
        terminated: (0..t).map(|i| i + 1 == t).collect(),
        prediction_dim: 0,
        predictions: vec![],
    }
}

fn batch(seed: u64) -> EpisodeBatch {
    let episodes: Vec<Episode> = (0..8)
        .map(|i| episode(seed * 8 + i, ((seed + i) % 2) as u32))
        .collect();
    EpisodeBatch::from_episodes(&episodes, Device::Cpu).unwrap()
}

fn snapshot(vs: &nn::VarStore, prefix: &str) -> BTreeMap<String, Tensor> {
    vs.variables()
        .into_iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, v)| (k, v.detach().copy()))
        .collect()
}

fn changed(before: &BTreeMap<String, Tensor>, vs: &nn::VarStore) -> bool {
    let now = vs.variables();
    before
        .iter()
        .any(|(k, v)| (v - &now[k]).abs().max().double_value(&[]) > 0.0)
}

#[test]
fn rewards_are_base_minus_the_current_prediction_loss() {
    let _serial = serial();
    // Logits (0, ln 3) for label 1: p = 3/4, cross-entropy ln(4/3).
    let logits = Tensor::from_slice(&[0.0f32, 3f32.ln()]).view([1, 1, 2]);
    let targets = BatchTargets::Class(Tensor::from_slice(&[1i64]).view([1, 1]));
    let loss = prediction_loss(&logits, &targets, 1.0);
    assert!((loss.double_value(&[0, 0]) - (4.0f64 / 3.0).ln()).abs() < 1e-6);
    let normalized = prediction_loss(&logits, &targets, 2f64.ln());
    assert!((normalized.double_value(&[0, 0]) - (4.0f64 / 3.0).ln() / 2f64.ln()).abs() < 1e-6);
    let base = Tensor::from_slice(&[-0.002f32]).view([1, 1]);
    let r = recompute_rewards(&base, &loss.set_requires_grad(true));
    assert!((r.double_value(&[0, 0]) - (-0.002 - (4.0f64 / 3.0).ln())).abs() < 1e-6);
    assert!(!r.requires_grad(), "the reward is stop-gradient");
    // Regression: mean squared error over the values.
    let pred = Tensor::from_slice(&[1.0f32, 2.0]).view([1, 1, 2]);
    let values = BatchTargets::Values(Tensor::from_slice(&[0.0f32, 0.0]).view([1, 1, 2]));
    assert!((prediction_loss(&pred, &values, 1.0).double_value(&[0, 0]) - 2.5).abs() < 1e-6);
}

#[test]
fn crossq_joint_pass_shares_batch_statistics() {
    let _serial = serial();
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let mut critic = TwinCritic::new(&vs.root(), 4, 2, CriticNormConfig::batch_norm());
    let opts = (Kind::Float, Device::Cpu);
    let (s, a) = (Tensor::randn([6, 4], opts), Tensor::randn([6, 2], opts));
    let (s2, a2) = (
        Tensor::randn([6, 4], opts) + 3.0,
        Tensor::randn([6, 2], opts),
    );
    // Two more critics with the same parameters and statistics: one for a single pass over the
    // concatenation, one for two separate passes.
    let copy_of = |vs: &nn::VarStore| {
        let mut other = nn::VarStore::new(Device::Cpu);
        let critic = TwinCritic::new(&other.root(), 4, 2, CriticNormConfig::batch_norm());
        other.copy(vs).expect("same layout");
        (other, critic)
    };
    let (_vs_joint, mut one_pass) = copy_of(&vs);
    let (_vs_separate, mut two_passes) = copy_of(&vs);
    let joint = joint_q(&CriticPair::new(false), &mut critic, (&s, &a), (&s2, &a2));
    let q = Tensor::stack(&joint.passes.each_ref().map(|p| p.q.shallow_clone()), 0);
    let (q_now, q_next) = (q.narrow(1, 0, 6), q.narrow(1, 6, 6));
    assert_eq!((q_now.size(), q_next.size()), (vec![2, 6], vec![2, 6]));
    assert!(q_now.requires_grad());
    let max_diff = |x: &Tensor, y: &Tensor| (x - y).abs().max().double_value(&[]);
    // Exactly one train-mode pass over the concatenation of (s, a) and (s', a') ...
    let joint = one_pass.forward(
        &Tensor::cat(&[&s, &s2], 0),
        &Tensor::cat(&[&a, &a2], 0),
        true,
    );
    assert!(max_diff(&q_now, &joint.narrow(1, 0, 6)) < 1e-6);
    assert!(max_diff(&q_next, &joint.narrow(1, 6, 6)) < 1e-6);
    // ... which two separate passes are not: batch normalisation saw both halves.
    let separate_now = two_passes.forward(&s, &a, true);
    let separate_next = two_passes.forward(&s2, &a2, true);
    assert!(max_diff(&q_now, &separate_now) > 1e-3);
    assert!(max_diff(&q_next, &separate_next) > 1e-3);
}

#[test]
fn gradients_reach_the_backbone_from_both_losses() {
    let _serial = serial();
    for algorithm in [Algorithm::CrossQ, Algorithm::Sac] {
        let norm = match algorithm {
            Algorithm::CrossQ => RenormConfig::batch_norm(),
            _ => RenormConfig::batch_renorm(),
        };
        let mut cfg = config(algorithm);
        cfg.policy_delay = 1000; // critic only at first
        let mut agent = Agent::new(spec(norm), cfg, Device::Cpu, 1);
        let b = batch(0);
        let backbone = snapshot(&agent.vs, "backbone");
        let heads = snapshot(&agent.vs, "predictor");
        let critic = snapshot(&agent.vs, "critic");
        agent.update(&b, 0.0);
        assert!(
            changed(&backbone, &agent.vs),
            "{algorithm:?}: critic loss moves the backbone"
        );
        assert!(changed(&critic, &agent.vs));
        assert!(
            !changed(&heads, &agent.vs),
            "the critic step leaves the predictor alone"
        );

        let mut cfg = config(algorithm);
        cfg.policy_delay = 1;
        cfg.lr_critic = 0.0;
        let mut agent = Agent::new(spec(norm), cfg, Device::Cpu, 1);
        agent.update(&b, 0.0); // critic step with lr 0 (changes only statistics), then actor step
        let backbone = snapshot(&agent.vs, "backbone");
        let heads = snapshot(&agent.vs, "predictor");
        let critic_weights: BTreeMap<_, _> = snapshot(&agent.vs, "critic")
            .into_iter()
            .filter(|(k, _)| !k.contains("running") && !k.contains("steps"))
            .collect();
        agent.update(&b, 0.0);
        assert!(
            changed(&backbone, &agent.vs),
            "{algorithm:?}: actor + prediction loss move it"
        );
        assert!(
            changed(&heads, &agent.vs),
            "the prediction loss trains the predictor"
        );
        assert!(
            !changed(&critic_weights, &agent.vs),
            "the actor step leaves the critic alone"
        );
        // Nor does its backward compute the critics' weight gradients (only dQ/da): the last
        // step was the actor's, after every gradient was zeroed.
        let critic_grad: f64 = agent
            .vs
            .variables()
            .iter()
            .filter(|(k, t)| k.starts_with("critic.") && t.requires_grad())
            .map(|(_, t)| t.grad().abs().sum(Kind::Float).double_value(&[]))
            .sum();
        assert_eq!(critic_grad, 0.0, "{algorithm:?}: critic weight gradients");
        let actor_grad: f64 = agent
            .vs
            .variables()
            .iter()
            .filter(|(k, _)| k.starts_with("actor."))
            .map(|(_, t)| t.grad().abs().sum(Kind::Float).double_value(&[]))
            .sum();
        assert!(actor_grad > 0.0, "{algorithm:?}: the actor head's gradient");
    }
}

#[test]
fn critics_on_two_threads_give_the_same_updates() {
    let _serial = serial();
    // One libtorch thread here, as the pool's threads run and as `tap train`'s update thread.
    tch::set_num_threads(1);
    for algorithm in [Algorithm::CrossQ, Algorithm::Sac] {
        let norm = match algorithm {
            Algorithm::CrossQ => RenormConfig::batch_norm(),
            _ => RenormConfig::batch_renorm(),
        };
        let agent_with = |parallel_critics| {
            let cfg = AgentConfig {
                parallel_critics,
                ..config(algorithm)
            };
            Agent::new(spec(norm), cfg, Device::Cpu, 5)
        };
        let (mut here, mut threads) = (agent_with(false), agent_with(true));
        let before = snapshot(&here.vs, "");
        for update in 0..4 {
            let b = batch(update);
            for agent in [&mut here, &mut threads] {
                tch::manual_seed(100 + update as i64);
                agent.update(&b, 0.0);
            }
        }
        assert!(
            changed(&before, &here.vs),
            "{algorithm:?}: the updates move"
        );
        // Bit for bit: each critic's pass is the same sequence of one-thread kernels on either
        // thread (a gap as small as a reduction's order would show: AdamW turns a sign flip
        // of a near-zero gradient into a whole step).
        let (a, b) = (here.vs.variables(), threads.vs.variables());
        assert_eq!(a.len(), b.len());
        for (name, value) in &a {
            let gap = (value - &b[name]).abs().max().double_value(&[]);
            assert_eq!(gap, 0.0, "{algorithm:?} {name}");
        }
    }
}

/// Every trainable backbone and encoder gradient of `vs`, by name.
fn backbone_grads(vs: &nn::VarStore) -> BTreeMap<String, Tensor> {
    vs.variables()
        .into_iter()
        .filter(|(k, t)| {
            (k.starts_with("backbone") || k.starts_with("encoder")) && t.requires_grad()
        })
        .map(|(k, t)| (k, t.grad().copy()))
        .collect()
}

/// Features and backbone gradients of `halves` for the loss `sum(h * w)`.
fn halves_pass(
    halves: &BackboneHalves,
    net: &tap_net::nn::network::TapNetwork,
    vs: &nn::VarStore,
    fields: &[Tensor],
    train: bool,
) -> (Tensor, BTreeMap<String, Tensor>) {
    for (_, t) in vs.variables() {
        if t.requires_grad() && t.grad().defined() {
            let _ = t.grad().zero_();
        }
    }
    let features = halves.features(net, fields, train);
    let h = features.joint();
    let w = Tensor::linspace(-1.0, 1.0, h.numel() as i64, (Kind::Float, Device::Cpu))
        .view(h.size().as_slice());
    (&h * w).sum(Kind::Float).backward();
    halves.backward(net, features);
    (h.detach().copy(), backbone_grads(vs))
}

#[test]
fn the_backbone_in_halves_gives_the_whole_batchs_features_and_gradients() {
    let _serial = serial();
    tch::set_num_threads(1);
    let mut with_dropout = spec(RenormConfig::batch_norm());
    with_dropout.transformer.dropout = 0.2;
    tch::manual_seed(2);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = tap_net::nn::network::TapNetwork::new(&vs, with_dropout);
    let fields = batch(0).fields;
    let whole = BackboneHalves::new(SecondThread::new(false), false);
    let here = BackboneHalves::new(SecondThread::new(false), true);
    let threads = BackboneHalves::new(SecondThread::new(true), true);
    // Without dropout (eval mode) the halves give one pass's numbers, up to the order of the
    // weight gradients' sums.
    let (h, grads) = halves_pass(&whole, &net, &vs, &fields, false);
    for halves in [&here, &threads] {
        let (h2, grads2) = halves_pass(halves, &net, &vs, &fields, false);
        assert_eq!(h.size(), h2.size());
        assert!((&h - &h2).abs().max().double_value(&[]) < 1e-5);
        assert_eq!(grads.len(), grads2.len());
        for (name, g) in &grads {
            let scale = 1.0 + g.abs().max().double_value(&[]);
            let gap = (g - &grads2[name]).abs().max().double_value(&[]);
            assert!(gap < 1e-4 * scale, "{name}: {gap}");
        }
        assert!(grads2
            .values()
            .any(|g| g.abs().sum(Kind::Float).double_value(&[]) > 0.0));
    }
    // With dropout, the halves on two threads give what both halves on this thread give, bit
    // for bit: the masks come from the seeds drawn here, not from whichever half asks first.
    for _ in 0..3 {
        tch::manual_seed(9);
        let (h_here, grads_here) = halves_pass(&here, &net, &vs, &fields, true);
        tch::manual_seed(9);
        let (h_threads, grads_threads) = halves_pass(&threads, &net, &vs, &fields, true);
        assert_eq!((&h_here - &h_threads).abs().max().double_value(&[]), 0.0);
        for (name, g) in &grads_here {
            let gap = (g - &grads_threads[name]).abs().max().double_value(&[]);
            assert_eq!(gap, 0.0, "{name}");
        }
        // And the masks are dropout's: they differ from eval mode's features.
        assert!((&h_here - &h).abs().max().double_value(&[]) > 1e-3);
    }
}

/// The training passes by hand (`agent.vit_by_hand`, `agent.backbone_by_hand`), each alone and
/// both, give autograd's features and encoder and backbone gradients, for the whole batch, its
/// halves on one thread and on two, with dropout in the ViT and the transformer (the same
/// masks, from the same seeds).
#[test]
fn the_passes_by_hand_give_autograds_features_and_gradients() {
    let _serial = serial();
    tch::set_num_threads(1);
    let mut tactile = spec(RenormConfig::batch_norm());
    tactile.fields = vec![
        ObsField {
            name: "sensor_img".into(),
            shape: vec![32, 32, 3],
            is_u8: true,
        },
        ObsField {
            name: "time_step".into(),
            shape: vec![1],
            is_u8: false,
        },
    ];
    tactile.transformer.dropout = 0.2;
    // Eight heads, the shipped layout: the transformer's pass by hand is written for them.
    tactile.transformer.heads = 8;
    tactile.transformer.final_layer_norm = false;
    tch::manual_seed(4);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = tap_net::nn::network::TapNetwork::new(&vs, tactile);
    let (b, t) = (4, 7);
    let fields = [
        Tensor::randint(256, [b, t, 32, 32, 3], (Kind::Uint8, Device::Cpu)),
        Tensor::rand([b, t, 1], (Kind::Float, Device::Cpu)),
    ];
    let placements = [(false, false), (true, false), (true, true)];
    let passes = [(true, false), (false, true), (true, true)]
        .map(|(vit, backbone)| ByHand { vit, backbone });
    for (split, two_threads) in placements {
        let halves_with =
            |by_hand| BackboneHalves::new(SecondThread::new(two_threads), split).by_hand(by_hand);
        let autograd = halves_with(ByHand::NONE);
        for (pass, train) in passes.into_iter().flat_map(|p| [(p, false), (p, true)]) {
            let by_hand = halves_with(pass);
            tch::manual_seed(9);
            let (h, grads) = halves_pass(&autograd, &net, &vs, &fields, train);
            tch::manual_seed(9);
            let (h2, grads2) = halves_pass(&by_hand, &net, &vs, &fields, train);
            let at = format!("{pass:?}, split {split}, two threads {two_threads}, train {train}");
            let gap = (&h - &h2).abs().max().double_value(&[]);
            let scale = h.abs().max().double_value(&[]);
            assert!(
                gap < 1e-5 * scale,
                "{at}: features differ by {gap} of {scale}"
            );
            let target = by_hand.features_no_grad(&net, &fields, train);
            assert!(
                !target.requires_grad(),
                "{at}: a target pass makes no graph"
            );
            assert_eq!(grads.len(), grads2.len());
            let encoder = grads.keys().filter(|k| k.starts_with("encoder")).count();
            assert!(encoder > 40, "{at}: {encoder} encoder gradients");
            let backbone = grads.keys().filter(|k| k.starts_with("backbone")).count();
            assert!(backbone >= 14, "{at}: {backbone} backbone gradients");
            for (name, g) in &grads {
                let scale = g.abs().max().double_value(&[]);
                assert!(scale > 0.0, "{at}: {name} got no gradient");
                let gap = (g - &grads2[name]).abs().max().double_value(&[]);
                assert!(
                    gap < 1e-4 * scale,
                    "{at}: {name} differs by {gap} of {scale}"
                );
            }
        }
    }
}

#[test]
fn the_backbone_in_halves_updates_the_same_from_run_to_run() {
    let _serial = serial();
    tch::set_num_threads(1);
    for algorithm in [Algorithm::CrossQ, Algorithm::Sac, Algorithm::Rnd] {
        let norm = match algorithm {
            Algorithm::Sac => RenormConfig::batch_renorm(),
            _ => RenormConfig::batch_norm(),
        };
        let mut with_dropout = spec(norm);
        with_dropout.transformer.dropout = 0.2;
        let agent_with = |parallel_critics| {
            let cfg = AgentConfig {
                parallel_critics,
                parallel_backbone: true,
                ..config(algorithm)
            };
            Agent::new(with_dropout.clone(), cfg, Device::Cpu, 5)
        };
        // The halves on the second thread with the critics one after the other, and twice with
        // critic 1 on that thread too: whichever thread finishes first, the same numbers.
        let (mut one, mut two, mut three) = (agent_with(false), agent_with(true), agent_with(true));
        let before = snapshot(&one.vs, "backbone");
        for update in 0..3 {
            let b = batch(update);
            for agent in [&mut one, &mut two, &mut three] {
                tch::manual_seed(100 + update as i64);
                agent.update(&b, 0.0);
            }
        }
        assert!(
            changed(&before, &one.vs),
            "{algorithm:?}: the backbone learns through its halves"
        );
        let a = one.vs.variables();
        for other in [&two, &three] {
            let b = other.vs.variables();
            for (name, value) in &a {
                let gap = (value - &b[name]).abs().max().double_value(&[]);
                assert_eq!(gap, 0.0, "{algorithm:?} {name}");
            }
        }
    }
}

#[test]
fn the_policy_term_reaches_the_backbone_only_when_configured_to() {
    let _serial = serial();
    for algorithm in [Algorithm::CrossQ, Algorithm::Sac] {
        let norm = match algorithm {
            Algorithm::CrossQ => RenormConfig::batch_norm(),
            _ => RenormConfig::batch_renorm(),
        };
        for to_backbone in [false, true] {
            let mut cfg = config(algorithm);
            cfg.policy_delay = 1;
            cfg.lr_critic = 0.0;
            cfg.prediction_loss_weight = 0.0; // the actor step's loss is the policy term alone
            cfg.adamw.weight_decay = 0.0;
            cfg.policy_gradient_to_backbone = to_backbone;
            let mut agent = Agent::new(spec(norm), cfg, Device::Cpu, 1);
            let b = batch(0);
            let backbone = snapshot(&agent.vs, "backbone");
            let actor = snapshot(&agent.vs, "actor");
            agent.update(&b, 0.0);
            assert_eq!(
                changed(&backbone, &agent.vs),
                to_backbone,
                "{algorithm:?}: the policy term reached the backbone: {}, configured {to_backbone}",
                !to_backbone
            );
            assert!(
                changed(&actor, &agent.vs),
                "{algorithm:?}: the actor head learns"
            );
        }
    }
}

#[test]
fn checkpoints_restore_identical_outputs_and_updates() {
    let _serial = serial();
    let mut a = Agent::new(
        spec(RenormConfig::batch_renorm()),
        config(Algorithm::Sac),
        Device::Cpu,
        3,
    );
    for i in 0..3 {
        a.update(&batch(i), 0.1);
    }
    let state: Vec<(String, Tensor)> = a.state().into_iter().map(|(k, v)| (k, v.copy())).collect();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("agent.ot");
    Tensor::save_multi(&state, &file).unwrap();
    let loaded = Tensor::load_multi(&file).unwrap();
    let mut b = Agent::new(
        spec(RenormConfig::batch_renorm()),
        config(Algorithm::Sac),
        Device::Cpu,
        99,
    );
    b.load_state(loaded).unwrap();
    assert_eq!(b.updates(), 3);
    assert_eq!(a.alpha(), b.alpha());
    let probe = batch(7);
    let fa = a.net.features(&probe.fields, false);
    let fb = b.net.features(&probe.fields, false);
    assert_eq!((&fa - &fb).abs().max().double_value(&[]), 0.0);
    // The next update, from the same random state, is identical too.
    tch::manual_seed(5);
    let ma = a.update(&probe, 0.2);
    tch::manual_seed(5);
    let mb = b.update(&probe, 0.2);
    assert_eq!(ma, mb);
    let fa = a.net.features(&probe.fields, false);
    let fb = b.net.features(&probe.fields, false);
    assert_eq!((fa - fb).abs().max().double_value(&[]), 0.0);
}

/// A fresh SAC agent for the checkpoint tests, the same one each call.
fn checkpointed_agent() -> Agent {
    Agent::new(
        spec(RenormConfig::batch_renorm()),
        config(Algorithm::Sac),
        Device::Cpu,
        3,
    )
}

/// [`checkpointed_agent`] after `updates` updates, its checkpoint saved with `progress` in a
/// fresh run folder (kept alive by the returned directory).
fn saved_checkpoint(
    updates: u64,
    progress: &tap_learner::checkpoint::Progress,
) -> (tempfile::TempDir, tap_proto::RunDir, Agent) {
    let dir = tempfile::tempdir().unwrap();
    let run = tap_proto::RunDir::new(dir.path());
    let mut agent = checkpointed_agent();
    for i in 0..updates {
        agent.update(&batch(i), 0.1);
    }
    tap_learner::checkpoint::save_checkpoint(&run, &agent, progress).unwrap();
    (dir, run, agent)
}

#[test]
fn a_checkpoint_write_that_fails_leaves_the_previous_one_loadable() {
    use tap_learner::checkpoint::{load_checkpoint, save_checkpoint, Progress};
    let _serial = serial();
    let first = Progress {
        env_steps: 100,
        weights_version: 3,
    };
    let (_dir, run, mut a) = saved_checkpoint(2, &first);
    let saved = std::fs::read(run.checkpoint_tensors()).unwrap();
    a.update(&batch(2), 0.1);
    let later = Progress {
        env_steps: 200,
        weights_version: 4,
    };
    // Each file's write fails as on a full disk (`/dev/full` stands for it).
    let mut counters_tmp = run.progress().into_os_string();
    counters_tmp.push(".tmp");
    for tmp in [run.checkpoint_tensors_partial(), counters_tmp.into()] {
        std::os::unix::fs::symlink("/dev/full", &tmp).unwrap();
        assert!(
            save_checkpoint(&run, &a, &later).is_err(),
            "{}",
            tmp.display()
        );
        assert!(
            !tmp.exists(),
            "the failed write is cleaned up: {}",
            tmp.display()
        );
        assert_eq!(std::fs::read(run.checkpoint_tensors()).unwrap(), saved);
        let mut b = checkpointed_agent();
        let progress = load_checkpoint(&run, &mut b)
            .unwrap()
            .expect("a checkpoint");
        assert_eq!((progress.env_steps, progress.weights_version), (100, 3));
        assert_eq!(b.updates(), 2, "the previous checkpoint, whole");
    }
    save_checkpoint(&run, &a, &later).unwrap();
    let mut b = checkpointed_agent();
    let progress = load_checkpoint(&run, &mut b)
        .unwrap()
        .expect("a checkpoint");
    assert_eq!((progress.env_steps, b.updates()), (200, 3));
}

#[test]
fn a_damaged_checkpoint_is_refused_never_loaded_with_other_values() {
    use tap_learner::checkpoint::{load_checkpoint, Progress};
    let _serial = serial();
    let progress = Progress {
        env_steps: 100,
        weights_version: 1,
    };
    let (_dir, run, a) = saved_checkpoint(1, &progress);
    let good = std::fs::read(run.checkpoint_tensors()).unwrap();
    let saved: BTreeMap<String, Tensor> = a.state().into_iter().collect();
    // 40 cuts, and 260 copies with one byte overwritten (an LCG picks where and what).
    let mut copies: Vec<(String, Vec<u8>)> = (0..40)
        .map(|k| {
            (
                format!("cut at {k}/40"),
                good[..good.len() * k / 40].to_vec(),
            )
        })
        .collect();
    let mut state = 12_345u64;
    for _ in 0..260 {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        let (at, value) = ((state >> 33) as usize % good.len(), (state >> 20) as u8);
        let mut bytes = good.clone();
        if bytes[at] == value {
            continue;
        }
        bytes[at] = value;
        copies.push((format!("byte {at} set to {value}"), bytes));
    }
    let mut refused = 0;
    for (what, bytes) in &copies {
        std::fs::write(run.checkpoint_tensors(), bytes).unwrap();
        let mut b = checkpointed_agent();
        match load_checkpoint(&run, &mut b) {
            Err(e) => {
                assert!(e.to_string().contains("agent.ot"), "{what}: {e}");
                refused += 1;
            }
            Ok(_) => {
                // What loads is the checkpoint as saved: a byte the tensors never read.
                for (name, tensor) in b.state() {
                    assert!(tensor.equal(&saved[&name]), "{what}: {name} loaded changed");
                }
            }
        }
    }
    assert!(
        refused > copies.len() / 2,
        "{refused} of {} refused",
        copies.len()
    );
    // The undamaged file loads whole.
    std::fs::write(run.checkpoint_tensors(), &good).unwrap();
    let mut b = checkpointed_agent();
    load_checkpoint(&run, &mut b)
        .unwrap()
        .expect("the undamaged checkpoint");
    assert_eq!(b.updates(), a.updates());
}

#[test]
fn rnd_trains_perception_alone() {
    // The official `random_act`: no critic update, actor-loss coefficient 0, so only the
    // prediction loss trains (encoder, backbone, predictor), through the actor optimiser.
    let _serial = serial();
    let mut cfg = config(Algorithm::Rnd);
    cfg.adamw.weight_decay = 0.0; // so a parameter without gradient stays exactly where it is
    let mut agent = Agent::new(spec(RenormConfig::batch_renorm()), cfg, Device::Cpu, 5);
    let critic = snapshot(&agent.vs, "critic");
    let actor = snapshot(&agent.vs, "actor");
    let backbone = snapshot(&agent.vs, "backbone");
    let predictor = snapshot(&agent.vs, "predictor");
    let alpha = agent.alpha();
    let first = agent.update(&batch(0), 0.0);
    assert!(!first.contains_key("losses/critic"), "{first:?}");
    assert!(!first.contains_key("losses/actor"), "{first:?}");
    let mut last = BTreeMap::new();
    for i in 0..150 {
        last = agent.update(&batch(i % 10), 0.0);
    }
    assert_eq!(agent.updates(), 151);
    assert!(
        !changed(&critic, &agent.vs),
        "the critic (and its statistics) untouched"
    );
    assert!(!changed(&actor, &agent.vs), "no policy is trained");
    assert_eq!(agent.alpha(), alpha, "nor the temperature");
    assert!(changed(&backbone, &agent.vs) && changed(&predictor, &agent.vs));
    let (start, end) = (first["losses/prediction"], last["losses/prediction"]);
    assert!(
        end < start - 0.1 && end < 0.3,
        "the prediction loss falls: {start} -> {end}"
    );
    assert!(last["train/accuracy"] > 0.7, "{last:?}");
    assert!(last["train/above_chance"] > 0.7, "{last:?}");
}

/// The official LSTM experiments' critics: CrossQ with batch-normalised inputs and a LayerNorm
/// backbone, SAC with no normalisation, both with their optimisers clipping the gradient.
#[test]
fn critics_with_layer_norm_or_none_train_with_clipped_gradients() {
    let _serial = serial();
    for (algorithm, inputs, hidden, max_grad_norm) in [
        (
            Algorithm::CrossQ,
            CriticNorm::BatchNorm,
            CriticNorm::LayerNorm,
            0.1,
        ),
        (Algorithm::Sac, CriticNorm::None, CriticNorm::None, 41.0),
    ] {
        let mut cfg = config(algorithm);
        cfg.critic_norm = hidden;
        cfg.critic_input_norm = Some(inputs);
        cfg.max_grad_norm = Some(max_grad_norm);
        let norms = cfg.critic_norms();
        assert_eq!(norms.inputs, inputs.layer_config(cfg.renorm_warmup));
        assert_eq!(norms.hidden, hidden.layer_config(cfg.renorm_warmup));
        let mut agent = Agent::new(spec_with(norms), cfg, Device::Cpu, 6);
        let names: Vec<String> = agent.vs.variables().into_keys().collect();
        let has = |part: &str| {
            names
                .iter()
                .any(|n| n.starts_with("critic.q0.") && n.contains(part))
        };
        assert_eq!(
            has("norm1.running_mean"),
            hidden == CriticNorm::BatchNorm,
            "{names:?}"
        );
        assert_eq!(
            has("norm_state.running_mean"),
            inputs == CriticNorm::BatchNorm
        );
        assert_eq!(has("norm1.weight"), hidden == CriticNorm::LayerNorm);
        let critic = snapshot(&agent.vs, "critic");
        let first = agent.update(&batch(0), 0.0);
        let mut last = BTreeMap::new();
        for i in 0..150 {
            last = agent.update(&batch(i % 10), 0.0);
        }
        assert!(
            changed(&critic, &agent.vs),
            "{algorithm:?}: the critic trains"
        );
        for (name, value) in &last {
            assert!(value.is_finite(), "{algorithm:?}: {name} = {value}");
        }
        let (start, end) = (first["losses/prediction"], last["losses/prediction"]);
        assert!(end < start - 0.1, "{algorithm:?}: {start} -> {end}");
    }
}

#[test]
fn perception_learns_on_an_easy_task() {
    let _serial = serial();
    let mut agent = Agent::new(
        spec(RenormConfig::batch_norm()),
        config(Algorithm::CrossQ),
        Device::Cpu,
        4,
    );
    let first = agent.update(&batch(0), 0.0)["losses/prediction"];
    let mut last = BTreeMap::new();
    for i in 0..150 {
        last = agent.update(&batch(i % 10), 0.0);
    }
    // The untrained network's loss depends on its draw (flax-style init gives confident
    // logits now and then); what must hold is that training takes it well below chance.
    let end = last["losses/prediction"];
    assert!(end < first - 0.1, "the loss falls: {first} -> {end}");
    assert!(end < 0.3, "{first} -> {:?}", last);
    assert!(last["train/accuracy"] > 0.7, "{last:?}");
    assert!(last["train/above_chance"] > 0.7, "{last:?}");
}

/// A batch whose actions a fresh policy could have taken (PPO's data is its own policy's).
fn on_policy_batch(seed: u64) -> EpisodeBatch {
    let episodes: Vec<Episode> = (0..8)
        .map(|i| {
            let mut e = episode(seed * 8 + i, ((seed + i) % 2) as u32);
            e.actions.iter_mut().for_each(|a| *a *= 0.3);
            e
        })
        .collect();
    EpisodeBatch::from_episodes(&episodes, Device::Cpu).unwrap()
}

#[test]
fn ppo_trains_perception_value_and_policy_and_checkpoints() {
    let _serial = serial();
    let mut agent = Agent::new(
        spec(RenormConfig::batch_norm()),
        config(Algorithm::Ppo),
        Device::Cpu,
        11,
    );
    let value_before = snapshot(&agent.vs, "critic_value");
    let actor_before = snapshot(&agent.vs, "actor");
    assert!(!value_before.is_empty(), "a PPO agent has a value head");
    let first = agent.update(&on_policy_batch(0), 0.0);
    for k in [
        "losses/actor",
        "losses/value",
        "charts/approx_kl",
        "charts/grad_norm",
    ] {
        assert!(first[k].is_finite(), "{k}: {first:?}");
    }
    let mut last = BTreeMap::new();
    for i in 0..60 {
        last = agent.update(&on_policy_batch(i % 10), 0.0);
    }
    assert_eq!(agent.updates(), 61, "one update per PPO iteration");
    assert!(changed(&value_before, &agent.vs) && changed(&actor_before, &agent.vs));
    let (start, end) = (first["losses/prediction"], last["losses/prediction"]);
    assert!(
        end < start - 0.1 && end < 0.3,
        "the prediction loss falls: {start} -> {end}"
    );
    // Resuming gives the same next iteration.
    let state: Vec<(String, Tensor)> = agent
        .state()
        .into_iter()
        .map(|(k, v)| (k, v.copy()))
        .collect();
    assert!(state.iter().any(|(k, _)| k.starts_with("opt.ppo")));
    let mut restored = Agent::new(
        spec(RenormConfig::batch_norm()),
        config(Algorithm::Ppo),
        Device::Cpu,
        77,
    );
    restored.load_state(state).unwrap();
    tch::manual_seed(9);
    let a = agent.update(&on_policy_batch(3), 0.5);
    tch::manual_seed(9);
    let b = restored.update(&on_policy_batch(3), 0.5);
    assert_eq!(a, b);
}

/// HAM's network on the test episodes: the glimpse network (time as the "location"), an LSTM,
/// the clipped Gaussian location policy.
fn ham_spec() -> NetworkSpec {
    NetworkSpec {
        lstm: Some(LstmConfig {
            width: 32,
            embedding: vec![],
        }),
        glimpse: Some(GlimpseConfig {
            reading: 16,
            location: 8,
            location_fields: vec!["time_step".into()],
        }),
        policy: PolicyKind::ClippedGaussian,
        ..spec(RenormConfig::batch_norm())
    }
}

/// Episodes whose final prediction (the actor's) is right exactly when their actions are
/// positive, whatever the label: REINFORCE must move the location policy towards positive
/// actions.
fn ham_batch(seed: u64) -> EpisodeBatch {
    let episodes: Vec<Episode> = (0..8)
        .map(|i| {
            let label = ((seed + i) % 2) as u32;
            let rewarded = (i / 2) % 2 == 0;
            let mut e = episode(seed * 8 + i, label);
            let sign = if rewarded { 0.5 } else { -0.5 };
            e.actions.iter_mut().for_each(|a| *a = sign);
            e.raw_actions = e.actions.clone();
            let said = if rewarded { label } else { 1 - label };
            e.prediction_dim = 2;
            e.predictions = (0..e.steps)
                .flat_map(|_| if said == 1 { [0.0, 1.0] } else { [1.0, 0.0] })
                .collect();
            e
        })
        .collect();
    EpisodeBatch::from_episodes(&episodes, Device::Cpu).unwrap()
}

/// The REINFORCE term alone (no classifier loss): the location policy moves towards the actions
/// of the episodes whose final prediction was right, and the baseline learns.
#[test]
fn ham_reinforces_the_locations_of_right_final_predictions() {
    let _serial = serial();
    let seed: i64 = std::env::var("TAP_TEST_SEED").map_or(5, |s| s.parse().unwrap_or(5));
    let mut cfg = config(Algorithm::Ham);
    cfg.lr_actor = 0.005;
    cfg.ham.beta = 1.0;
    cfg.prediction_loss_weight = 0.0;
    let mut agent = Agent::new(ham_spec(), cfg, Device::Cpu, seed);
    assert!(agent
        .vs
        .variables()
        .keys()
        .any(|k| k.starts_with("encoder.glimpse")));
    let mean_action = |agent: &Agent| {
        let b = ham_batch(0);
        let h = agent.net.features(&b.fields, false).narrow(1, 0, b.steps());
        agent.net.policy(&h).0.mean(Kind::Float).double_value(&[])
    };
    let before = mean_action(&agent);
    let baseline_before = snapshot(&agent.vs, "critic_value");
    let first = agent.update(&ham_batch(0), 0.0);
    // Half the episodes end right: the mean final reward is 0.5.
    assert!(
        (first["train/final_correct"] - 0.5).abs() < 1e-6,
        "{first:?}"
    );
    for i in 0..100 {
        agent.update(&ham_batch(i % 4), 0.0);
    }
    let after = mean_action(&agent);
    assert!(
        after > before + 0.2,
        "the policy mean moves to rewarded actions: {before:.3} -> {after:.3}"
    );
    assert!(changed(&baseline_before, &agent.vs), "the baseline learns");
    assert_eq!(agent.updates(), 101);
}

/// The classifier's loss (and the baseline's) through Nesterov SGD: the classifier learns, and a
/// checkpoint resumes to the identical next step, momentum included. The REINFORCE term is off:
/// on these episodes, whose negative-advantage actions it pushes the mean away from without
/// bound, its gradient through the shared LSTM collapsed the classifier to ln 2 (a 50/50
/// prediction, HAM's failure in the paper) for 3 of 8 seeds at beta 0.4.
#[test]
fn ham_learns_to_classify_and_checkpoints() {
    let _serial = serial();
    let seed: i64 = std::env::var("TAP_TEST_SEED").map_or(5, |s| s.parse().unwrap_or(5));
    let mut cfg = config(Algorithm::Ham);
    cfg.lr_actor = 0.02;
    cfg.ham.beta = 0.0;
    let mut agent = Agent::new(ham_spec(), cfg.clone(), Device::Cpu, seed);
    let first = agent.update(&ham_batch(0), 0.0);
    let mut last = BTreeMap::new();
    for i in 0..80 {
        last = agent.update(&ham_batch(i % 4), 0.0);
    }
    let (start, end) = (first["losses/prediction"], last["losses/prediction"]);
    assert!(end < start - 0.1, "the classifier learns: {start} -> {end}");
    let state: Vec<(String, Tensor)> = agent
        .state()
        .into_iter()
        .map(|(k, v)| (k, v.copy()))
        .collect();
    assert!(state.iter().any(|(k, _)| k == "opt.ham.trace"));
    let mut restored = Agent::new(ham_spec(), cfg, Device::Cpu, 99);
    restored.load_state(state).unwrap();
    let a = agent.update(&ham_batch(1), 0.5);
    let b = restored.update(&ham_batch(1), 0.5);
    assert_eq!(a, b);
}

/// The FLOP count's phases differ by exactly the passes the table in `tap_learner::flops`
/// says each step makes.
#[test]
fn each_flop_phase_counts_the_passes_its_step_makes() {
    use tap_learner::flops::UpdateFlops;
    use tap_net::nn::flops::{total, ForwardGemms};
    let s = spec(RenormConfig::batch_norm());
    let with_delay = |algorithm| AgentConfig {
        policy_delay: 2,
        policy_updates: 2,
        ..config(algorithm)
    };
    let (b, t) = (8, 8);
    let g = ForwardGemms::of(&s, b, t + 1).expect("counted");
    let rows = (b * (t + 1)) as f64;
    let q_row = total(&g.critic_row);
    let crossq = UpdateFlops::of(&s, &with_delay(Algorithm::CrossQ), b, t).expect("counted");
    let critic = crossq.critic.expect("CrossQ has a critic step");
    // The joint pass scores twice the rows the actor step's critic does.
    assert!((critic.forward - crossq.actor.forward - q_row * rows).abs() < 1.0);
    // Critic step: everything it runs with gradients, twice; the actor step's critic only
    // passes its input gradient back.
    let pi = total(&g.policy);
    assert!((critic.backward - 2.0 * (critic.forward - pi)).abs() < 1.0);
    assert!((crossq.actor.backward - (2.0 * crossq.actor.forward - q_row * rows)).abs() < 1.0);
    assert_eq!(crossq.actor_steps_per_update, 1.0);
    assert_eq!(crossq.per_update(), critic.total() + crossq.actor.total());
    // TAP-RND: features and predictor only.
    let rnd = UpdateFlops::of(&s, &with_delay(Algorithm::Rnd), b, t).expect("counted");
    assert!(rnd.critic.is_none());
    let p = total(&g.predictor) * t as f64 / (t + 1) as f64;
    assert!((rnd.actor.forward - (g.features() + p)).abs() < 1.0);
    // SAC's critic step adds the target network's features and critic.
    let sac = UpdateFlops::of(&s, &with_delay(Algorithm::Sac), b, t).expect("counted");
    let sac_critic = sac.critic.expect("SAC has a critic step");
    assert!(sac_critic.forward > critic.forward + g.features() - q_row * rows);
    assert!(UpdateFlops::of(&s, &with_delay(Algorithm::Ppo), b, t).is_none());
}

/// The learner's update thread: every job on one OS thread, which keeps the libtorch thread
/// count it was given while every other thread keeps the process's; an update through it
/// trains.
// The guard serialises this test against the other tests of the binary, not against tasks of
// its own runtime, which never take it.
#[allow(clippy::await_holding_lock)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_update_thread_runs_every_job_on_one_thread_with_its_own_libtorch_threads() {
    use tap_learner::update_thread::UpdateThread;
    let _serial = serial();
    // The process's count, as a thread that has not run an operator yet takes it.
    let process = std::thread::spawn(tch::get_num_threads).join().unwrap();
    let own = process as usize + 1;
    let updates = UpdateThread::spawn(own, || {
        Agent::new(
            spec(RenormConfig::batch_renorm()),
            config(Algorithm::CrossQ),
            Device::Cpu,
            3,
        )
    })
    .unwrap();
    let on_thread = || (std::thread::current().id(), tch::get_num_threads());
    let (first, threads) = updates.run(move |_| on_thread()).await;
    assert_eq!(threads as usize, own);
    assert_ne!(first, std::thread::current().id());
    assert_eq!(
        std::thread::spawn(tch::get_num_threads).join().unwrap(),
        process,
        "a thread started after the update thread keeps the process's count"
    );
    let b = batch(1);
    let (metrics, n, second) = updates
        .run(move |agent| {
            let m = agent.update(&b, 0.5);
            (m, agent.updates(), std::thread::current().id())
        })
        .await;
    assert_eq!(second, first);
    assert_eq!(n, 1);
    assert!(metrics.values().all(|v| v.is_finite()), "{metrics:?}");
}

/// A job that panics raises its panic in the caller, and the thread goes on with the next job.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_on_the_update_thread_reaches_the_caller_and_the_thread_goes_on() {
    use tap_learner::update_thread::UpdateThread;
    let updates = std::sync::Arc::new(
        UpdateThread::spawn(0, || {
            Agent::new(
                spec(RenormConfig::batch_renorm()),
                config(Algorithm::Rnd),
                Device::Cpu,
                4,
            )
        })
        .unwrap(),
    );
    let u = updates.clone();
    let failed =
        tokio::spawn(async move { u.run(|_| -> u64 { panic!("a job's panic") }).await }).await;
    let panic = failed.expect_err("the job panicked").into_panic();
    assert_eq!(panic.downcast_ref::<&str>(), Some(&"a job's panic"));
    assert_eq!(updates.run(|agent| agent.updates()).await, 0);
}
