//! `tap bench`: throughput measurements quoted in the project's notes (never timed tests).

use crate::error::{AnalysisError, Result};
use clap::{Args, Subcommand};
use rand::Rng;
use rand_pcg::Pcg64;
use std::time::Instant;
use tap_actor::env::{registry, Split, VectorEnv};
use tap_actor::objects::ObjectsConfig;
use tap_proto::encode;

/// The benchmarks.
#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Environment steps/s on one thread, random actions, auto-reset included.
    Env(EnvBenchArgs),
    /// Replay insert and sample throughput over loopback zenoh (in-process server and client),
    /// in memory or from a log beyond it.
    Replay(crate::bench_replay::ReplayBenchArgs),
    /// Learner updates/s for a config, on batches of real episodes of its task, with the update's
    /// FLOPs, the CPU's own matrix-product rate at its shapes, and libtorch's operator counts.
    Learner(LearnerBenchArgs),
    /// How fast perception learns by supervision: CircleSquare's informative vs random glimpses,
    /// or a tactile task's random touches (`--config`), with or without the images.
    Perception(crate::perception::PerceptionBenchArgs),
    /// Weight broadcast latency: the config's network weights, publisher to decoding
    /// subscribers, through a router (`--connect`) or an in-process one.
    Broadcast(crate::bench_net::BroadcastBenchArgs),
    /// Policy-version lag of a running training's actors behind its learner.
    Lag(crate::bench_net::LagBenchArgs),
    /// Sample-query latency (p50, p90, p99) against a live replay, as a learner sees it.
    Sample(crate::bench_net::SampleBenchArgs),
}

/// Arguments of `tap bench learner`.
#[derive(Args, Debug)]
pub struct LearnerBenchArgs {
    /// The training configuration.
    #[arg(long, default_value = "configs/circle_square_crossq.toml")]
    config: std::path::PathBuf,
    /// Override a configuration field.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Updates to time, after the warm-up ones. For PPO an update is a whole iteration.
    #[arg(long, default_value_t = 200)]
    updates: u64,
    /// Untimed updates first, so that allocations and libtorch's caches are warm.
    #[arg(long, default_value_t = 20)]
    warmup: u64,
    /// libtorch intra-op threads (default: libtorch's choice).
    #[arg(long)]
    threads: Option<i32>,
}

/// Arguments of `tap bench env`.
#[derive(Args, Debug)]
pub struct EnvBenchArgs {
    /// Task id.
    #[arg(long, default_value = "circle-square")]
    task: String,
    /// Batch sizes to measure.
    #[arg(long, value_delimiter = ',', default_value = "1,4,64")]
    envs: Vec<usize>,
    /// Seconds per measurement.
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
    #[command(flatten)]
    objects: tap_run::config_args::ObjectsArg,
}

/// `tap bench`: runs one benchmark.
pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Env(args) => bench_env(args),
        BenchCommand::Replay(args) => crate::runtime()?.block_on(crate::bench_replay::run(args)),
        BenchCommand::Learner(args) => bench_learner(args),
        BenchCommand::Perception(args) => crate::perception::run(args),
        BenchCommand::Broadcast(args) => {
            crate::runtime()?.block_on(crate::bench_net::broadcast(args))
        }
        BenchCommand::Lag(args) => crate::runtime()?.block_on(crate::bench_net::lag(args)),
        BenchCommand::Sample(args) => crate::runtime()?.block_on(crate::bench_net::sample(args)),
    }
}

