//! `tap bench perception`: how fast the network's perception (encoder, backbone, predictor)
//! learns a task by plain supervision.
//!
//! On CircleSquare it compares glimpses that reveal the shape (a scripted policy that knows
//! where the object is and moves onto one of its corners, where a square is filled and a circle
//! is not) with uniformly random glimpses; a third condition visits the corner and then leaves,
//! so the final prediction must come from the transformer's memory of earlier glimpses.
//!
//! On the tactile tasks (`--config` of one) it learns from uniformly random touches of the
//! training split and scores touches of the evaluation split; `--blank-images` zeroes the
//! tactile images, so what is left is what the sensor's positions alone tell.
//!
//! A diagnostic for the learning pipeline: if the informative episodes are not learned quickly,
//! the fault is in perception or its data path; if they are, a slow RL run is about exploration.

use crate::error::{AnalysisError, Result};
use crate::random_episodes;
use clap::Args;
use rand::Rng;
use rand_pcg::Pcg64;
use tap_actor::env::circle_square::{CircleSquare, CircleSquareEpisode, DATASET_SIZE};
use tap_actor::env::{EnvEvent, Environment, Observation, Split, Target};
use tap_actor::recorder::EpisodeRecorder;
use tap_learner::agent::prediction_loss;
use tap_learner::batch::{BatchTargets, EpisodeBatch};
use tap_learner::flat::FlatParams;
use tap_learner::optim::{AdamW, AdamWConfig};
use tap_net::nn::network::TapNetwork;
use tap_proto::Episode;
use tch::{nn, Kind};

/// Arguments of `tap bench perception`.
#[derive(Args, Debug)]
pub struct PerceptionBenchArgs {
    /// The configuration whose task, network and agent are used.
    #[arg(long, default_value = "configs/circle_square_crossq.toml")]
    config: std::path::PathBuf,
    /// Tactile tasks: zero the tactile images (the ViT's input), keeping the positions.
    #[arg(long)]
    blank_images: bool,
    /// Training episodes per condition.
    #[arg(long, default_value_t = 4000)]
    episodes: usize,
    /// Supervised updates (batches of 8 episodes).
    #[arg(long, default_value_t = 2000)]
    updates: usize,
    /// Report every this many updates.
    #[arg(long, default_value_t = 250)]
    every: usize,
    /// Only the random-action condition (the slow one).
    #[arg(long)]
    random_only: bool,
    /// Only the straight-sweep condition.
    #[arg(long, conflicts_with = "random_only")]
    sweep_only: bool,
    /// Learning rate of the supervised AdamW.
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    /// Train with the full learner update (`Agent::update`: critic, actor, temperature and the
    /// prediction loss, as in training) instead of plain supervision of the predictor.
    #[arg(long)]
    agent: bool,
    /// Diagnostic input scaling: glimpse values x become (x - 0.9) * GAIN.
    #[arg(long)]
    glimpse_gain: Option<f64>,
    /// Override a field of the configuration (the network's sizes, dropout, learning rates).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

/// What the scripted episodes show.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Glimpses {
    /// Move onto the object's corner and stay.
    Corner,
    /// Start on the corner for 8 steps, then leave for the far side of the image: the final
    /// prediction needs the transformer's memory of earlier steps.
    CornerThenAway,
    /// Uniformly random actions.
    Random,
    /// One uniformly random direction per episode, every step at full length: the sensor
    /// sweeps a straight line (bouncing off nothing: positions clip at the border), the way a
    /// near-deterministic initial policy moves.
    Sweep,
}

/// The scripted glimpse path: towards the object's (+3, +3) px corner, where the square is
/// filled and the circle (radius 4) is not; with `away`, towards the image corner farthest
/// from the object instead.
fn oracle_action(episode: &CircleSquareEpisode, position: [f64; 2], away: bool) -> [f32; 2] {
    // Glimpse position p maps to pixel 13.5 + 11.5 p (x: column, y: row).
    let centre = [f64::from(episode.col), f64::from(episode.row)];
    let target = if away {
        centre.map(|c| if c > 13.5 { -1.0 } else { 1.0 })
    } else {
        [
            (centre[0] + 3.0 - 13.5) / 11.5,
            (centre[1] + 3.0 - 13.5) / 11.5,
        ]
    };
    let d = [
        (target[0] - position[0]) / 0.2,
        (target[1] - position[1]) / 0.2,
    ];
    let n = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1.0);
    [(d[0] / n) as f32, (d[1] / n) as f32]
}

