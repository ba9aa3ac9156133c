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
/// (TactileMNIST's digits, Starstruck's scenes, Toolbox's wrench; the procedural ones when it
/// names no source).
pub fn make_with(
    task: &str,
    split: Split,
    objects: &ObjectsConfig,
) -> Result<Box<dyn Environment>, EnvError> {
    let taxim = SensorKind::Taxim { shadow: true };
    // Taxim without its shadow pass is the reference's `shadow=False`.
    let no_shadow = SensorKind::Taxim { shadow: false };
    // The tasks whose objects are always procedural refuse a mesh source.
    let procedural = || match objects.source {
        None => Ok(()),
        Some(_) => Err(EnvError(format!(
            "task.objects: `{task}` takes no mesh objects (TactileMNIST's digits, Starstruck's \
             scenes and Toolbox's wrench do)"
        ))),
    };
    let tactile_mnist = |kind| -> Result<Box<dyn Environment>, EnvError> {
        Ok(Box::new(TactileMnist::with_objects(split, kind, objects)?))
    };
    let toolbox = |kind| -> Result<Box<dyn Environment>, EnvError> {
        Ok(Box::new(Toolbox::with_objects(split, kind, objects)?))
    };
    let starstruck = |kind| -> Result<Box<dyn Environment>, EnvError> {
        Ok(Box::new(Starstruck::with_objects(split, kind, objects)?))
    };
    match task {
        // Synthetic: both splits draw from the same 1568 data points, as in ap-gym.
        "circle-square" | "CircleSquare-v0" => {
            procedural()?;
            Ok(Box::new(CircleSquare::new()))
        }
        "circle-square-easy" => {
            procedural()?;
            Ok(Box::new(CircleSquare::easy()))
        }
        "tactile-mnist" | "TactileMNIST-v0" => tactile_mnist(taxim),
        "tactile-mnist-depth" | "TactileMNISTDepth-v0" => tactile_mnist(SensorKind::Depth),
        "tactile-mnist-noshadow" => tactile_mnist(no_shadow),
        "starstruck" | "Starstruck-v0" => starstruck(taxim),
        "starstruck-depth" | "Starstruck-Depth-v0" => starstruck(SensorKind::Depth),
        "starstruck-noshadow" => starstruck(no_shadow),
        "toolbox" | "Toolbox-v0" => toolbox(taxim),
        "toolbox-depth" | "Toolbox-Depth-v0" => toolbox(SensorKind::Depth),
        "toolbox-noshadow" => toolbox(no_shadow),
        other => Err(EnvError(format!(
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
