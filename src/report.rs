//! `kfml report ESTIMATES.jsonl [--truth TRUTH.jsonl] [--model MODEL.json] [--data DATA.csv]
//! --out DIR`: SVG figures of a run, after the paper's (Sun & Yang, Figs. 3–8).
//!
//! - `parameters.svg` (Figs. 4, 7): each p̂ with its ±2 std band, the true parameter and the
//!   time of its change;
//! - `state-error.svg` (Figs. 5, 8): the filtered state error x_true − x̂ with the filter's own
//!   ±2 sd band, and the fixed-lag smoothed error (the first state of each RTS window, lag N − 1);
//! - `outputs.svg` (Figs. 3, 6): the measured outputs y against C(p̂) x̂ + D(p̂) u, filtered and
//!   fixed-lag smoothed (needs the model and the data CSV);
//! - `fault-timeline.svg`: when the fault was active and which parameters were named, against the
//!   true change times.
//!
//! Inputs are the estimate objects of the wire contract, one per line (what `kfml fit` prints and
//! `kfml demo` writes), the simulator's truth objects (or the `x.*`/`p.*` columns of a data CSV)
//! and optionally the model and the data. Figures that lack their inputs are skipped and said so.
//! Shell code: files in, files out; the SVG is drawn with plotters' SVG backend (text as SVG
//! `<text>`, no font files).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

use kfml_core::data::DataSet;
use kfml_core::discretize::dt_key;
use kfml_core::model::Model;
use kfml_core::wire::{Estimate, Truth};
use kfml_io::files::{load_data, load_model, read_text};

/// The flags of `kfml report`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReportArgs {
    /// Estimates, one JSON object per line (`kfml fit` output, `kfml demo`'s estimates.jsonl).
    pub estimates: PathBuf,
    /// The truth, one JSON object per line (sim-publisher's truth topic, `kfml demo`'s truth.jsonl).
    #[arg(long, value_name = "TRUTH.jsonl")]
    pub truth: Option<PathBuf>,
    /// The model file (needed for the outputs figure and the state names).
    #[arg(long, value_name = "MODEL.json")]
    pub model: Option<PathBuf>,
    /// The data CSV the estimates were made from (measured outputs; with `x.*`/`p.*` columns it
    /// is also the truth when --truth is not given). Needs --model.
    #[arg(long, value_name = "DATA.csv")]
    pub data: Option<PathBuf>,
    /// Directory the SVG files are written to (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

/// The true states and parameters of a run, per sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TruthSeries {
    /// Sample times.
    pub t: Vec<f64>,
    /// True states, one vector per sample.
    pub x: Vec<Vec<f64>>,
    /// True parameters per sample, in the estimates' parameter order.
    pub p: Vec<Vec<f64>>,
}

impl TruthSeries {
    /// The truth columns of a data CSV (None when it has no `x.*` or no `p.*` columns).
    pub fn from_data(data: &DataSet, model: &Model) -> Option<TruthSeries> {
        let (x, p) = (data.x.as_ref()?, data.p.as_ref()?);
        let (n, k) = (model.n(), model.n_params());
        Some(TruthSeries {
            t: data.t.clone(),
            x: x.chunks(n).map(<[f64]>::to_vec).collect(),
            p: p.chunks(k).map(<[f64]>::to_vec).collect(),
        })
    }

    /// Per parameter, the first time its true value differs from its first value.
    pub fn change_times(&self) -> Vec<Option<f64>> {
        let Some(first) = self.p.first() else {
            return vec![];
        };
        (0..first.len())
            .map(|i| {
                self.p
                    .iter()
                    .zip(&self.t)
                    .find(|(p, _)| p[i] != first[i])
                    .map(|(_, &t)| t)
            })
            .collect()
    }
}

/// Everything a report is drawn from.
#[derive(Debug, Clone, Default)]
pub struct ReportInputs {
    /// The estimates, in time order.
    pub estimates: Vec<Estimate>,
    /// The truth, if known.
    pub truth: Option<TruthSeries>,
    /// The model, if known.
    pub model: Option<Arc<Model>>,
    /// The data the estimates were made from, if known.
    pub data: Option<DataSet>,
}