fn episodes(n: usize, kind: Glimpses, rng: &mut Pcg64) -> Vec<Episode> {
    let mut env = CircleSquare::new();
    let spec = env.spec().clone();
    let mut obs = Observation::zeros(&spec);
    let mut recorder = EpisodeRecorder::new(&spec, "perception", 0);
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let i = rng.gen_range(0..DATASET_SIZE);
        let mut start = [rng.gen_range(-1.0..=1.0), rng.gen_range(-1.0..=1.0)];
        if kind == Glimpses::CornerThenAway {
            // Start on the corner, so it is in view for the first 8 steps.
            let probe = CircleSquareEpisode::from_index(i, [0.0, 0.0]);
            let corner = |c: u32| ((f64::from(c) + 3.0 - 13.5) / 11.5).clamp(-1.0, 1.0);
            start = [corner(probe.col), corner(probe.row)];
        }
        // Drawn only for sweeps, so the other conditions keep their random streams.
        let angle: f64 = if kind == Glimpses::Sweep {
            rng.gen_range(0.0..std::f64::consts::TAU)
        } else {
            0.0
        };
        let ep = CircleSquareEpisode::from_index(i, start);
        let Ok(json) = serde_json::to_value(ep) else {
            continue;
        };
        if env.reset_to(&json, &mut obs).is_err() {
            continue;
        }
        recorder.record(&EnvEvent::Reset, &[], &[], 0, &obs, 0);
        for t in 0.. {
            let action = match kind {
                Glimpses::Corner => oracle_action(&ep, env.position(), false),
                Glimpses::CornerThenAway => oracle_action(&ep, env.position(), t >= 8),
                Glimpses::Random => [rng.gen_range(-1.0..=1.0), rng.gen_range(-1.0..=1.0)],
                Glimpses::Sweep => [angle.cos() as f32, angle.sin() as f32],
            };
            let mut target = Target::Class(0);
            let result = env.step(rng, &action, &mut obs, &mut target);
            let event = EnvEvent::Transition { result, target };
            if let Some(e) = recorder.record(&event, &action, &[], 0, &obs, out.len() as u64) {
                out.push(e);
                break;
            }
        }
    }
    out
}

/// A batch of 8 episodes drawn uniformly (with replacement) from `train`.
fn random_batch(train: &[Episode], rng: &mut Pcg64, device: tch::Device) -> Result<EpisodeBatch> {
    let picks: Vec<Episode> = (0..8)
        .map(|_| train[rng.gen_range(0..train.len())].clone())
        .collect();
    Ok(EpisodeBatch::from_episodes(&picks, device)?)
}

/// `(average accuracy, final-step accuracy)` of the network on `batch`.
fn accuracy(net: &TapNetwork, batch: &EpisodeBatch) -> (f64, f64) {
    let BatchTargets::Class(labels) = &batch.targets else {
        return (0.0, 0.0);
    };
    tch::no_grad(|| {
        let t = batch.steps();
        let h = net.features(&batch.fields, false).narrow(1, 0, t);
        let correct = net
            .predict(&h)
            .argmax(-1, false)
            .eq_tensor(labels)
            .to_kind(Kind::Float);
        (
            correct.mean(Kind::Float).double_value(&[]),
            correct.select(1, t - 1).mean(Kind::Float).double_value(&[]),
        )
    })
}

/// One condition's data: its name, the training episodes and the held-out ones.
struct Condition {
    name: String,
    train: Vec<Episode>,
    held_out: Vec<Episode>,
}

