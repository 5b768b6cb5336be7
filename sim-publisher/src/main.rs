//! `sim-publisher`: simulates a kfml scenario and publishes its inputs, measurements and truth
//! over Zenoh (SPEC §4, §5). Thin over `kfml_core::sim` and `kfml_io::simpub`.
//!
//! `--streams K` publishes K robots `<stream>-0 … <stream>-{K−1}`, stream i simulated with seed
//! `S + i`. `--record FILE` writes the simulated CSV (the format `kfml fit` reads); with K > 1,
//! one file per stream, the stream id inserted before the extension (`run.csv` →
//! `run.robot-0.csv`, …).

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;

use kfml_core::keys::validate_chunk;
use kfml_io::files::{load_scenario, load_truth_model};
use kfml_io::simpub::{publish, simulate_streams, PublishOptions, SimStream};
use kfml_io::zenoh_args::ZenohArgs;

#[derive(Debug, Parser)]
#[command(
    name = "sim-publisher",
    version,
    about = "Publishes a simulated kfml scenario (inputs, measurements, truth) over Zenoh"
)]
struct Cli {
    /// The scenario file (names its model).
    #[arg(long)]
    scenario: PathBuf,
    /// Stream id (with --streams K > 1, the base of <stream>-0 … <stream>-{K-1}).
    #[arg(long, default_value = "robot")]
    stream: String,
    /// Random seed (stream i uses seed + i).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Multiple of real time; 0 = as fast as possible.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Number of streams.
    #[arg(long, default_value_t = 1)]
    streams: usize,
    /// Never run more than K measurements ahead of the daemon's estimates (K = 1: lockstep).
    #[arg(long, value_name = "K")]
    in_flight: Option<usize>,
    /// Seconds to wait for a subscriber before the first sample (0: do not wait).
    #[arg(long, default_value_t = 10.0)]
    wait: f64,
    /// Key prefix.
    #[arg(long, default_value = kfml_core::keys::DEFAULT_PREFIX)]
    prefix: String,
    /// Write the simulated data as CSV (one file per stream with --streams > 1).
    #[arg(long, value_name = "FILE")]
    record: Option<PathBuf>,
    /// Do not publish the truth.
    #[arg(long)]
    no_truth: bool,
    /// Spread the streams' samples evenly over one sample period instead of publishing them
    /// all at the same instant (a fleet's robots are not in phase).
    #[arg(long)]
    stagger: bool,
    /// Samples kept per input and measurement key in the publisher's cache (zenoh-ext
    /// AdvancedPublisher, with sample-miss detection): a `kfml serve --fleet` that takes a stream
    /// over or restarts rebuilds its window from it; 0 = no cache.
    #[arg(long, default_value_t = kfml_io::simpub::DEFAULT_CACHE)]
    cache: usize,
    /// Log lines on stderr: `text` or `json` (one object per line).
    #[arg(long, value_enum, default_value = "text")]
    log_format: kfml_io::logging::LogFormat,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// Why the run failed: 2 for usage or bad input files, 1 at run time.
enum Failure {
    Usage(anyhow::Error),
    Runtime(anyhow::Error),
}

/// The record file of stream `name` when there are `count` streams.
fn record_path(base: &Path, name: &str, count: usize) -> PathBuf {
    if count == 1 {
        return base.to_path_buf();
    }
    let stem = base.file_stem().unwrap_or_default().to_string_lossy();
    let file = match base.extension() {
        Some(ext) => format!("{stem}.{name}.{}", ext.to_string_lossy()),
        None => format!("{stem}.{name}"),
    };
    base.with_file_name(file)
}

fn record(base: &Path, streams: &[SimStream], model: &kfml_core::model::Model) -> Result<()> {
    for s in streams {
        let path = record_path(base, &s.name, streams.len());
        std::fs::write(&path, kfml_core::data::write_csv(&s.data, model))
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

async fn run(cli: Cli) -> Result<(), Failure> {
    let (scenario, model) = load_scenario(&cli.scenario).map_err(Failure::Usage)?;
    // The simulator runs the scenario's truth model when it has one.
    let model = load_truth_model(&cli.scenario, &scenario, &model).map_err(Failure::Usage)?;
    validate_chunk(&cli.stream).map_err(|r| Failure::Usage(anyhow::anyhow!("--stream: {r}")))?;
    kfml_core::keys::validate_prefix(&cli.prefix)
        .map_err(|r| Failure::Usage(anyhow::anyhow!("--prefix: {r}")))?;
    if !(cli.wait.is_finite() && cli.wait >= 0.0) {
        return Err(Failure::Usage(anyhow::anyhow!(
            "--wait {}: must be a number of seconds ≥ 0",
            cli.wait
        )));
    }
    let zconfig = cli.zenoh.to_config().map_err(Failure::Usage)?;
    let streams = simulate_streams(&model, &scenario, &cli.stream, cli.seed, cli.streams)
        .map_err(Failure::Usage)?;
    if let Some(base) = &cli.record {
        record(base, &streams, &model).map_err(Failure::Runtime)?;
    }
    let opts = PublishOptions {
        prefix: cli.prefix.clone(),
        speed: cli.speed,
        in_flight: cli.in_flight,
        match_timeout: Duration::from_secs_f64(cli.wait),
        truth: !cli.no_truth,
        stagger: cli.stagger,
        cache: cli.cache,
        ..PublishOptions::default()
    };
    let session = zenoh::open(zconfig)
        .await
        .map_err(|e| Failure::Runtime(anyhow::Error::from_boxed(e)))?;
    let total = streams.iter().map(|s| s.data.len()).min().unwrap_or(0) as u64;
    let bar = std::io::stderr().is_terminal().then(|| {
        let bar = indicatif::ProgressBar::new(total);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:40}] {pos}/{len} samples",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar
    });
    let mut on_progress = |k: usize, _total: usize| {
        if let Some(b) = &bar {
            b.set_position(k as u64);
        }
    };
    let result = publish(
        &session,
        &model,
        &streams,
        &opts,
        &mut on_progress,
        kfml_io::shutdown_signal(),
    )
    .await;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let closed = session.close().await;
    let report = result.map_err(Failure::Runtime)?;
    closed.map_err(|e| Failure::Runtime(anyhow::Error::from_boxed(e)))?;
    tracing::info!(
        samples = report.samples,
        streams = streams.len(),
        interrupted = report.interrupted,
        "published {} samples per stream in {:.2} s",
        report.samples,
        report.elapsed.as_secs_f64()
    );
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    kfml_io::logging::init_logging(cli.log_format, "warn,sim_publisher=info");
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("sim-publisher: cannot start the runtime: {e}");
            return ExitCode::from(1);
        }
    };
    let result = runtime.block_on(run(cli));
    runtime.shutdown_timeout(Duration::from_secs(1));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Usage(e)) => {
            eprintln!("sim-publisher: {e:#}");
            ExitCode::from(2)
        }
        Err(Failure::Runtime(e)) => {
            eprintln!("sim-publisher: {e:#}");
            ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_paths() {
        let p = Path::new("out/run.csv");
        assert_eq!(record_path(p, "robot", 1), Path::new("out/run.csv"));
        assert_eq!(
            record_path(p, "robot-1", 2),
            Path::new("out/run.robot-1.csv")
        );
        assert_eq!(
            record_path(Path::new("run"), "r-0", 2),
            Path::new("run.r-0")
        );
    }
}
