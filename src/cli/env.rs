//! `tap env`: list tasks, print rollouts as JSON lines.

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use rand::Rng;
use rand_pcg::Pcg64;
use serde_json::{json, Value};
use tap_actor::env::{registry, EnvSpec, FieldData, Observation, Split, Target};

#[derive(Subcommand, Debug)]
pub enum EnvCommand {
    /// List the tasks and their specs.
    List,
    /// Play one episode and print, as JSON lines, the episode, then each step's action,
    /// observation, base reward, target and termination.
    Rollout(RolloutArgs),
}

#[derive(Args, Debug)]
pub struct RolloutArgs {
    /// Task id.
    #[arg(long, default_value = "circle-square")]
    task: String,
    /// The episode, in the task's JSON form, e.g. for circle-square
    /// '{"label":1,"row":5,"col":7,"start":[0.1,-0.3]}' (default: a random one from --seed).
    #[arg(long)]
    episode: Option<String>,
    /// Actions as a JSON list of rows, e.g. '[[0.5,0.5],[1,0]]' (default: uniform random
    /// actions from --seed for the whole episode).
    #[arg(long)]
    actions: Option<String>,
    /// Seed for a random episode and random actions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Draw from the evaluation split.
    #[arg(long)]
    eval: bool,
    #[command(flatten)]
    objects: tap_run::config_args::ObjectsArg,
}

pub fn run(cmd: EnvCommand) -> Result<()> {
    match cmd {
        EnvCommand::List => {
            for task in registry::TASKS {
                let env = registry::make(task, Split::Train)?;
                println!("{}", spec_json(env.spec()));
            }
            Ok(())
        }
        EnvCommand::Rollout(args) => rollout(args),
    }
}

fn spec_json(spec: &EnvSpec) -> Value {
    let fields: Vec<_> = spec
        .observation
        .iter()
        .map(|f| json!({"name": f.name, "shape": f.shape, "kind": format!("{:?}", f.kind)}))
        .collect();
    json!({
        "task": spec.task,
        "observation": fields,
        "action_dim": spec.action_dim,
        "prediction": format!("{:?}", spec.prediction),
        "step_limit": spec.step_limit,
    })
}

fn obs_json(spec: &EnvSpec, obs: &Observation) -> Value {
    let map = spec
        .observation
        .iter()
        .zip(&obs.fields)
        .map(|(f, d)| {
            let v = match d {
                FieldData::F32(v) => json!(v),
                FieldData::U8(v) => json!(v),
            };
            (f.name.clone(), v)
        })
        .collect();
    Value::Object(map)
}

fn rollout(args: RolloutArgs) -> Result<()> {
    let split = if args.eval { Split::Eval } else { Split::Train };
    let mut env = registry::make_with(&args.task, split, &args.objects.resolve(None))?;
    let spec = env.spec().clone();
    let mut rng = Pcg64::new(u128::from(args.seed), 0xe5);
    let mut obs = Observation::zeros(&spec);
    match &args.episode {
        Some(text) => {
            let episode: Value = serde_json::from_str(text).context("--episode is not JSON")?;
            env.reset_to(&episode, &mut obs)?;
        }
        None => env.reset(&mut rng, &mut obs),
    }
    let actions: Vec<Vec<f32>> = match &args.actions {
        Some(text) => serde_json::from_str(text)
            .context("--actions must be a JSON list of lists of numbers")?,
        None => (0..spec.step_limit)
            .map(|_| {
                (0..spec.action_dim)
                    .map(|_| rng.gen_range(-1.0..=1.0))
                    .collect()
            })
            .collect(),
    };
    if let Some((i, row)) = actions
        .iter()
        .enumerate()
        .find(|(_, r)| r.len() != spec.action_dim)
    {
        bail!(
            "action {i} has {} values; {} takes {}",
            row.len(),
            spec.task,
            spec.action_dim
        );
    }
    println!(
        "{}",
        json!({"task": spec.task, "episode": env.episode(), "t": 0, "obs": obs_json(&spec, &obs)})
    );
    let mut target = Target::Class(0);
    for (t, action) in actions.iter().enumerate() {
        if action.iter().any(|v| !v.is_finite()) {
            return Err(anyhow!("action {t} is not finite"));
        }
        let result = env.step(&mut rng, action, &mut obs, &mut target);
        let target = match &target {
            Target::Class(c) => json!(c),
            Target::Values(v) => json!(v),
        };
        println!(
            "{}",
            json!({
                "t": t + 1,
                "action": action,
                "obs": obs_json(&spec, &obs),
                "base_reward": result.base_reward,
                "target": target,
                "terminated": result.terminated,
            })
        );
        if result.terminated {
            if t + 1 < actions.len() {
                tracing::warn!(
                    "the episode terminated after {} steps; {} actions were not used",
                    t + 1,
                    actions.len() - t - 1
                );
            }
            break;
        }
    }
    Ok(())
}
