//! The `kfml` command: thin over the library (parse, load, run, map errors to exit codes).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use kfml::cli::{
    estimator_config, init_logging, load_baseline, EstimatorSettings, LogFormat, SettingsOrigin,
};
use kfml::config::{ServeArgs, ServeConfig};
use kfml::demo::DemoArgs;
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::monitor::Monitor;
use kfml_core::sink::{JsonLines, OutputSink};
use kfml_io::files::{load_data, load_model, load_scenario, load_truth_model};

/// mimalloc instead of the system allocator: a fit allocates ≈ 200 small blocks (the
/// optimiser's state, the estimate's maps and JSON) on whichever worker thread runs it, and
/// glibc's malloc/free took ≈ 10 % of the daemon's cycles at 1000 streams.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Parser)]
#[command(
    name = "kfml",
    version,
    about = "Online parametric fault diagnosis with the KF-ML method, over Zenoh"
)]
struct Cli {
    /// Log lines on stderr: `text` or `json` (one object per line, for log shippers).
    #[arg(long, value_enum, global = true, default_value = "text")]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the sliding-window estimator over a data CSV; one estimate (JSON) per line on stdout.
    Fit {
        /// The model file.
        #[arg(long)]
        model: PathBuf,
        /// Stream id written into the estimates.
        #[arg(long, default_value = "robot")]
        stream: String,
        #[command(flatten)]
        estimator: EstimatorSettings,
        /// Also write the fault events (the payloads of <prefix>/<stream>/fault), one JSON
        /// object per line, to this file.
        #[arg(long, value_name = "FILE")]
        faults: Option<PathBuf>,
        /// The data CSV (t, inputs, outputs as named in the model).
        data: PathBuf,
    },
    /// Run the daemon: estimates for every stream published on <prefix>/<stream>/input and
    /// <prefix>/<stream>/measurement (SIGINT/SIGTERM stops it cleanly).
    Serve(Box<ServeArgs>),
    /// Daemon and simulator over Zenoh on loopback in one process; prints the estimates, a
    /// summary, and writes them as JSON lines.
    Demo(DemoArgs),
    /// Monte-Carlo evaluation over K seeded runs of a scenario: accuracy against the
    /// Cramér–Rao bound and detection per method, side by side.
    Eval(kfml::eval::EvalArgs),
    /// Simulate a scenario; writes t, inputs, outputs, true states and parameters as CSV.
    Simulate {
        /// The scenario file.
        #[arg(long)]
        scenario: PathBuf,
        /// Random seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output file (stdout if omitted).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Learn a healthy baseline offline from a data CSV (the first --baseline-s seconds, else
    /// the whole file) and write it as JSON, for `--baseline FILE`.
    Calibrate {
        /// The model file.
        #[arg(long)]
        model: PathBuf,
        #[command(flatten)]
        estimator: EstimatorSettings,
        /// The baseline file to write.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// The data CSV (t, inputs, outputs as named in the model).
        data: PathBuf,
    },
    /// Ask a running daemon for a stream's baseline, or to relearn it (a Zenoh client).
    Baseline(kfml::calibrate::BaselineArgs),
    /// The fleet of `kfml serve --fleet` daemons on a prefix (a Zenoh client).
    Fleet {
        #[command(subcommand)]
        #[allow(missing_docs)]
        action: kfml::fleet_cli::FleetAction,
    },
    /// The fleet live in a browser: a Zenoh client of the daemon's estimates and faults that
    /// serves a web page (--http 127.0.0.1:8080) until SIGINT/SIGTERM.
    Dashboard(Box<kfml::dashboard::DashboardArgs>),
    /// Validate a model file; print its dimensions and matrices at the nominal parameters and
    /// its exact discretisation at --dt.
    Check(kfml::check::CheckArgs),
    /// SVG figures of a run (parameters with ±2 std bands, state errors, outputs, fault
    /// timeline) from its estimates, truth, model and data.
    Report(kfml::report::ReportArgs),
}

/// Why a command failed: the exit code follows (2 for usage or configuration, 1 at run time).
enum Failure {
    /// Bad usage or a bad file: exit code 2.
    Usage(anyhow::Error),
    /// A failure while running: exit code 1.
    Runtime(anyhow::Error),
}

impl From<anyhow::Error> for Failure {
    fn from(e: anyhow::Error) -> Self {
        Failure::Runtime(e)
    }
}

impl From<std::io::Error> for Failure {
    fn from(e: std::io::Error) -> Self {
        Failure::Runtime(e.into())
    }
}

/// Marks a loading error as a usage/configuration error.
fn usage<T>(r: Result<T>) -> Result<T, Failure> {
    r.map_err(Failure::Usage)
}

/// Runs `f` on a multi-thread tokio runtime (Zenoh needs one).
fn block_on<F: std::future::Future<Output = Result<(), Failure>>>(f: F) -> Result<(), Failure> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the tokio runtime")?;
    let result = runtime.block_on(f);
    // Blocking fit workers past the drain timeout must not hold the exit.
    runtime.shutdown_timeout(std::time::Duration::from_secs(1));
    result
}

