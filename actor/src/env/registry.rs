//! Task ids and their constructors.

use super::circle_square::CircleSquare;
use super::starstruck::Starstruck;
use super::tactile::SensorKind;
use super::tactile_mnist::TactileMnist;
use super::{EnvError, Environment, Split};

/// Every task id `make` accepts (the reference's gym ids are accepted too).
pub const TASKS: &[&str] = &[
    "circle-square",
    "tactile-mnist",
    "tactile-mnist-depth",
    "starstruck",
    "starstruck-depth",
];

/// A new environment of `task` drawing from `split`.
pub fn make(task: &str, split: Split) -> Result<Box<dyn Environment>, EnvError> {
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
        (other, _) => Err(EnvError(format!(
            "unknown task `{other}`; known tasks: {}",
            TASKS.join(", ")
        ))),
    }
}
