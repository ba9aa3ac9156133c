//! `tap plot`: learning curves from runs' `metrics.csv` as a PNG (for the docs; TensorBoard reads
//! the event files for everything else).
//!
//! One line per (run, metric), against env steps; optional moving-average smoothing; axes with
//! numeric ticks and a legend, drawn with `plotters` (DejaVu Sans, anti-aliased). Colours are
//! fixed per line, in the order given (also printed to stdout, so a caption can name them).
//! Published curves (`--reference`, see [`crate::reference`]) are drawn dashed over a shaded
//! band of their mean +- one standard deviation. The legend goes to the corner of the plot
//! where it covers the fewest points.

use crate::error::{AnalysisError, Result};
use crate::reference::ReferenceCurve;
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
    /// Fixed x range in env steps (e.g. `0 200000`): every line is cut at its edges
    /// (interpolated there) and, without `--y-range`, the y axis fits what lies inside, so a
    /// short run is readable beside a reference that goes on to millions of steps.
    #[arg(long, num_args = 2)]
    x_range: Option<Vec<f64>>,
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

/// The lines' colours, in order (matplotlib's tab10).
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

/// One row of a metrics.csv.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
pub struct MetricRow {
    /// Seconds of training.
    pub wall_s: f64,
    /// Env steps by then.
    pub env_steps: f64,
    /// Updates by then.
    pub updates: f64,
    /// The metric.
    pub name: String,
    /// Its value.
    pub value: f64,
}

/// The rows of a metrics.csv (`wall_s,env_steps,updates,name,value`), read with the `csv`
/// crate; a row that does not parse (one cut short by a crash) is skipped.
pub fn rows(csv: &str) -> Vec<MetricRow> {
    csv::Reader::from_reader(csv.as_bytes())
        .deserialize()
        .filter_map(Result::ok)
        .collect()
}

