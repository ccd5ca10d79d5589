//! rcp-curve: the training curve of a run folder as one PNG, so a run can be judged (and shown
//! in a report) without a notebook.
//!
//! rcp-curve runs/stage1 --out stage1-curve.png
//! rcp-curve runs/pose-main --out pose-curve.png --window 200
//!
//! Reads what the two trainers write:
//! - `rcp-train` (scene flow): `val.csv` (`step,kind,epe3d,...`, one row per kind per
//!   validation) -> a panel of validation EPE3D per kind against the step;
//! - `rcp-train-pose` (registration): `curve.csv` (`step,elapsed_s,train_loss_avg,...,
//!   val_error_r_deg,...`) -> a rotation panel (Error(R), median, MAE(R)) and a translation panel;
//! - both: `train.log` (`step=N loss=X last=Y ...` or `step N loss X last Y ...`) -> a panel of
//!   the training loss (raw, and its trailing moving average over `--window` steps; log scale).
//!
//! A resumed run may log a step twice (the steps after its last checkpoint are trained again);
//! the later lines win, as in the trainers' own resume logic.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use clap::Parser;
use plotters::prelude::*;

#[derive(Debug, thiserror::Error)]
enum CurveError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}, line {line}: {msg}")]
    Format {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    #[error(
        "{0}: no val.csv (written by rcp-train) and no curve.csv (written by rcp-train-pose); \
         rcp-curve reads the run folders of those two trainers"
    )]
    UnknownRun(PathBuf),
    #[error("{0}: nothing to draw (no validation rows and no training-loss lines)")]
    Empty(PathBuf),
    #[error("drawing {path}: {msg}")]
    Draw { path: PathBuf, msg: String },
    #[error("{0}")]
    Usage(String),
}

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Draw a run's training curve (validation metrics and training loss against the step) as a PNG"
)]
struct Args {
    /// Run folder written by rcp-train (val.csv, train.log) or rcp-train-pose (curve.csv,
    /// train.log); only read.
    run_dir: PathBuf,
    /// PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// Width of the training-loss moving average, in steps.
    #[arg(long, default_value_t = 100)]
    window: u64,
    /// Picture width in pixels (each panel is 400 pixels high).
    #[arg(long, default_value_t = 1200)]
    width: u32,
}

/// One line on a panel: `(step, value)` pairs in increasing step order.
#[derive(Clone, Debug, PartialEq)]
struct Series {
    label: String,
    points: Vec<(u64, f64)>,
}

impl Series {
    fn new(label: &str) -> Self {
        Self {
            label: label.to_string(),
            points: Vec::new(),
        }
    }

    /// Appends a point; a step not after the last one means the run was resumed from an
    /// earlier checkpoint, so the points it re-trained are replaced. Non-finite values (a
    /// diverged validation) are not drawn.
    fn push(&mut self, step: u64, value: f64) {
        while self.points.last().is_some_and(|&(s, _)| s >= step) {
            self.points.pop();
        }
        if value.is_finite() {
            self.points.push((step, value));
        }
    }

    /// Best (lowest) value and its step.
    fn best(&self) -> Option<(u64, f64)> {
        self.points
            .iter()
            .copied()
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }
}

struct Panel {
    title: String,
    y_desc: String,
    log_y: bool,
    /// Series drawn thin and pale (raw noisy values behind their average).
    faint: Vec<Series>,
    series: Vec<Series>,
}

/// Column index by name in a CSV header.
fn columns(header: &str) -> HashMap<&str, usize> {
    header
        .split(',')
        .enumerate()
        .map(|(i, c)| (c.trim(), i))
        .collect()
}

fn need(cols: &HashMap<&str, usize>, name: &str, path: &Path) -> Result<usize, CurveError> {
    cols.get(name).copied().ok_or_else(|| CurveError::Format {
        path: path.to_path_buf(),
        line: 1,
        msg: format!("the header has no `{name}` column"),
    })
}

/// Splits a data row into fields, checking it is as wide as the header.
fn fields<'t>(
    line: &'t str,
    width: usize,
    path: &Path,
    line_no: usize,
) -> Result<Vec<&'t str>, CurveError> {
    let f: Vec<&str> = line.split(',').map(str::trim).collect();
    if f.len() != width {
        return Err(CurveError::Format {
            path: path.to_path_buf(),
            line: line_no,
            msg: format!("{} fields, the header has {width}", f.len()),
        });
    }
    Ok(f)
}

