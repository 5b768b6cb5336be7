//! `kfml demo`: the daemon and the simulator in one process, over real Zenoh sessions on
//! loopback (a free port on 127.0.0.1, multicast scouting off).
//!
//! The daemon ([`crate::service::Daemon`]) listens; a second session connects, publishes the
//! scenario with [`kfml_io::simpub::publish`] (by default as fast as the daemon keeps up, one
//! measurement in flight, so every window is fitted) and subscribes to the estimates, fault
//! events and truth. It prints one line per simulated second and a summary (detection times,
//! estimates before the fault and at the end against the truth, fits and their mean time), and
//! writes what it received as JSON lines: `<out>/estimates.jsonl`, `<out>/truth.jsonl`,
//! `<out>/faults.jsonl`, the simulated data as `<out>/data.csv`, and the figures of
//! [`crate::report`] (`parameters.svg`, `state-error.svg`, `outputs.svg`, `fault-timeline.svg`).

use kfml_core::keys::Keys;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use tokio::sync::{mpsc, oneshot, watch};

use crate::cli::{scenario_estimator_config, EstimatorSettings};
use crate::config::ServeConfig;
use crate::service::Daemon;
use kfml_core::data::DataSet;
use kfml_core::detect::FaultKind;
use kfml_core::estimator::EstimatorConfig;
use kfml_core::model::Model;
use kfml_core::sim::Scenario;
use kfml_core::wire::Estimate;
use kfml_io::files::{load_scenario, load_truth_model};
use kfml_io::simpub::{publish, simulate_streams, PublishOptions};
use kfml_io::zenoh_args::{free_local_port, ZenohArgs};

/// The paper's cases (SPEC §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Case {
    /// Step input, fault (θ, σ) = (1, 1) → (1.5, 10) at 10 s, N = 30.
    A,
    /// Sinusoidal input, fault (1, 1) → (0.5, 1.5) at 10 s, N = 10.
    B,
}

const MODEL_JSON: &str = include_str!("../config/models/robot-joint.json");
const CASE_A_JSON: &str = include_str!("../config/scenarios/case-a.json");
const CASE_B_JSON: &str = include_str!("../config/scenarios/case-b.json");

/// The flags of `kfml demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Which case of the paper (built into the binary).
    #[arg(long, value_enum, default_value = "a")]
    pub case: Case,
    /// A scenario file to run instead of the built-in case.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Random seed of the simulation.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Multiple of real time; 0 = as fast as the daemon keeps up.
    #[arg(long, default_value_t = 0.0)]
    pub speed: f64,
    /// Measurements the simulator may be ahead of the estimates (default 1 at --speed 0).
    #[arg(long, value_name = "K")]
    pub in_flight: Option<usize>,
    /// Directory for estimates.jsonl, truth.jsonl, faults.jsonl, data.csv and the SVG figures.
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Print no per-second lines, only the summary.
    #[arg(long, short = 'q')]
    pub quiet: bool,
    /// Also serve `kfml dashboard` on ADDR (127.0.0.1:8080 if no value is given); it stays up
    /// after the run until SIGINT/SIGTERM (watch the run live with --speed 1).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8080")]
    pub dashboard: Option<std::net::SocketAddr>,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub estimator: EstimatorSettings,
}

/// The demo's resolved settings.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Name printed in the summary.
    pub name: String,
    /// The scenario.
    pub scenario: Scenario,
    /// Its model (the daemon's).
    pub model: Arc<Model>,
    /// The model the simulator runs (the scenario's `truth_model`, else `model`).
    pub truth: Arc<Model>,
    /// Simulation seed.
    pub seed: u64,
    /// Multiple of real time (0: as fast as the daemon keeps up).
    pub speed: f64,
    /// Measurements in flight (None: no limit).
    pub in_flight: Option<usize>,
    /// Output directory.
    pub out: PathBuf,
    /// Print per-second lines.
    pub verbose: bool,
    /// Serve the dashboard on this address.
    pub dashboard: Option<std::net::SocketAddr>,
    /// The daemon's estimator settings.
    pub estimator: EstimatorConfig,
}