/// Reads estimate objects, one per line (blank lines skipped); errors name the file and line.
pub fn read_estimates(path: &Path) -> Result<Vec<Estimate>> {
    let text = read_text(path)?;
    let mut out: Vec<Estimate> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let e: Estimate = serde_json::from_str(line)
            .with_context(|| format!("{}:{}: not an estimate object", path.display(), i + 1))?;
        if let Some(first) = out.first() {
            if !first.parameters.keys().eq(e.parameters.keys()) {
                bail!(
                    "{}:{}: parameters {:?}, but line 1 has {:?}",
                    path.display(),
                    i + 1,
                    e.parameters.keys().collect::<Vec<_>>(),
                    first.parameters.keys().collect::<Vec<_>>()
                );
            }
            if e.state.x.len() != first.state.x.len() {
                bail!(
                    "{}:{}: {} states, but line 1 has {}",
                    path.display(),
                    i + 1,
                    e.state.x.len(),
                    first.state.x.len()
                );
            }
        }
        out.push(e);
    }
    if out.is_empty() {
        bail!("{}: no estimates", path.display());
    }
    Ok(out)
}

/// Reads truth objects, one per line, with the parameters in the order `names`.
pub fn read_truth(path: &Path, names: &[String]) -> Result<TruthSeries> {
    let text = read_text(path)?;
    let mut out = TruthSeries::default();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let at = || format!("{}:{}", path.display(), i + 1);
        let t: Truth =
            serde_json::from_str(line).with_context(|| format!("{}: not a truth object", at()))?;
        let p = names
            .iter()
            .map(|n| {
                t.parameters
                    .get(n)
                    .copied()
                    .ok_or_else(|| anyhow!("{}: no parameter {n:?} (the estimates have it)", at()))
            })
            .collect::<Result<Vec<f64>>>()?;
        out.t.push(t.t);
        out.x.push(t.x);
        out.p.push(p);
    }
    if out.t.is_empty() {
        bail!("{}: no truth objects", path.display());
    }
    Ok(out)
}

/// Loads and cross-checks the inputs named by the flags (every error is a usage error).
pub fn load(args: &ReportArgs) -> Result<ReportInputs> {
    let estimates = read_estimates(&args.estimates)?;
    let names: Vec<String> = estimates[0].parameters.keys().cloned().collect();
    let n = estimates[0].state.x.len();
    let model = args.model.as_deref().map(load_model).transpose()?;
    if let Some(m) = &model {
        let theirs: Vec<&str> = names.iter().map(String::as_str).collect();
        if m.parameter_names() != theirs || m.n() != n {
            bail!(
                "{}: the estimates have parameters {theirs:?} and {n} states, the model {:?} has \
                 {:?} and {}",
                args.estimates.display(),
                m.name,
                m.parameter_names(),
                m.n()
            );
        }
    }
    let data = match (&args.data, &model) {
        (Some(path), Some(m)) => Some(load_data(path, m)?),
        (Some(_), None) => bail!("--data needs --model (the CSV's columns are named by it)"),
        (None, _) => None,
    };
    let truth = match (&args.truth, &data, &model) {
        (Some(path), _, _) => Some(read_truth(path, &names)?),
        (None, Some(d), Some(m)) => TruthSeries::from_data(d, m),
        _ => None,
    };
    if let Some(tr) = &truth {
        if let Some((i, x)) = tr.x.iter().enumerate().find(|(_, x)| x.len() != n) {
            bail!(
                "truth sample {} (t = {}): {} states, the estimates have {n}",
                i + 1,
                tr.t[i],
                x.len()
            );
        }
    }
    Ok(ReportInputs {
        estimates,
        truth,
        model,
        data,
    })
}

/// One figure written (or skipped) by [`write_figures`].
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// The file (written or not).
    pub path: PathBuf,
    /// None when written; else why it was skipped.
    pub skipped: Option<String>,
}

