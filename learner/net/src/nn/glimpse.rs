//! HAM's glimpse network (`docs/reference/official-implementation.md` "HAM baseline": "a glimpse net, 64 units for the reading, 64
//! for the location"; Fleer et al. 2020 after Mnih et al.'s RAM): what the sensor read and where
//! it read it are embedded separately, then side by side feed the LSTM.
//!
//! ```text
//! g_t = concat( ReLU(Dense_r(reading_t)), ReLU(Dense_l(location_t)) )
//! ```
//! `reading_t` is every observation field but the location fields, flattened and concatenated in
//! the task's key order; `location_t` the location fields (CircleSquare: `glimpse_pos`).

use tch::{nn, Tensor};

/// Sizes of the glimpse network and which fields are the location (`[network.glimpse]`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GlimpseConfig {
    /// Units embedding the reading.
    pub reading: i64,
    /// Units embedding the location.
    pub location: i64,
    /// Observation fields that are the sensor's location.
    pub location_fields: Vec<String>,
}

impl Default for GlimpseConfig {
    fn default() -> Self {
        Self {
            reading: 64,
            location: 64,
            location_fields: vec!["glimpse_pos".into()],
        }
    }
}

/// The glimpse network.
#[derive(Debug)]
pub struct GlimpseNet {
    reading: nn::Linear,
    location: nn::Linear,
    is_location: Vec<bool>,
}

impl GlimpseConfig {
    /// Which fields are the location and the reading's and the location's input widths, for
    /// fields `names` embedded `widths` wide; fails when a location field is missing or either
    /// side would be empty.
    pub fn split(&self, names: &[&str], widths: &[i64]) -> Result<(Vec<bool>, i64, i64), String> {
        if let Some(missing) = self
            .location_fields
            .iter()
            .find(|f| !names.contains(&f.as_str()))
        {
            return Err(format!(
                "glimpse location field `{missing}` is not an observation field (the task has {names:?})"
            ));
        }
        let is_location: Vec<bool> = names
            .iter()
            .map(|n| self.location_fields.iter().any(|f| f == n))
            .collect();
        let width_of = |location: bool| -> i64 {
            widths
                .iter()
                .zip(&is_location)
                .filter(|(_, &l)| l == location)
                .map(|(w, _)| w)
                .sum()
        };
        let (reading_in, location_in) = (width_of(false), width_of(true));
        if reading_in == 0 || location_in == 0 {
            return Err(format!(
                "the glimpse network needs reading and location fields; location {:?} of {names:?}",
                self.location_fields
            ));
        }
        Ok((is_location, reading_in, location_in))
    }
}

impl GlimpseNet {
    /// A glimpse network over per-step field embeddings of `widths` (one per field, named
    /// `names`); fails as [`GlimpseConfig::split`] does.
    pub fn new(
        path: &nn::Path,
        names: &[&str],
        widths: &[i64],
        config: &GlimpseConfig,
    ) -> Result<Self, String> {
        let (is_location, reading_in, location_in) = config.split(names, widths)?;
        Ok(Self {
            reading: nn::linear(
                path / "reading",
                reading_in,
                config.reading,
                Default::default(),
            ),
            location: nn::linear(
                path / "location",
                location_in,
                config.location,
                Default::default(),
            ),
            is_location,
        })
    }

    /// Output width.
    pub fn width(&self) -> i64 {
        self.reading.ws.size()[0] + self.location.ws.size()[0]
    }

    /// `g_t` `[B, T, width]` of the fields' per-step embeddings `[B, T, w_k]`.
    pub fn forward(&self, parts: &[Tensor]) -> Tensor {
        let pick = |location: bool| -> Vec<&Tensor> {
            parts
                .iter()
                .zip(&self.is_location)
                .filter(|(_, &l)| l == location)
                .map(|(p, _)| p)
                .collect()
        };
        let reading = Tensor::cat(&pick(false), -1).apply(&self.reading).relu();
        let location = Tensor::cat(&pick(true), -1).apply(&self.location).relu();
        Tensor::cat(&[reading, location], -1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn reading_and_location_are_embedded_apart() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let names = ["glimpse", "glimpse_pos", "time_step"];
        let net =
            GlimpseNet::new(&vs.root(), &names, &[25, 2, 1], &GlimpseConfig::default()).unwrap();
        assert_eq!(net.width(), 128);
        let opts = (Kind::Float, Device::Cpu);
        let parts = [
            Tensor::rand([2, 3, 25], opts),
            Tensor::rand([2, 3, 2], opts),
            Tensor::rand([2, 3, 1], opts),
        ];
        let g = net.forward(&parts);
        assert_eq!(g.size(), [2, 3, 128]);
        assert!(g.min().double_value(&[]) >= 0.0);
        // Moving the location changes only the location half.
        let moved = [
            parts[0].shallow_clone(),
            &parts[1] + 1.0,
            parts[2].shallow_clone(),
        ];
        let g2 = net.forward(&moved);
        let diff = |a: i64, n: i64| {
            (g.narrow(2, a, n) - g2.narrow(2, a, n))
                .abs()
                .max()
                .double_value(&[])
        };
        assert_eq!(diff(0, 64), 0.0);
        assert!(diff(64, 64) > 0.0);
        let wrong = GlimpseConfig {
            location_fields: vec!["sensor_pos".into()],
            ..GlimpseConfig::default()
        };
        let err = GlimpseNet::new(&(vs.root() / "x"), &names, &[25, 2, 1], &wrong).unwrap_err();
        assert!(err.contains("sensor_pos"), "{err}");
    }
}
