//! Whole-episode batches as tensors: what one update consumes.
//!
//! Shapes, for `B` episodes padded to `T` transitions (the longest in the batch):
//! `fields[k]: [B, T + 1, shape_k...]` (observations `o_0..o_T`), `actions: [B, T, A]`,
//! `base_rewards, terminated, valid: [B, T]`, and targets `labels: [B, T]` (classification) or
//! `values: [B, T, D]` (regression). `valid` is 1 for real transitions, 0 for padding.

use tap_proto::{Episode, ObsData, Targets};
use tch::{Device, Kind, Tensor};

/// The prediction targets of a batch.
#[derive(Debug)]
pub enum BatchTargets {
    /// Class labels `[B, T]` (int64).
    Class(Tensor),
    /// Regression values `[B, T, D]`.
    Values(Tensor),
}

/// A batch of whole episodes.
#[derive(Debug)]
pub struct EpisodeBatch {
    /// Observation fields, each `[B, T + 1, shape...]`.
    pub fields: Vec<Tensor>,
    /// `[B, T, A]`.
    pub actions: Tensor,
    /// `[B, T, A]` pre-squash samples (`actions = tanh(raw)`), when every episode has them.
    pub raw_actions: Option<Tensor>,
    /// `[B, T]`.
    pub base_rewards: Tensor,
    /// `[B, T]`, 1.0 where the episode terminated with that transition.
    pub terminated: Tensor,
    /// `[B, T]`, 1.0 for real transitions, 0.0 for padding.
    pub valid: Tensor,
    /// The targets.
    pub targets: BatchTargets,
    /// The actors' own predictions `[B, T, P]`, when they made any.
    pub actor_predictions: Option<Tensor>,
    /// Policy versions of the episodes.
    pub policy_versions: Vec<u64>,
}

/// Why episodes cannot form one batch.
#[derive(Debug, PartialEq)]
pub struct BatchError(pub String);

impl std::fmt::Display for BatchError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BatchError {}

fn pad_rows<T: Copy>(rows: &[T], row_len: usize, rows_wanted: usize, fill: T) -> Vec<T> {
    let mut out = rows.to_vec();
    out.resize(rows_wanted * row_len, fill);
    out
}