/// Plotters errors carry the backend's error type; report them as text.
fn drawn<T, E: std::fmt::Display>(r: Result<T, E>) -> Result<T> {
    r.map_err(|e| anyhow!("drawing failed: {e}"))
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

const WIDTH: u32 = 900;
const PANEL_HEIGHT: u32 = 240;
const FONT: &str = "sans-serif";
const GRAY: RGBColor = RGBColor(150, 150, 150);
const BAND: RGBColor = RGBColor(70, 110, 220);
const EST: RGBColor = RGBColor(20, 60, 200);
const SMOOTH: RGBColor = RGBColor(0, 150, 70);
const FAULT: RGBColor = RGBColor(210, 30, 30);

/// [lo, hi] of the finite values, padded by `pad` of the span (never empty).
fn range(values: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let span = hi - lo;
    if span > 1e-12 * hi.abs().max(lo.abs()) && span > 0.0 {
        (lo - pad * span, hi + pad * span)
    } else {
        // A constant series: a band of ±10 % around it (or ±0.1 around 0).
        let half = lo.abs().max(1.0) * 0.1;
        (lo - half, hi + half)
    }
}

/// A y-axis tick label: scientific for small or large magnitudes (1e-5 is not "0.0").
fn tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 || (1e-2..1e5).contains(&a) {
        format!("{v:.3}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    } else {
        format!("{v:.1e}")
    }
}

/// The runs of consecutive finite points (a line is broken where a value is missing).
fn segments(points: impl Iterator<Item = (f64, f64)>) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = vec![vec![]];
    for (x, y) in points {
        if x.is_finite() && y.is_finite() {
            out.last_mut().expect("one run").push((x, y));
        } else if !out.last().expect("one run").is_empty() {
            out.push(vec![]);
        }
    }
    out.retain(|s| !s.is_empty());
    out
}

/// The runs of consecutive samples whose band (lo, hi) is finite.
fn band_runs(pts: &[(f64, f64, f64)]) -> Vec<Vec<(f64, f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64, f64)>> = vec![vec![]];
    for &(t, lo, hi) in pts {
        if t.is_finite() && lo.is_finite() && hi.is_finite() {
            out.last_mut().expect("one run").push((t, lo, hi));
        } else if !out.last().expect("one run").is_empty() {
            out.push(vec![]);
        }
    }
    out.retain(|s| !s.is_empty());
    out
}

/// A line series: label, colour, stroke width, points (NaN breaks the line).
type Line = (String, RGBColor, u32, Vec<(f64, f64)>);
/// A band series: label, colour, points (t, lo, hi).
type Band = (String, RGBColor, Vec<(f64, f64, f64)>);

/// A line chart panel: axis labels, lines, bands and vertical markers.
struct Panel {
    caption: String,
    y_desc: String,
    x: (f64, f64),
    y: (f64, f64),
    /// (label, colour, width, points); points with NaN break the line.
    lines: Vec<Line>,
    /// (label, colour, points (t, lo, hi)) filled between lo and hi, clamped to the y range.
    bands: Vec<Band>,
    /// (label, time) red vertical lines.
    markers: Vec<(String, f64)>,
}

impl Panel {
    fn new(caption: String, y_desc: String, x: (f64, f64), y: (f64, f64)) -> Self {
        Panel {
            caption,
            y_desc,
            x,
            y,
            lines: vec![],
            bands: vec![],
            markers: vec![],
        }
    }