/// The CircleSquare conditions the arguments ask for.
fn circle_square_conditions(args: &PerceptionBenchArgs) -> Vec<Condition> {
    let kinds = if args.random_only {
        vec![Glimpses::Random]
    } else if args.sweep_only {
        vec![Glimpses::Sweep]
    } else {
        vec![
            Glimpses::Corner,
            Glimpses::CornerThenAway,
            Glimpses::Random,
            Glimpses::Sweep,
        ]
    };
    kinds
        .into_iter()
        .map(|kind| {
            let mut rng = Pcg64::new(11, 3);
            let train = episodes(args.episodes, kind, &mut rng);
            let held_out = episodes(512, kind, &mut rng);
            let name = match kind {
                Glimpses::Corner => "scripted: onto the object's corner",
                Glimpses::CornerThenAway => {
                    "scripted: start on the corner for 8 steps, then far away"
                }
                Glimpses::Random => "random actions",
                Glimpses::Sweep => "straight sweeps: one random direction per episode, full steps",
            };
            Condition {
                name: name.to_string(),
                train,
                held_out,
            }
        })
        .collect()
}

/// Zeroes every image field of `batch` (the fields the ViT reads).
fn blank_images(batch: &mut EpisodeBatch, spec: &tap_net::nn::network::NetworkSpec) {
    for (field, x) in spec.fields.iter().zip(batch.fields.iter_mut()) {
        if field.is_image() {
            *x = x.zeros_like();
        }
    }
}

