//! Task ids and their constructors.

use super::circle_square::CircleSquare;
use super::{EnvError, Environment, Split};

/// Every task id `make` accepts.
pub const TASKS: &[&str] = &["circle-square"];

/// A new environment of `task` drawing from `split`.
pub fn make(task: &str, split: Split) -> Result<Box<dyn Environment>, EnvError> {
    match (task, split) {
        // Synthetic: both splits draw from the same 1568 data points, as in ap-gym.
        ("circle-square" | "CircleSquare-v0", Split::Train | Split::Eval) => {
            Ok(Box::new(CircleSquare::new()))
        }
        (other, _) => Err(EnvError(format!(
            "unknown task `{other}`; known tasks: {}",
            TASKS.join(", ")
        ))),
    }
}