fn bench_env(args: EnvBenchArgs) -> Result<()> {
    println!(
        "task {}: env steps/s on one thread (random actions, auto-reset calls counted); \
         per CPU-second of this thread as well, so other load on the machine does not count",
        args.task
    );
    let objects = args.objects.resolve(None);
    if let Some(source) = &objects.source {
        bench_bake(source, &args.task)?;
    }
    let memory = env_memory(&args.task, &objects, 8)?;
    for &n in &args.envs {
        let envs = (0..n.max(1))
            .map(|_| registry::make_with(&args.task, Split::Train, &objects))
            .collect::<Result<Vec<_>, _>>()?;
        let mut venv = VectorEnv::new(envs, 1)?;
        let a = venv.spec().action_dim;
        let mut rng = Pcg64::new(9, 9);
        let mut actions = vec![0f32; n * a];
        venv.reset();
        let mut calls = 0u64;
        let cpu_started = thread_cpu_seconds();
        let started = Instant::now();
        while started.elapsed().as_secs_f64() < args.seconds {
            for _ in 0..64 {
                for x in actions.iter_mut() {
                    *x = rng.gen_range(-1.0..=1.0);
                }
                std::hint::black_box(venv.step(&actions));
            }
            calls += 64;
        }
        let dt = started.elapsed().as_secs_f64();
        let steps = (calls * n as u64) as f64;
        let per_cpu = match (cpu_started, thread_cpu_seconds()) {
            (Some(a), Some(b)) if b > a => format!(", {:.0} per CPU-second", steps / (b - a)),
            _ => String::new(),
        };
        println!(
            "  envs {n:>4}: {:>12.0} steps/s ({:.2} us per step){per_cpu}",
            steps / dt,
            dt * 1e6 / steps
        );
    }
    match memory {
        Some((first, each)) => println!(
            "  heap memory: the first env {:.1} MB (with what all envs of the process share: \
             datasets, Taxim tables), each further env {:.3} MB",
            first as f64 / 1e6,
            each as f64 / 1e6
        ),
        None => println!(
            "  heap memory: counted in a benchmark build only (cargo build --release --features \
             bench-alloc)"
        ),
    }
    let (bytes, steps) = stored_episode_bytes(&args.task, &objects)?;
    println!(
        "  one stored episode: {bytes} B as the replay keeps it in memory and on disk \
         (the wire frame of {steps} transitions: {:.0} B per stored step)",
        bytes as f64 / f64::from(steps.max(1) + 1)
    );
    Ok(())
}

/// Live heap growth of the process for its first env of `task` and, on average, for each
/// of `more` further ones, every env stepped through a few episodes so its buffers exist.
/// Called before the throughput runs, so no freed env-sized memory can hide a cost. `None` in a
/// build that does not count the heap.
fn env_memory(task: &str, objects: &ObjectsConfig, more: usize) -> Result<Option<(usize, usize)>> {
    let step_all = |venv: &mut VectorEnv| {
        let a = venv.spec().action_dim * venv.observations().len();
        let mut rng = Pcg64::new(1, 1);
        venv.reset();
        for _ in 0..200 {
            let actions: Vec<f32> = (0..a).map(|_| rng.gen_range(-1.0..=1.0)).collect();
            venv.step(&actions);
        }
    };
    let live = || crate::heap::live_bytes().ok_or(NotCounted);
    let Ok(start) = live() else {
        return Ok(None);
    };
    let mut first = VectorEnv::new(vec![registry::make_with(task, Split::Train, objects)?], 1)?;
    step_all(&mut first);
    let one = live().unwrap_or(start);
    let envs = (0..more)
        .map(|_| registry::make_with(task, Split::Train, objects))
        .collect::<Result<Vec<_>, _>>()?;
    let mut rest = VectorEnv::new(envs, 2)?;
    step_all(&mut rest);
    let all = live().unwrap_or(one);
    std::hint::black_box((&first, &rest));
    Ok(Some((
        one.saturating_sub(start),
        all.saturating_sub(one) / more.max(1),
    )))
}

/// Bake time and size of every object of `source` (its `train` split and the unsplit
/// objects) on `task`'s grid, by the rasterizer, and by a ray per sample on the first object
/// for comparison.
fn bench_bake(source: &std::path::Path, task: &str) -> Result<()> {
    use tap_actor::objects::{self, bake};
    let task_limits = registry::object_limits(task).ok_or_else(|| {
        AnalysisError::Measurement(format!("task.objects: `{task}` takes no mesh objects"))
    })?;
    let spacing = task_limits.spacing;
    // Every object is measured, whatever the task would refuse.
    let limits = objects::Limits {
        classes: u32::MAX,
        cell: f64::INFINITY,
        margin: 0.0,
        at_origin: false,
        ..task_limits
    };
    let started = Instant::now();
    let set = objects::load(source, "train", limits)
        .map_err(|e| AnalysisError::Measurement(e.to_string()))?;
    let load_s = started.elapsed().as_secs_f64();
    let (mut bake_s, mut bytes, mut triangles) = (0.0, 0usize, 0usize);
    for object in &set {
        let started = Instant::now();
        let field = bake::top_envelope(object.mesh(), spacing);
        bake_s += started.elapsed().as_secs_f64();
        bytes += objects::field_bytes(&field);
        triangles += object.mesh().indices().len();
        std::hint::black_box(field);
    }
    let n = set.len() as f64;
    println!(
        "  objects: {} from {} read in {load_s:.2} s, {:.0} triangles each; baked at {:.2} mm: \
         {:.2} ms and {:.0} kB per object (the cache holds the baked fields)",
        set.len(),
        source.display(),
        triangles as f64 / n,
        spacing * 1e3,
        bake_s * 1e3 / n,
        bytes as f64 / n / 1e3
    );
    if let Some(first) = set.first() {
        let started = Instant::now();
        std::hint::black_box(bake::top_envelope_by_rays(first.mesh(), spacing));
        println!(
            "  the first object by one parry3d ray per sample instead: {:.2} ms",
            started.elapsed().as_secs_f64() * 1e3
        );
    }
    Ok(())
}