/// `tap bench perception`: supervised learning curves of each condition.
pub fn run(args: PerceptionBenchArgs) -> Result<()> {
    let config = tap_run::config::TrainConfig::load(&args.config, &args.set)?;
    let task = config.task.id.clone();
    let (env_spec, conditions) = if task == "circle-square" {
        if args.blank_images {
            return Err(AnalysisError::Usage(
                "--blank-images: CircleSquare has no tactile images".into(),
            ));
        }
        (
            CircleSquare::new().spec().clone(),
            circle_square_conditions(&args),
        )
    } else {
        tracing::info!(
            task,
            episodes = args.episodes,
            "recording random-touch episodes"
        );
        let (spec, train) = random_episodes::collect(&task, Split::Train, args.episodes, 11)?;
        let (_, held_out) = random_episodes::collect(&task, Split::Eval, 512, 12)?;
        let name = if args.blank_images {
            "random touches, images zeroed (positions only)"
        } else {
            "random touches"
        };
        let conditions = vec![Condition {
            name: name.to_string(),
            train,
            held_out,
        }];
        (spec, conditions)
    };
    let spec = tap_run::spec::network_spec(&config, &env_spec);
    let agent_config = tap_learner::agent::AgentConfig {
        blind_guess_loss: env_spec.prediction.blind_guess_loss(),
        ..config.agent.clone()
    };
    let device = tch::Device::Cpu;
    let prepare = |batch: &mut EpisodeBatch| {
        if let Some(gain) = args.glimpse_gain {
            batch.fields[0] = (&batch.fields[0] - 0.9) * gain;
        }
        if args.blank_images {
            blank_images(batch, &spec);
        }
    };
    for Condition {
        name,
        train,
        held_out,
    } in conditions
    {
        let mut rng = Pcg64::new(11, 4);
        let mut test = EpisodeBatch::from_episodes(&held_out, device)?;
        prepare(&mut test);
        tch::manual_seed(0);
        println!(
            "{task}, {name}: {} training episodes, {} held out",
            train.len(),
            held_out.len()
        );
        if args.agent {
            let mut agent =
                tap_learner::agent::Agent::new(spec.clone(), agent_config.clone(), device, 0);
            for update in 1..=args.updates {
                let mut batch = random_batch(&train, &mut rng, device)?;
                prepare(&mut batch);
                let m = agent.update(&batch, 0.5);
                if update % args.every == 0 {
                    let (avg, last) = accuracy(&agent.net, &test);
                    println!(
                        "  update {update:5}: prediction loss {:.3}, held-out accuracy average {avg:.3}, final step {last:.3}",
                        m.get("losses/prediction").copied().unwrap_or(f64::NAN)
                    );
                }
            }
            continue;
        }
        let vs = nn::VarStore::new(device);
        let net = TapNetwork::new(&vs, spec.clone());
        let flat = FlatParams::new(
            &vs,
            &[&["critic", "actor"], &["encoder", "backbone", "predictor"]],
            true,
        )
        .map_err(AnalysisError::Measurement)?;
        let (values, grads) = flat.span(1, 1);
        let mut opt = AdamW::new(values, grads, AdamWConfig::default());
        let divisor = agent_config.loss_divisor();
        for update in 1..=args.updates {
            let mut batch = random_batch(&train, &mut rng, device)?;
            prepare(&mut batch);
            let h = net
                .features(&batch.fields, true)
                .narrow(1, 0, batch.steps());
            let loss = prediction_loss(&net.predict(&h), &batch.targets, divisor).mean(Kind::Float);
            flat.zero_grad();
            loss.backward();
            opt.step(args.lr);
            if update % args.every == 0 {
                let (avg, last) = accuracy(&net, &test);
                println!(
                    "  update {update:5}: train loss {:.3}, held-out accuracy average {avg:.3}, final step {last:.3}",
                    loss.double_value(&[])
                );
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The mean of `metric` over updates `range` (1-based, inclusive) of `log`.
    fn window(log: &[tap_learner::agent::Metrics], metric: &str, range: (usize, usize)) -> f64 {
        let values: Vec<f64> = log[range.0 - 1..range.1]
            .iter()
            .filter_map(|m| m.get(metric).copied())
            .collect();
        values.iter().sum::<f64>() / values.len().max(1) as f64
    }

    /// The shipped CrossQ update, from the untrained network, on uniformly random CircleSquare
    /// episodes. Without a final LayerNorm (the official layout) the backbone's output has ~10x
    /// unit scale, so the first policy is saturated (entropy estimate near -10) and the first
    /// predictions are overconfident (loss ~3 nats, chance ln 2); the official update recovers
    /// from both within a few hundred steps. Critic passes that leave out an observation (over
    /// o_0..o_{T-1} and o_1..o_T rather than every o_0..o_T, as the official code has it) do
    /// not: measured, entropy estimate -9.6 -> -8.3 and prediction loss 3.05 by update 400.
    #[test]
    fn the_crossq_update_recovers_from_the_saturated_first_policy() {
        let config = tap_run::config::TrainConfig::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../configs/circle_square_crossq.toml"),
            &[],
        )
        .expect("the shipped config");
        let env_spec = CircleSquare::new().spec().clone();
        let spec = tap_run::spec::network_spec(&config, &env_spec);
        let agent_config = tap_learner::agent::AgentConfig {
            blind_guess_loss: env_spec.prediction.blind_guess_loss(),
            ..config.agent.clone()
        };
        let mut rng = Pcg64::new(5, 3);
        let train = episodes(1000, Glimpses::Random, &mut rng);
        let device = tch::Device::Cpu;
        let mut agent = tap_learner::agent::Agent::new(spec, agent_config.clone(), device, 0);
        let log: Vec<_> = (0..800)
            .map(|_| {
                let batch = random_batch(&train, &mut rng, device).expect("a batch");
                agent.update(&batch, 0.0)
            })
            .collect();
        let start = window(&log, "charts/entropy", (1, 50));
        // The logged loss is over a blind guess's (CE / ln 2): back to nats.
        let nats = agent_config.loss_divisor();
        let first_loss = window(&log, "losses/prediction", (1, 50)) * nats;
        let chance = std::f64::consts::LN_2;
        assert!(
            start < -4.0 && first_loss > chance + 1.5,
            "the premise: the untrained policy is saturated (entropy estimate {start:.2}) and \
             its predictions overconfident (loss {first_loss:.3}, chance {chance:.3})"
        );
        // Measured: entropy estimate -9.9 -> 0.83, prediction loss 2.94 -> 0.84 over updates
        // 751-800 (random glimpses seldom show the shape, so this early the loss stays near
        // chance: the recovery is from confident errors to calibrated guesses).
        let entropy = window(&log, "charts/entropy", (751, 800));
        let prediction = window(&log, "losses/prediction", (751, 800)) * nats;
        assert!(
            entropy > -3.0 && prediction < chance + 0.25,
            "the update recovers: entropy estimate {start:.2} -> {entropy:.2} (> -3), prediction \
             loss {first_loss:.3} -> {prediction:.3} (< ln 2 + 0.25) over updates 751-800"
        );
    }
}