/// `(x, y)` points of `metric` in `csv` (a metrics.csv), by env steps.
pub fn series(csv: &str, metric: &str) -> Vec<(f64, f64)> {
    rows(csv)
        .into_iter()
        .filter(|r| r.name == metric)
        .map(|r| (r.env_steps, r.value))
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

/// `tap plot`: the runs' curves (and the references) as one PNG.
pub fn run(args: PlotArgs) -> Result<()> {
    let curves = run_curves(&args.runs, &args.metrics, args.smooth)?;
    let references = args.reference.load()?;
    let x_range = match args.x_range.as_deref() {
        None => None,
        Some(&[lo, hi]) if lo.is_finite() && hi.is_finite() && lo < hi => Some((lo, hi)),
        Some(other) => {
            return Err(AnalysisError::Usage(format!(
                "--x-range takes two finite env-step counts, the lower first (got {other:?})"
            )))
        }
    };
    draw(
        &curves,
        &references,
        Axes {
            x: x_range,
            y: args.y_range.as_deref().and_then(|r| match r {
                &[lo, hi] => Some((lo, hi)),
                _ => None,
            }),
        },
        (args.size[0], args.size[1]),
        &args.out,
    )
}

/// Fixed axis ranges of a plot; `None` fits the axis to what is drawn.
#[derive(Clone, Copy, Debug, Default)]
pub struct Axes {
    /// Env steps.
    pub x: Option<(f64, f64)>,
    /// The metric.
    pub y: Option<(f64, f64)>,
}

/// The part of a line (points in increasing `x`) inside `[lo, hi]`, with a point interpolated
/// by `lerp(p, q, s)` wherever a segment crosses an edge, so the line runs to the edge.
fn clip_x<P: Copy>(
    points: &[P],
    x: impl Fn(&P) -> f64,
    lerp: impl Fn(&P, &P, f64) -> P,
    (lo, hi): (f64, f64),
) -> Vec<P> {
    let mut inside = Vec::new();
    for (i, p) in points.iter().enumerate() {
        if let Some(prev) = i.checked_sub(1).map(|j| &points[j]) {
            let (x0, x1) = (x(prev), x(p));
            for edge in [lo, hi] {
                if x0 < edge && edge < x1 {
                    inside.push(lerp(prev, p, (edge - x0) / (x1 - x0)));
                }
            }
        }
        if (lo..=hi).contains(&x(p)) {
            inside.push(*p);
        }
    }
    inside
}

fn lerp2(p: &(f64, f64), q: &(f64, f64), s: f64) -> (f64, f64) {
    (p.0 + s * (q.0 - p.0), p.1 + s * (q.1 - p.1))
}

fn lerp3(p: &(f64, f64, f64), q: &(f64, f64, f64), s: f64) -> (f64, f64, f64) {
    (
        p.0 + s * (q.0 - p.0),
        p.1 + s * (q.1 - p.1),
        p.2 + s * (q.2 - p.2),
    )
}

/// One curve per (run, metric) from the runs' `metrics.csv`, smoothed over `window` points; a
/// metric a run never wrote is skipped with a message.
pub fn run_curves(runs: &[PathBuf], metrics: &[String], window: usize) -> Result<Vec<Curve>> {
    let mut curves = Vec::new();
    for run in runs {
        let path = tap_proto::RunDir::new(run).metrics_csv();
        let csv =
            std::fs::read_to_string(&path).map_err(|e| AnalysisError::file("reading", &path, e))?;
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

/// Draws `curves` and, dashed over their bands, `references` into the PNG `out` (see the
/// module doc); a fixed x range cuts the lines at its edges, and an axis that `axes` leaves
/// free spans what is drawn (the x axis from 0 at most).
pub fn draw(
    curves: &[Curve],
    references: &[ReferenceCurve],
    axes: Axes,
    size: (usize, usize),
    out: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    // A fixed x range cuts every line at its edges, so the free y axis fits what is inside.
    let (curves, references) = match axes.x {
        None => (curves.to_vec(), references.to_vec()),
        Some(range) => (
            curves
                .iter()
                .map(|c| Curve {
                    label: c.label.clone(),
                    points: clip_x(&c.points, |p| p.0, lerp2, range),
                })
                .filter(|c| !c.points.is_empty())
                .collect(),
            references
                .iter()
                .map(|r| ReferenceCurve {
                    name: r.name.clone(),
                    points: clip_x(&r.points, |p| p.0, lerp3, range),
                })
                .filter(|r| !r.points.is_empty())
                .collect(),
        ),
    };
    let (curves, references) = (curves.as_slice(), references.as_slice());
    if curves.is_empty() && references.is_empty() {
        return Err(AnalysisError::Usage(
            "nothing to plot: no run has the metrics asked for, and no reference is given".into(),
        ));
    }
    register_font(out)?;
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
    if let Some(range) = axes.x {
        (x0, x1) = range;
    }
    if let Some(range) = axes.y {
        (y0, y1) = range;
    }
    if y1 - y0 < 1e-9 {
        y1 = y0 + 1.0;
    }
    if x1 - x0 < 1e-9 {
        x1 = x0 + 1.0;
    }
    let (w, h) = (size.0.max(200), size.1.max(150));
    let mut rgb = vec![255u8; w * h * 3];
    let plot_err = |e: &dyn std::fmt::Display| AnalysisError::Draw {
        path: out.to_owned(),
        message: e.to_string(),
    };
    let mut legend_entries = Vec::new();
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w as u32, h as u32)).into_drawing_area();
        let mut chart = ChartBuilder::on(&root)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| plot_err(&e))?;
        chart
            .configure_mesh()
            .x_desc("env steps")
            .x_labels(6)
            .y_labels(6)
            .x_label_formatter(&|v| tick_label(*v))
            .y_label_formatter(&|v| tick_label(*v))
            .label_style(("sans-serif", 14))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| plot_err(&e))?;
        // References first, so the runs are drawn over them.
        for (i, reference) in references.iter().enumerate() {
            let [r, g, b] = COLOURS[(curves.len() + i) % COLOURS.len()];
            let colour = RGBColor(r, g, b);
            let band: Vec<(f64, f64)> = reference
                .points
                .iter()
                .map(|p| (p.0, p.1 + p.2))
                .chain(reference.points.iter().rev().map(|p| (p.0, p.1 - p.2)))
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(
                    band,
                    colour.mix(0.18).filled(),
                )))
                .map_err(|e| plot_err(&e))?;
            let label = format!("reference {} (mean +- std)", reference.name);
            chart
                .draw_series(DashedLineSeries::new(
                    reference.points.iter().map(|p| (p.0, p.1)),
                    8,
                    5,
                    colour.stroke_width(2),
                ))
                .map_err(|e| plot_err(&e))?
                .label(label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            println!(
                "rgb{:?}, dashed over a band: {label} ({} points)",
                [r, g, b],
                reference.points.len()
            );
            legend_entries.push(label);
        }
        for (i, curve) in curves.iter().enumerate() {
            let [r, g, b] = COLOURS[i % COLOURS.len()];
            let colour = RGBColor(r, g, b);
            chart
                .draw_series(LineSeries::new(
                    curve.points.iter().copied(),
                    colour.stroke_width(2),
                ))
                .map_err(|e| plot_err(&e))?
                .label(curve.label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            if curve.points.len() == 1 {
                chart
                    .draw_series(std::iter::once(Circle::new(
                        curve.points[0],
                        3,
                        colour.filled(),
                    )))
                    .map_err(|e| plot_err(&e))?;
            }
            println!(
                "rgb{:?}: {} ({} points)",
                [r, g, b],
                curve.label,
                curve.points.len()
            );
            legend_entries.push(curve.label.clone());
        }
        // The plot area in pixels, for the legend's corner.
        let (xs, ys) = chart.plotting_area().get_pixel_range();
        let drawn: Vec<(f64, f64)> = curves
            .iter()
            .flat_map(|c| c.points.iter().copied())
            .chain(
                references
                    .iter()
                    .flat_map(|r| r.points.iter().map(|p| (p.0, p.1))),
            )
            .map(|(x, y)| {
                let (px, py) = chart.backend_coord(&(x, y));
                (f64::from(px), f64::from(py))
            })
            .collect();
        let area = (
            (i64::from(xs.start), i64::from(xs.end)),
            (i64::from(ys.start), i64::from(ys.end)),
        );
        let size = legend_size(&legend_entries);
        let corner = legend_corner(&drawn, size, area);
        let position = match (corner.0 <= area.0 .0 + 8, corner.1 <= area.1 .0 + 8) {
            (true, true) => SeriesLabelPosition::UpperLeft,
            (false, true) => SeriesLabelPosition::UpperRight,
            (true, false) => SeriesLabelPosition::LowerLeft,
            (false, false) => SeriesLabelPosition::LowerRight,
        };
        chart
            .configure_series_labels()
            .position(position)
            .margin(8)
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.9))
            .border_style(RGBColor(200, 200, 200))
            .draw()
            .map_err(|e| plot_err(&e))?;
        root.present().map_err(|e| plot_err(&e))?;
    }
    std::fs::write(out, crate::png::encode(w, h, 3, &rgb))
        .map_err(|e| AnalysisError::file("writing", out, e))?;
    println!(
        "x: env steps {x0}..{x1}; y: {y0:.3}..{y1:.3}; wrote {}",
        out.display()
    );
    Ok(())
}