    fn draw(&self, area: &Area) -> Result<()> {
        let mut chart = drawn(
            ChartBuilder::on(area)
                .caption(&self.caption, (FONT, 16))
                .margin(8)
                .x_label_area_size(36)
                .y_label_area_size(70)
                .build_cartesian_2d(self.x.0..self.x.1, self.y.0..self.y.1),
        )?;
        drawn(
            chart
                .configure_mesh()
                .x_desc("t [s]")
                .y_desc(self.y_desc.as_str())
                .y_label_formatter(&|v| tick(*v))
                .max_light_lines(0)
                .draw(),
        )?;
        let (ylo, yhi) = self.y;
        for (label, colour, pts) in &self.bands {
            let clamp = |v: f64| v.clamp(ylo, yhi);
            let mut first = true;
            for run in band_runs(pts) {
                let mut poly: Vec<(f64, f64)> =
                    run.iter().map(|&(t, _, hi)| (t, clamp(hi))).collect();
                poly.extend(run.iter().rev().map(|&(t, lo, _)| (t, clamp(lo))));
                let series = drawn(chart.draw_series(std::iter::once(Polygon::new(
                    poly,
                    colour.mix(0.25).filled(),
                ))))?;
                if first {
                    let c = *colour;
                    series.label(label.as_str()).legend(move |(x, y)| {
                        Rectangle::new([(x, y - 5), (x + 20, y + 5)], c.mix(0.25).filled())
                    });
                    first = false;
                }
            }
        }
        for (label, colour, width, pts) in &self.lines {
            let mut first = true;
            for run in segments(pts.iter().copied()) {
                let series =
                    drawn(chart.draw_series(LineSeries::new(run, colour.stroke_width(*width))))?;
                if first {
                    let c = *colour;
                    series.label(label.as_str()).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                    });
                    first = false;
                }
            }
        }
        for (i, (label, t)) in self.markers.iter().enumerate() {
            let series = drawn(chart.draw_series(LineSeries::new(
                vec![(*t, ylo), (*t, yhi)],
                FAULT.stroke_width(1),
            )))?;
            if i == 0 {
                series.label(label.as_str()).legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], FAULT.stroke_width(1))
                });
            }
        }
        drawn(
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font((FONT, 12))
                .draw(),
        )?;
        Ok(())
    }
}

/// Draws `panels` stacked into one SVG document.
fn svg(panels: &[Panel]) -> Result<String> {
    let mut text = String::new();
    {
        let height = PANEL_HEIGHT * panels.len().max(1) as u32;
        let root = SVGBackend::with_string(&mut text, (WIDTH, height)).into_drawing_area();
        drawn(root.fill(&WHITE))?;
        let areas = root.split_evenly((panels.len().max(1), 1));
        for (panel, area) in panels.iter().zip(&areas) {
            panel.draw(area)?;
        }
        drawn(root.present())?;
    }
    Ok(text)
}

/// Index of each truth sample by time.
fn index_by_time(t: &[f64]) -> HashMap<i64, usize> {
    t.iter().enumerate().map(|(i, &t)| (dt_key(t), i)).collect()
}

fn time_range(est: &[Estimate]) -> (f64, f64) {
    let (lo, hi) = (est[0].t, est[est.len() - 1].t);
    if hi > lo {
        (lo, hi)
    } else {
        (lo - 0.5, lo + 0.5)
    }
}

/// The earliest true change, as a marker.
fn fault_markers(truth: Option<&TruthSeries>) -> Vec<(String, f64)> {
    let first = truth
        .map(|tr| tr.change_times())
        .unwrap_or_default()
        .into_iter()
        .flatten()
        .fold(f64::INFINITY, f64::min);
    if first.is_finite() {
        vec![(format!("true change, t = {first}"), first)]
    } else {
        vec![]
    }
}

fn parameters_figure(inp: &ReportInputs) -> Result<String> {
    let est = &inp.estimates;
    let names: Vec<&String> = est[0].parameters.keys().collect();
    let x = time_range(est);
    let truth = inp.truth.as_ref();
    let at = truth.map(|tr| index_by_time(&tr.t));
    let mut panels = vec![];
    for (i, name) in names.iter().enumerate() {
        let p_hat: Vec<(f64, f64)> = est
            .iter()
            .map(|e| (e.t, e.parameters.get(*name).copied().unwrap_or(f64::NAN)))
            .collect();
        let true_p: Vec<(f64, f64)> = match (truth, &at) {
            (Some(tr), Some(at)) => est
                .iter()
                .map(|e| {
                    let v = at.get(&dt_key(e.t)).map_or(f64::NAN, |&j| tr.p[j][i]);
                    (e.t, v)
                })
                .collect(),
            _ => vec![],
        };
        let band: Vec<(f64, f64, f64)> = est
            .iter()
            .map(|e| {
                let p = e.parameters.get(*name).copied().unwrap_or(f64::NAN);
                match e.std.get(*name).copied().flatten() {
                    Some(s) if s.is_finite() => (e.t, p - 2.0 * s, p + 2.0 * s),
                    _ => (e.t, f64::NAN, f64::NAN),
                }
            })
            .collect();
        let y = range(p_hat.iter().chain(&true_p).map(|p| p.1), 0.25);
        let mut panel = Panel::new(format!("{name}: estimate ± 2 std"), name.to_string(), x, y);
        panel.bands.push(("± 2 std".to_string(), BAND, band));
        panel
            .lines
            .push((format!("{name} estimate"), EST, 2, p_hat));
        if !true_p.is_empty() {
            panel.lines.push((format!("{name} true"), BLACK, 1, true_p));
        }
        panel.markers = fault_markers(truth);
        panels.push(panel);
    }
    svg(&panels)
}

