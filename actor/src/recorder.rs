//! Collects one environment's steps into a whole [`Episode`]; nothing leaves it half-done.

use crate::env::{EnvEvent, EnvSpec, FieldData, Observation, PredictionSpec, Target};
use tap_proto::{Episode, ObsColumn, ObsData, Targets};

/// The episode being recorded for one environment.
pub struct EpisodeRecorder {
    spec: EnvSpec,
    actor_id: String,
    columns: Vec<ObsData>,
    actions: Vec<f32>,
    raw_actions: Vec<f32>,
    base_rewards: Vec<f32>,
    labels: Vec<u32>,
    target_values: Vec<f32>,
    terminated: Vec<bool>,
    predictions: Vec<f32>,
    prediction_dim: usize,
    policy_version: Option<u64>,
    started: bool,
}

impl EpisodeRecorder {
    /// A recorder for episodes of `spec` published as `actor_id`, with predictions of
    /// `prediction_dim` values (0: none).
    pub fn new(spec: &EnvSpec, actor_id: &str, prediction_dim: usize) -> Self {
        let columns = Observation::zeros(spec)
            .fields
            .into_iter()
            .map(|f| match f {
                FieldData::F32(_) => ObsData::F32(Vec::new()),
                FieldData::U8(_) => ObsData::U8(Vec::new()),
            })
            .collect();
        Self {
            spec: spec.clone(),
            actor_id: actor_id.to_owned(),
            columns,
            actions: Vec::new(),
            raw_actions: Vec::new(),
            base_rewards: Vec::new(),
            labels: Vec::new(),
            target_values: Vec::new(),
            terminated: Vec::new(),
            predictions: Vec::new(),
            prediction_dim,
            policy_version: None,
            started: false,
        }
    }

    fn push_obs(&mut self, obs: &Observation) {
        for (column, field) in self.columns.iter_mut().zip(&obs.fields) {
            match (column, field) {
                (ObsData::F32(c), FieldData::F32(f)) => c.extend_from_slice(f),
                (ObsData::U8(c), FieldData::U8(f)) => c.extend_from_slice(f),
                _ => unreachable!("columns are built from the same spec"),
            }
        }
    }

    /// Notes the pre-squash sample `u` behind the action the next [`Self::record`] gets
    /// (a stochastic tanh-Gaussian policy's; episodes keep them only when every step has one).
    pub fn record_raw_action(&mut self, raw: &[f32]) {
        self.raw_actions.extend_from_slice(raw);
    }

    /// Records what the env did with `action` (and `prediction`, made with it under weights
    /// `policy_version`); returns the episode when it finished. A [`EnvEvent::Reset`] drops any
    /// unfinished episode and starts a new one from `obs`.
    pub fn record(
        &mut self,
        event: &EnvEvent,
        action: &[f32],
        prediction: &[f32],
        policy_version: u64,
        obs: &Observation,
        episode_id: u64,
    ) -> Option<Episode> {
        match event {
            EnvEvent::Reset => {
                self.clear();
                self.started = true;
                self.push_obs(obs);
                None
            }
            EnvEvent::Transition { result, target } => {
                if !self.started {
                    return None;
                }
                self.actions.extend_from_slice(action);
                self.predictions
                    .extend_from_slice(&prediction[..self.prediction_dim]);
                self.base_rewards.push(result.base_reward);
                match target {
                    Target::Class(label) => self.labels.push(*label),
                    Target::Values(v) => self.target_values.extend_from_slice(v),
                }
                self.terminated.push(result.terminated);
                // The oldest weights any action came from: staleness is never understated.
                self.policy_version = Some(
                    self.policy_version
                        .map_or(policy_version, |v| v.min(policy_version)),
                );
                self.push_obs(obs);
                result.terminated.then(|| self.finish(episode_id))
            }
        }
    }

    fn clear(&mut self) {
        for column in &mut self.columns {
            match column {
                ObsData::F32(c) => c.clear(),
                ObsData::U8(c) => c.clear(),
            }
        }
        self.actions.clear();
        self.raw_actions.clear();
        self.base_rewards.clear();
        self.labels.clear();
        self.target_values.clear();
        self.terminated.clear();
        self.predictions.clear();
        self.policy_version = None;
        self.started = false;
    }

    fn finish(&mut self, episode_id: u64) -> Episode {
        let steps = self.base_rewards.len() as u32;
        let observations = self
            .spec
            .observation
            .iter()
            .zip(&mut self.columns)
            .map(|(field, column)| ObsColumn {
                name: field.name.clone(),
                shape: field.shape.iter().map(|&d| d as u32).collect(),
                data: match column {
                    ObsData::F32(c) => ObsData::F32(std::mem::take(c)),
                    ObsData::U8(c) => ObsData::U8(std::mem::take(c)),
                },
            })
            .collect();
        let targets = match self.spec.prediction {
            PredictionSpec::Classification { num_classes } => Targets::Class {
                num_classes: num_classes as u32,
                labels: std::mem::take(&mut self.labels),
            },
            PredictionSpec::Regression { dim, .. } => Targets::Regression {
                dim: dim as u32,
                values: std::mem::take(&mut self.target_values),
            },
        };
        let episode = Episode {
            actor_id: self.actor_id.clone(),
            episode_id,
            // The publisher numbers what it sends (`Episode::incarnation`).
            incarnation: 0,
            policy_version: self.policy_version.unwrap_or(0),
            task: self.spec.task.clone(),
            steps,
            observations,
            action_dim: self.spec.action_dim as u32,
            raw_actions: if self.raw_actions.len() == self.actions.len() {
                std::mem::take(&mut self.raw_actions)
            } else {
                self.raw_actions.clear();
                Vec::new()
            },
            actions: std::mem::take(&mut self.actions),
            base_rewards: std::mem::take(&mut self.base_rewards),
            targets,
            terminated: std::mem::take(&mut self.terminated),
            prediction_dim: self.prediction_dim as u32,
            predictions: std::mem::take(&mut self.predictions),
        };
        self.clear();
        episode
    }
}