impl DemoArgs {
    /// Loads the scenario (built in or `--scenario`) and resolves the settings.
    pub fn options(&self) -> Result<DemoOptions> {
        let (name, scenario, model, truth) = match &self.scenario {
            Some(path) => {
                let (s, m) = load_scenario(path)?;
                let truth = load_truth_model(path, &s, &m)?;
                (path.display().to_string(), s, m, truth)
            }
            None => {
                let (text, name) = match self.case {
                    Case::A => (CASE_A_JSON, "case a"),
                    Case::B => (CASE_B_JSON, "case b"),
                };
                let model = Arc::new(Model::from_json(MODEL_JSON, "robot-joint.json (built in)")?);
                let s = Scenario::from_json(text, &format!("{name} (built in)"))?;
                s.validate(&model)?;
                (name.to_string(), s, model.clone(), model)
            }
        };
        let estimator = scenario_estimator_config(&scenario, &model, &self.estimator)?;
        if !(self.speed.is_finite() && self.speed >= 0.0) {
            bail!("--speed {}: must be a number ≥ 0", self.speed);
        }
        let in_flight = match (self.in_flight, self.speed) {
            (Some(k), _) => Some(k),
            (None, 0.0) => Some(1),
            (None, _) => None,
        };
        Ok(DemoOptions {
            name,
            scenario,
            model,
            truth,
            seed: self.seed,
            speed: self.speed,
            in_flight,
            out: self.out.clone(),
            verbose: !self.quiet,
            dashboard: self.dashboard,
            estimator,
        })
    }
}

/// Per parameter: when its fault was first flagged at or after the true change.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// Parameter name.
    pub parameter: String,
    /// Time of the true change (None: it never changed).
    pub changed_at: Option<f64>,
    /// First estimate time at or after the change where the parameter's flag rises.
    pub detected_at: Option<f64>,
    /// Whether the flag was already up (a false alarm) just before the change.
    pub flagged_at_change: bool,
    /// Estimates before the change (the whole run if none) with the parameter flagged.
    pub false_alarms: usize,
}

/// The outcome of a demo run.
#[derive(Debug, Clone)]
pub struct DemoSummary {
    /// Samples published.
    pub samples: usize,
    /// Estimates received.
    pub estimates: Vec<Estimate>,
    /// Per-parameter detection.
    pub detections: Vec<Detection>,
    /// Fits run.
    pub fits: usize,
    /// Mean fit time, microseconds.
    pub mean_fit_micros: Option<f64>,
    /// Wall time of the run.
    pub elapsed: Duration,
}

#[derive(Debug, Clone, Copy)]
enum Topic {
    Estimate,
    Fault,
    Truth,
}

#[derive(Default)]
struct Received {
    estimates: Vec<(Estimate, String)>,
    faults: Vec<String>,
    truth: Vec<String>,
}

fn fmt_param(e: &Estimate, name: &str, truth: Option<f64>) -> String {
    let v = e.parameters.get(name).copied().unwrap_or(f64::NAN);
    let std = match e.std.get(name).copied().flatten() {
        Some(s) => format!("{s:.4}"),
        None => "—".to_string(),
    };
    match truth {
        Some(t) => format!("{name} = {v:.4} ± {std} (true {t:.3})"),
        None => format!("{name} = {v:.4} ± {std}"),
    }
}

/// The true parameters at sample `seq`.
fn truth_at(data: &DataSet, k: usize, seq: u64) -> Option<Vec<f64>> {
    let p = data.p.as_ref()?;
    let i = seq as usize;
    (i < data.len()).then(|| p[i * k..(i + 1) * k].to_vec())
}

async fn collect(
    mut rx: mpsc::UnboundedReceiver<(Topic, String)>,
    count: watch::Sender<usize>,
    model: Arc<Model>,
    data: DataSet,
    verbose: bool,
) -> Received {
    let mut got = Received::default();
    let names: Vec<String> = model
        .parameter_names()
        .iter()
        .map(|s| s.to_string())
        .collect();
    let k = names.len();
    let mut last_second = f64::NEG_INFINITY;
    while let Some((topic, text)) = rx.recv().await {
        match topic {
            Topic::Estimate => {
                let Ok(e) = serde_json::from_str::<Estimate>(&text) else {
                    continue;
                };
                let second = (e.t + 1e-9).floor();
                if verbose && second > last_second {
                    last_second = second;
                    let truth = truth_at(&data, k, e.seq);
                    let params: Vec<String> = names
                        .iter()
                        .enumerate()
                        .map(|(i, n)| fmt_param(&e, n, truth.as_ref().map(|t| t[i])))
                        .collect();
                    let fault = match e.fault.kind {
                        Some(FaultKind::Mismatch) => "mismatch".to_string(),
                        _ if e.fault.parameters.is_empty() => "none".to_string(),
                        _ => e.fault.parameters.join(","),
                    };
                    println!("t = {:5.1} s  {}  fault: {fault}", e.t, params.join("  "));
                }
                got.estimates.push((e, text));
                count.send_replace(got.estimates.len());
            }
            Topic::Fault => got.faults.push(text),
            Topic::Truth => got.truth.push(text),
        }
    }
    got
}

