//! Command-line pieces shared by the commands: the estimator flags.

use clap::Args;

use crate::config::EstimatorSettings;
use kfml_core::detect::Method;
use kfml_core::estimator::{EstimatorConfig, PriorMode};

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
    pub hold: Option<kfml_core::discretize::Hold>,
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

pub use kfml_io::logging::{init_logging, LogFormat};