fn parse_field<T: std::str::FromStr>(
    s: &str,
    what: &str,
    path: &Path,
    line_no: usize,
) -> Result<T, CurveError> {
    s.parse().map_err(|_| CurveError::Format {
        path: path.to_path_buf(),
        line: line_no,
        msg: format!("{what} `{s}` is not a number"),
    })
}

/// Data rows of a CSV with their 1-based line numbers (blank lines skipped).
fn rows(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .skip(1)
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
}

/// `val.csv` of a scene-flow run: EPE3D per kind (in the order the kinds first appear).
fn parse_flow_val(text: &str, path: &Path) -> Result<Vec<Series>, CurveError> {
    let header = text.lines().next().unwrap_or("");
    let cols = columns(header);
    let (step_c, kind_c, epe_c) = (
        need(&cols, "step", path)?,
        need(&cols, "kind", path)?,
        need(&cols, "epe3d", path)?,
    );
    let mut out: Vec<Series> = Vec::new();
    for (n, line) in rows(text) {
        let f = fields(line, cols.len(), path, n)?;
        let step: u64 = parse_field(f[step_c], "step", path, n)?;
        let epe: f64 = parse_field(f[epe_c], "epe3d", path, n)?;
        let kind = f[kind_c];
        let i = match out.iter().position(|s| s.label == kind) {
            Some(i) => i,
            None => {
                out.push(Series::new(kind));
                out.len() - 1
            }
        };
        out[i].push(step, epe);
    }
    Ok(out)
}

/// Columns of a pose run's `curve.csv` drawn on the rotation and the translation panel.
const POSE_ROTATION: [(&str, &str); 3] = [
    ("val_error_r_deg", "Error(R)"),
    ("val_median_error_r_deg", "median Error(R)"),
    ("val_mae_r_deg", "MAE(R)"),
];
const POSE_TRANSLATION: [(&str, &str); 3] = [
    ("val_error_t", "Error(t)"),
    ("val_median_error_t", "median Error(t)"),
    ("val_mae_t", "MAE(t)"),
];

/// `curve.csv` of a pose run: (rotation series in degrees, translation series). Error(R) and
/// Error(t) are required; the medians and MAEs are drawn when present.
fn parse_pose_curve(text: &str, path: &Path) -> Result<(Vec<Series>, Vec<Series>), CurveError> {
    let header = text.lines().next().unwrap_or("");
    let cols = columns(header);
    let step_c = need(&cols, "step", path)?;
    need(&cols, "val_error_r_deg", path)?;
    need(&cols, "val_error_t", path)?;
    let pick = |spec: &[(&str, &str)]| -> Vec<(usize, Series)> {
        spec.iter()
            .filter_map(|(col, label)| cols.get(col).map(|&i| (i, Series::new(label))))
            .collect()
    };
    let (mut rot, mut trans) = (pick(&POSE_ROTATION), pick(&POSE_TRANSLATION));
    for (n, line) in rows(text) {
        let f = fields(line, cols.len(), path, n)?;
        let step: u64 = parse_field(f[step_c], "step", path, n)?;
        for (c, s) in rot.iter_mut().chain(trans.iter_mut()) {
            let v = parse_field(f[*c], &s.label, path, n)?;
            s.push(step, v);
        }
    }
    let strip = |v: Vec<(usize, Series)>| v.into_iter().map(|(_, s)| s).collect();
    Ok((strip(rot), strip(trans)))
}

/// One training step of `train.log`: `(step, loss, last)`.
///
/// Both trainers' formats: `step=12 loss=0.5 last=0.2 ...` (rcp-train) and
/// `step 10 loss 0.5 last 0.2 ...` (rcp-train-pose). Other lines (headers, validation,
/// checkpoints) and skipped steps give `None`.
fn parse_loss_line(line: &str) -> Option<(u64, f64, Option<f64>)> {
    let toks: Vec<&str> = line.split_whitespace().collect();
    if toks.contains(&"skipped") {
        return None;
    }
    let pairs: Vec<(&str, &str)> = if toks.first()?.starts_with("step=") {
        toks.iter().filter_map(|t| t.split_once('=')).collect()
    } else if *toks.first()? == "step" {
        toks.chunks_exact(2).map(|c| (c[0], c[1])).collect()
    } else {
        return None;
    };
    let get = |k: &str| pairs.iter().find(|(key, _)| *key == k).map(|(_, v)| *v);
    let step = get("step")?.parse().ok()?;
    let loss = get("loss")?.parse().ok()?;
    let last = get("last").and_then(|v| v.parse().ok());
    Some((step, loss, last))
}

