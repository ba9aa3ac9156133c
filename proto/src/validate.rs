//! Layout rules of each message, checked on receipt (see [`crate::codec::decode`]).

use crate::codec::WireMessage;
use crate::messages::*;

/// Longest episode accepted (the paper's longest task, Toolbox, has 64 steps).
pub const MAX_EPISODE_STEPS: u32 = 4096;
/// Longest id or name string accepted.
pub const MAX_NAME_LEN: usize = 128;
/// Most observation columns per episode.
pub const MAX_OBS_COLUMNS: usize = 32;
/// Most numbers an [`AckReply`] lists above its whole prefix.
pub const MAX_ACK_BEYOND: usize = 4096;
/// Largest batch a sample request may ask for.
pub const MAX_SAMPLE_BATCH: u32 = 4096;

fn check_name(what: &str, s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > MAX_NAME_LEN {
        return Err(format!("{what} must have 1..={MAX_NAME_LEN} bytes"));
    }
    if s.chars().any(|c| c.is_control()) {
        return Err(format!("{what} contains control characters"));
    }
    Ok(())
}

fn check_finite(what: &str, values: &[f32]) -> Result<(), String> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(format!("{what}[{i}] is not finite ({})", values[i])),
        None => Ok(()),
    }
}

fn check_len(what: &str, got: usize, expected: usize) -> Result<(), String> {
    if got != expected {
        return Err(format!("{what} has {got} values, expected {expected}"));
    }
    Ok(())
}

/// Product of a shape's dimensions, refusing overflow and zero-sized dimensions.
fn shape_elements(what: &str, shape: &[u32]) -> Result<usize, String> {
    if shape.len() > 8 {
        return Err(format!("{what}: more than 8 dimensions"));
    }
    shape.iter().try_fold(1usize, |acc, &d| {
        if d == 0 {
            return Err(format!("{what}: zero-sized dimension"));
        }
        acc.checked_mul(d as usize)
            .ok_or_else(|| format!("{what}: shape overflows"))
    })
}

impl WireMessage for Episode {
    const KIND: u8 = 1;

    fn validate(&self) -> Result<(), String> {
        check_name("actor_id", &self.actor_id)?;
        check_name("task", &self.task)?;
        let steps = self.steps;
        if steps == 0 || steps > MAX_EPISODE_STEPS {
            return Err(format!(
                "steps = {steps}, must be in 1..={MAX_EPISODE_STEPS}"
            ));
        }
        let t = steps as usize;
        if self.observations.is_empty() || self.observations.len() > MAX_OBS_COLUMNS {
            return Err(format!(
                "{} observation columns, must be 1..={MAX_OBS_COLUMNS}",
                self.observations.len()
            ));
        }
        for (i, column) in self.observations.iter().enumerate() {
            check_name("observation name", &column.name)?;
            if self.observations[..i].iter().any(|c| c.name == column.name) {
                return Err(format!("observation `{}` appears twice", column.name));
            }
            let per_row = shape_elements(&column.name, &column.shape)?;
            let expected = per_row
                .checked_mul(t + 1)
                .ok_or_else(|| format!("observation `{}` is too large", column.name))?;
            check_len(
                &format!("observation `{}`", column.name),
                column.data.len(),
                expected,
            )?;
            if let ObsData::F32(values) = &column.data {
                check_finite(&format!("observation `{}`", column.name), values)?;
            }
        }
        if self.action_dim == 0 || self.action_dim > 64 {
            return Err(format!("action_dim = {}, must be 1..=64", self.action_dim));
        }
        check_len("actions", self.actions.len(), t * self.action_dim as usize)?;
        check_finite("actions", &self.actions)?;
        if !self.raw_actions.is_empty() {
            check_len("raw_actions", self.raw_actions.len(), self.actions.len())?;
            check_finite("raw_actions", &self.raw_actions)?;
        }
        check_len("base_rewards", self.base_rewards.len(), t)?;
        check_finite("base_rewards", &self.base_rewards)?;
        check_len("terminated", self.terminated.len(), t)?;
        if self.terminated[..t - 1].iter().any(|&done| done) {
            return Err("a terminal flag is set before the last transition".into());
        }
        match &self.targets {
            Targets::Class {
                num_classes,
                labels,
            } => {
                if *num_classes < 2 {
                    return Err(format!("num_classes = {num_classes}, must be >= 2"));
                }
                check_len("targets", labels.len(), t)?;
                if let Some(bad) = labels.iter().find(|&&l| l >= *num_classes) {
                    return Err(format!("label {bad} outside 0..{num_classes}"));
                }
            }
            Targets::Regression { dim, values } => {
                if *dim == 0 || *dim > 1024 {
                    return Err(format!("target dim = {dim}, must be 1..=1024"));
                }
                check_len("targets", values.len(), t * *dim as usize)?;
                check_finite("targets", values)?;
            }
        }
        check_len(
            "predictions",
            self.predictions.len(),
            t * self.prediction_dim as usize,
        )?;
        check_finite("predictions", &self.predictions)?;
        Ok(())
    }
}

