//! Published learning curves to draw and tabulate beside a run's (`tap plot --reference`,
//! `tap compare --reference`).
//!
//! A reference file is CSV with the header `method,curve,env_steps,mean,std`: one row per
//! point, the points of one series (`method/curve`, e.g. `crossq/train_final`) in order of env
//! steps. `docs/reference/circle-square-official.csv` holds the official implementation's
//! CircleSquare curves (mean and standard deviation over its seeds) in this form.

use anyhow::{bail, Context, Result};
use std::path::Path;

/// One published curve: `(env_steps, mean, std)` points, by env steps.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceCurve {
    /// `method/curve`.
    pub name: String,
    /// The points, env steps increasing.
    pub points: Vec<(f64, f64, f64)>,
}

impl ReferenceCurve {
    /// The mean and standard deviation at `env_steps`, linearly interpolated between the two
    /// points around it; `None` outside the curve.
    pub fn at(&self, env_steps: f64) -> Option<(f64, f64)> {
        let after = self.points.iter().position(|p| p.0 >= env_steps)?;
        let b = self.points[after];
        if after == 0 {
            return (b.0 == env_steps).then_some((b.1, b.2));
        }
        let a = self.points[after - 1];
        let t = (env_steps - a.0) / (b.0 - a.0);
        Some((a.1 + t * (b.1 - a.1), a.2 + t * (b.2 - a.2)))
    }
}

/// The series of the reference file `path`, in the order they first appear; with `only`
/// non-empty, just the series named there (each must exist).
pub fn load(path: &Path, only: &[String]) -> Result<Vec<ReferenceCurve>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the reference curves {}", path.display()))?;
    let curves = parse(&text).with_context(|| format!("in {}", path.display()))?;
    if only.is_empty() {
        return Ok(curves);
    }
    only.iter()
        .map(|name| {
            curves
                .iter()
                .find(|c| &c.name == name)
                .cloned()
                .with_context(|| {
                    let known: Vec<&str> = curves.iter().map(|c| c.name.as_str()).collect();
                    format!(
                        "no reference series `{name}` in {} (it has: {})",
                        path.display(),
                        known.join(", ")
                    )
                })
        })
        .collect()
}

/// Parses reference CSV text (see the module doc).
pub fn parse(text: &str) -> Result<Vec<ReferenceCurve>> {
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, header)) if header.trim() == "method,curve,env_steps,mean,std" => {}
        _ => bail!("the first line must be the header `method,curve,env_steps,mean,std`"),
    }
    let mut curves: Vec<ReferenceCurve> = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        let [method, curve, x, mean, std] = cols[..] else {
            bail!("line {}: expected 5 columns, found {}", i + 1, cols.len());
        };
        let number = |s: &str, what: &str| -> Result<f64> {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .with_context(|| format!("line {}: {what} `{s}` is not a finite number", i + 1))
        };
        let point = (
            number(x, "env_steps")?,
            number(mean, "mean")?,
            number(std, "std")?,
        );
        let name = format!("{method}/{curve}");
        match curves.iter_mut().find(|c| c.name == name) {
            Some(c) => {
                if c.points.last().is_some_and(|p| p.0 >= point.0) {
                    bail!("line {}: `{name}`'s env steps must increase", i + 1);
                }
                c.points.push(point);
            }
            None => curves.push(ReferenceCurve {
                name,
                points: vec![point],
            }),
        }
    }
    if curves.is_empty() {
        bail!("no points");
    }
    Ok(curves)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn series_interpolation_and_errors() {
        let text = "method,curve,env_steps,mean,std\n\
                    a,final,0,0.5,0.1\n\
                    b,avg,0,0.4,0\n\
                    a,final,100,0.7,0.3\n";
        let curves = parse(text).unwrap();
        assert_eq!(curves.len(), 2);
        assert_eq!(curves[0].name, "a/final");
        let (mean, std) = curves[0].at(25.0).unwrap();
        assert!((mean - 0.55).abs() < 1e-12 && (std - 0.15).abs() < 1e-12);
        assert_eq!(curves[0].at(0.0), Some((0.5, 0.1)));
        assert_eq!(curves[0].at(100.0), Some((0.7, 0.3)));
        assert_eq!(curves[0].at(101.0), None);
        assert_eq!(curves[0].at(-1.0), None);

        let err = |t: &str| format!("{:#}", parse(t).unwrap_err());
        assert!(err("x,y\n").contains("header"));
        assert!(err("method,curve,env_steps,mean,std\na,b,1,2\n").contains("line 2"));
        assert!(err("method,curve,env_steps,mean,std\na,b,1,nan,0\n").contains("mean `nan`"));
        assert!(
            err("method,curve,env_steps,mean,std\na,b,5,1,0\na,b,5,1,0\n").contains("increase")
        );
        assert!(err("method,curve,env_steps,mean,std\n").contains("no points"));
    }

    #[test]
    fn the_shipped_official_curves_load() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../docs/reference/circle-square-official.csv");
        let curves = load(&path, &[]).unwrap();
        let names: Vec<&str> = curves.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "crossq/train_final",
                "crossq/train_avg",
                "sac/train_final",
                "sac/train_avg",
                "rand_act/train_final",
                "rand_act/train_avg"
            ]
        );
        // The paper's table: CrossQ 0.96-0.97, SAC 0.97 (0.95 in the code release), random
        // actions 0.68 at best, final-step accuracy at 250k env steps.
        let last = |name: &str| {
            let c = curves.iter().find(|c| c.name == name).unwrap();
            c.at(250_000.0).unwrap().0
        };
        assert!((last("crossq/train_final") - 0.967).abs() < 1e-3);
        assert!((last("sac/train_final") - 0.947).abs() < 1e-3);
        assert!(last("rand_act/train_final") < 0.6);
        let only = load(&path, &["sac/train_final".into()]).unwrap();
        assert_eq!(only.len(), 1);
        let missing = load(&path, &["sac/final".into()]).unwrap_err();
        assert!(format!("{missing:#}").contains("it has: crossq/train_final"));
    }
}