impl EpisodeBatch {
    /// Stacks validated episodes of one task (same fields, action and target sizes).
    pub fn from_episodes(episodes: &[Episode], device: Device) -> Result<Self, BatchError> {
        let first = episodes
            .first()
            .ok_or_else(|| BatchError("an empty batch".into()))?;
        let b = episodes.len() as i64;
        let t = episodes.iter().map(|e| e.steps).max().unwrap_or(0) as usize;
        let a = first.action_dim as usize;
        for e in episodes {
            let same_fields = e.observations.len() == first.observations.len()
                && e.observations
                    .iter()
                    .zip(&first.observations)
                    .all(|(x, y)| x.name == y.name && x.shape == y.shape);
            if !same_fields || e.action_dim != first.action_dim || e.task != first.task {
                return Err(BatchError(format!(
                    "episode {} of `{}` does not match the batch's layout",
                    e.episode_id, e.actor_id
                )));
            }
        }
        let mut fields = Vec::new();
        for (k, column) in first.observations.iter().enumerate() {
            let per_row: usize = column.shape.iter().map(|&d| d as usize).product();
            let mut shape = vec![b, t as i64 + 1];
            shape.extend(column.shape.iter().map(|&d| i64::from(d)));
            let tensor = match &column.data {
                ObsData::F32(_) => {
                    let mut all = Vec::with_capacity(episodes.len() * (t + 1) * per_row);
                    for e in episodes {
                        let ObsData::F32(v) = &e.observations[k].data else {
                            return Err(BatchError("mixed observation types".into()));
                        };
                        // Padding repeats nothing meaningful; it is masked out by `valid`.
                        all.extend(pad_rows(v, per_row, t + 1, 0.0));
                    }
                    Tensor::from_slice(&all)
                }
                ObsData::U8(_) => {
                    let mut all = Vec::with_capacity(episodes.len() * (t + 1) * per_row);
                    for e in episodes {
                        let ObsData::U8(v) = &e.observations[k].data else {
                            return Err(BatchError("mixed observation types".into()));
                        };
                        all.extend(pad_rows(v, per_row, t + 1, 0));
                    }
                    Tensor::from_slice(&all)
                }
            };
            fields.push(tensor.view(shape.as_slice()).to_device(device));
        }
        let mut actions = Vec::new();
        let mut rewards = Vec::new();
        let mut terminated = Vec::new();
        let mut valid = Vec::new();
        let mut predictions = Vec::new();
        let pdim = first.prediction_dim as usize;
        for e in episodes {
            actions.extend(pad_rows(&e.actions, a, t, 0.0));
            rewards.extend(pad_rows(&e.base_rewards, 1, t, 0.0));
            let done: Vec<f32> = e
                .terminated
                .iter()
                .map(|&d| f32::from(u8::from(d)))
                .collect();
            terminated.extend(pad_rows(&done, 1, t, 0.0));
            valid.extend((0..t).map(|i| if i < e.steps as usize { 1f32 } else { 0.0 }));
            if pdim > 0 && e.prediction_dim as usize == pdim {
                predictions.extend(pad_rows(&e.predictions, pdim, t, 0.0));
            }
        }
        let targets = match &first.targets {
            Targets::Class { .. } => {
                let mut labels = Vec::new();
                for e in episodes {
                    let Targets::Class { labels: l, .. } = &e.targets else {
                        return Err(BatchError("mixed target kinds".into()));
                    };
                    labels.extend(pad_rows(
                        &l.iter().map(|&x| i64::from(x)).collect::<Vec<_>>(),
                        1,
                        t,
                        0,
                    ));
                }
                BatchTargets::Class(
                    Tensor::from_slice(&labels)
                        .view([b, t as i64])
                        .to_device(device),
                )
            }
            Targets::Regression { dim, .. } => {
                let mut values = Vec::new();
                for e in episodes {
                    let Targets::Regression { values: v, .. } = &e.targets else {
                        return Err(BatchError("mixed target kinds".into()));
                    };
                    values.extend(pad_rows(v, *dim as usize, t, 0.0));
                }
                BatchTargets::Values(
                    Tensor::from_slice(&values)
                        .view([b, t as i64, i64::from(*dim)])
                        .to_device(device),
                )
            }
        };
        let bt = |v: Vec<f32>| Tensor::from_slice(&v).view([b, t as i64]).to_device(device);
        let actor_predictions =
            (predictions.len() == episodes.len() * t * pdim && pdim > 0).then(|| {
                Tensor::from_slice(&predictions)
                    .view([b, t as i64, pdim as i64])
                    .to_device(device)
            });
        let raw_actions = episodes.iter().all(|e| !e.raw_actions.is_empty()).then(|| {
            let raw: Vec<f32> = episodes
                .iter()
                .flat_map(|e| pad_rows(&e.raw_actions, a, t, 0.0))
                .collect();
            Tensor::from_slice(&raw)
                .view([b, t as i64, a as i64])
                .to_device(device)
        });
        Ok(Self {
            fields,
            raw_actions,
            actions: Tensor::from_slice(&actions)
                .view([b, t as i64, a as i64])
                .to_device(device),
            base_rewards: bt(rewards),
            terminated: bt(terminated),
            valid: bt(valid),
            targets,
            actor_predictions,
            policy_versions: episodes.iter().map(|e| e.policy_version).collect(),
        })
    }

