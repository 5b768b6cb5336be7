//! The JSON payloads of the wire contract (SPEC §4), shared by `kfml serve` and `kfml fit`.
//!
//! Maps keyed by parameter name keep the model's parameter order.

use indexmap::IndexMap;
use serde::{Deserialize, Serialize};

/// One estimate, published on `<prefix>/<stream>/estimate` for every accepted measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The stream id.
    pub stream: String,
    /// Sample time of the measurement, seconds (the stream's clock).
    pub t: f64,
    /// Index of the accepted measurement, from 0, contiguous.
    pub seq: u64,
    /// The current estimate p̂ (the initial guess while warming up).
    pub parameters: IndexMap<String, f64>,
    /// Standard errors of p̂, null where not available.
    pub std: IndexMap<String, Option<f64>>,
    /// The fault decision.
    pub fault: FaultSummary,
    /// Filtered state at t with p̂.
    pub state: StateEstimate,
    /// RTS-smoothed states over the window, null while warming up.
    pub smoothed: Option<Smoothed>,
    /// The window fit, null while warming up.
    pub fit: Option<FitInfo>,
    /// The window this estimate was made from.
    pub window: WindowInfo,
    /// True when the measurement was processed without a fresh input (the last one was held).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub input_held: bool,
    /// What the decision tests against: absent for the model file's nominal values, else
    /// `learning` (no fault is raised), `learnt` or `file` ([`BaselineStatus`]).
    #[serde(default, skip_serializing_if = "BaselineStatus::is_nominal")]
    pub baseline: BaselineStatus,
}

/// Where the decision's reference stands (an estimate's `baseline`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BaselineStatus {
    /// The model file's nominal values (the field is left out of the estimate).
    #[default]
    Nominal,
    /// Learning this stream's baseline: no fault is raised.
    Learning,
    /// Tested against the baseline learnt on this stream (also after a restart reloaded it).
    Learnt,
    /// Tested against a baseline given as a file (`--baseline FILE`).
    File,
}

impl BaselineStatus {
    /// Whether this is [`BaselineStatus::Nominal`] (then the estimate leaves the field out).
    pub fn is_nominal(&self) -> bool {
        *self == BaselineStatus::Nominal
    }
}

/// The fault part of an estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultSummary {
    /// Whether a fault is active.
    pub active: bool,
    /// Sample time at which it became active, while it is.
    pub since: Option<f64>,
    /// Names of the parameters that deviate.
    pub parameters: Vec<String>,
}

/// A filtered state estimate: mean and marginal variances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateEstimate {
    /// Mean, n.
    pub x: Vec<f64>,
    /// Diagonal of the covariance, n.
    pub var: Vec<f64>,
}

/// Smoothed states over the window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Smoothed {
    /// Sample times of the window, N.
    pub t: Vec<f64>,
    /// Smoothed means, N × n.
    pub x: Vec<Vec<f64>>,
}

/// How the window fit went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitInfo {
    /// NLL at p̂ (null if the fit failed).
    pub nll: Option<f64>,
    /// BFGS iterations.
    pub iterations: u64,
    /// NLL evaluations.
    pub evaluations: u64,
    /// Whether the optimiser converged; false also for a skipped or failed fit.
    pub converged: bool,
    /// Wall time of the fit, microseconds.
    pub micros: u64,
    /// Why the fit failed or did not converge (the last good estimate was kept).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// True when the fit was skipped because newer samples were waiting.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub skipped: bool,
}

/// The window of an estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowInfo {
    /// Number of measurements in the window.
    pub len: usize,
    /// Sample time of the window's first measurement.
    pub t_start: f64,
}

/// A fault event, published on `<prefix>/<stream>/fault` when the decision changes (made by
/// [`crate::monitor::Monitor`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultEvent {
    /// The stream id.
    pub stream: String,
    /// Sample time of the change.
    pub t: f64,
    /// Whether a fault is now active.
    pub active: bool,
    /// The deviating parameters (empty when the fault cleared).
    pub parameters: IndexMap<String, ParameterDeviation>,
}

/// One parameter's deviation in a fault event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParameterDeviation {
    /// p̂.
    pub estimate: f64,
    /// The nominal value.
    pub nominal: f64,
    /// (p̂ − nominal) / |nominal|, or against the reference when there is one.
    pub deviation: f64,
    /// The learnt baseline's reference value, when the decision tests against one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<f64>,
}

/// An input sample, received on `<prefix>/<stream>/input`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSample {
    /// Time from which the input holds.
    pub t: f64,
    /// Input vector, m.
    pub u: Vec<f64>,
}

/// A measurement, received on `<prefix>/<stream>/measurement`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeasurementSample {
    /// Sample time.
    pub t: f64,
    /// Output vector, r.
    pub y: Vec<f64>,
    /// Optionally, the input at t (then also taken as an input sample).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u: Option<Vec<f64>>,
}

/// The simulator's truth, published on `<prefix>/<stream>/truth`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// Sample time.
    pub t: f64,
    /// True state, n.
    pub x: Vec<f64>,
    /// True parameters.
    pub parameters: IndexMap<String, f64>,
}