/// Training loss and last-iteration loss from `train.log`.
fn parse_train_log(text: &str) -> (Series, Series) {
    let mut loss = Series::new("loss");
    let mut last = Series::new("last");
    for (step, l, la) in text.lines().filter_map(parse_loss_line) {
        loss.push(step, l);
        match la {
            Some(v) => last.push(step, v),
            // keep the two aligned on a resume even when a line lacks `last`
            None => last.push(step, f64::NAN),
        }
    }
    (loss, last)
}

/// Trailing moving average: each point is the mean of the points in `(step - window, step]`.
fn moving_average(s: &Series, window: u64, label: &str) -> Series {
    let mut out = Series::new(label);
    let mut lo = 0;
    let mut sum = 0.0;
    for (i, &(step, v)) in s.points.iter().enumerate() {
        sum += v;
        while s.points[lo].0 + window <= step {
            sum -= s.points[lo].1;
            lo += 1;
        }
        out.points.push((step, sum / (i + 1 - lo) as f64));
    }
    out
}

fn read_if_exists(path: &Path) -> Result<Option<String>, CurveError> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(Some(t)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(CurveError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// The panels of a run folder, and a one-line description of what was found.
fn load_run(dir: &Path, window: u64) -> Result<(Vec<Panel>, String), CurveError> {
    let mut panels = Vec::new();
    let kind;
    let val_path = dir.join("val.csv");
    let curve_path = dir.join("curve.csv");
    if let Some(text) = read_if_exists(&val_path)? {
        kind = "scene flow (val.csv)";
        let series = parse_flow_val(&text, &val_path)?;
        panels.push(Panel {
            title: "validation EPE3D".into(),
            y_desc: "EPE3D (m)".into(),
            log_y: false,
            faint: Vec::new(),
            series,
        });
    } else if let Some(text) = read_if_exists(&curve_path)? {
        kind = "registration (curve.csv)";
        let (rot, trans) = parse_pose_curve(&text, &curve_path)?;
        panels.push(Panel {
            title: "validation rotation error".into(),
            y_desc: "degrees".into(),
            log_y: false,
            faint: Vec::new(),
            series: rot,
        });
        panels.push(Panel {
            title: "validation translation error".into(),
            y_desc: "translation".into(),
            log_y: false,
            faint: Vec::new(),
            series: trans,
        });
    } else {
        return Err(CurveError::UnknownRun(dir.to_path_buf()));
    }
    if let Some(text) = read_if_exists(&dir.join("train.log"))? {
        let (loss, last) = parse_train_log(&text);
        if !loss.points.is_empty() {
            let ma = moving_average(&loss, window, &format!("loss, mean of {window} steps"));
            let ma_last = moving_average(
                &last,
                window,
                &format!("last-iteration term, mean of {window} steps"),
            );
            let mut series = vec![ma];
            if !ma_last.points.is_empty() {
                series.push(ma_last);
            }
            let mut raw = loss;
            raw.label = "loss per logged step".into();
            panels.push(Panel {
                title: "training loss".into(),
                y_desc: "loss (log scale)".into(),
                log_y: true,
                faint: vec![raw],
                series,
            });
        }
    }
    if panels
        .iter()
        .all(|p| p.series.iter().all(|s| s.points.is_empty()))
    {
        return Err(CurveError::Empty(dir.to_path_buf()));
    }
    Ok((panels, kind.to_string()))
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Value range of a panel with a margin; positive only on a log scale.
fn value_range(panel: &Panel) -> Range<f64> {
    let vals = panel
        .series
        .iter()
        .chain(&panel.faint)
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .filter(|v| !panel.log_y || *v > 0.0);
    let (lo, hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if !lo.is_finite() {
        return if panel.log_y { 0.1..1.0 } else { 0.0..1.0 };
    }
    if panel.log_y {
        lo / 1.2..hi * 1.2
    } else {
        let pad = ((hi - lo) * 0.08).max(1e-6);
        // errors are not negative: do not draw the axis below zero for them
        let bottom = if lo >= 0.0 {
            (lo - pad).max(0.0)
        } else {
            lo - pad
        };
        bottom..hi + pad
    }
}

/// Compact value label: three significant digits.
fn short(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let digits = (2 - v.abs().log10().floor() as i32).clamp(0, 8) as usize;
    format!("{v:.digits$}")
}

/// One panel. A log-scale panel is drawn as log10 of the values on a linear axis whose labels
/// show the values themselves (plotters' own log axis labels few ticks on short ranges).
fn draw_panel(area: &Area<'_>, panel: &Panel, x: Range<f64>) -> Result<(), String> {
    let log_y = panel.log_y;
    let map = |v: f64| if log_y { v.log10() } else { v };
    let y = value_range(panel);
    let y = map(y.start)..map(y.end);
    let label = |v: &f64| short(if log_y { 10f64.powf(*v) } else { *v });
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d(x, y)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("training step")
        .y_desc(panel.y_desc.as_str())
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&label)
        .y_labels(10)
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| e.to_string())?;
    let points = |s: &Series| -> Vec<(f64, f64)> {
        s.points
            .iter()
            .filter(|p| !log_y || p.1 > 0.0)
            .map(|&(st, v)| (st as f64, map(v)))
            .collect()
    };
    let grey = RGBColor(200, 200, 200);
    for s in &panel.faint {
        chart
            .draw_series(LineSeries::new(points(s), grey.stroke_width(1)))
            .map_err(|e| e.to_string())?
            .label(s.label.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], grey));
    }
    for (i, s) in panel.series.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let pts = points(s);
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
            .map_err(|e| e.to_string())?
            .label(s.label.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2)));
        // validation points are sparse: mark each one
        if !log_y {
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(|e| e.to_string())?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// Writes the panels one above the other, all on the same step axis.
fn draw(path: &Path, title: &str, panels: &[Panel], width: u32) -> Result<(), CurveError> {
    let err = |msg: String| CurveError::Draw {
        path: path.to_path_buf(),
        msg,
    };
    let height = 40 + 400 * panels.len() as u32;
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (head, body) = root.split_vertically(40);
    head.draw(&Text::new(
        title.to_string(),
        (10, 10),
        ("sans-serif", 20).into_font(),
    ))
    .map_err(|e| err(e.to_string()))?;
    let max_step = panels
        .iter()
        .flat_map(|p| p.series.iter().chain(&p.faint))
        .filter_map(|s| s.points.last().map(|p| p.0))
        .max()
        .unwrap_or(1)
        .max(1);
    let x = 0.0..max_step as f64 * 1.02;
    for (area, panel) in body.split_evenly((panels.len(), 1)).iter().zip(panels) {
        draw_panel(area, panel, x.clone()).map_err(err)?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

fn run(a: &Args) -> Result<(), CurveError> {
    if a.window == 0 {
        return Err(CurveError::Usage("--window must be at least 1 step".into()));
    }
    if !(400..=8000).contains(&a.width) {
        return Err(CurveError::Usage(format!(
            "--width {}: give 400..=8000 pixels",
            a.width
        )));
    }
    let (panels, kind) = load_run(&a.run_dir, a.window)?;
    let title = format!("{}: {kind}", a.run_dir.display());
    draw(&a.out, &title, &panels, a.width)?;
    println!("{title} -> {}", a.out.display());
    for p in &panels {
        for s in &p.series {
            if let (Some(best), Some(last)) = (s.best(), s.points.last()) {
                println!(
                    "  {} / {}: {} points, lowest {:.5} at step {}, last {:.5} at step {}",
                    p.title,
                    s.label,
                    s.points.len(),
                    best.1,
                    best.0,
                    last.1,
                    last.0
                );
            }
        }
    }
    Ok(())
}

fn main() {
    let a = Args::parse();
    if let Err(e) = run(&a) {
        eprintln!("rcp-curve: {e}");
        std::process::exit(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FLOW_VAL: &str = "step,kind,epe3d,acc3ds,acc3dr,outliers3d,train_seconds\n\
        100,things,1.59714,0.0000,0.0004,1.0000,311\n\
        100,lidar,0.78821,0.0001,0.0012,0.9998,311\n\
        200,things,0.90827,0.0000,0.0001,1.0000,791\n\
        \n\
        200,lidar,0.63039,0.0010,0.0096,0.9983,791\n";

    #[test]
    fn flow_val_csv_gives_one_series_per_kind() {
        let s = parse_flow_val(FLOW_VAL, Path::new("val.csv")).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].label, "things");
        assert_eq!(s[0].points, vec![(100, 1.59714), (200, 0.90827)]);
        assert_eq!(s[1].label, "lidar");
        assert_eq!(s[1].points, vec![(100, 0.78821), (200, 0.63039)]);
        assert_eq!(s[1].best(), Some((200, 0.63039)));
    }

    #[test]
    fn columns_are_found_by_name_not_position() {
        let text = "kind,epe3d,step\nthings,0.5,100\nthings,0.25,200\n";
        let s = parse_flow_val(text, Path::new("v.csv")).unwrap();
        assert_eq!(s[0].points, vec![(100, 0.5), (200, 0.25)]);
    }

    #[test]
    fn malformed_csv_names_the_line_and_the_problem() {
        let short = "step,kind,epe3d\n100,things,0.5\n200,things\n";
        let e = parse_flow_val(short, Path::new("v.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 3") && e.contains("2 fields"), "{e}");
        let bad = "step,kind,epe3d\n100,things,abc\n";
        let e = parse_flow_val(bad, Path::new("v.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("epe3d `abc`"), "{e}");
        let no_col = "step,kind,acc3ds\n";
        let e = parse_flow_val(no_col, Path::new("v.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no `epe3d` column"), "{e}");
    }

    #[test]
    fn a_resumed_run_replaces_the_retrained_steps() {
        let text = "step,kind,epe3d\n100,a,1.0\n200,a,0.9\n300,a,0.8\n200,a,0.7\n300,a,0.6\n";
        let s = parse_flow_val(text, Path::new("v.csv")).unwrap();
        assert_eq!(s[0].points, vec![(100, 1.0), (200, 0.7), (300, 0.6)]);
        // a diverged (NaN) validation is not drawn
        let text = "step,kind,epe3d\n100,a,NaN\n200,a,0.5\n";
        let s = parse_flow_val(text, Path::new("v.csv")).unwrap();
        assert_eq!(s[0].points, vec![(200, 0.5)]);
    }

    #[test]
    fn pose_curve_csv_gives_rotation_and_translation_series() {
        let text = "step,elapsed_s,train_loss_avg,train_last_avg,val_error_r_deg,val_error_t,val_median_error_r_deg,val_median_error_t,val_mae_r_deg,val_mae_t\n\
            100,552.3,3.43965,0.39641,26.2953,0.21893,12.9085,0.18870,13.8491,0.10931\n\
            200,873.5,3.12213,0.35735,41.6322,0.18962,23.4520,0.13463,23.4479,0.09148\n";
        let (rot, trans) = parse_pose_curve(text, Path::new("curve.csv")).unwrap();
        let labels: Vec<&str> = rot.iter().map(|s| s.label.as_str()).collect();
        assert_eq!(labels, ["Error(R)", "median Error(R)", "MAE(R)"]);
        assert_eq!(rot[0].points, vec![(100, 26.2953), (200, 41.6322)]);
        assert_eq!(trans[2].label, "MAE(t)");
        assert_eq!(trans[2].points, vec![(100, 0.10931), (200, 0.09148)]);
        // the optional columns may be missing, the errors may not
        let minimal = "step,val_error_r_deg,val_error_t\n10,5.0,0.1\n";
        let (rot, trans) = parse_pose_curve(minimal, Path::new("c.csv")).unwrap();
        assert_eq!((rot.len(), trans.len()), (1, 1));
        let e = parse_pose_curve("step,val_error_t\n", Path::new("c.csv"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("val_error_r_deg"), "{e}");
    }

    #[test]
    fn train_log_lines_of_both_trainers_parse() {
        assert_eq!(
            parse_loss_line(
                "step=12 loss=0.65303 last=0.24711 lr=1.000e-3 grad_norm=1.5384 s_per_step=2.715"
            ),
            Some((12, 0.65303, Some(0.24711)))
        );
        assert_eq!(
            parse_loss_line("step 10 loss 6.11713 last 0.83914 grad_norm 13.048 lr 5.00e-4"),
            Some((10, 6.11713, Some(0.83914)))
        );
        for other in [
            "# started at step 0 (threads RAYON_NUM_THREADS=2): {}",
            "checkpoint step=98 dir=runs/stage1/checkpoint",
            "val step=100 kind=things epe3d=1.5971",
            "step=5 loss=nan last=0.1 skipped",
            "step 9: skipped (non-finite gradient)",
            "start step 0 args Args { name: \"main\" }",
            "",
        ] {
            assert_eq!(parse_loss_line(other), None, "{other}");
        }
    }

    #[test]
    fn train_log_keeps_the_latest_history_and_averages_over_steps() {
        let log = "# started\nstep=1 loss=4 last=1\nstep=2 loss=2 last=1\nstep=3 loss=9 last=1\n\
                   # resumed at step 2\nstep=3 loss=3 last=1\nstep=4 loss=1 last=1\n";
        let (loss, last) = parse_train_log(log);
        assert_eq!(loss.points, vec![(1, 4.0), (2, 2.0), (3, 3.0), (4, 1.0)]);
        assert_eq!(last.points.len(), 4);
        let ma = moving_average(&loss, 2, "ma");
        // window of 2 steps: (4), (4+2)/2, (2+3)/2, (3+1)/2
        assert_eq!(ma.points, vec![(1, 4.0), (2, 3.0), (3, 2.5), (4, 2.0)]);
        // sparse logging (every 10 steps) with a 15-step window averages the last two lines
        let sparse = Series {
            label: "l".into(),
            points: vec![(10, 1.0), (20, 3.0), (30, 5.0)],
        };
        let ma = moving_average(&sparse, 15, "ma");
        assert_eq!(ma.points, vec![(10, 1.0), (20, 2.0), (30, 4.0)]);
    }

    #[test]
    fn value_labels_keep_three_significant_digits() {
        assert_eq!(short(0.0), "0");
        assert_eq!(short(0.31622), "0.316");
        assert_eq!(short(2.5), "2.50");
        assert_eq!(short(123.4), "123");
        assert_eq!(short(0.0012345), "0.00123");
    }

    #[test]
    fn draws_a_flow_run_and_a_pose_run_and_refuses_other_folders() {
        let dir = tempfile::tempdir().unwrap();
        let flow = dir.path().join("flow");
        std::fs::create_dir(&flow).unwrap();
        std::fs::write(flow.join("val.csv"), FLOW_VAL).unwrap();
        std::fs::write(
            flow.join("train.log"),
            (1..=300)
                .map(|s| format!("step={s} loss={} last=0.5\n", 1.0 + 1.0 / s as f64))
                .collect::<String>(),
        )
        .unwrap();
        let (panels, kind) = load_run(&flow, 50).unwrap();
        assert!(kind.contains("val.csv"));
        assert_eq!(panels.len(), 2);
        assert_eq!(panels[1].series[0].points.len(), 300);
        let png = dir.path().join("flow.png");
        draw(&png, "flow", &panels, 900).unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);

        let pose = dir.path().join("pose");
        std::fs::create_dir(&pose).unwrap();
        std::fs::write(
            pose.join("curve.csv"),
            "step,val_error_r_deg,val_error_t\n100,30,0.2\n200,25,0.15\n",
        )
        .unwrap();
        // no train.log: only the two validation panels
        let (panels, kind) = load_run(&pose, 50).unwrap();
        assert!(kind.contains("curve.csv"));
        assert_eq!(panels.len(), 2);
        draw(&dir.path().join("pose.png"), "pose", &panels, 900).unwrap();

        let e = load_run(dir.path(), 50).err().unwrap().to_string();
        assert!(e.contains("no val.csv"), "{e}");
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        std::fs::write(empty.join("val.csv"), "step,kind,epe3d\n").unwrap();
        let e = load_run(&empty, 50).err().unwrap().to_string();
        assert!(e.contains("nothing to draw"), "{e}");
    }
}
