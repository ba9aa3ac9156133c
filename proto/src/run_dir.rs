//! The run folder's layout: where each role of a run keeps what it writes. One type knows every
//! name in it, so the learner, the replay, `tap eval`, `tap compare` and the tests agree.
//!
//! ```text
//! <run.dir>/<run.name>/
//!   config.toml                the resolved configuration (what `tap eval` reads)
//!   metrics.csv                wall_s,env_steps,updates,name,value
//!   tensorboard/               TensorBoard event files
//!   checkpoint/agent.ot        parameters, optimiser states, temperature, counters
//!   checkpoint/progress.json   env steps and weights version of that checkpoint
//!   checkpoint/published_version   the newest weights version broadcast
//!   replay/                    the replay's episode log and state
//!   eval.csv, eval.json        the last `tap eval` (or closing evaluation) of the run
//! ```

use std::path::{Path, PathBuf};

/// A run's folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// The run folder at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// The folder of run `name` under `parent` (`run.dir`).
    pub fn of(parent: &Path, name: &str) -> Self {
        Self::new(parent.join(name))
    }

    /// The folder itself.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The resolved configuration.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    /// The metrics as CSV rows.
    pub fn metrics_csv(&self) -> PathBuf {
        self.root.join("metrics.csv")
    }

    /// The TensorBoard event files' folder.
    pub fn tensorboard(&self) -> PathBuf {
        self.root.join("tensorboard")
    }

    /// The learner's checkpoint folder.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }

    /// The checkpoint's tensors.
    pub fn checkpoint_tensors(&self) -> PathBuf {
        self.checkpoint().join("agent.ot")
    }

    /// Where the next checkpoint's tensors are written before they replace the last ones.
    pub fn checkpoint_tensors_partial(&self) -> PathBuf {
        self.checkpoint().join("agent.tmp.ot")
    }

    /// The checkpoint's counters.
    pub fn progress(&self) -> PathBuf {
        self.checkpoint().join("progress.json")
    }

    /// The newest weights version broadcast.
    pub fn published_version(&self) -> PathBuf {
        self.checkpoint().join("published_version")
    }

    /// The replay's storage folder.
    pub fn replay(&self) -> PathBuf {
        self.root.join("replay")
    }

    /// The last evaluation, per step.
    pub fn eval_csv(&self) -> PathBuf {
        self.root.join("eval.csv")
    }

    /// The last evaluation's report.
    pub fn eval_json(&self) -> PathBuf {
        self.root.join("eval.json")
    }
}

impl AsRef<Path> for RunDir {
    fn as_ref(&self) -> &Path {
        &self.root
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_sits_in_its_place() {
        let run = RunDir::of(Path::new("runs"), "cs");
        assert_eq!(run.root(), Path::new("runs/cs"));
        assert_eq!(run.config(), Path::new("runs/cs/config.toml"));
        assert_eq!(run.metrics_csv(), Path::new("runs/cs/metrics.csv"));
        assert_eq!(
            run.progress(),
            Path::new("runs/cs/checkpoint/progress.json")
        );
        assert_eq!(
            run.published_version(),
            Path::new("runs/cs/checkpoint/published_version")
        );
        assert_eq!(
            run.checkpoint_tensors(),
            Path::new("runs/cs/checkpoint/agent.ot")
        );
        assert_eq!(run.replay(), Path::new("runs/cs/replay"));
        assert_eq!(run.eval_json(), Path::new("runs/cs/eval.json"));
    }
}