impl WireMessage for Weights {
    const KIND: u8 = 2;

    fn validate(&self) -> Result<(), String> {
        if self.version == 0 {
            return Err("weights version 0 is reserved for `no weights`".into());
        }
        check_name("architecture", &self.architecture)?;
        for (i, tensor) in self.tensors.iter().enumerate() {
            check_name("tensor name", &tensor.name)?;
            if self.tensors[..i].iter().any(|t| t.name == tensor.name) {
                return Err(format!("tensor `{}` appears twice", tensor.name));
            }
            let n = shape_elements(&tensor.name, &tensor.shape)?;
            check_len(&format!("tensor `{}`", tensor.name), tensor.data.len(), n)?;
            check_finite(&format!("tensor `{}`", tensor.name), &tensor.data)?;
        }
        Ok(())
    }
}

impl WireMessage for SampleRequest {
    const KIND: u8 = 3;

    fn validate(&self) -> Result<(), String> {
        if self.batch_size == 0 || self.batch_size > MAX_SAMPLE_BATCH {
            return Err(format!(
                "batch_size = {}, must be 1..={MAX_SAMPLE_BATCH}",
                self.batch_size
            ));
        }
        if let Some(r) = self.samples_per_insert {
            if !(r.is_finite() && r > 0.0) {
                return Err(format!(
                    "samples_per_insert = {r}: must be a positive number"
                ));
            }
        }
        Ok(())
    }
}

impl WireMessage for SampleReply {
    const KIND: u8 = 4;

    fn validate(&self) -> Result<(), String> {
        match self {
            SampleReply::Batch { episodes, .. } => episodes.iter().try_for_each(|e| e.validate()),
            SampleReply::NotReady { .. } => Ok(()),
        }
    }
}

impl WireMessage for AdmitRequest {
    const KIND: u8 = 5;

    fn validate(&self) -> Result<(), String> {
        check_name("actor_id", &self.actor_id)?;
        if self.episodes == 0 || self.episodes > MAX_SAMPLE_BATCH {
            return Err(format!(
                "episodes = {}, must be 1..={MAX_SAMPLE_BATCH}",
                self.episodes
            ));
        }
        Ok(())
    }
}

impl WireMessage for AdmitReply {
    const KIND: u8 = 6;

    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
}

impl WireMessage for AckRequest {
    const KIND: u8 = 7;

    fn validate(&self) -> Result<(), String> {
        check_name("actor_id", &self.actor_id)
    }
}

impl WireMessage for AckReply {
    const KIND: u8 = 8;

    fn validate(&self) -> Result<(), String> {
        if self.beyond.len() > MAX_ACK_BEYOND {
            return Err(format!(
                "{} numbers beyond the prefix, at most {MAX_ACK_BEYOND}",
                self.beyond.len()
            ));
        }
        let mut last = self.received;
        for &n in &self.beyond {
            if n <= last {
                return Err(format!(
                    "beyond must ascend above received = {}: {n} after {last}",
                    self.received
                ));
            }
            last = n;
        }
        Ok(())
    }
}