fn state_names(inp: &ReportInputs) -> Vec<String> {
    match &inp.model {
        Some(m) => m.states.clone(),
        None => (1..=inp.estimates[0].state.x.len())
            .map(|i| format!("x{i}"))
            .collect(),
    }
}

/// The q-quantile of the finite values (0 if none).
fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    v.retain(|x| x.is_finite());
    kfml_core::stats::quantile(&mut v, q).unwrap_or(0.0)
}

fn state_error_figure(inp: &ReportInputs, truth: &TruthSeries) -> Result<String> {
    let est = &inp.estimates;
    let at = index_by_time(&truth.t);
    let x = time_range(est);
    let names = state_names(inp);
    let mut panels = vec![];
    for (i, name) in names.iter().enumerate() {
        let filtered: Vec<(f64, f64)> = est
            .iter()
            .map(|e| {
                let err = at
                    .get(&dt_key(e.t))
                    .map_or(f64::NAN, |&j| truth.x[j][i] - e.state.x[i]);
                (e.t, err)
            })
            .collect();
        let band: Vec<(f64, f64, f64)> = est
            .iter()
            .map(|e| {
                let s = 2.0 * e.state.var[i].max(0.0).sqrt();
                (e.t, -s, s)
            })
            .collect();
        let smoothed: Vec<(f64, f64)> = est
            .iter()
            .filter_map(|e| {
                let s = e.smoothed.as_ref()?;
                let (t, xs) = (*s.t.first()?, s.x.first()?);
                let j = *at.get(&dt_key(t))?;
                Some((t, truth.x[j][i] - xs[i]))
            })
            .collect();
        // The filter's first samples (P0) would flatten the rest: scale to the bulk.
        let extent = quantile(
            filtered
                .iter()
                .map(|p| p.1.abs())
                .chain(band.iter().map(|b| b.2))
                .collect(),
            0.99,
        )
        .max(1e-12);
        let mut panel = Panel::new(
            format!("state {name}: estimation error x_true − x̂"),
            format!("error in {name}"),
            x,
            (-1.3 * extent, 1.3 * extent),
        );
        panel
            .bands
            .push(("± 2 sd (filter)".to_string(), BAND, band));
        panel.lines.push(("filtered".to_string(), EST, 1, filtered));
        if !smoothed.is_empty() {
            panel.lines.push((
                "fixed-lag smoothed (RTS, window start)".to_string(),
                SMOOTH,
                1,
                smoothed,
            ));
        }
        panel.markers = fault_markers(Some(truth));
        panels.push(panel);
    }
    svg(&panels)
}