fn write_lines(path: &std::path::Path, lines: impl Iterator<Item = String>) -> Result<usize> {
    let mut text = String::new();
    let mut n = 0;
    for l in lines {
        text.push_str(&l);
        text.push('\n');
        n += 1;
    }
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(n)
}

/// Runs the demo (see the module docs); prints to stdout.
pub async fn run(opts: DemoOptions) -> Result<DemoSummary> {
    let model = opts.model.clone();
    let truth = opts.truth.clone();
    let streams = simulate_streams(&truth, &opts.scenario, "robot", opts.seed, 1)?;
    let data = streams[0].data.clone();
    let total = data.len();
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;

    let port = free_local_port()?;
    let mut serve = ServeConfig::new(
        model.clone(),
        ZenohArgs::loopback(Some(port), None).to_config()?,
    );
    serve.estimator = opts.estimator.clone();
    let prefix = serve.prefix.clone();
    let daemon = Daemon::start(serve).await?;
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let daemon_task = tokio::spawn(daemon.run(async {
        let _ = stop_rx.await;
    }));

    // The dashboard listens too, and the simulator connects to it: peers do not forward each
    // other's samples, and the dashboard needs the measurements beside the daemon's estimates.
    let mut sim_zenoh = ZenohArgs::loopback(None, Some(port));
    let dashboard =
        match opts.dashboard {
            Some(addr) => {
                let dport = free_local_port()?;
                sim_zenoh.connect.push(format!("tcp/127.0.0.1:{dport}"));
                let zenoh = ZenohArgs::loopback(Some(dport), Some(port)).to_config()?;
                let d = crate::dashboard::Dashboard::start(
                    crate::dashboard::DashboardOptions::new(zenoh, addr, Some(model.clone())),
                )
                .await?;
                println!("dashboard: http://{}/", d.addr());
                Some(d)
            }
            None => None,
        };
    let session = zenoh::open(sim_zenoh.to_config()?)
        .await
        .map_err(anyhow::Error::from_boxed)
        .context("cannot open the simulator's Zenoh session")?;
    let (tx, rx) = mpsc::unbounded_channel();
    let mut subs = Vec::new();
    for (topic, suffix) in [
        (Topic::Estimate, "estimate"),
        (Topic::Fault, "fault"),
        (Topic::Truth, "truth"),
    ] {
        let tx = tx.clone();
        let key = Keys::new(prefix.as_str()).stream("robot", suffix);
        let sub = session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                if let Ok(text) = sample.payload().try_to_string() {
                    let _ = tx.send((topic, text.into_owned()));
                }
            })
            .await
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("cannot subscribe to {key}"))?;
        subs.push(sub);
    }
    drop(tx);
    let (count_tx, mut count_rx) = watch::channel(0usize);
    let collector = tokio::spawn(collect(
        rx,
        count_tx,
        model.clone(),
        data.clone(),
        opts.verbose,
    ));

    println!(
        "{} (seed {}): {} samples over {:.1} s, window N = {}, hold {:?}, detect {}, \
         daemon on tcp/127.0.0.1:{port}",
        opts.name,
        opts.seed,
        total,
        data.t.last().copied().unwrap_or(0.0),
        opts.estimator.window,
        opts.estimator.hold,
        opts.estimator.detect.method,
    );
    let started = Instant::now();
    let popts = PublishOptions {
        prefix: prefix.clone(),
        speed: opts.speed,
        in_flight: opts.in_flight,
        ..PublishOptions::default()
    };
    let published = publish(
        &session,
        &truth,
        &streams,
        &popts,
        &mut |_, _| {},
        std::future::pending::<()>(),
    )
    .await;
    let waited = match &published {
        Ok(_) => tokio::time::timeout(Duration::from_secs(30), count_rx.wait_for(|n| *n >= total))
            .await
            .is_ok(),
        Err(_) => false,
    };
    let elapsed = started.elapsed();
    let _ = stop_tx.send(());
    let daemon_report = daemon_task.await.context("the daemon task failed")??;
    // Truth and faults were published before the last estimate; let them land.
    tokio::time::sleep(Duration::from_millis(50)).await;
    drop(subs);
    let got = collector.await.context("the collector failed")?;
    session
        .close()
        .await
        .map_err(anyhow::Error::from_boxed)
        .context("closing the simulator's session")?;
    let report = published?;
    if !waited {
        bail!(
            "received {} of {total} estimates within 30 s of the last sample",
            got.estimates.len()
        );
    }

    let n_est = write_lines(
        &opts.out.join("estimates.jsonl"),
        got.estimates.iter().map(|(_, s)| s.clone()),
    )?;
    let n_truth = write_lines(&opts.out.join("truth.jsonl"), got.truth.into_iter())?;
    let n_faults = write_lines(&opts.out.join("faults.jsonl"), got.faults.into_iter())?;
    let data_path = opts.out.join("data.csv");
    std::fs::write(&data_path, kfml_core::data::write_csv(&data, &truth))
        .with_context(|| format!("cannot write {}", data_path.display()))?;
    let estimates: Vec<Estimate> = got.estimates.into_iter().map(|(e, _)| e).collect();
    let figures = crate::report::write_figures(
        &crate::report::ReportInputs {
            estimates: estimates.clone(),
            // The true states are the estimator's only when the truth model has its states.
            truth: (truth.states == model.states)
                .then(|| crate::report::TruthSeries::from_data(&data, &truth))
                .flatten(),
            model: Some(model.clone()),
            data: Some(data.clone()),
        },
        &opts.out,
    )?;
    let summary = summarise(&model, &data, estimates, report.samples, elapsed);
    print_summary(&model, &data, &summary, daemon_report.skipped_fits);
    println!(
        "written: {} ({n_est} lines), {} ({n_truth}), {} ({n_faults}), {}",
        opts.out.join("estimates.jsonl").display(),
        opts.out.join("truth.jsonl").display(),
        opts.out.join("faults.jsonl").display(),
        data_path.display(),
    );
    let svgs: Vec<String> = figures
        .iter()
        .filter(|f| f.skipped.is_none())
        .map(|f| f.path.display().to_string())
        .collect();
    println!("figures: {}", svgs.join(", "));
    if let Some(d) = dashboard {
        println!(
            "dashboard: still serving http://{}/ (SIGINT/SIGTERM stops it)",
            d.addr()
        );
        kfml_io::shutdown_signal().await;
        d.stop().await?;
    }
    Ok(summary)
}

