//! Command-line pieces shared by the commands: the estimator flags.

use clap::Args;

use crate::detect::{DetectConfig, Method};
use crate::estimator::{EstimatorConfig, PriorMode};
use crate::fit::FitOptions;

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
}

impl EstimatorArgs {
    /// The flags applied over `base` (flags win; unset flags keep `base`).
    pub fn apply(&self, mut base: EstimatorConfig) -> EstimatorConfig {
        if let Some(n) = self.window {
            base.window = n;
            base.detect.history = n;
        }
        if let Some(p) = self.prior {
            base.prior = p;
        }
        if self.lead_in.is_some() {
            base.lead_in = self.lead_in;
        }
        if let Some(v) = self.inflate {
            base.inflate = v;
        }
        let d: &mut DetectConfig = &mut base.detect;
        if let Some(m) = self.detect {
            d.method = m;
        }
        if let Some(v) = self.threshold {
            d.threshold = v;
        }
        if let Some(v) = self.alpha {
            d.alpha = v;
        }
        if let Some(v) = self.alpha_name {
            d.alpha_name = v;
        }
        if let Some(v) = self.persistence {
            d.persistence = v;
        }
        let f: &mut FitOptions = &mut base.fit;
        if let Some(v) = self.max_iters {
            f.max_iters = v;
        }
        if self.no_smooth {
            base.smooth = false;
        }
        if let Some(h) = self.hold {
            base.hold = h;
        }
        base
    }
}