fn outputs_figure(inp: &ReportInputs, model: &Model, data: &DataSet) -> Result<String> {
    let est = &inp.estimates;
    let (m, r) = (model.m(), model.r());
    let at = index_by_time(&data.t);
    let x = time_range(est);
    let p_of = |e: &Estimate| -> Vec<f64> {
        model
            .parameter_names()
            .iter()
            .map(|n| e.parameters[*n])
            .collect()
    };
    // ŷ = C(p̂) x + D(p̂) u(t) for each estimate's filtered state and its window's first
    // smoothed state.
    let mut filtered = vec![vec![]; r];
    let mut smoothed = vec![vec![]; r];
    for e in est {
        let sys = model.matrices(&p_of(e));
        let out = |t: f64, xs: &[f64], sink: &mut Vec<Vec<(f64, f64)>>| {
            let Some(&j) = at.get(&dt_key(t)) else {
                return;
            };
            let u = &data.u[j * m..(j + 1) * m];
            for (k, s) in sink.iter_mut().enumerate() {
                let cx: f64 = (0..xs.len()).map(|c| sys.c[(k, c)] * xs[c]).sum();
                let du: f64 = (0..m).map(|c| sys.d[(k, c)] * u[c]).sum();
                s.push((t, cx + du));
            }
        };
        out(e.t, &e.state.x, &mut filtered);
        if let Some(s) = &e.smoothed {
            if let (Some(&t), Some(xs)) = (s.t.first(), s.x.first()) {
                out(t, xs, &mut smoothed);
            }
        }
    }
    let mut panels = vec![];
    for (k, name) in model.outputs.iter().enumerate() {
        let y: Vec<(f64, f64)> = data
            .t
            .iter()
            .enumerate()
            .filter(|(_, &t)| t >= x.0 && t <= x.1)
            .map(|(j, &t)| (t, data.y[j * r + k]))
            .collect();
        let yr = range(y.iter().map(|p| p.1), 0.08);
        let mut panel = Panel::new(
            format!("output {name}: measured and estimated"),
            name.clone(),
            x,
            yr,
        );
        panel.lines.push(("measured y".to_string(), GRAY, 1, y));
        panel.lines.push((
            "C x̂ + D u (filtered, p̂)".to_string(),
            EST,
            1,
            std::mem::take(&mut filtered[k]),
        ));
        if !smoothed[k].is_empty() {
            panel.lines.push((
                "fixed-lag smoothed".to_string(),
                SMOOTH,
                1,
                std::mem::take(&mut smoothed[k]),
            ));
        }
        panel.markers = fault_markers(inp.truth.as_ref());
        panels.push(panel);
    }
    svg(&panels)
}

fn timeline_figure(inp: &ReportInputs) -> Result<String> {
    let est = &inp.estimates;
    let names: Vec<&String> = est[0].parameters.keys().collect();
    let (x0, x1) = time_range(est);
    let rows = names.len() + 1;
    let changes = inp
        .truth
        .as_ref()
        .map(|t| t.change_times())
        .unwrap_or_default();
    // Caption: when each parameter changed and when it was first named after that.
    let mut notes = vec![];
    for (i, name) in names.iter().enumerate() {
        let named = |e: &Estimate| e.fault.parameters.iter().any(|p| p == *name);
        match changes.get(i).copied().flatten() {
            Some(c) => {
                let at = est
                    .iter()
                    .find(|e| e.t >= c - 1e-9 && named(e))
                    .map(|e| e.t);
                notes.push(match at {
                    Some(t) => format!("{name} changed at {c:.2} s, named at {t:.2} s"),
                    None => format!("{name} changed at {c:.2} s, never named after"),
                });
            }
            None if inp.truth.is_some() => notes.push(format!("{name} never changed")),
            None => {}
        }
    }
    let caption = if notes.is_empty() {
        "fault timeline".to_string()
    } else {
        format!("fault timeline: {}", notes.join("; "))
    };
    let mut text = String::new();
    {
        let height = 70 + 45 * rows as u32;
        let root = SVGBackend::with_string(&mut text, (WIDTH, height)).into_drawing_area();
        drawn(root.fill(&WHITE))?;
        let mut chart = drawn(
            ChartBuilder::on(&root)
                .caption(caption, (FONT, 15))
                .margin(8)
                .x_label_area_size(36)
                .y_label_area_size(20)
                .build_cartesian_2d(x0..x1, -0.6..(rows as f64 - 0.4)),
        )?;
        drawn(
            chart
                .configure_mesh()
                .x_desc("t [s]")
                .y_desc("")
                .y_labels(0)
                .disable_y_mesh()
                .max_light_lines(0)
                .draw(),
        )?;
        let label_font = (FONT, 13).into_font();
        // Row 0 (top) is the stream's fault flag, then one row per parameter.
        let row_y = |row: usize| (rows - 1 - row) as f64;
        let mut row_names = vec!["fault active".to_string()];
        row_names.extend(names.iter().map(|n| format!("{n} named")));
        for (row, label) in row_names.iter().enumerate() {
            let on = |e: &Estimate| {
                if row == 0 {
                    e.fault.active
                } else {
                    e.fault.parameters.iter().any(|p| p == names[row - 1])
                }
            };
            let colour = if row == 0 { FAULT } else { EST };
            // One rectangle per run of consecutive estimates with the flag up, reaching to the
            // next estimate's time.
            let mut rects = vec![];
            let y = row_y(row);
            let mut start: Option<f64> = None;
            for (j, e) in est.iter().enumerate() {
                match (on(e), start) {
                    (true, None) => start = Some(e.t),
                    (false, Some(t0)) => {
                        rects.push(Rectangle::new(
                            [(t0, y - 0.3), (e.t, y + 0.3)],
                            colour.mix(0.7).filled(),
                        ));
                        start = None;
                    }
                    _ => {}
                }
                if j + 1 == est.len() {
                    if let Some(t0) = start {
                        rects.push(Rectangle::new(
                            [(t0, y - 0.3), (e.t, y + 0.3)],
                            colour.mix(0.7).filled(),
                        ));
                    }
                }
            }
            drawn(chart.draw_series(rects))?;
            drawn(chart.draw_series(std::iter::once(Text::new(
                label.clone(),
                (x0 + 0.005 * (x1 - x0), row_y(row) + 0.45),
                label_font.clone(),
            ))))?;
        }
        for c in changes.iter().flatten() {
            drawn(chart.draw_series(LineSeries::new(
                vec![(*c, -0.6), (*c, rows as f64 - 0.4)],
                FAULT.stroke_width(1),
            )))?;
        }
        drawn(root.present())?;
    }
    Ok(text)
}

