//! Task ids and their constructors.

use super::circle_square::CircleSquare;
use super::starstruck::Starstruck;
use super::tactile::SensorKind;
use super::tactile_mnist::TactileMnist;
use super::toolbox::Toolbox;
use super::{EnvError, Environment, Split};
use crate::objects::ObjectsConfig;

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
/// (TactileMNIST's digits, Toolbox's wrench; the procedural ones when it names no source).
pub fn make_with(
    task: &str,
    split: Split,
    objects: &ObjectsConfig,
) -> Result<Box<dyn Environment>, EnvError> {
    if objects.source.is_some() {
        let taxim = |shadow| SensorKind::Taxim { shadow };
        let kind = match task {
            "tactile-mnist" | "TactileMNIST-v0" | "toolbox" | "Toolbox-v0" => Some(taxim(true)),
            "tactile-mnist-noshadow" | "toolbox-noshadow" => Some(taxim(false)),
            "tactile-mnist-depth"
            | "TactileMNISTDepth-v0"
            | "toolbox-depth"
            | "Toolbox-Depth-v0" => Some(SensorKind::Depth),
            _ => None,
        };
        let Some(kind) = kind else {
            return Err(EnvError(format!(
                "task.objects: `{task}` takes no mesh objects (TactileMNIST's digits and \
                 Toolbox's wrench do; Starstruck's scenes are procedural only)"
            )));
        };
        return if task.to_ascii_lowercase().starts_with("toolbox") {
            Ok(Box::new(Toolbox::with_objects(split, kind, objects)?))
        } else {
            Ok(Box::new(TactileMnist::with_objects(split, kind, objects)?))
        };
    }
    match (task, split) {
        // Synthetic: both splits draw from the same 1568 data points, as in ap-gym.
        ("circle-square" | "CircleSquare-v0", Split::Train | Split::Eval) => {
            Ok(Box::new(CircleSquare::new()))
        }
        ("tactile-mnist" | "TactileMNIST-v0", split) => Ok(Box::new(TactileMnist::new(
            split,
            SensorKind::Taxim { shadow: true },
        )?)),
        ("tactile-mnist-depth" | "TactileMNISTDepth-v0", split) => {
            Ok(Box::new(TactileMnist::new(split, SensorKind::Depth)?))
        }
        ("starstruck" | "Starstruck-v0", split) => Ok(Box::new(Starstruck::new(
            split,
            SensorKind::Taxim { shadow: true },
        )?)),
        ("starstruck-depth" | "Starstruck-Depth-v0", split) => {
            Ok(Box::new(Starstruck::new(split, SensorKind::Depth)?))
        }
        ("toolbox" | "Toolbox-v0", split) => Ok(Box::new(Toolbox::new(
            split,
            SensorKind::Taxim { shadow: true },
        )?)),
        ("toolbox-depth" | "Toolbox-Depth-v0", split) => {
            Ok(Box::new(Toolbox::new(split, SensorKind::Depth)?))
        }
        // Taxim without its shadow pass (the reference's `shadow=False`).
        ("tactile-mnist-noshadow", split) => Ok(Box::new(TactileMnist::new(
            split,
            SensorKind::Taxim { shadow: false },
        )?)),
        ("starstruck-noshadow", split) => Ok(Box::new(Starstruck::new(
            split,
            SensorKind::Taxim { shadow: false },
        )?)),
        ("toolbox-noshadow", split) => Ok(Box::new(Toolbox::new(
            split,
            SensorKind::Taxim { shadow: false },
        )?)),
        ("circle-square-easy", Split::Train | Split::Eval) => Ok(Box::new(CircleSquare::easy())),
        (other, _) => Err(EnvError(format!(
            "unknown task `{other}`; known tasks: {}",
            TASKS.join(", ")
        ))),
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