fn run(cli: Cli) -> Result<(), Failure> {
    init_logging(cli.log_format, "warn,kfml=info");
    match cli.command {
        Command::Serve(args) => {
            let config = usage(ServeConfig::from_args(&args))?;
            block_on(async move {
                kfml::service::run(config, kfml::service::shutdown_signal()).await?;
                Ok(())
            })
        }
        Command::Demo(args) => {
            // Bad flags are usage errors before the runtime or any Zenoh session starts.
            let opts = usage(args.options())?;
            block_on(async move {
                kfml::demo::run(opts).await?;
                Ok(())
            })
        }
        Command::Eval(args) => {
            let plan = usage(args.plan())?;
            Ok(kfml::eval::run_cli(&args, plan)?)
        }
        Command::Fit {
            model,
            stream,
            estimator,
            faults,
            data,
        } => {
            let mut cfg = usage(estimator_config(&[(SettingsOrigin::Flags, &estimator)]))?;
            let model = usage(load_model(&model))?;
            usage(load_baseline(&mut cfg, &model))?;
            let data = usage(load_data(&data, &model))?;
            Ok(fit(&stream, model, cfg, &data, faults.as_deref())?)
        }
        Command::Calibrate {
            model,
            estimator,
            out,
            data,
        } => {
            let cfg = usage(estimator_config(&[(SettingsOrigin::Flags, &estimator)]))?;
            let model = usage(load_model(&model))?;
            let data = usage(load_data(&data, &model))?;
            let whole_file = estimator.baseline_s.is_none();
            let b = usage(kfml::calibrate::calibrate(model, cfg, whole_file, &data))?;
            kfml_io::files::write_baseline(&out, &b)?;
            eprintln!(
                "{}; written to {}",
                kfml::calibrate::summary(&b),
                out.display()
            );
            Ok(())
        }
        Command::Fleet { action } => {
            let kfml::fleet_cli::FleetAction::Status(args) = &action;
            usage(args.check())?;
            block_on(async move {
                kfml::fleet_cli::run(&action).await?;
                Ok(())
            })
        }
        Command::Baseline(args) => {
            let (key, client) = usage(args.key())?;
            block_on(async move {
                kfml::calibrate::query(key, client).await?;
                Ok(())
            })
        }
        Command::Dashboard(args) => {
            let opts = usage(args.options())?;
            block_on(async move {
                kfml::dashboard::run(opts, kfml_io::shutdown_signal()).await?;
                Ok(())
            })
        }
        Command::Simulate {
            scenario,
            seed,
            out,
        } => {
            let (sc, model) = usage(load_scenario(&scenario))?;
            let model = usage(load_truth_model(&scenario, &sc, &model))?;
            let data = kfml_core::sim::simulate(&model, &sc, seed)
                .map_err(|e| Failure::Runtime(e.into()))?;
            let text = kfml_core::data::write_csv(&data, &model);
            match out {
                Some(path) => std::fs::write(&path, text)
                    .with_context(|| format!("cannot write {}", path.display()))?,
                None => std::io::stdout().write_all(text.as_bytes())?,
            }
            Ok(())
        }
        Command::Check(args) => {
            let origin = args.model.display().to_string();
            let model = usage(load_model(&args.model))?;
            let text = usage(kfml::check::report(&model, &origin, args.at, args.dt))?;
            std::io::stdout().write_all(text.as_bytes())?;
            Ok(())
        }
        Command::Report(args) => {
            let inputs = usage(kfml::report::load(&args))?;
            for f in kfml::report::write_figures(&inputs, &args.out)? {
                match f.skipped {
                    None => println!("written: {}", f.path.display()),
                    Some(why) => println!("skipped: {} ({why})", f.path.display()),
                }
            }
            Ok(())
        }
    }
}

/// Runs the estimator over `data`: the estimates as JSON lines on stdout, the fault events to
/// the file `faults` when given.
fn fit(
    stream: &str,
    model: Arc<kfml_core::model::Model>,
    cfg: EstimatorConfig,
    data: &kfml_core::data::DataSet,
    faults: Option<&Path>,
) -> Result<()> {
    let mut monitor = Monitor::new(Estimator::new(stream, model, cfg));
    // Without a file the events go to io::sink(), which never fails: the name is never shown.
    let fault_name = faults.map(|p| p.display().to_string()).unwrap_or_default();
    let fault_out: Box<dyn Write> = match faults {
        Some(path) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("cannot create {fault_name}"))?,
        )),
        None => Box::new(std::io::sink()),
    };
    let stdout = std::io::stdout();
    // Stdout's own line buffer scans each chunk handed to it for its last newline: a buffer of
    // many estimates (≈ 3.3 kB each) hands it few chunks.
    let estimates = std::io::BufWriter::with_capacity(64 * 1024, stdout.lock());
    let mut out = JsonLines::new(estimates, fault_out);
    for k in 0..data.len() {
        let o = monitor
            .step_data(data, k)
            .with_context(|| format!("sample {k} (t = {})", data.t[k]))?;
        out.estimate(&o.estimate)
            .context("cannot write the estimates to stdout")?;
        if let Some(event) = &o.fault {
            out.fault(event)
                .with_context(|| format!("cannot write {fault_name}"))?;
        }
    }
    let (mut estimates, mut fault_out) = out.into_inner();
    estimates
        .flush()
        .context("cannot write the estimates to stdout")?;
    fault_out
        .flush()
        .with_context(|| format!("cannot write {fault_name}"))?;
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Usage(e)) => {
            eprintln!("kfml: {e:#}");
            ExitCode::from(2)
        }
        Err(Failure::Runtime(e)) => {
            eprintln!("kfml: {e:#}");
            ExitCode::from(1)
        }
    }
}
