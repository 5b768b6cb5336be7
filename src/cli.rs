//! Command-line pieces shared by the commands: the estimator flags.

use clap::Args;

use crate::config::EstimatorSettings;
use crate::detect::Method;
use crate::estimator::{EstimatorConfig, PriorMode};

/// Flags that set up a stream's estimator (`kfml fit`, `kfml serve`, `kfml eval`).
#[derive(Debug, Clone, Default, Args)]
pub struct EstimatorArgs {
    /// Window length N (measurements per fit).
    #[arg(long, short = 'N')]
    pub window: Option<usize>,
    /// Window prior: `running` (the paper) or `refilter` (consistent with the candidate p).
    #[arg(long)]
    pub prior: Option<PriorMode>,
    /// Lead-in L of the refilter prior (default N).
    #[arg(long)]
    pub lead_in: Option<usize>,
    /// Covariance inflation where the refilter lead-in starts.
    #[arg(long)]
    pub inflate: Option<f64>,
    /// Fault decision: `threshold` (the paper), `wald` or `lrt`.
    #[arg(long)]
    pub detect: Option<Method>,
    /// Relative band of the threshold rule.
    #[arg(long)]
    pub threshold: Option<f64>,
    /// Per-window false-alarm rate of the wald and lrt tests.
    #[arg(long)]
    pub alpha: Option<f64>,
    /// Second-stage rate at which the lrt method names parameters once the joint test fired.
    #[arg(long)]
    pub alpha_name: Option<f64>,
    /// Windows a test must fire (or be quiet) to raise (or clear) a fault.
    #[arg(long)]
    pub persistence: Option<usize>,
    /// Maximum BFGS iterations per window.
    #[arg(long)]
    pub max_iters: Option<u64>,
    /// Leave the RTS-smoothed window out of the estimates.
    #[arg(long)]
    pub no_smooth: bool,
    /// Input hold between samples: `zoh` (the paper) or `foh` (linear).
    #[arg(long)]
    pub hold: Option<crate::discretize::Hold>,
    /// A time gap longer than this many median sampling intervals resets the window (0 = never).
    #[arg(long)]
    pub max_gap: Option<f64>,
}

impl EstimatorArgs {
    /// The flags as config-file settings (unset flags stay unset).
    pub fn settings(&self) -> EstimatorSettings {
        EstimatorSettings {
            window: self.window,
            prior: self.prior,
            lead_in: self.lead_in,
            inflate: self.inflate,
            detect: self.detect,
            threshold: self.threshold,
            alpha: self.alpha,
            alpha_name: self.alpha_name,
            persistence: self.persistence,
            max_iters: self.max_iters,
            tol_grad: None,
            smooth: self.no_smooth.then_some(false),
            hold: self.hold,
            max_gap: self.max_gap,
        }
    }

    /// The flags applied over `base` (flags win; unset flags keep `base`).
    pub fn apply(&self, base: EstimatorConfig) -> EstimatorConfig {
        self.settings().apply(base)
    }
}

/// How log lines are written to stderr (`--log-format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines (coloured on a terminal).
    #[default]
    Text,
    /// One JSON object per line (timestamp, level, target, fields), for log shippers.
    Json,
}

/// Starts logging to stderr in `format`; `RUST_LOG` overrides `default_filter`.
pub fn init_logging(format: LogFormat, default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .init(),
        // No ANSI escapes inside JSON strings; the span list is noise for a shipper.
        LogFormat::Json => builder
            .json()
            .with_ansi(false)
            .with_current_span(false)
            .with_span_list(false)
            .init(),
    }
}
