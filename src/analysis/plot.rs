//! `tap plot`: learning curves from runs' `metrics.csv` as a PNG (for the docs; TensorBoard reads
//! the event files for everything else).
//!
//! One line per (run, metric), against env steps; optional moving-average smoothing; axes with
//! numeric ticks and a legend (a 3x5 pixel font). Colours are fixed per line, in the order given
//! (also printed to stdout, so a caption can name them). Published curves (`--reference`, see
//! [`crate::reference`]) are drawn dashed, with their mean +- one standard deviation as thin
//! lines of the same colour.

use crate::reference::ReferenceCurve;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

/// Arguments of `tap plot`.
#[derive(Args, Debug)]
pub struct PlotArgs {
    /// Run folders (each holding metrics.csv); one line per run and metric.
    #[arg(long = "run", required = true)]
    runs: Vec<PathBuf>,
    /// Metrics to draw (names as in metrics.csv).
    #[arg(long = "metric", default_values_t = ["train/accuracy".to_string(), "eval/final_accuracy".to_string()])]
    metrics: Vec<String>,
    /// Moving-average window (points) applied to each line.
    #[arg(long, default_value_t = 1)]
    smooth: usize,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Fixed y range (e.g. `0.4 1.0`), so plots of different runs compare.
    #[arg(long, num_args = 2)]
    y_range: Option<Vec<f64>>,
    /// Image width and height in pixels.
    #[arg(long, default_values_t = [900, 520], num_args = 2)]
    size: Vec<usize>,
    #[command(flatten)]
    reference: ReferenceArgs,
}

/// Published curves to draw beside the runs' (shared by `tap plot` and `tap compare`).
#[derive(Args, Debug)]
pub struct ReferenceArgs {
    /// A reference-curve CSV (`method,curve,env_steps,mean,std`), e.g.
    /// `docs/reference/circle-square-official.csv`, the official implementation's curves.
    #[arg(long = "reference")]
    pub file: Option<PathBuf>,
    /// Only these series of the reference file (`method/curve`, e.g. `crossq/train_final`;
    /// repeatable); all of them if none is given.
    #[arg(long = "reference-series", requires = "file")]
    pub series: Vec<String>,
}

impl ReferenceArgs {
    /// The chosen reference curves (none without `--reference`).
    pub fn load(&self) -> Result<Vec<ReferenceCurve>> {
        self.file
            .as_deref()
            .map_or(Ok(Vec::new()), |f| crate::reference::load(f, &self.series))
    }
}

/// One line to draw: a label and its `(env_steps, value)` points.
#[derive(Clone, Debug, PartialEq)]
pub struct Curve {
    /// What the legend calls it.
    pub label: String,
    /// The points, by env steps.
    pub points: Vec<(f64, f64)>,
}

const COLOURS: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

/// 3x5 glyphs of `0-9 A-Z k . - / _ ( ) : + =` (and a blank), one row per `u8` (low 3 bits,
/// left = 4).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '/' => [1, 1, 2, 4, 4],
        '_' => [0, 0, 0, 0, 7],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        ':' => [0, 2, 0, 2, 0],
        '+' => [0, 2, 7, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        ' ' => [0; 5],
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'k' => [4, 5, 6, 5, 5],
        _ => return None,
    })
}

/// How a line is drawn: two pixels wide, two wide in 6-pixel dashes, or one wide.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Stroke {
    Solid,
    Dashed,
    Thin,
}

struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let at = (y as usize * self.w + x as usize) * 3;
            self.rgb[at..at + 3].copy_from_slice(&c);
        }
    }

    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
        self.stroke(a, b, c, Stroke::Solid);
    }

    /// A line in `stroke`'s pattern; the dash phase `k / 6` restarts with each segment.
    fn stroke(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3], stroke: Stroke) {
        let n = (a.0 - b.0).abs().max((a.1 - b.1).abs()).ceil().max(1.0) as i64;
        for k in 0..=n {
            if stroke == Stroke::Dashed && (k / 6) % 2 == 1 {
                continue;
            }
            let t = k as f64 / n as f64;
            let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
            self.put(x.round() as i64, y.round() as i64, c);
            if stroke != Stroke::Thin {
                self.put(x.round() as i64, y.round() as i64 + 1, c);
            }
        }
    }

    fn rect(&mut self, x: (i64, i64), y: (i64, i64), c: [u8; 3]) {
        for yy in y.0..y.1 {
            for xx in x.0..x.1 {
                self.put(xx, yy, c);
            }
        }
    }

    fn text(&mut self, x: i64, y: i64, s: &str, scale: i64) {
        let mut cx = x;
        for ch in s.chars() {
            if let Some(g) = glyph(ch) {
                for (r, bits) in g.iter().enumerate() {
                    for col in 0..3 {
                        if bits & (4 >> col) != 0 {
                            for dy in 0..scale {
                                for dx in 0..scale {
                                    self.put(
                                        cx + col * scale + dx,
                                        y + r as i64 * scale + dy,
                                        [0; 3],
                                    );
                                }
                            }
                        }
                    }
                }
            }
            cx += 4 * scale;
        }
    }
}

fn tick_label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1000.0 {
        format!("{}k", (v / 1000.0).round())
    } else if v.abs() >= 10.0 {
        format!("{}", v.round())
    } else {
        format!("{v:.2}")
    }
}

/// The rows of a metrics.csv: `(wall_s, env_steps, updates, name, value)`, malformed rows
/// skipped.
pub fn rows(csv: &str) -> impl Iterator<Item = (f64, f64, f64, &str, f64)> {
    csv.lines().skip(1).filter_map(|l| {
        let cols: Vec<&str> = l.split(',').collect();
        if cols.len() != 5 {
            return None;
        }
        Some((
            cols[0].parse().ok()?,
            cols[1].parse().ok()?,
            cols[2].parse().ok()?,
            cols[3],
            cols[4].parse().ok()?,
        ))
    })
}

/// `(x, y)` points of `metric` in `csv` (a metrics.csv), by env steps.
pub fn series(csv: &str, metric: &str) -> Vec<(f64, f64)> {
    rows(csv)
        .filter(|r| r.3 == metric)
        .map(|(_, steps, _, _, value)| (steps, value))
        .collect()
}

fn smooth(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    if window <= 1 {
        return points.to_vec();
    }
    (0..points.len())
        .map(|i| {
            let lo = i.saturating_sub(window - 1);
            let slice = &points[lo..=i];
            (
                points[i].0,
                slice.iter().map(|p| p.1).sum::<f64>() / slice.len() as f64,
            )
        })
        .collect()
}

pub fn run(args: PlotArgs) -> Result<()> {
    let curves = run_curves(&args.runs, &args.metrics, args.smooth)?;
    let references = args.reference.load()?;
    draw(
        &curves,
        &references,
        args.y_range.as_deref(),
        (args.size[0], args.size[1]),
        &args.out,
    )
}

/// One curve per (run, metric) from the runs' `metrics.csv`, smoothed over `window` points; a
/// metric a run never wrote is skipped with a message.
pub fn run_curves(runs: &[PathBuf], metrics: &[String], window: usize) -> Result<Vec<Curve>> {
    let mut curves = Vec::new();
    for run in runs {
        let path = run.join("metrics.csv");
        let csv = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        for metric in metrics {
            let points = smooth(&series(&csv, metric), window);
            if points.is_empty() {
                eprintln!("{}: no `{metric}` values", path.display());
                continue;
            }
            curves.push(Curve {
                label: format!("{} {metric}", run.display()),
                points,
            });
        }
    }
    Ok(curves)
}