/// Registers DejaVu Sans (from the `dejavu` crate) as plotters' `sans-serif`, once, before
/// drawing `out`.
fn register_font(out: &Path) -> Result<()> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(
            "sans-serif",
            plotters::style::FontStyle::Normal,
            dejavu::sans::regular(),
        )
        .is_ok()
    });
    if !ok {
        return Err(AnalysisError::Draw {
            path: out.to_owned(),
            message: "the DejaVu Sans font did not load".into(),
        });
    }
    Ok(())
}

/// Height of one legend row, in pixels.
const LEGEND_ROW: i64 = 18;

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

/// About the legend's width and height in pixels (13-pixel DejaVu Sans: about 7 pixels a
/// character), its margin included.
fn legend_size(labels: &[String]) -> (i64, i64) {
    let chars = labels.iter().map(|l| l.chars().count()).max().unwrap_or(0) as i64;
    (40 + chars * 7 + 10, LEGEND_ROW * labels.len() as i64 + 10)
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
            Axes::default(),
            (300, 200),
            &out,
        )
        .unwrap();
        let with_reference = std::fs::read(&out).unwrap();
        draw(
            std::slice::from_ref(&curve),
            &[],
            Axes::default(),
            (300, 200),
            &out,
        )
        .unwrap();
        let without = std::fs::read(&out).unwrap();
        assert!(with_reference.starts_with(b"\x89PNG"));
        assert_ne!(with_reference, without, "the reference changes the picture");
        let wide = Axes {
            x: Some((0.0, 1000.0)),
            y: None,
        };
        draw(&[curve], &[], wide, (300, 200), &out).unwrap();
        assert_ne!(without, std::fs::read(&out).unwrap(), "a fixed x range");
        draw(&[], &[reference], Axes::default(), (300, 200), &out).unwrap();
        assert!(draw(&[], &[], Axes::default(), (300, 200), &out).is_err());
    }

    #[test]
    fn lines_are_cut_at_the_x_range_and_run_to_its_edges() {
        let line = [(0.0, 0.0), (100.0, 1.0), (200.0, 2.0), (400.0, 4.0)];
        assert_eq!(
            clip_x(&line, |p| p.0, lerp2, (50.0, 300.0)),
            [(50.0, 0.5), (100.0, 1.0), (200.0, 2.0), (300.0, 3.0)]
        );
        // One segment across both edges; a range beside the line.
        assert_eq!(
            clip_x(&line[2..], |p| p.0, lerp2, (250.0, 350.0)),
            [(250.0, 2.5), (350.0, 3.5)]
        );
        assert!(clip_x(&line, |p| p.0, lerp2, (500.0, 600.0)).is_empty());
        let band = [(0.0, 0.5, 0.1), (200.0, 0.9, 0.3)];
        assert_eq!(
            clip_x(&band, |p| p.0, lerp3, (0.0, 100.0)),
            [(0.0, 0.5, 0.1), (100.0, 0.7, 0.2)]
        );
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
