//! Task ids and their constructors.

use super::circle_square::CircleSquare;
use super::starstruck::Starstruck;
use super::tactile::SensorKind;
use super::tactile_mnist::TactileMnist;
use super::toolbox::Toolbox;
use super::{starstruck, tactile_mnist, toolbox};
use super::{EnvError, Environment, Split};
use crate::objects::{Limits, ObjectsConfig};

/// Every task id `make` accepts (the reference's gym ids are accepted too).
pub const TASKS: &[&str] = &[
    "circle-square",
    "circle-square-easy",
    "tactile-mnist",
    "tactile-mnist-depth",
    "starstruck",
    "starstruck-depth",
    "toolbox",
    "toolbox-depth",
    "tactile-mnist-noshadow",
    "starstruck-noshadow",
    "toolbox-noshadow",
];

/// A new environment of `task` drawing from `split`, with the task's procedural objects.
pub fn make(task: &str, split: Split) -> Result<Box<dyn Environment>, EnvError> {
    make_with(task, split, &ObjectsConfig::procedural())
}

/// A new environment of `task` drawing from `split`, its objects from `objects`
/// (TactileMNIST's digits, Starstruck's scenes, Toolbox's wrench; the procedural ones when it
/// names no source).
pub fn make_with(
    task: &str,
    split: Split,
    objects: &ObjectsConfig,
) -> Result<Box<dyn Environment>, EnvError> {
    let Some(parsed) = Task::parse(task) else {
        return Err(EnvError(format!(
            "unknown task `{task}`; known tasks: {}",
            TASKS.join(", ")
        )));
    };
    if objects.source.is_some() && parsed.object_limits().is_none() {
        return Err(EnvError(format!(
            "task.objects: `{task}` takes no mesh objects (TactileMNIST's digits, Starstruck's \
             scenes and Toolbox's wrench do)"
        )));
    }
    Ok(match parsed {
        // Synthetic: both splits draw from the same 1568 data points, as in ap-gym.
        Task::CircleSquare { easy: false } => Box::new(CircleSquare::new()),
        Task::CircleSquare { easy: true } => Box::new(CircleSquare::easy()),
        Task::TactileMnist(kind) => Box::new(TactileMnist::with_objects(split, kind, objects)?),
        Task::Starstruck(kind) => Box::new(Starstruck::with_objects(split, kind, objects)?),
        Task::Toolbox(kind) => Box::new(Toolbox::with_objects(split, kind, objects)?),
    })
}

/// The limits `task` holds mesh objects to (classes, plate, margin, bake grid, placement), or
/// `None` for an unknown task or one that takes none.
pub fn object_limits(task: &str) -> Option<Limits> {
    Task::parse(task)?.object_limits()
}

/// A task id, parsed: its environment and sensor.
#[derive(Clone, Copy)]
enum Task {
    CircleSquare { easy: bool },
    TactileMnist(SensorKind),
    Starstruck(SensorKind),
    Toolbox(SensorKind),
}

impl Task {
    fn parse(task: &str) -> Option<Self> {
        let taxim = SensorKind::Taxim { shadow: true };
        // Taxim without its shadow pass is the reference's `shadow=False`.
        let no_shadow = SensorKind::Taxim { shadow: false };
        let depth = SensorKind::Depth;
        Some(match task {
            "circle-square" | "CircleSquare-v0" => Task::CircleSquare { easy: false },
            "circle-square-easy" => Task::CircleSquare { easy: true },
            "tactile-mnist" | "TactileMNIST-v0" => Task::TactileMnist(taxim),
            "tactile-mnist-depth" | "TactileMNISTDepth-v0" => Task::TactileMnist(depth),
            "tactile-mnist-noshadow" => Task::TactileMnist(no_shadow),
            "starstruck" | "Starstruck-v0" => Task::Starstruck(taxim),
            "starstruck-depth" | "Starstruck-Depth-v0" => Task::Starstruck(depth),
            "starstruck-noshadow" => Task::Starstruck(no_shadow),
            "toolbox" | "Toolbox-v0" => Task::Toolbox(taxim),
            "toolbox-depth" | "Toolbox-Depth-v0" => Task::Toolbox(depth),
            "toolbox-noshadow" => Task::Toolbox(no_shadow),
            _ => return None,
        })
    }

    fn object_limits(self) -> Option<Limits> {
        match self {
            Task::CircleSquare { .. } => None,
            Task::TactileMnist(_) => Some(tactile_mnist::OBJECT_LIMITS),
            Task::Starstruck(_) => Some(starstruck::OBJECT_LIMITS),
            Task::Toolbox(_) => Some(toolbox::OBJECT_LIMITS),
        }
    }
}

/// Decodes a pose target (or prediction) to `(x, y, yaw)`.
pub type PoseDecoder = fn(&[f32]) -> [f64; 3];

/// For tasks whose regression target is a planar pose, the decoder from a target (or
/// prediction) to `(x, y, yaw)` (m, m, rad), so evaluations can report pose errors.
pub fn pose_decoder(task: &str) -> Option<PoseDecoder> {
    match task {
        "toolbox" | "toolbox-depth" | "toolbox-noshadow" | "Toolbox-v0" | "Toolbox-Depth-v0" => {
            Some(|t| {
                let p = super::toolbox::decode_pose(t);
                [p.x, p.y, p.yaw]
            })
        }
        _ => None,
    }
}