/// Draws `curves` and, dashed, `references` into the PNG `out` (see the module doc); the x axis
/// spans both.
pub fn draw(
    curves: &[Curve],
    references: &[ReferenceCurve],
    y_range: Option<&[f64]>,
    size: (usize, usize),
    out: &Path,
) -> Result<()> {
    if curves.is_empty() && references.is_empty() {
        bail!("nothing to plot");
    }
    let run_points = curves.iter().flat_map(|c| c.points.iter().copied());
    let reference_points = references.iter().flat_map(|r| {
        r.points
            .iter()
            .flat_map(|p| [(p.0, p.1 - p.2), (p.0, p.1 + p.2)])
    });
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in run_points.chain(reference_points) {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    x0 = x0.min(0.0);
    if let Some(r) = y_range {
        if r.len() == 2 {
            (y0, y1) = (r[0], r[1]);
        }
    }
    if y1 - y0 < 1e-9 {
        y1 = y0 + 1.0;
    }
    let (w, h) = (size.0.max(200), size.1.max(150));
    let mut canvas = Canvas {
        w,
        h,
        rgb: vec![255; w * h * 3],
    };
    let (left, right, top, bottom) = (70.0, 20.0, 20.0, 40.0);
    let px = |x: f64| left + (x - x0) / (x1 - x0).max(1e-9) * (w as f64 - left - right);
    let py = |y: f64| h as f64 - bottom - (y - y0) / (y1 - y0) * (h as f64 - top - bottom);
    let grey = [200, 200, 200];
    for k in 0..=5 {
        let fx = x0 + (x1 - x0) * k as f64 / 5.0;
        let fy = y0 + (y1 - y0) * k as f64 / 5.0;
        canvas.line((px(fx), top), (px(fx), h as f64 - bottom), grey);
        canvas.line((left, py(fy)), (w as f64 - right, py(fy)), grey);
        canvas.text(
            px(fx) as i64 - 10,
            h as i64 - bottom as i64 + 10,
            &tick_label(fx),
            2,
        );
        canvas.text(5, py(fy) as i64 - 5, &tick_label(fy), 2);
    }
    let mut legend = Vec::new();
    // References first, so the runs are drawn over them.
    for (i, reference) in references.iter().enumerate() {
        let colour = COLOURS[(curves.len() + i) % COLOURS.len()];
        let faint = colour.map(|c| ((c as u16 + 2 * 255) / 3) as u8);
        for pair in reference.points.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            for sign in [-1.0, 1.0] {
                canvas.stroke(
                    (px(a.0), py(a.1 + sign * a.2)),
                    (px(b.0), py(b.1 + sign * b.2)),
                    faint,
                    Stroke::Thin,
                );
            }
            canvas.stroke(
                (px(a.0), py(a.1)),
                (px(b.0), py(b.1)),
                colour,
                Stroke::Dashed,
            );
        }
        let label = format!("reference {} (mean +- std)", reference.name);
        println!(
            "rgb{colour:?}, dashed: {label} ({} points)",
            reference.points.len()
        );
        legend.push((colour, label));
    }
    for (i, curve) in curves.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let points = &curve.points;
        for pair in points.windows(2) {
            canvas.line(
                (px(pair[0].0), py(pair[0].1)),
                (px(pair[1].0), py(pair[1].1)),
                colour,
            );
        }
        if points.len() == 1 {
            canvas.line(
                (px(points[0].0) - 2.0, py(points[0].1)),
                (px(points[0].0) + 2.0, py(points[0].1)),
                colour,
            );
        }
        println!("rgb{colour:?}: {} ({} points)", curve.label, points.len());
        legend.push((colour, curve.label.clone()));
    }
    let drawn: Vec<(f64, f64)> = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| (px(p.0), py(p.1))))
        .chain(
            references
                .iter()
                .flat_map(|r| r.points.iter().map(|p| (px(p.0), py(p.1)))),
        )
        .collect();
    let area = (
        (left as i64, w as i64 - right as i64),
        (top as i64, h as i64 - bottom as i64),
    );
    let at = legend_corner(&drawn, legend_size(&legend), area);
    draw_legend(&mut canvas, &legend, at);
    std::fs::write(out, crate::png::encode(w, h, 3, &canvas.rgb))
        .with_context(|| format!("writing {}", out.display()))?;
    println!(
        "x: env steps {x0}..{x1}; y: {y0:.3}..{y1:.3}; wrote {}",
        out.display()
    );
    Ok(())
}

/// Height of one legend row, in pixels.
const LEGEND_ROW: i64 = 14;

