//! Turning a training configuration and a task's spec into the network's and the update's
//! settings, in one place, so learner, actors and evaluation build the same network.

use crate::config::{BackboneKind, ConfigError, TrainConfig};
use tap_actor::env::{EnvSpec, FieldKind};
use tap_learner::agent::Algorithm;
use tap_net::nn::lstm::LstmConfig;
use tap_net::nn::network::{NetworkSpec, ObsField};
use tap_net::nn::transformer::TransformerConfig;
use tap_net::nn::vit::VitConfig;

/// The network for `env` under `config`.
pub fn network_spec(config: &TrainConfig, env: &EnvSpec) -> NetworkSpec {
    let n = &config.network;
    NetworkSpec {
        fields: env
            .observation
            .iter()
            .map(|f| ObsField {
                name: f.name.clone(),
                shape: f.shape.iter().map(|&d| d as i64).collect(),
                is_u8: f.kind == FieldKind::U8,
            })
            .collect(),
        action_dim: env.action_dim as i64,
        prediction_dim: env.prediction.dim() as i64,
        transformer: TransformerConfig {
            width: n.width,
            layers: n.layers,
            heads: n.heads,
            mlp_width: n.mlp_width,
            dropout: n.dropout,
            final_layer_norm: n.final_layer_norm,
            // o_0..o_T
            max_steps: i64::from(env.step_limit) + 1,
        },
        vit: vit_config(env, n.dropout),
        lstm: match n.backbone {
            BackboneKind::Transformer => None,
            BackboneKind::Lstm => Some(LstmConfig {
                width: n.lstm_width,
                embedding: n.lstm_embedding.clone(),
            }),
        },
        glimpse: n.glimpse.clone(),
        policy: n.policy,
        critic_norm: config.agent.critic_norms(),
    }
}

/// What only the task can show is wrong with `config`: glimpse location fields it lacks, HAM
/// on a task it cannot reward (HAM rewards right classifications).
pub fn check_against_task(config: &TrainConfig, env: &EnvSpec) -> Result<(), ConfigError> {
    if config.agent.algorithm == Algorithm::Ham
        && !matches!(
            env.prediction,
            tap_actor::env::PredictionSpec::Classification { .. }
        )
    {
        return Err(ConfigError::Field {
            field: "agent.algorithm".into(),
            message: format!(
                "ham rewards right classifications, and `{}` is a regression task",
                config.task.id
            ),
        });
    }
    if let Err(e) = network_spec(config, env).validate() {
        return Err(ConfigError::Field {
            field: "network.glimpse.location_fields".into(),
            message: e.to_string(),
        });
    }
    Ok(())
}

/// The ViT for the task's image field (`H x W x C`, flattened below 101 values): its side and
/// channels follow the field (RGB Taxim images, or one depth channel).
fn vit_config(env: &EnvSpec, dropout: f64) -> VitConfig {
    let image = env
        .observation
        .iter()
        .find(|f| f.len() >= tap_net::nn::network::FLATTEN_BELOW as usize && f.shape.len() == 3);
    let mut vit = VitConfig {
        dropout,
        ..VitConfig::default()
    };
    if let Some(f) = image {
        vit.image = f.shape[0] as i64;
        vit.channels = f.shape[2] as i64;
    }
    vit
}

#[cfg(test)]
mod tests {
    use super::*;
    use tap_actor::env::{registry, Split};

    /// Every file in `configs/` parses, passes the checks against its task and builds its
    /// network (the ViT for image tasks, the LSTM, HAM's glimpse network).
    #[test]
    fn every_shipped_config_builds_its_network() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs");
        let mut built = Vec::new();
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                continue;
            }
            let config = TrainConfig::load(&path, &[]).unwrap();
            let env = registry::make(&config.task.id, Split::Train)
                .unwrap()
                .spec()
                .clone();
            check_against_task(&config, &env)
                .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            let vs = tch::nn::VarStore::new(tch::Device::Cpu);
            let net = tap_net::nn::network::TapNetwork::new(&vs, network_spec(&config, &env));
            assert!(net.feature_width() > 0);
            built.push(config.run.name);
        }
        for name in [
            "circle-square-ham",
            "tactile-mnist-crossq-lstm",
            "tactile-mnist-ppo",
        ] {
            assert!(built.iter().any(|b| b == name), "{name} in {built:?}");
        }
        assert!(built.len() >= 23, "{built:?}");
    }
}
