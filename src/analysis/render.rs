//! `tap render`: one evaluation episode drawn like the paper's Fig. 8/13: the plate and its
//! objects from above with the sensor's path (each touch's footprint coloured by whether the
//! prediction made there is right, its brightness by the confidence), and the tactile image of
//! every step, as PNG files.

use crate::error::{AnalysisError, Result};
use clap::Args;
use std::path::PathBuf;
use tap_actor::env::{registry, EnvEvent, Observation, Split, Target, VectorEnv};
use tap_actor::policy::{Policy, RandomPolicy};
use tap_actor::sensor::touch::SURFACE_SIZE_M;
use tap_net::nn::network::TapNetwork;
use tap_run::config::TrainConfig;
use tap_run::parts as run_parts;
use tap_run::spec::network_spec;

/// Arguments of `tap render`.
#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Task id (default: the run's task with --checkpoint).
    #[arg(long)]
    task: Option<String>,
    /// A run folder whose checkpoint drives the sensor (deterministic policy).
    #[arg(long, conflicts_with = "random")]
    checkpoint: Option<PathBuf>,
    /// Uniformly random actions instead of a checkpoint.
    #[arg(long)]
    random: bool,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Which evaluation episode (the environment's random stream).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Side of the plate drawing in pixels.
    #[arg(long, default_value_t = 600)]
    size: usize,
    #[command(flatten)]
    objects: tap_run::config_args::ObjectsArg,
}

/// One step of the drawn episode.
struct Step {
    xy: [f64; 2],
    image: Vec<u8>,
    channels: usize,
    /// Whether the prediction made at this observation was right (classification).
    correct: Option<bool>,
    /// The prediction's probability of its chosen class (classification).
    confidence: f64,
}

