//! Published learning curves to draw and tabulate beside a run's (`tap plot --reference`,
//! `tap compare --reference`).
//!
//! A reference file is CSV with the header `method,curve,env_steps,mean,std`: one row per
//! point, the points of one series (`method/curve`, e.g. `crossq/train_final`) in order of env
//! steps. `docs/reference/circle-square-official.csv` holds the official implementation's
//! CircleSquare curves (mean and standard deviation over its seeds) in this form.

use crate::error::{AnalysisError, Result};
use std::path::Path;

/// What is wrong with a reference-curve file.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum ReferenceError {
    /// The first line is not the header.
    #[error("the first line must be the header `method,curve,env_steps,mean,std`")]
    Header,
    /// A row has the wrong number of columns.
    #[error("line {line}: expected 5 columns, found {found}")]
    Columns {
        /// The 1-based line.
        line: usize,
        /// How many it has.
        found: usize,
    },
    /// A number is not a finite number.
    #[error("line {line}: {column} `{value}` is not a finite number")]
    NotANumber {
        /// The 1-based line.
        line: usize,
        /// `env_steps`, `mean` or `std`.
        column: &'static str,
        /// The text found.
        value: String,
    },
    /// A series' env steps do not increase.
    #[error("line {line}: `{series}`'s env steps must increase")]
    NotIncreasing {
        /// The 1-based line.
        line: usize,
        /// The series, `method/curve`.
        series: String,
    },
    /// The file has a header and nothing else.
    #[error("no points")]
    Empty,
    /// A series asked for is not in the file.
    #[error("no reference series `{name}` (it has: {})", known.join(", "))]
    NoSeries {
        /// The series asked for.
        name: String,
        /// Those the file has.
        known: Vec<String>,
    },
}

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
        .map_err(|e| AnalysisError::file("reading the reference curves", path, e))?;
    let in_file = |source| AnalysisError::Reference {
        path: path.to_owned(),
        source,
    };
    let curves = parse(&text).map_err(in_file)?;
    if only.is_empty() {
        return Ok(curves);
    }
    only.iter()
        .map(|name| {
            curves
                .iter()
                .find(|c| &c.name == name)
                .cloned()
                .ok_or_else(|| {
                    in_file(ReferenceError::NoSeries {
                        name: name.clone(),
                        known: curves.iter().map(|c| c.name.clone()).collect(),
                    })
                })
        })
        .collect()
}

/// Parses reference CSV text (see the module doc).
pub fn parse(text: &str) -> Result<Vec<ReferenceCurve>, ReferenceError> {
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, header)) if header.trim() == "method,curve,env_steps,mean,std" => {}
        _ => return Err(ReferenceError::Header),
    }
    let mut curves: Vec<ReferenceCurve> = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        let [method, curve, x, mean, std] = cols[..] else {
            return Err(ReferenceError::Columns {
                line: i + 1,
                found: cols.len(),
            });
        };
        let number = |s: &str, column: &'static str| {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| ReferenceError::NotANumber {
                    line: i + 1,
                    column,
                    value: s.to_owned(),
                })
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
                    return Err(ReferenceError::NotIncreasing {
                        line: i + 1,
                        series: name,
                    });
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
        return Err(ReferenceError::Empty);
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

        let err = |t: &str| parse(t).unwrap_err().to_string();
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
                "rand_act/train_avg",
                "crossq_lstm/train_avg",
                "sac_lstm/train_avg"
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
        // The LSTM baselines run to 1M env steps and are still near chance at 250k (Fig. 4).
        let lstm = |name: &str, at: f64| {
            let c = curves.iter().find(|c| c.name == name).unwrap();
            c.at(at).unwrap().0
        };
        assert!((lstm("crossq_lstm/train_avg", 999_996.0) - 0.702).abs() < 1e-3);
        assert!((lstm("sac_lstm/train_avg", 999_996.0) - 0.722).abs() < 1e-3);
        assert!(lstm("crossq_lstm/train_avg", 250_000.0) < 0.55);
        let only = load(&path, &["sac/train_final".into()]).unwrap();
        assert_eq!(only.len(), 1);
        let missing = load(&path, &["sac/final".into()]).unwrap_err();
        let AnalysisError::Reference {
            path: named,
            source,
        } = &missing
        else {
            panic!("{missing:?}");
        };
        assert_eq!(named, &path);
        assert!(matches!(source, ReferenceError::NoSeries { name, .. } if name == "sac/final"));
        assert!(source.to_string().contains("it has: crossq/train_final"));
    }

    #[test]
    fn the_shipped_official_tactile_curves_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/reference");
        let at = |curves: &[ReferenceCurve], name: &str, x: f64| {
            let c = curves.iter().find(|c| c.name == name).unwrap();
            c.at(x).unwrap().0
        };
        let digits = load(&dir.join("tactile-mnist-official.csv"), &[]).unwrap();
        assert_eq!(digits.len(), 6);
        // The official TactileMNIST CrossQ final-step accuracy: 0.58 at 0.5M, 0.69 at 1M,
        // 0.88 at 5M env steps; random actions stay below.
        assert!((at(&digits, "crossq/eval_final", 500_000.0) - 0.58).abs() < 0.03);
        assert!((at(&digits, "crossq/eval_final", 1_000_000.0) - 0.69).abs() < 0.03);
        assert!((at(&digits, "crossq/eval_final", 4_988_036.0) - 0.88).abs() < 0.01);
        assert!(at(&digits, "rand_act/eval_final", 4_988_036.0) < 0.75);
        let wrench = load(&dir.join("toolbox-official.csv"), &[]).unwrap();
        assert_eq!(wrench.len(), 18);
        // Toolbox CrossQ: 1.94 cm and 0.236 rad after the last touch at 10M env steps.
        assert!((at(&wrench, "crossq/eval_final_lin", 1e7) - 0.0194).abs() < 1e-3);
        assert!((at(&wrench, "crossq/eval_final_ang", 1e7) - 0.236).abs() < 0.01);
        // The per-touch file is not a curve over env steps, and says so in its header.
        let per_touch = dir.join("tactile-mnist-official-per-touch.csv");
        let text = std::fs::read_to_string(&per_touch).unwrap();
        assert_eq!(parse(&text), Err(ReferenceError::Header));
        let touches = text
            .lines()
            .filter(|l| l.starts_with("crossq,eval_acc_vec,"))
            .count();
        assert_eq!(touches, 16);
    }
}