/// First sample index where each parameter's true value leaves its initial value.
fn change_times(data: &DataSet, k: usize) -> Vec<Option<f64>> {
    let Some(p) = &data.p else {
        return vec![None; k];
    };
    (0..k)
        .map(|i| {
            (0..data.len())
                .find(|&j| p[j * k + i] != p[i])
                .map(|j| data.t[j])
        })
        .collect()
}

fn summarise(
    model: &Model,
    data: &DataSet,
    estimates: Vec<Estimate>,
    samples: usize,
    elapsed: Duration,
) -> DemoSummary {
    let names = model.parameter_names();
    let changes = change_times(data, names.len());
    let detections = names
        .iter()
        .zip(&changes)
        .map(|(name, &changed_at)| {
            let flagged = |e: &Estimate| e.fault.parameters.iter().any(|p| p == name);
            let before = |e: &&Estimate| changed_at.is_none_or(|c| e.t < c - 1e-9);
            // A detection is the flag rising at or after the change; a flag already up from a
            // false alarm before the change does not count.
            let detected_at = changed_at.and_then(|c| {
                estimates.iter().enumerate().find_map(|(j, e)| {
                    let rising = flagged(e) && (j == 0 || !flagged(&estimates[j - 1]));
                    (e.t >= c - 1e-9 && rising).then_some(e.t)
                })
            });
            Detection {
                parameter: name.to_string(),
                changed_at,
                detected_at,
                flagged_at_change: changed_at.is_some_and(|c| {
                    estimates
                        .iter()
                        .rev()
                        .find(|e| e.t < c - 1e-9)
                        .is_some_and(flagged)
                }),
                false_alarms: estimates
                    .iter()
                    .filter(before)
                    .filter(|e| flagged(e))
                    .count(),
            }
        })
        .collect();
    let fitted: Vec<u64> = estimates
        .iter()
        .filter_map(|e| e.fit.as_ref())
        .filter(|f| !f.skipped)
        .map(|f| f.micros)
        .collect();
    DemoSummary {
        samples,
        detections,
        fits: fitted.len(),
        mean_fit_micros: (!fitted.is_empty())
            .then(|| fitted.iter().sum::<u64>() as f64 / fitted.len() as f64),
        estimates,
        elapsed,
    }
}