/// `tap render`: draws one evaluation episode as PNG files.
pub fn run(args: RenderArgs) -> Result<()> {
    let (task, objects, mut policy): (String, _, Box<dyn Policy>) =
        match (&args.checkpoint, args.random) {
            (Some(run_dir), _) => {
                let run_dir = tap_proto::RunDir::new(run_dir);
                let config = TrainConfig::load(&run_dir.config(), &[])?;
                let env = run_parts::env_spec(&config)?;
                let spec = network_spec(&config, &env);
                let agent = tap_learner::process::load_network(
                    &run_dir,
                    &spec,
                    &config.agent,
                    tch::Device::Cpu,
                )?;
                let mut policy = run_parts::eval_policy(&config, 1)?;
                policy
                    .apply_weights(&TapNetwork::export_weights(&agent.vs, &spec, 1))
                    .map_err(tap_run::parts::RunError::Weights)?;
                let task = args.task.clone().unwrap_or(config.task.id.clone());
                if task != config.task.id {
                    return Err(AnalysisError::Usage(format!(
                        "--task {task} differs from the run's task {}",
                        config.task.id
                    )));
                }
                let objects = args.objects.resolve(Some(&config.task.objects));
                (task, objects, policy)
            }
            (None, true) => {
                let task = args
                    .task
                    .clone()
                    .ok_or_else(|| AnalysisError::Usage("--task is needed with --random".into()))?;
                let objects = args.objects.resolve(None);
                (task, objects, Box::new(RandomPolicy::with_seed(args.seed)))
            }
            (None, false) => {
                return Err(AnalysisError::Usage(
                    "give --checkpoint RUN or --random".into(),
                ))
            }
        };
    let env = registry::make_with(&task, Split::Eval, &objects)?;
    let mut venv = VectorEnv::new(vec![env], args.seed)?;
    let spec = venv.spec().clone();
    let p = policy.prediction_dim();
    let mut actions = vec![0f32; spec.action_dim];
    let mut predictions = vec![0f32; p.max(1)];
    venv.reset();
    policy.begin_episode(0);
    let mut steps = Vec::new();
    let channels = spec.observation[0].shape.get(2).copied().unwrap_or(1);
    let image_of = |obs: &Observation| match &obs.fields[0] {
        tap_actor::env::FieldData::U8(v) => v.clone(),
        tap_actor::env::FieldData::F32(v) => crate::png::to_bytes(v),
    };
    let first = &venv.observations()[0];
    let sensor_xy = |v: &VectorEnv| v.sensor_xy(0);
    let no_plate = || AnalysisError::Usage(format!("the task `{task}` has no plate to draw"));
    let mut pending = (sensor_xy(&venv).ok_or_else(no_plate)?, image_of(first));
    let (plate, cell) = venv.plate_view(0, args.size).ok_or_else(no_plate)?;
    loop {
        policy.act(venv.observations(), &mut actions, &mut predictions[..p]);
        let events = venv.step(&actions).to_vec();
        let EnvEvent::Transition { result, target } = &events[0] else {
            break;
        };
        let (correct, confidence) = match target {
            Target::Class(label) if p > 0 => {
                let best = (0..p)
                    .max_by(|&i, &j| predictions[i].total_cmp(&predictions[j]))
                    .unwrap_or(0);
                let max = predictions[best];
                let total: f32 = predictions[..p].iter().map(|v| (v - max).exp()).sum();
                (Some(best as u32 == *label), f64::from(1.0 / total))
            }
            _ => (None, 1.0),
        };
        steps.push(Step {
            xy: pending.0,
            image: pending.1.clone(),
            channels,
            correct,
            confidence,
        });
        pending = (
            sensor_xy(&venv).ok_or_else(no_plate)?,
            image_of(&venv.observations()[0]),
        );
        if result.terminated {
            break;
        }
    }
    std::fs::create_dir_all(&args.out)
        .map_err(|e| AnalysisError::file("creating", &args.out, e))?;
    let write = |name: &str, bytes: Vec<u8>| {
        let path = args.out.join(name);
        std::fs::write(&path, bytes).map_err(|e| AnalysisError::file("writing", &path, e))
    };
    write("plate.png", draw_plate(&plate, cell, &steps, args.size))?;
    if objects.source.is_some() {
        // The task's procedural object of the same episode seed on the left, the mesh on the
        // right, each on its plate seen from above (brighter is taller).
        let procedural = tap_actor::objects::ObjectsConfig {
            source: None,
            ..objects.clone()
        };
        let mut beside = VectorEnv::new(
            vec![registry::make_with(&task, Split::Eval, &procedural)?],
            args.seed,
        )?;
        beside.reset();
        let left = beside.plate_view(0, args.size).ok_or_else(no_plate)?.0;
        write("objects.png", side_by_side(&left, &plate, args.size))?;
    }
    write("tactile.png", draw_tactile(&steps))?;
    let summary = serde_json::json!({
        "task": task,
        "episode": venv.episode(0),
        "steps": steps.iter().map(|s| serde_json::json!({
            "x": s.xy[0], "y": s.xy[1], "correct": s.correct, "confidence": s.confidence,
        })).collect::<Vec<_>>(),
    });
    // A `Value`'s alternate Display is its pretty JSON.
    write("episode.json", format!("{summary:#}").into_bytes())?;
    println!(
        "drew {} steps of {task} to {}/plate.png, tactile.png, episode.json (and objects.png, \
         the procedural object beside the mesh, with --objects)",
        steps.len(),
        args.out.display()
    );
    Ok(())
}

/// A plate view's heights as gray levels, brighter is taller (the plate 60, the tallest 230).
fn plate_gray(plate: &tap_actor::sensor::image::Image) -> Vec<u8> {
    let top = plate.data.iter().cloned().fold(1e-6, f32::max);
    plate
        .data
        .iter()
        .map(|h| (60.0 + 170.0 * h / top) as u8)
        .collect()
}

/// Two `side x side` plate views as one PNG (gray, as RGB like the other drawings), left then
/// right.
fn side_by_side(
    left: &tap_actor::sensor::image::Image,
    right: &tap_actor::sensor::image::Image,
    side: usize,
) -> Vec<u8> {
    let (l, r) = (plate_gray(left), plate_gray(right));
    let mut pixels = Vec::with_capacity(2 * side * side * 3);
    for row in 0..side {
        for &v in l[row * side..(row + 1) * side]
            .iter()
            .chain(&r[row * side..(row + 1) * side])
        {
            pixels.extend_from_slice(&[v, v, v]);
        }
    }
    crate::png::encode(2 * side, side, 3, &pixels)
}

