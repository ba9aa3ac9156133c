//! `tap sensor`: the simulated GelSight Mini on its own, so users can check the optical model
//! against their own sensor data.

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use tap_actor::sensor::npy::{encode_f32, NpyArray};
use tap_actor::sensor::taxim::{default_calibration_dir, Calibration, Taxim};

/// Sensor commands.
#[derive(Subcommand, Debug)]
pub enum SensorCommand {
    /// Render a height map through Taxim's optical model.
    Render(RenderArgs),
}

/// `tap sensor render`.
#[derive(Args, Debug)]
pub struct RenderArgs {
    /// The height map: mm in the sensor frame, relative to the gel's furthest point (negative =
    /// pressed into the gel), rows x columns (64 x 64 for the GelSight Mini tasks); `.npy` or
    /// `.json` (nested lists).
    #[arg(long)]
    height_map: PathBuf,
    /// Output image: `.png` (8-bit RGB), `.npy` (rows x columns x 3 float32 in [0, 1]) or `.json`.
    #[arg(long)]
    out: PathBuf,
    /// Cast shadows (Taxim's shadow model).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    shadow: bool,
    /// Taxim's contact scale (the tactile tasks use 0.6; the calibration file says 0.4).
    #[arg(long, default_value_t = tap_actor::env::tactile::CONTACT_SCALE)]
    contact_scale: f64,
    /// The calibration folder (default: the one scripts/setup.sh installs, or TAP_TAXIM_CALIB).
    #[arg(long)]
    calibration: Option<PathBuf>,
}

/// Runs a sensor command.
pub fn run(cmd: SensorCommand) -> Result<()> {
    match cmd {
        SensorCommand::Render(args) => render(args),
    }
}

fn render(args: RenderArgs) -> Result<()> {
    let (h, w, values) = read_height_map(&args.height_map)?;
    let dir = args.calibration.unwrap_or_else(default_calibration_dir);
    let calib = Calibration::load(&dir).map_err(|e| anyhow!(e))?;
    let taxim = Taxim::new(&calib, h, w, Some(args.contact_scale));
    let img = taxim.render(&values, args.shadow);
    write_image(&args.out, h, w, &img.data)?;
    eprintln!(
        "rendered {h} x {w} (shadow {}) to {}",
        args.shadow,
        args.out.display()
    );
    Ok(())
}

fn read_height_map(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let (shape, values): (Vec<usize>, Vec<f64>) = match ext {
        "npy" => {
            let a = NpyArray::read(path).map_err(|e| anyhow!(e))?;
            (a.shape, a.values)
        }
        "json" => {
            let text =
                std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            let rows: Vec<Vec<f64>> = serde_json::from_slice(&text).with_context(|| {
                format!(
                    "{}: expected a JSON list of rows of numbers",
                    path.display()
                )
            })?;
            let w = rows.first().map_or(0, Vec::len);
            if rows.iter().any(|r| r.len() != w) {
                bail!("{}: rows of different lengths", path.display());
            }
            (vec![rows.len(), w], rows.into_iter().flatten().collect())
        }
        _ => bail!("{}: the height map must be .npy or .json", path.display()),
    };
    if shape.len() != 2 || shape[0] < 3 || shape[1] < 3 {
        bail!(
            "{}: the height map must be 2-D (rows x columns, at least 3 x 3), got {shape:?}",
            path.display()
        );
    }
    if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
        bail!("{}: the height map holds {bad}", path.display());
    }
    Ok((
        shape[0],
        shape[1],
        values.iter().map(|&v| v as f32).collect(),
    ))
}

fn write_image(path: &Path, h: usize, w: usize, rgb: &[f32]) -> Result<()> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let bytes = match ext {
        "png" => tap_analysis::png::encode(w, h, 3, &tap_analysis::png::to_bytes(rgb)),
        "npy" => encode_f32(&[h, w, 3], rgb),
        "json" => {
            let rows: Vec<Vec<&[f32]>> = rgb
                .chunks_exact(w * 3)
                .map(|row| row.chunks_exact(3).collect())
                .collect();
            serde_json::to_vec(&rows)?
        }
        _ => bail!("{}: the output must be .png, .npy or .json", path.display()),
    };
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}
