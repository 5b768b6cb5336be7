//! The JSON payloads of the wire contract (SPEC §4), shared by `kfml serve` and `kfml fit`.
//!
//! Maps keyed by parameter name keep the model's parameter order.

use indexmap::IndexMap;
use serde::{Deserialize, Serialize};

use crate::detect::FaultKind;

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
    /// The model's adequacy at p̂ on this window; absent while warming up, on a skipped fit and
    /// when the fit failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adequacy: Option<AdequacySummary>,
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
    /// Names of the parameters that deviate (none for a mismatch).
    pub parameters: Vec<String>,
    /// The active fault's kind, `parameter` or `mismatch`; absent while none is active.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<FaultKind>,
    /// When the change happened (sample time after which it took effect), from the change-point
    /// search of the `lrt` decision, while a fault is active.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onset: Option<f64>,
    /// The onset's profile-likelihood interval, [earliest, latest], with `onset`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onset_interval: Option<[f64; 2]>,
}

/// The model-adequacy tests of a window at p̂ ([`crate::adequacy`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdequacySummary {
    /// No test rejects at `alpha`.
    pub adequate: bool,
    /// The level of each test.
    pub alpha: f64,
    /// The normalised innovation squared against χ²_dof (two-sided).
    pub nis: NisSummary,
    /// The Ljung–Box whiteness test of each output's standardised innovation, by output name.
    pub whiteness: IndexMap<String, WhitenessSummary>,
}

/// The NIS test of a window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NisSummary {
    /// Σ‖ε‖² over the window.
    pub statistic: f64,
    /// Degrees of freedom N·r.
    pub dof: usize,
    /// Two-sided p-value.
    pub p_value: f64,
}

/// The Ljung–Box test of one output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WhitenessSummary {
    /// Q = N(N+2) Σ ρ̂ₕ² / (N − h).
    pub statistic: f64,
    /// The lags H (its χ² degrees of freedom).
    pub lags: usize,
    /// Upper-tail p-value.
    pub p_value: f64,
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
    /// The deviating parameters (empty when the fault cleared or is a mismatch).
    pub parameters: IndexMap<String, ParameterDeviation>,
    /// The active fault's kind, `parameter` or `mismatch`; absent when the fault cleared.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<FaultKind>,
    /// The fault's onset at the time of the event (see [`FaultSummary::onset`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onset: Option<f64>,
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