/// The top left corner, 8 pixels inside one of the plot `area`'s corners (x range, y range),
/// where a legend of `size` covers the fewest `drawn` points (the first such in the order top
/// left, top right, bottom left, bottom right).
fn legend_corner(
    drawn: &[(f64, f64)],
    size: (i64, i64),
    area: ((i64, i64), (i64, i64)),
) -> (i64, i64) {
    let (lw, lh) = size;
    let ((x0, x1), (y0, y1)) = area;
    let (left, right) = (x0 + 8, x1 - 8 - lw);
    let (top, bottom) = (y0 + 8, y1 - 8 - lh);
    let covered = |&(x, y): &(i64, i64)| {
        let (xs, ys) = (x as f64..(x + lw) as f64, y as f64..(y + lh) as f64);
        drawn
            .iter()
            .filter(|p| xs.contains(&p.0) && ys.contains(&p.1))
            .count()
    };
    [(left, top), (right, top), (left, bottom), (right, bottom)]
        .into_iter()
        .min_by_key(covered)
        .unwrap_or((left, top))
}

/// The legend's width and height in pixels, its white margin included.
fn legend_size(entries: &[([u8; 3], String)]) -> (i64, i64) {
    let chars = entries
        .iter()
        .map(|e| e.1.chars().count())
        .max()
        .unwrap_or(0) as i64;
    (28 + chars * 8 + 8, LEGEND_ROW * entries.len() as i64 + 4)
}

/// The legend with its top left corner at `at`: a swatch and the label, upper-cased, per line,
/// on white.
fn draw_legend(canvas: &mut Canvas, entries: &[([u8; 3], String)], at: (i64, i64)) {
    let (lw, lh) = legend_size(entries);
    let (x, y) = at;
    canvas.rect((x, x + lw), (y, y + lh), [255; 3]);
    let (x, y) = (x + 4, y + 4);
    for (k, (colour, label)) in entries.iter().enumerate() {
        let yy = y + LEGEND_ROW * k as i64;
        canvas.rect((x, x + 20), (yy + 4, yy + 6), *colour);
        canvas.text(x + 28, yy, &label.to_uppercase(), 2);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_legend_avoids_the_drawn_points() {
        let area = ((0, 100), (0, 100));
        // Nothing drawn: top left; points there: top right; the top full: bottom left.
        assert_eq!(legend_corner(&[], (20, 10), area), (8, 8));
        assert_eq!(legend_corner(&[(10.0, 10.0)], (20, 10), area), (72, 8));
        let top = [(10.0, 10.0), (80.0, 10.0)];
        assert_eq!(legend_corner(&top, (20, 10), area), (8, 82));
    }

    #[test]
    fn legend_labels_have_glyphs() {
        let label = "runs/cs-crossq-v12 eval/final_accuracy reference sac/train_avg (mean +- std)";
        for c in label.to_uppercase().chars() {
            assert!(glyph(c).is_some(), "no glyph for {c:?}");
        }
    }

    #[test]
    fn runs_and_references_are_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("plot.png");
        let curve = Curve {
            label: "run".into(),
            points: vec![(0.0, 0.5), (100.0, 0.7)],
        };
        let reference = ReferenceCurve {
            name: "a/b".into(),
            points: vec![(0.0, 0.5, 0.1), (200.0, 0.9, 0.05)],
        };
        draw(
            std::slice::from_ref(&curve),
            std::slice::from_ref(&reference),
            None,
            (300, 200),
            &out,
        )
        .unwrap();
        let with_reference = std::fs::read(&out).unwrap();
        draw(&[curve], &[], None, (300, 200), &out).unwrap();
        let without = std::fs::read(&out).unwrap();
        assert!(with_reference.starts_with(b"\x89PNG"));
        assert_ne!(with_reference, without, "the reference changes the picture");
        draw(&[], &[reference], None, (300, 200), &out).unwrap();
        assert!(draw(&[], &[], None, (300, 200), &out).is_err());
    }

    #[test]
    fn series_and_smoothing() {
        let csv =
            "wall_s,env_steps,updates,name,value\n1,100,1,a,0.5\n2,200,2,b,9\n3,300,3,a,1.5\n";
        assert_eq!(series(csv, "a"), [(100.0, 0.5), (300.0, 1.5)]);
        assert_eq!(smooth(&series(csv, "a"), 2), [(100.0, 0.5), (300.0, 1.0)]);
        assert_eq!(tick_label(25_000.0), "25k");
        assert_eq!(tick_label(0.5), "0.50");
    }
}