/// The process does not count its heap.
struct NotCounted;

/// The encoded size of one whole episode of `task` with random actions: what the replay
/// stores per episode (its table holds the wire frames).
fn stored_episode_bytes(task: &str, objects: &ObjectsConfig) -> Result<(usize, u32)> {
    let env = registry::make_with(task, Split::Train, objects)?;
    let mut venv = VectorEnv::new(vec![env], 5)?;
    let spec = venv.spec().clone();
    let prediction_dim = spec.prediction.dim();
    let mut recorder = tap_actor::recorder::EpisodeRecorder::new(&spec, "bench", prediction_dim);
    let mut rng = Pcg64::new(3, 3);
    let prediction = vec![0f32; prediction_dim];
    let events = venv.reset().to_vec();
    recorder.record(&events[0], &[], &prediction, 0, &venv.observations()[0], 0);
    for _ in 0..10_000 {
        let action: Vec<f32> = (0..spec.action_dim)
            .map(|_| rng.gen_range(-1.0..=1.0))
            .collect();
        let events = venv.step(&action).to_vec();
        let obs = &venv.observations()[0];
        if let Some(episode) = recorder.record(&events[0], &action, &prediction, 0, obs, 0) {
            return Ok((encode(&episode).len(), episode.steps));
        }
    }
    Err(AnalysisError::Measurement(format!(
        "no episode of `{task}` ended in 10,000 steps"
    )))
}

/// CPU time (user + system) of the calling thread (Linux `/proc/thread-self/stat`, in clock
/// ticks of 1/100 s), if readable.
fn thread_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

fn bench_learner(args: LearnerBenchArgs) -> Result<()> {
    let config = tap_run::config::TrainConfig::load(&args.config, &args.set)?;
    if let Some(t) = args.threads {
        tch::set_num_threads(t);
    }
    let lc = tap_run::parts::learner_config(&config)?;
    if args.updates == 0 {
        return Err(AnalysisError::Measurement(
            "--updates must be at least 1".into(),
        ));
    }
    // Real episodes of the task with random actions: at least two batches of them, so that
    // consecutive updates do not see the same batch (PPO's iteration takes 512 episodes).
    let per_batch = lc.agent.batch_episodes as usize;
    let (spec, episodes) =
        crate::random_episodes::collect(&config.task.id, Split::Train, (2 * per_batch).max(64), 3)?;
    let batches: Vec<_> = episodes
        .chunks(per_batch)
        .filter(|c| c.len() == per_batch)
        .map(|c| tap_learner::batch::EpisodeBatch::from_episodes(c, lc.device))
        .collect::<Result<_, _>>()?;
    if batches.is_empty() {
        return Err(AnalysisError::Measurement(format!(
            "agent.batch_episodes = {per_batch}: no batch of that many episodes to time"
        )));
    }
    let mut agent = tap_learner::agent::Agent::new(lc.spec.clone(), lc.agent.clone(), lc.device, 0);
    for i in 0..args.warmup as usize {
        agent.update(&batches[i % batches.len()], 0.5);
    }
    let started = Instant::now();
    for i in 0..args.updates {
        agent.update(&batches[i as usize % batches.len()], 0.5);
    }
    let dt = started.elapsed().as_secs_f64();
    let per_update = dt / args.updates as f64;
    println!(
        "{} ({:?}), batch {} episodes x {} steps, device {:?}, {} torch threads: {:.1} updates/s ({:.2} ms per update, policy every {} critic updates x {})",
        args.config.display(),
        lc.agent.algorithm,
        lc.agent.batch_episodes,
        spec.step_limit,
        lc.device,
        tch::get_num_threads(),
        1.0 / per_update,
        per_update * 1e3,
        lc.agent.policy_delay,
        lc.agent.policy_updates,
    );
    report_flops(&lc, spec.step_limit as i64, per_update);
    // A separate pass with libtorch's operator observer on (it slows what it observes).
    let observed = args.updates.min(10);
    let started = Instant::now();
    let counts = crate::op_count::count(|| {
        for i in 0..observed {
            agent.update(&batches[i as usize % batches.len()], 0.5);
        }
    });
    let observed_per_update = started.elapsed().as_secs_f64() / observed as f64;
    match counts {
        Some(c) => report_ops(&c, observed, observed_per_update),
        None => println!("  operator counts: libtorch refused the observer"),
    }
    Ok(())
}