/// The colour of a step: green when right, red when wrong (brighter = more confident), blue for
/// regression tasks.
fn step_colour(step: &Step) -> [u8; 3] {
    let v = (80.0 + 175.0 * step.confidence.clamp(0.0, 1.0)) as u8;
    match step.correct {
        Some(true) => [0, v, 0],
        Some(false) => [v, 0, 0],
        None => [40, 90, 255],
    }
}

fn draw_plate(
    plate: &tap_actor::sensor::image::Image,
    cell: f64,
    steps: &[Step],
    side: usize,
) -> Vec<u8> {
    let mut rgb = vec![0u8; side * side * 3];
    for (px, v) in rgb.chunks_exact_mut(3).zip(plate_gray(plate)) {
        px.copy_from_slice(&[v, v, v]);
    }
    let to_px = |x: f64, y: f64| {
        (
            ((x + cell / 2.0) / cell * side as f64) as i64,
            ((cell / 2.0 - y) / cell * side as f64) as i64,
        )
    };
    let mut put = |c: i64, r: i64, colour: [u8; 3]| {
        if c >= 0 && r >= 0 && (c as usize) < side && (r as usize) < side {
            let at = (r as usize * side + c as usize) * 3;
            rgb[at..at + 3].copy_from_slice(&colour);
        }
    };
    // The path between consecutive touches, then each footprint's outline.
    for pair in steps.windows(2) {
        let (a, b) = (
            to_px(pair[0].xy[0], pair[0].xy[1]),
            to_px(pair[1].xy[0], pair[1].xy[1]),
        );
        let n = (a.0 - b.0).abs().max((a.1 - b.1).abs()).max(1);
        for k in 0..=n {
            put(
                a.0 + (b.0 - a.0) * k / n,
                a.1 + (b.1 - a.1) * k / n,
                [255, 220, 0],
            );
        }
    }
    for step in steps {
        let (x0, y0) = to_px(
            step.xy[0] - SURFACE_SIZE_M[0] / 2.0,
            step.xy[1] + SURFACE_SIZE_M[1] / 2.0,
        );
        let (x1, y1) = to_px(
            step.xy[0] + SURFACE_SIZE_M[0] / 2.0,
            step.xy[1] - SURFACE_SIZE_M[1] / 2.0,
        );
        let colour = step_colour(step);
        for c in x0..=x1 {
            put(c, y0, colour);
            put(c, y1, colour);
        }
        for r in y0..=y1 {
            put(x0, r, colour);
            put(x1, r, colour);
        }
    }
    crate::png::encode(side, side, 3, &rgb)
}

fn draw_tactile(steps: &[Step]) -> Vec<u8> {
    let per_row = 8usize;
    let (scale, border, side) = (3usize, 3usize, 32usize);
    let cell = side * scale + 2 * border;
    let rows = steps.len().div_ceil(per_row).max(1);
    let (w, h) = (per_row * cell, rows * cell);
    let mut rgb = vec![255u8; w * h * 3];
    for (i, step) in steps.iter().enumerate() {
        let (ox, oy) = ((i % per_row) * cell, (i / per_row) * cell);
        let colour = step_colour(step);
        for y in 0..cell {
            for x in 0..cell {
                let at = ((oy + y) * w + ox + x) * 3;
                let inner = x >= border && y >= border && x < cell - border && y < cell - border;
                if !inner {
                    rgb[at..at + 3].copy_from_slice(&colour);
                    continue;
                }
                let (sx, sy) = ((x - border) / scale, (y - border) / scale);
                let src = (sy * side + sx) * step.channels;
                for k in 0..3 {
                    rgb[at + k] = step.image[src + k.min(step.channels - 1)];
                }
            }
        }
    }
    crate::png::encode(w, h, 3, &rgb)
}