/// Draws every figure the inputs allow into `dir` (created if missing).
pub fn write_figures(inp: &ReportInputs, dir: &Path) -> Result<Vec<Figure>> {
    if inp.estimates.is_empty() {
        bail!("no estimates to draw");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut figures = vec![];
    let mut put = |name: &str, svg: Result<Option<String>>, why: &str| -> Result<()> {
        let path = dir.join(name);
        match svg? {
            Some(text) => {
                std::fs::write(&path, text)
                    .with_context(|| format!("cannot write {}", path.display()))?;
                figures.push(Figure {
                    path,
                    skipped: None,
                });
            }
            None => figures.push(Figure {
                path,
                skipped: Some(why.to_string()),
            }),
        }
        Ok(())
    };
    put("parameters.svg", parameters_figure(inp).map(Some), "")?;
    put(
        "state-error.svg",
        inp.truth
            .as_ref()
            .map(|t| state_error_figure(inp, t))
            .transpose(),
        "needs the truth (--truth, or --data with x.* columns)",
    )?;
    put(
        "outputs.svg",
        match (&inp.model, &inp.data) {
            (Some(m), Some(d)) => outputs_figure(inp, m, d).map(Some),
            _ => Ok(None),
        },
        "needs --model and --data",
    )?;
    put("fault-timeline.svg", timeline_figure(inp).map(Some), "")?;
    Ok(figures)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_padded_and_never_empty() {
        assert_eq!(range([1.0, 3.0].into_iter(), 0.5), (0.0, 4.0));
        let (lo, hi) = range([2.0, 2.0].into_iter(), 0.0);
        assert!(lo < 2.0 && hi > 2.0);
        assert_eq!(range([f64::NAN].into_iter(), 0.1), (-1.0, 1.0));
    }

    #[test]
    fn segments_break_at_missing_values() {
        let pts = [(0.0, 1.0), (1.0, f64::NAN), (2.0, 2.0), (3.0, 3.0)];
        let s = segments(pts.into_iter());
        assert_eq!(s, vec![vec![(0.0, 1.0)], vec![(2.0, 2.0), (3.0, 3.0)]]);
    }

    #[test]
    fn change_times_per_parameter() {
        let tr = TruthSeries {
            t: vec![0.0, 0.1, 0.2],
            x: vec![vec![0.0]; 3],
            p: vec![vec![1.0, 1.0], vec![1.0, 1.0], vec![1.5, 1.0]],
        };
        assert_eq!(tr.change_times(), vec![Some(0.2), None]);
    }
}