/// Operators per update and where the time of the top-level ones goes; `per_update` is the
/// observed pass's own time per update (the observer slows it).
fn report_ops(c: &crate::op_count::OpCounts, updates: u64, per_update: f64) {
    let n = updates as f64;
    let top = c.top_seconds() / n;
    println!(
        "  libtorch operators per update: {:.0} dispatched, {:.0} of them top-level (autograd's backward nodes included)",
        c.all_calls as f64 / n,
        c.top_calls() as f64 / n,
    );
    println!(
        "  with the observer on: {:.2} ms per update, {:.2} ms inside top-level operators, {:.2} ms outside any (the update's own Rust: AdamW's loop, masks, bookkeeping)",
        per_update * 1e3,
        top * 1e3,
        (per_update - top) * 1e3
    );
    println!("  top-level operators by time (calls and ms per update, share of their time):");
    let total = c.top_seconds().max(f64::MIN_POSITIVE);
    for op in c.top.iter().take(16) {
        let name = op
            .name
            .strip_prefix("autograd::engine::evaluate_function: ")
            .map_or(op.name.clone(), |node| format!("backward {node}"));
        println!(
            "    {:<44} {:>6.1} {:>8.3} ms {:>5.1}%",
            name,
            op.calls as f64 / n,
            op.seconds / n * 1e3,
            100.0 * op.seconds / total
        );
    }
}

/// The update's matrix-product FLOPs by phase, the rate it achieves, the CPU's own rate at the
/// same shapes and threads, and so its model-FLOP utilisation.
fn report_flops(lc: &tap_learner::process::LearnerConfig, steps: i64, per_update: f64) {
    let b = lc.agent.batch_episodes as i64;
    let counted = tap_net::nn::flops::ForwardGemms::of(&lc.spec, b, steps + 1).and_then(|g| {
        tap_learner::flops::UpdateFlops::from_gemms(&g, &lc.agent, b, steps).map(|f| (g, f))
    });
    let Some((gemms, flops)) = counted else {
        println!("  FLOPs: not counted for this algorithm or backbone (transformer CrossQ, SAC, RND only)");
        return;
    };
    let g = |x: f64| x / 1e9;
    if let Some(c) = flops.critic {
        println!(
            "  critic step: {:.3} GFLOP forward + {:.3} backward",
            g(c.forward),
            g(c.backward)
        );
    }
    println!(
        "  actor step: {:.3} GFLOP forward + {:.3} backward, {:.2} per update",
        g(flops.actor.forward),
        g(flops.actor.backward),
        flops.actor_steps_per_update
    );
    let total = flops.per_update();
    let achieved = total / per_update;
    let at_shapes = crate::matmul_rate::at_shapes(&gemms.all(), lc.device, tch::Kind::Float);
    let peak = crate::matmul_rate::peak(1024, lc.device, tch::Kind::Float);
    let in_products = total / at_shapes;
    println!(
        "  {:.3} GFLOP per update (matrix products only): {:.1} GFLOP/s achieved",
        g(total),
        g(achieved)
    );
    println!(
        "  this device's matrix products at the update's shapes: {:.1} GFLOP/s (1024^3: {:.1}); model-FLOP utilisation {:.1}% of the former, {:.1}% of the latter",
        g(at_shapes),
        g(peak),
        100.0 * achieved / at_shapes,
        100.0 * achieved / peak
    );
    println!(
        "  time in matrix products (at that rate) {:.2} ms of {:.2} ms per update; {:.2} ms outside them",
        in_products * 1e3,
        per_update * 1e3,
        (per_update - in_products) * 1e3
    );
    // The limit of removing every other cost: an update that is nothing but its products.
    println!(
        "  an update of its products alone would run {:.1} updates/s, {:.2}x this rate",
        1.0 / in_products,
        per_update / in_products
    );
    // What lower precision would give the products themselves (the update stays f32).
    let bf16 = crate::matmul_rate::at_shapes(&gemms.all(), lc.device, tch::Kind::BFloat16);
    let bf16_peak = crate::matmul_rate::peak(1024, lc.device, tch::Kind::BFloat16);
    println!(
        "  the same products in bf16: {:.1} GFLOP/s at the update's shapes (1024^3: {:.1}), {:.2} ms per update; of its products alone, in bf16: {:.2}x this rate",
        g(bf16),
        g(bf16_peak),
        total / bf16 * 1e3,
        per_update / (total / bf16)
    );
}