    /// Checks that the batch fits `spec` (fields, action size, episode length), so episodes of
    /// another task are refused with a message instead of failing inside the network.
    pub fn check_fits(&self, spec: &tap_net::nn::network::NetworkSpec) -> Result<(), BatchError> {
        if self.fields.len() != spec.fields.len() {
            return Err(BatchError(format!(
                "{} observation fields, the network takes {}",
                self.fields.len(),
                spec.fields.len()
            )));
        }
        for (t, f) in self.fields.iter().zip(&spec.fields) {
            if t.size()[2..] != f.shape[..] {
                return Err(BatchError(format!(
                    "field `{}` has shape {:?}, the network takes {:?}",
                    f.name,
                    &t.size()[2..],
                    f.shape
                )));
            }
        }
        if self.actions.size()[2] != spec.action_dim {
            return Err(BatchError(format!(
                "actions of {} values, the network takes {}",
                self.actions.size()[2],
                spec.action_dim
            )));
        }
        if self.steps() + 1 > spec.transformer.max_steps {
            return Err(BatchError(format!(
                "episodes of {} steps, the network takes at most {}",
                self.steps(),
                spec.transformer.max_steps - 1
            )));
        }
        Ok(())
    }

    /// Episodes in the batch.
    pub fn len(&self) -> i64 {
        self.actions.size()[0]
    }

    /// Whether the batch is empty (never: construction refuses it).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Transitions per episode (after padding).
    pub fn steps(&self) -> i64 {
        self.actions.size()[1]
    }

    /// Kind of the float tensors.
    pub fn kind(&self) -> Kind {
        self.actions.kind()
    }

    /// The episodes at `index` (`[n]`, int64), in that order: a minibatch.
    pub fn select(&self, index: &Tensor) -> EpisodeBatch {
        let pick = |t: &Tensor| t.index_select(0, &index.to_device(t.device()));
        let rows: Vec<i64> = Vec::<i64>::try_from(index).unwrap_or_default();
        EpisodeBatch {
            fields: self.fields.iter().map(pick).collect(),
            actions: pick(&self.actions),
            raw_actions: self.raw_actions.as_ref().map(pick),
            base_rewards: pick(&self.base_rewards),
            terminated: pick(&self.terminated),
            valid: pick(&self.valid),
            targets: match &self.targets {
                BatchTargets::Class(t) => BatchTargets::Class(pick(t)),
                BatchTargets::Values(t) => BatchTargets::Values(pick(t)),
            },
            actor_predictions: self.actor_predictions.as_ref().map(pick),
            policy_versions: rows
                .iter()
                .filter_map(|&i| self.policy_versions.get(i as usize).copied())
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tap_proto::fixtures;

    #[test]
    fn stacks_and_pads_episodes() {
        let a = fixtures::episode("a", 0, 4);
        let b = fixtures::episode("a", 1, 2);
        let batch = EpisodeBatch::from_episodes(&[a.clone(), b], Device::Cpu).unwrap();
        assert_eq!(batch.fields[0].size(), [2, 5, 5, 5, 1]);
        assert_eq!(batch.actions.size(), [2, 4, 2]);
        assert_eq!(
            Vec::<f32>::try_from(batch.valid.flatten(0, -1)).unwrap(),
            [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]
        );
        assert_eq!(
            Vec::<f32>::try_from(batch.terminated.flatten(0, -1)).unwrap(),
            [0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0]
        );
        let BatchTargets::Class(labels) = &batch.targets else {
            panic!()
        };
        assert_eq!(
            Vec::<i64>::try_from(labels.flatten(0, -1)).unwrap(),
            [0, 0, 0, 0, 1, 1, 0, 0]
        );
        let ObsData::F32(g) = &a.observations[0].data else {
            panic!()
        };
        let got = batch.fields[0].get(0).get(3).flatten(0, -1);
        assert_eq!(Vec::<f32>::try_from(got).unwrap(), g[3 * 25..4 * 25]);
        assert!(batch.actor_predictions.is_none());
    }

    #[test]
    fn refuses_mixed_layouts() {
        let a = fixtures::episode("a", 0, 4);
        let mut b = fixtures::episode("a", 1, 4);
        b.observations[1].name = "other".into();
        assert!(EpisodeBatch::from_episodes(&[a, b], Device::Cpu).is_err());
        assert!(EpisodeBatch::from_episodes(&[], Device::Cpu).is_err());
    }
}