/// Mean of p̂_i and of the truth over the estimates with t in [from, to).
fn mean_over(
    estimates: &[Estimate],
    data: &DataSet,
    k: usize,
    i: usize,
    name: &str,
    from: f64,
    to: f64,
) -> Option<(f64, f64)> {
    let (mut se, mut st, mut n) = (0.0, 0.0, 0usize);
    for e in estimates.iter().filter(|e| e.t >= from && e.t < to) {
        let truth = truth_at(data, k, e.seq)?;
        se += e.parameters.get(name).copied()?;
        st += truth[i];
        n += 1;
    }
    (n > 0).then(|| (se / n as f64, st / n as f64))
}

fn print_summary(model: &Model, data: &DataSet, s: &DemoSummary, skipped: u64) {
    let names = model.parameter_names();
    let k = names.len();
    let t_end = data.t.last().copied().unwrap_or(0.0);
    let secs = s.elapsed.as_secs_f64();
    println!();
    println!(
        "summary: {} samples, {:.1} s simulated in {:.2} s ({:.1}× real time)",
        s.samples,
        t_end,
        secs,
        if secs > 0.0 { t_end / secs } else { 0.0 }
    );
    let fault_t = s
        .detections
        .iter()
        .filter_map(|d| d.changed_at)
        .fold(f64::INFINITY, f64::min);
    for d in &s.detections {
        let already = if d.flagged_at_change {
            " (the flag was already up from a false alarm at the change)"
        } else {
            ""
        };
        match (d.changed_at, d.detected_at) {
            (Some(c), Some(t)) => println!(
                "  {}: changed at t = {c:.1} s, detected at t = {t:.1} s ({:.1} s later){already}; \
                 flagged in {} estimates before the change",
                d.parameter,
                t - c,
                d.false_alarms
            ),
            (Some(c), None) => println!(
                "  {}: changed at t = {c:.1} s, no detection after it{already}; flagged in {} \
                 estimates before the change",
                d.parameter, d.false_alarms
            ),
            (None, _) => println!(
                "  {}: never changed; flagged in {} estimates (false alarms)",
                d.parameter, d.false_alarms
            ),
        }
    }
    let before = if fault_t.is_finite() {
        Some((fault_t - 2.0, fault_t))
    } else {
        None
    };
    let end = (t_end - 5.0, f64::INFINITY);
    println!("  estimates vs truth (means):");
    for (i, name) in names.iter().enumerate() {
        let show = |range: Option<(f64, f64)>, label: &str| -> String {
            match range.and_then(|(a, b)| mean_over(&s.estimates, data, k, i, name, a, b)) {
                Some((e, t)) => format!(
                    "{label} {e:.4} (true {t:.3}, {:+.1} %)",
                    100.0 * (e - t) / t.abs().max(f64::MIN_POSITIVE)
                ),
                None => String::new(),
            }
        };
        println!(
            "    {name:>8}: {}   {}",
            show(before, "before the fault [−2 s]:"),
            show(Some(end), "last 5 s:")
        );
    }
    println!(
        "  fits: {} (skipped {}), mean fit time {}",
        s.fits,
        skipped,
        s.mean_fit_micros
            .map_or("—".to_string(), |m| format!("{:.2} ms", m / 1000.0))
    );
}
