//! One stream's KF-ML estimator: the sliding window, the running filter, the window prior, the
//! warm-started fit, the smoother and the decision — one [`Estimate`] per accepted measurement.
//!
//! Per measurement k (paper §3.5):
//! 1. once N measurements are in, fit p̂ on the window [k−N+1, k] from the previous p̂;
//! 2. run the smoother over the window with p̂ and take the filtered state at k;
//! 3. decide on a fault; under `lrt`, while it is active, search the window for the change point
//!    that names the parameters and gives the onset ([`crate::isolate`]);
//! 4. advance the running filter (the filter over the whole stream) to k with the latest p̂.
//!
//! Before the first N measurements there is no fit: p̂ is the initial guess and the state comes
//! from the running filter.
//!
//! A window never spans a reset: a time gap longer than `max_gap` median sampling intervals
//! (the window restarts from the running filter's prediction across the gap), or a running
//! filter that became non-finite or could not take a measurement for N samples in a row (it
//! restarts from the model's (x0, P0)). After a reset p̂ stays until N new samples are in.

use std::collections::VecDeque;
use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use nalgebra::DVector;

use crate::adequacy::Adequacy;
use crate::baseline::{Baseline, BaselineChoice, BaselineError, EvidenceScratch, Learner};
use crate::detect::Method;
use crate::detect::{DetectConfig, Detector, FaultKind, FaultStatus, WindowEvidence};
use crate::discretize::{dt_key, Discrete, Discretizer, Hold};
use crate::filter::{self, Gaussian};
use crate::fit::{fit_window, FitError, FitOptions, FitResult};
use crate::isolate::{IsolateConfig, Isolator, Search};
use crate::likelihood::{Span, Trace, WindowLikelihood, WindowPrior};
use crate::model::{Domain, Model, SystemMatrices};
use crate::pass::Observed;
use crate::settings::EstimatorSettings;
use crate::smoother;
use crate::wire::{
    AdequacySummary, BaselineStatus, ByName, Estimate, FaultSummary, FitInfo, NisSummary, Rows,
    Smoothed, StateEstimate, WhitenessSummary, WindowInfo,
};

/// Where the window filter's prior comes from (SPEC §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PriorMode {
    /// The paper: the running filter's state just before the window, made with older estimates.
    Running,
    /// Consistent with the candidate p: the filter starts a lead-in before the window from the
    /// running filter's state with its covariance inflated and runs with the candidate throughout.
    #[default]
    Refilter,
}

impl FromStr for PriorMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "running" => Ok(PriorMode::Running),
            "refilter" => Ok(PriorMode::Refilter),
            _ => Err(format!(
                "unknown prior {s:?} (expected running or refilter)"
            )),
        }
    }
}

impl fmt::Display for PriorMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PriorMode::Running => "running",
            PriorMode::Refilter => "refilter",
        })
    }
}

/// Settings of one stream's estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorConfig {
    /// Window length N (measurements).
    pub window: usize,
    /// The window prior.
    pub prior: PriorMode,
    /// Lead-in L of the `refilter` prior (None: L = N).
    pub lead_in: Option<usize>,
    /// Factor on the running filter's covariance where the `refilter` lead-in starts.
    pub inflate: f64,
    /// Optimiser settings.
    pub fit: FitOptions,
    /// Decision settings.
    pub detect: DetectConfig,
    /// Whether to publish the RTS-smoothed window.
    pub smooth: bool,
    /// How the input moves between samples.
    pub hold: Hold,
    /// A time gap longer than this many median sampling intervals (of the samples in the
    /// buffer) resets the window: fits resume once N samples after the gap are in; 0 = never.
    pub max_gap: f64,
    /// What the decision tests against ([`crate::baseline`]).
    pub baseline: BaselineChoice,
    /// How long a stream learns its baseline, seconds (`BaselineChoice::Learn`).
    pub baseline_s: f64,
    /// The baseline of a `BaselineChoice::File`, loaded by the shell (the core reads no file).
    pub reference: Option<Arc<Baseline>>,
}

/// Alarm windows in a row whose change-point search may be deferred
/// ([`Estimator::defer_search`]): 0.5 s at 10 Hz, so that a daemon that stays behind still names
/// a fault within about that much more than an idle one (under a fleet-wide fault the searches
/// of streams deferred for long had never run 5 s after it).
pub const MAX_DEFERRED_WINDOWS: usize = 5;

/// Default [`EstimatorConfig::max_gap`]: 50 median sampling intervals (5 s at dt = 0.1 s).
pub const DEFAULT_MAX_GAP: f64 = 50.0;

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            window: 30,
            prior: PriorMode::Refilter,
            lead_in: None,
            inflate: 10.0,
            fit: FitOptions::default(),
            detect: DetectConfig::default(),
            smooth: true,
            hold: Hold::Zoh,
            max_gap: DEFAULT_MAX_GAP,
            baseline: BaselineChoice::Nominal,
            baseline_s: crate::baseline::DEFAULT_BASELINE_S,
            reference: None,
        }
    }
}

impl EstimatorConfig {
    /// The lead-in length actually used.
    pub fn lead_in_len(&self) -> usize {
        match self.prior {
            PriorMode::Running => 0,
            PriorMode::Refilter => self.lead_in.unwrap_or(self.window),
        }
    }

    /// Samples of a window's filter span: the lead-in and the window N.
    pub fn span_len(&self) -> usize {
        self.lead_in_len() + self.window
    }

    /// A decision with `detect`'s settings over `k` parameters for this config's windows: the
    /// threshold rule's history is the window N (derived here only, never set by hand).
    pub fn detector(&self, detect: DetectConfig, k: usize) -> Detector {
        Detector::new(detect, k, self.window.max(1))
    }
}

/// Why a sample was not accepted. Nothing in the estimator changes when one is rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SampleError {
    /// The input vector has the wrong length.
    #[error("input has {found} entries, the model has {expected} inputs")]
    InputDimension {
        /// Found.
        found: usize,
        /// The model's m.
        expected: usize,
    },
    /// The measurement vector has the wrong length.
    #[error("measurement has {found} entries, the model has {expected} outputs")]
    OutputDimension {
        /// Found.
        found: usize,
        /// The model's r.
        expected: usize,
    },
    /// A value is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// The time is not after the last accepted sample's.
    #[error("t = {t} is not after the last accepted t = {last}")]
    TimeOrder {
        /// This sample's time.
        t: f64,
        /// The last accepted time.
        last: f64,
    },
}

/// Checks a sample for a model with m inputs and r outputs: u (when given) has m entries and y
/// (when given) r, every value
/// is finite, and t is after `last_t` by at least the discretiser's resolution. The estimator
/// and the daemon's intake share this rule.
pub fn check_sample(
    m: usize,
    r: usize,
    last_t: Option<f64>,
    t: f64,
    u: Option<&[f64]>,
    y: Option<&[f64]>,
) -> Result<(), SampleError> {
    if let Some(u) = u {
        if u.len() != m {
            return Err(SampleError::InputDimension {
                found: u.len(),
                expected: m,
            });
        }
    }
    if let Some(y) = y {
        if y.len() != r {
            return Err(SampleError::OutputDimension {
                found: y.len(),
                expected: r,
            });
        }
    }
    if !t.is_finite() {
        return Err(SampleError::NonFinite("t"));
    }
    if u.is_some_and(|u| !u.iter().all(|v| v.is_finite())) {
        return Err(SampleError::NonFinite("u"));
    }
    if y.is_some_and(|y| !y.iter().all(|v| v.is_finite())) {
        return Err(SampleError::NonFinite("y"));
    }
    if let Some(last) = last_t {
        // Intervals below the discretiser's resolution are the same instant.
        if dt_key(t - last) <= 0 {
            return Err(SampleError::TimeOrder { t, last });
        }
    }
    Ok(())
}

/// The newest window's filter span (lead-in + window) as contiguous buffers, with its prior;
/// built once per measurement and shared by the fit, the window pass and the diagnostics.
#[derive(Debug, Clone, Default)]
struct WindowSpan {
    t: Vec<f64>,
    u: Vec<f64>,
    y: Vec<f64>,
    nll_from: usize,
    prior: Option<WindowPrior>,
}

impl WindowSpan {
    fn span(&self) -> Span<'_> {
        Span {
            t: &self.t,
            u: &self.u,
            y: &self.y,
            nll_from: self.nll_from,
        }
    }
}

/// One accepted sample in the ring buffer, with the running filter's estimate at it.
#[derive(Debug, Clone)]
struct Slot {
    t: f64,
    u: Vec<f64>,
    y: Vec<f64>,
    /// Running filter's filtered estimate at t.
    filtered: Gaussian,
}

/// One stream's estimator.
#[derive(Debug, Clone)]
pub struct Estimator {
    stream: String,
    model: Arc<Model>,
    cfg: EstimatorConfig,
    buffer: VecDeque<Slot>,
    seq: u64,
    p_hat: Vec<f64>,
    std: Vec<Option<f64>>,
    inv_hessian_z: Option<Vec<Vec<f64>>>,
    lik: WindowLikelihood,
    detector: Detector,
    running: RunningFilter,
    fault: FaultStatus,
    // Scratch for the contiguous span of a fit.
    window: WindowSpan,
    trace: Trace,
    /// Scratch: the standardised innovations of the window pass at p̂ (sample-major).
    innovations: Vec<f64>,
    /// The model's adequacy at p̂ on the last step's window (`None`: no fit, or it failed).
    adequacy: Option<Adequacy>,
    failed_fits: u64,
    /// Why the last step's fit failed (`None` when it converged or did not run).
    fit_error: Option<FitError>,
    /// `seq` of the first sample of the current segment (0, or the first after a reset).
    segment_start: u64,
    /// The running filter's predicted state at the segment's first sample (after a reset).
    segment_prior: Option<Gaussian>,
    window_resets: u64,
    /// Consecutive samples the running filter could not update with (it only predicted).
    update_failures: usize,
    /// Whether the running filter restarts from (x0, P0) at the next sample.
    restart_filter: bool,
    /// Scratch for the median sampling interval.
    dts: Vec<f64>,
    /// The change-point search of the `lrt` decision (None for other methods, or a model
    /// without exact gradients: they name parameters by their own tests).
    isolator: Option<Isolator>,
    /// p̂ after each of the last N measurements since the first converged fit, flat (oldest
    /// first): the pre-change estimate of a window is the one of the window that ended where it
    /// begins.
    history: VecDeque<f64>,
    /// Whether the last step ran a change-point search.
    searched: bool,
    /// Whether change-point searches are deferred ([`Estimator::defer_search`]).
    search_deferred: bool,
    /// Alarm windows whose search was deferred.
    deferred_searches: u64,
    /// Alarm windows deferred in a row since the last search ran ([`MAX_DEFERRED_WINDOWS`]).
    deferred_in_a_row: usize,
    /// Whether the last change-point search explains its window (decisive, and its split fit
    /// adequate): an inadequate window is then a parameter fault, not a mismatch.
    change_explains: bool,
    /// Whether a fit has converged yet (p̂ is an estimate, not the initial guess).
    fitted: bool,
    /// What the decision tests against.
    baseline: BaselineState,
    /// The baseline learnt with the last step, until taken ([`Estimator::take_learnt`]).
    learnt_now: Option<Arc<Baseline>>,
    /// The parameters' domains (the baseline's coordinates).
    domains: Vec<Domain>,
    evidence: EvidenceScratch,
    /// The model's parameter names, shared by every estimate's `parameters` and `std`.
    parameter_names: Arc<[String]>,
    /// The model's output names, shared by every estimate's `adequacy.whiteness`.
    output_names: Arc<[String]>,
}

/// The decision's reference.
#[derive(Debug, Clone)]
enum BaselineState {
    /// The model file's nominal values.
    Nominal,
    /// Learning: no fault is raised.
    Learning(Box<Learner>),
    /// Testing against a baseline (learnt here, reloaded, or from a file).
    Using(Arc<Baseline>, BaselineStatus),
}

/// The filter over the whole stream, with the latest estimate.
#[derive(Debug, Clone)]
struct RunningFilter {
    discretizer: Discretizer,
    sys: SystemMatrices,
    disc: Discrete,
    scratch: Vec<f64>,
}

impl Estimator {
    /// A new estimator for stream `stream` of `model`.
    pub fn new(stream: &str, model: Arc<Model>, mut cfg: EstimatorConfig) -> Self {
        cfg.window = cfg.window.max(1);
        let k = model.n_params();
        let sys = model.matrices(&model.initial());
        Estimator {
            stream: stream.to_string(),
            lik: WindowLikelihood::new(&model).with_hold(cfg.hold),
            detector: cfg.detector(cfg.detect.clone(), k),
            running: RunningFilter {
                discretizer: Discretizer::new(!model.dependence().a),
                disc: Discrete::zeros(model.n(), model.m()),
                sys,
                scratch: vec![],
            },
            p_hat: model.initial(),
            std: vec![None; k],
            inv_hessian_z: None,
            buffer: VecDeque::with_capacity(cfg.span_len() + 2),
            seq: 0,
            fault: FaultStatus {
                deviating: vec![false; k],
                ..Default::default()
            },
            window: WindowSpan::default(),
            trace: Trace::default(),
            innovations: Vec::new(),
            adequacy: None,
            failed_fits: 0,
            fit_error: None,
            segment_start: 0,
            segment_prior: None,
            window_resets: 0,
            update_failures: 0,
            restart_filter: false,
            dts: Vec::new(),
            isolator: (cfg.detect.method == Method::Lrt
                && WindowLikelihood::has_exact_gradient(&model))
            .then(|| Isolator::new(IsolateConfig::new(cfg.detect.alpha_name, cfg.detect.alpha))),
            history: VecDeque::with_capacity((cfg.window + 1) * 2 * k),
            searched: false,
            search_deferred: false,
            deferred_searches: 0,
            deferred_in_a_row: 0,
            change_explains: false,
            fitted: false,
            baseline: BaselineState::Nominal,
            learnt_now: None,
            domains: model.parameters.iter().map(|p| p.domain).collect(),
            evidence: EvidenceScratch::default(),
            parameter_names: model.parameters.iter().map(|p| p.name.clone()).collect(),
            output_names: model.outputs.iter().cloned().collect(),
            model,
            cfg,
        }
        .with_configured_baseline()
    }

    /// The baseline state the settings ask for.
    fn with_configured_baseline(mut self) -> Self {
        self.baseline = match (&self.cfg.baseline, &self.cfg.reference) {
            (BaselineChoice::Nominal, _) => BaselineState::Nominal,
            (BaselineChoice::File(_), Some(b)) => {
                BaselineState::Using(b.clone(), BaselineStatus::File)
            }
            // A file the shell did not load (it always does): learn rather than test nominal.
            (BaselineChoice::Learn, _) | (BaselineChoice::File(_), None) => {
                BaselineState::Learning(Box::new(self.new_learner()))
            }
        };
        self
    }

    fn new_learner(&self) -> Learner {
        Learner::new(&self.model, self.cfg.window, self.cfg.baseline_s)
    }

    /// Where the decision's reference stands (the estimates' `baseline`).
    pub fn baseline_status(&self) -> BaselineStatus {
        match &self.baseline {
            BaselineState::Nominal => BaselineStatus::Nominal,
            BaselineState::Learning(_) => BaselineStatus::Learning,
            BaselineState::Using(_, s) => *s,
        }
    }

    /// The baseline the decision tests against, once there is one.
    pub fn baseline(&self) -> Option<&Arc<Baseline>> {
        match &self.baseline {
            BaselineState::Using(b, _) => Some(b),
            _ => None,
        }
    }

    /// The values p̂ is tested against: the baseline's reference, else the model's nominal.
    pub fn reference(&self) -> Vec<f64> {
        match &self.baseline {
            BaselineState::Using(b, _) => b.reference(),
            _ => self.model.nominal(),
        }
    }

    /// The learner, while learning: a window's model-adequacy statistics go in with
    /// [`Learner::statistic`] (`"nis"`, …), so that the baseline carries their healthy level and
    /// [`Baseline::adequacy_threshold`] tests them once it is learnt.
    pub fn learner_mut(&mut self) -> Option<&mut Learner> {
        match &mut self.baseline {
            BaselineState::Learning(l) => Some(l),
            _ => None,
        }
    }

    /// Tests against `baseline` from the next window on (`status`: learnt or file); the
    /// decision starts afresh.
    pub fn use_baseline(&mut self, baseline: Arc<Baseline>, status: BaselineStatus) {
        self.baseline = BaselineState::Using(baseline, status);
        self.reset_decision();
    }

    /// Learns the baseline anew from the next sample on (after a repair); the decision starts
    /// afresh and no fault is raised until it is learnt.
    pub fn relearn(&mut self) {
        self.baseline = BaselineState::Learning(Box::new(self.new_learner()));
        self.learnt_now = None;
        self.reset_decision();
    }

    /// Ends learning now with the windows collected so far (`kfml calibrate` over a whole
    /// file); the baseline is then in use.
    pub fn finish_learning(&mut self) -> Result<Arc<Baseline>, BaselineError> {
        let BaselineState::Learning(l) = &self.baseline else {
            return self
                .baseline()
                .cloned()
                .ok_or(BaselineError::TooFewWindows {
                    windows: 0,
                    effective: 0.0,
                });
        };
        let b = Arc::new(l.finish(EstimatorSettings::from(&self.cfg))?);
        self.baseline = BaselineState::Using(b.clone(), BaselineStatus::Learnt);
        Ok(b)
    }

    /// The baseline learnt with the last step, once (to publish and store it).
    pub fn take_learnt(&mut self) -> Option<Arc<Baseline>> {
        self.learnt_now.take()
    }

    fn reset_decision(&mut self) {
        let k = self.model.n_params();
        self.detector = self.cfg.detector(self.cfg.detect.clone(), k);
        self.fault = FaultStatus {
            deviating: vec![false; k],
            ..Default::default()
        };
    }

    /// The same estimator with its likelihood on the heap-matrix path only (no stack kernel), to
    /// check and time the kernel against it.
    pub fn heap_only(mut self) -> Self {
        self.lik = self.lik.heap_only();
        self
    }

    /// The same estimator with the change-point search's settings `cfg` (`lrt` only; by
    /// default [`IsolateConfig::new`] at `alpha_name` and `alpha`).
    pub fn with_isolate_config(mut self, cfg: IsolateConfig) -> Self {
        if self.isolator.is_some() {
            self.isolator = Some(Isolator::new(cfg));
        }
        self
    }

    /// The model.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }
    /// The settings.
    pub fn config(&self) -> &EstimatorConfig {
        &self.cfg
    }
    /// The stream id.
    pub fn stream(&self) -> &str {
        &self.stream
    }
    /// Number of accepted measurements so far (the next estimate's `seq`).
    pub fn accepted(&self) -> u64 {
        self.seq
    }
    /// Number of fits that failed (the last good estimate was kept).
    pub fn failed_fits(&self) -> u64 {
        self.failed_fits
    }
    /// Why the last step's window fit failed: `None` when it converged, was skipped or there
    /// was none (its text is that estimate's `fit.error`).
    pub fn fit_error(&self) -> Option<&FitError> {
        self.fit_error.as_ref()
    }
    /// Number of window resets: time gaps longer than `max_gap`, and restarts of the running
    /// filter from the model's (x0, P0) after its prediction became non-finite or it could not
    /// take a measurement for N samples in a row.
    pub fn window_resets(&self) -> u64 {
        self.window_resets
    }
    /// The current estimate p̂.
    pub fn estimate(&self) -> &[f64] {
        &self.p_hat
    }
    /// The model's adequacy at p̂ on the last step's window: `None` while warming up, on a
    /// skipped fit, or when the fit failed (the evidence the decision took as [`WindowEvidence::adequacy`]).
    pub fn adequacy(&self) -> Option<&Adequacy> {
        self.adequacy.as_ref()
    }
    /// Time of the last accepted sample.
    pub fn last_t(&self) -> Option<f64> {
        self.buffer.back().map(|s| s.t)
    }

    /// Checks a sample without changing anything: dimensions, finiteness, time order.
    pub fn check(&self, t: f64, u: &[f64], y: &[f64]) -> Result<(), SampleError> {
        check_sample(
            self.model.m(),
            self.model.r(),
            self.last_t(),
            t,
            Some(u),
            Some(y),
        )
    }

    /// Takes one measurement y at t with the input u in force at t (held until the next
    /// sample) and returns its estimate. With `fit = false` the window fit is skipped (the
    /// service does that when newer samples are already waiting) and p̂ is carried over.
    pub fn step(
        &mut self,
        t: f64,
        u: &[f64],
        y: &[f64],
        fit: bool,
    ) -> Result<Estimate, SampleError> {
        self.check(t, u, y)?;
        if self.update_failures >= self.cfg.window {
            // A running filter that has only predicted for a window's worth of samples (its
            // state ruined, e.g. by a huge input) would ruin every later window prior.
            self.start_segment();
            self.restart_filter = true;
        } else if self.is_long_gap(t) {
            self.start_segment();
        }
        let n_win = self.cfg.window;
        let capacity = n_win + self.cfg.lead_in_len() + 1;
        let placeholder = Gaussian::new(self.model.x0.clone(), self.model.p0.clone());
        self.buffer.push_back(Slot {
            t,
            u: u.to_vec(),
            y: y.to_vec(),
            filtered: placeholder,
        });
        while self.buffer.len() > capacity {
            self.buffer.pop_front();
        }
        let seq = self.seq;
        self.seq += 1;
        if let BaselineState::Learning(l) = &mut self.baseline {
            l.sample(t);
        }

        let full = seq + 1 >= self.segment_start + n_win as u64;
        self.fit_error = None;
        self.adequacy = None;
        let mut fit_info = None;
        let mut window_state: Option<(StateEstimate, Option<Smoothed>)> = None;
        if full && fit {
            let mut result = self.fit();
            if result.converged {
                if let Some(name) = self.at_domain_edge(&result.p) {
                    result.converged = false;
                    result.error = Some(FitError::Diverged {
                        parameter: name.to_string(),
                        p: result.p.clone(),
                    });
                }
            }
            // Only a converged fit replaces the estimate; otherwise the last good one stays.
            let accepted = result.converged;
            if accepted {
                self.p_hat.clone_from(&result.p);
                self.std.clone_from(&result.std);
                self.inv_hessian_z.clone_from(&result.inv_hessian_z);
                self.fitted = true;
            } else {
                self.failed_fits += 1;
                self.inv_hessian_z = None;
            }
            let nll_hat = result.nll;
            // The window filter at p̂: its state at t, the smoother, the adequacy tests and (for
            // lrt) NLL(p_nominal).
            window_state = self.window_pass();
            // A failed fit keeps the last decision: there is no new evidence.
            if !accepted {
                self.adequacy = None;
            }
            if accepted {
                // Learning (no fault raised), or tested against the learnt baseline; else
                // against the model file's nominal values.
                if !self.learn_or_test(t, seq) {
                    let nominal = self.model.nominal();
                    let nll_nominal = if self.detector.needs_nominal_nll() {
                        self.nll_at(&nominal)
                    } else {
                        None
                    };
                    let ev = WindowEvidence {
                        t,
                        estimate: &self.p_hat,
                        std: &self.std,
                        nominal: &nominal,
                        nll: nll_nominal.map(|nom| (nll_hat, nom)),
                        adequacy: self.adequacy.as_ref(),
                    };
                    self.fault = self.detector.observe(ev);
                }
                self.isolate(nll_hat);
            }
            fit_info = Some(FitInfo {
                nll: nll_hat.is_finite().then_some(nll_hat),
                iterations: result.iterations,
                evaluations: result.evaluations,
                converged: result.converged,
                micros: result.micros,
                error: result.error.as_ref().map(ToString::to_string),
                skipped: false,
            });
            self.fit_error = result.error;
        } else if full {
            fit_info = Some(FitInfo {
                nll: None,
                iterations: 0,
                evaluations: 0,
                converged: false,
                micros: 0,
                error: None,
                skipped: true,
            });
        }

        self.record_estimate();
        self.advance_running_filter();
        let (state, smoothed) = window_state.unwrap_or_else(|| {
            let running = &self.buffer[self.buffer.len() - 1].filtered;
            (state_estimate(running), None)
        });
        let in_segment = (self.seq - self.segment_start) as usize;
        let win_len = self.buffer.len().min(n_win).min(in_segment);
        let t_start = self.buffer[self.buffer.len() - win_len].t;
        let names = &self.parameter_names;
        Ok(Estimate {
            stream: self.stream.clone(),
            t,
            seq,
            parameters: ByName::new(names.clone(), self.p_hat.clone()),
            std: ByName::new(names.clone(), self.std.clone()),
            fault: FaultSummary {
                active: self.fault.active,
                since: self.fault.since,
                parameters: names
                    .iter()
                    .zip(&self.fault.deviating)
                    .filter(|(_, d)| **d)
                    .map(|(n, _)| n.clone())
                    .collect(),
                kind: self.fault.kind,
                onset: self.fault.onset.map(|(t, _)| t),
                onset_interval: self.fault.onset.map(|(_, i)| i),
            },
            state,
            smoothed: if self.cfg.smooth { smoothed } else { None },
            fit: fit_info,
            window: WindowInfo {
                len: win_len,
                t_start,
            },
            adequacy: self.adequacy.as_ref().map(|a| self.adequacy_summary(a)),
            input_held: false,
            baseline: self.baseline_status(),
            owner: None,
            epoch: None,
        })
    }

    /// The decision of an accepted window under a baseline: while learning the window (and its
    /// adequacy statistics) is collected and no fault is raised; once learnt, the window's
    /// adequacy is judged against the learnt healthy levels and p̂ is tested against the
    /// baseline. Returns false under `nominal` (the caller tests against the model's nominal
    /// values).
    fn learn_or_test(&mut self, t: f64, seq: u64) -> bool {
        if let BaselineState::Learning(l) = &mut self.baseline {
            let learnt = if l.done(t) {
                l.finish(EstimatorSettings::from(&self.cfg)).ok()
            } else {
                None
            };
            match learnt {
                Some(b) => {
                    let b = Arc::new(b);
                    self.learnt_now = Some(b.clone());
                    self.baseline = BaselineState::Using(b, BaselineStatus::Learnt);
                }
                None => {
                    if l.window(seq, t, &self.p_hat, &self.std) {
                        if let Some(a) = &self.adequacy {
                            a.each(|name, test| l.statistic(name, test.statistic));
                        }
                    }
                    return true;
                }
            }
        }
        let BaselineState::Using(b, _) = &self.baseline else {
            return false;
        };
        if let Some(a) = self.adequacy.as_mut() {
            b.judge(a);
        }
        let nominal = self.model.nominal();
        let ev = WindowEvidence {
            t,
            estimate: &self.p_hat,
            std: &self.std,
            nominal: &nominal,
            nll: None,
            adequacy: self.adequacy.as_ref(),
        };
        let method = self.cfg.detect.method;
        if let Some(ev) = b.evidence(method, &self.domains, ev, &mut self.evidence) {
            self.fault = self.detector.observe(ev);
        }
        true
    }

    /// [`Estimator::step`] on sample `k` of a data set (of this estimator's model).
    pub fn step_data(
        &mut self,
        data: &crate::data::DataSet,
        k: usize,
        fit: bool,
    ) -> Result<Estimate, SampleError> {
        let (m, r) = (self.model.m(), self.model.r());
        self.step(
            data.t[k],
            &data.u[k * m..(k + 1) * m],
            &data.y[k * r..(k + 1) * r],
            fit,
        )
    }

    /// The current fault decision.
    pub fn fault(&self) -> &FaultStatus {
        &self.fault
    }

    /// The last change-point search of the current fault (`lrt` only): every hypothesis at its
    /// best onset, the decision, and the best split fit's standardised innovations.
    pub fn isolation(&self) -> Option<&Search> {
        self.isolator.as_ref()?.last()
    }

    /// Defers (or, with `false`, resumes) the change-point search of later steps: while
    /// deferred, an alarm window keeps the last search's named set and onset (a fault just
    /// raised is active with nothing named yet) and the search runs on the first alarm window
    /// after. A daemon that has fallen behind defers searches, so that a fleet faulting in the
    /// same second sheds searches before it sheds fits. At most [`MAX_DEFERRED_WINDOWS`] alarm
    /// windows in a row are passed over: then the search runs anyway, so that a fault is named
    /// within a bounded time however long the daemon stays behind.
    pub fn defer_search(&mut self, defer: bool) {
        self.search_deferred = defer;
    }

    /// Alarm windows passed over while change-point searches were deferred
    /// ([`Estimator::defer_search`]).
    pub fn deferred_searches(&self) -> u64 {
        self.deferred_searches
    }

    /// Whether the last step ran a change-point search.
    pub fn searched(&self) -> bool {
        self.searched
    }

    /// Change-point searches run so far.
    pub fn searches(&self) -> u64 {
        self.isolator.as_ref().map_or(0, Isolator::searches)
    }

    /// Under `lrt`, replaces the detector's naming by the change-point search's: while the
    /// fault is active the search runs by its rule ([`crate::isolate`]) and its decided set is
    /// named (none while undecided); a cleared fault forgets it.
    // Out of line so that a profile attributes the step's parts (scripts/callgrind-parts.py).
    #[inline(never)]
    fn isolate(&mut self, nll_hat: f64) {
        self.searched = false;
        let Some(iso) = self.isolator.as_mut() else {
            if self.fault.kind == Some(FaultKind::Mismatch) {
                // No change-point search for this model (its A depends on the parameters): an
                // inadequate window that the parameter test also flags may be one straddling a
                // change, and is reported as that parameter fault; see the README's limits.
                let param = self.detector.parameter_status();
                if param.kind == Some(FaultKind::Parameter) {
                    self.fault.kind = param.kind;
                    self.fault.deviating = param.deviating;
                }
            }
            return;
        };
        if !self.fault.active {
            iso.clear();
            self.change_explains = false;
            return;
        }
        let (before, before_std) = pre_change(&self.history, self.p_hat.len(), self.cfg.window)
            .unwrap_or_else(|| (self.model.nominal(), vec![f64::NAN; self.p_hat.len()]));
        let w = &self.window;
        if self.search_deferred && self.deferred_in_a_row < MAX_DEFERRED_WINDOWS {
            // Deferred (the daemon is behind): the last result stands, and the search runs on a
            // later alarm window, as if this one had not been an alarm window for it.
            self.deferred_searches += 1;
            self.deferred_in_a_row += 1;
        } else if let Some(prior) = w.prior.as_ref() {
            self.deferred_in_a_row = 0;
            // A search the filter cannot run keeps the last result.
            self.searched = iso
                .on_alarm(
                    &self.model,
                    &mut self.lik,
                    prior,
                    w.span(),
                    (&before, &before_std),
                    &self.p_hat,
                    &self.std,
                    nll_hat,
                )
                .unwrap_or(false);
        }
        if self.searched {
            // Whether the change-point hypothesis explains the window: decisive, and its split
            // fit's standardised innovations pass the adequacy tests the constant p̂ failed.
            let r = self.model.r();
            let alpha = self.cfg.detect.alpha_model;
            let baseline = match &self.baseline {
                BaselineState::Using(b, _) => Some(b.as_ref()),
                _ => None,
            };
            self.change_explains = iso.last().is_some_and(|s| {
                s.decided
                    && Adequacy::assess(&s.standardised, r, alpha).is_some_and(|mut a| {
                        if let Some(b) = baseline {
                            b.judge(&mut a);
                        }
                        a.adequate
                    })
            });
        }
        if self.fault.kind == Some(FaultKind::Mismatch) {
            if !(self.change_explains && iso.named().is_some()) {
                // A model that does not explain the window names nothing (and has no onset).
                self.fault.onset = None;
                return;
            }
            // The mismatch rule's alternative explanation ([`crate::detect::judged_mismatch`]):
            // a parameter change inside the window, which no constant p̂ fits either.
            self.fault.kind = Some(FaultKind::Parameter);
        }
        let named = iso.named().unwrap_or(&[]);
        for (i, d) in self.fault.deviating.iter_mut().enumerate() {
            *d = named.contains(&i);
        }
        self.fault.onset = iso.onset();
    }

    /// Appends p̂ after this measurement to the history (N entries), from the first converged
    /// fit on.
    fn record_estimate(&mut self) {
        if self.isolator.is_none() || !self.fitted {
            return;
        }
        let k = self.p_hat.len();
        self.history.extend(self.p_hat.iter().copied());
        self.history
            .extend(self.std.iter().map(|s| s.unwrap_or(f64::NAN)));
        while self.history.len() > self.cfg.window * 2 * k {
            self.history.pop_front();
        }
    }

    /// Whether a sample at `t` comes after a gap longer than `max_gap` median intervals.
    fn is_long_gap(&mut self, t: f64) -> bool {
        let (Some(last), true) = (self.last_t(), self.cfg.max_gap > 0.0) else {
            return false;
        };
        self.dts.clear();
        let mut prev = None;
        for s in &self.buffer {
            if let Some(p) = prev {
                self.dts.push(s.t - p);
            }
            prev = Some(s.t);
        }
        if self.dts.is_empty() {
            return false;
        }
        let mid = self.dts.len() / 2;
        let (_, median, _) = self.dts.select_nth_unstable_by(mid, f64::total_cmp);
        t - last > self.cfg.max_gap * *median
    }

    /// Starts a new segment at the sample about to be accepted: the window restarts empty.
    fn start_segment(&mut self) {
        self.segment_start = self.seq;
        self.segment_prior = None;
        self.window_resets += 1;
        self.update_failures = 0;
    }

    /// The name of the first parameter of `p` not strictly inside its domain (an optimiser
    /// that ran off to a bound, e.g. a positive parameter at 0).
    fn at_domain_edge(&self, p: &[f64]) -> Option<&str> {
        self.model
            .parameters
            .iter()
            .zip(p)
            .find(|(par, v)| !par.domain.contains(**v))
            .map(|(par, _)| par.name.as_str())
    }

    /// Copies the filter span (lead-in + window) into the window buffers and builds the prior.
    fn prepare(&mut self) {
        let n_win = self.cfg.window;
        let len = self.buffer.len();
        // The newest sample is in the buffer but the running filter has not reached it yet:
        // slots [0, len−1) carry filtered estimates.
        let lead = self.cfg.lead_in_len();
        // Samples of the current segment, the newest included.
        let total_seen = (self.seq - self.segment_start) as usize;
        let span_len = (n_win + lead).min(total_seen).min(len);
        let start = len - span_len;
        let w = &mut self.window;
        w.t.clear();
        w.u.clear();
        w.y.clear();
        for s in self.buffer.range(start..) {
            w.t.push(s.t);
            // Element by element: a memcpy call per one- or two-value slice cost more.
            w.u.extend(s.u.iter().copied());
            w.y.extend(s.y.iter().copied());
        }
        w.nll_from = span_len - n_win.min(span_len);
        // The span starts at the segment's first sample when nothing was dropped before it:
        // the stream's (x0, P0), or after a reset the running filter's prediction there.
        let at_segment_start = total_seen == span_len;
        w.prior = Some(if at_segment_start {
            match &self.segment_prior {
                Some(g) if self.segment_start > 0 => {
                    let mut state = g.clone();
                    if self.cfg.prior == PriorMode::Refilter {
                        state.p *= self.cfg.inflate;
                    }
                    WindowPrior {
                        state,
                        predict_from: None,
                    }
                }
                _ => WindowPrior::initial(&self.model),
            }
        } else {
            let before = &self.buffer[start - 1];
            let mut state = before.filtered.clone();
            if self.cfg.prior == PriorMode::Refilter {
                state.p *= self.cfg.inflate;
            }
            WindowPrior {
                state,
                predict_from: Some((before.t, DVector::from_column_slice(&before.u))),
            }
        });
    }

    /// Fits the newest window from the current estimate (warm start).
    fn fit(&mut self) -> FitResult {
        self.prepare();
        if let Some(name) = self.frozen_output() {
            let k = self.p_hat.len();
            return FitResult {
                p: self.p_hat.clone(),
                nll: f64::NAN,
                iterations: 0,
                evaluations: 0,
                converged: false,
                micros: 0,
                std: vec![None; k],
                inv_hessian_z: None,
                error: Some(FitError::FrozenSensor {
                    output: name.to_string(),
                }),
            };
        }
        let w = &self.window;
        let prior = w.prior.as_ref().expect("prepared just now");
        fit_window(
            &self.model,
            &mut self.lik,
            prior,
            w.span(),
            &self.p_hat,
            self.inv_hessian_z.as_deref(),
            &self.cfg.fit,
        )
    }

    /// The first output whose N window values are all identical (a frozen sensor), N ≥ 2.
    fn frozen_output(&self) -> Option<&str> {
        let w = &self.window;
        let r = self.model.r();
        let ys = &w.y[w.nll_from * r..];
        if r == 0 || ys.len() < 2 * r {
            return None;
        }
        (0..r)
            .find(|&j| ys.iter().skip(j).step_by(r).all(|&v| v == ys[j]))
            .map(|j| self.model.outputs[j].as_str())
    }

    /// Expected (Fisher) information at `p` of the window of the last fit, with the same window
    /// prior; its inverse is the window's Cramér–Rao bound. `None` before the first full
    /// window, for models without exact gradients, or where the filter fails at `p`.
    pub fn fisher_at(&mut self, p: &[f64]) -> Option<nalgebra::DMatrix<f64>> {
        if (self.seq as usize) < self.cfg.window
            || !WindowLikelihood::has_exact_gradient(&self.model)
        {
            return None;
        }
        let w = &self.window;
        let mut g = vec![0.0; p.len()];
        let mut info = nalgebra::DMatrix::zeros(p.len(), p.len());
        self.lik
            .nll_grad(
                &self.model,
                p,
                w.prior.as_ref()?,
                w.span(),
                &mut g,
                Some(&mut info),
            )
            .ok()?;
        Some(info)
    }

    /// NLL at `p` of the window of the last fit, with the same window prior.
    // Out of line so that a profile attributes the step's parts (scripts/callgrind-parts.py).
    #[inline(never)]
    pub fn nll_at(&mut self, p: &[f64]) -> Option<f64> {
        let w = &self.window;
        self.lik
            .nll(&self.model, p, w.prior.as_ref()?, w.span(), None)
            .ok()
    }

    /// The window filter at p̂: filtered state at the newest sample and the smoothed window;
    /// the adequacy tests of its standardised innovations go to `self.adequacy`.
    // Out of line so that a profile attributes the step's parts (scripts/callgrind-parts.py).
    #[inline(never)]
    fn window_pass(&mut self) -> Option<(StateEstimate, Option<Smoothed>)> {
        let w = &self.window;
        let innovations = &mut self.innovations;
        innovations.clear();
        let mut observe = |o: &Observed<'_>| {
            if o.in_nll {
                o.push_standardised(innovations);
            }
        };
        self.lik
            .nll_observed(
                &self.model,
                &self.p_hat,
                w.prior.as_ref()?,
                w.span(),
                Some(&mut self.trace),
                &mut observe,
            )
            .ok()?;
        self.adequacy = Adequacy::assess(
            &self.innovations,
            self.model.r(),
            self.cfg.detect.alpha_model,
        );
        let last = state_estimate(self.trace.filtered.last()?);
        let smoothed = self.cfg.smooth.then(|| Smoothed {
            t: w.t[w.nll_from..].to_vec(),
            x: Rows::new(self.model.n(), smoother::rts_means(&self.trace, w.nll_from)),
        });
        Some((last, smoothed))
    }

    /// The wire form of an adequacy result, keyed by the model's output names.
    fn adequacy_summary(&self, a: &Adequacy) -> AdequacySummary {
        AdequacySummary {
            adequate: a.adequate,
            alpha: a.alpha,
            nis: NisSummary {
                statistic: a.nis.statistic,
                dof: a.nis.dof,
                p_value: a.nis.p_value,
            },
            whiteness: ByName::new(
                self.output_names.clone(),
                a.whiteness
                    .iter()
                    .map(|w| WhitenessSummary {
                        statistic: w.statistic,
                        lags: w.dof,
                        p_value: w.p_value,
                    })
                    .collect(),
            ),
        }
    }

    /// Advances the running filter to the newest sample with p̂ and stores its estimate there
    /// (in the newest buffer slot's `filtered`).
    // Out of line so that a profile attributes the step's parts (scripts/callgrind-parts.py).
    #[inline(never)]
    fn advance_running_filter(&mut self) {
        let len = self.buffer.len();
        let rf = &mut self.running;
        self.model
            .matrices_into(&self.p_hat, &mut rf.scratch, &mut rf.sys);
        let restart = std::mem::take(&mut self.restart_filter);
        let mut state = if self.seq == 1 || restart {
            Gaussian::new(self.model.x0.clone(), self.model.p0.clone())
        } else {
            let prev = &self.buffer[len - 2];
            let mut g = prev.filtered.clone();
            let key = dt_key(self.buffer[len - 1].t - prev.t);
            rf.discretizer.discretize_into(&rf.sys, key, &mut rf.disc);
            filter::predict_hold(
                &mut g,
                &rf.disc,
                self.cfg.hold,
                &prev.u,
                &self.buffer[len - 1].u,
            );
            g
        };
        let finite = |g: &Gaussian| g.x.iter().chain(g.p.iter()).all(|v| v.is_finite());
        if !finite(&state) {
            // A gap too long for the discretisation (or a diverged state): restart from the
            // model's prior, with a new segment starting here.
            state = Gaussian::new(self.model.x0.clone(), self.model.p0.clone());
            if self.segment_start + 1 != self.seq {
                self.segment_start = self.seq - 1;
                self.window_resets += 1;
            }
        }
        if self.segment_start + 1 == self.seq && self.segment_start > 0 {
            self.segment_prior = Some(state.clone());
        }
        let newest = &self.buffer[len - 1];
        // A failed update leaves the state as it was (the failure comes before the correction):
        // the prediction is kept, as a measurement the filter cannot use must not stop the stream.
        if filter::update(&mut state, &rf.sys, &newest.y, &newest.u).is_err() {
            self.update_failures += 1;
        } else {
            self.update_failures = 0;
        }
        self.buffer[len - 1].filtered = state;
    }
}

/// The wire form of a filtered state: its mean and marginal variances.
fn state_estimate(g: &Gaussian) -> StateEstimate {
    StateEstimate {
        x: g.x.as_slice().to_vec(),
        var: g.variances(),
    }
}

/// The pre-change estimate of the newest window: p̂ of the window that ended just before it
/// begins (the oldest of the N entries of `history`, k values each), once the history is full.
fn pre_change(history: &VecDeque<f64>, k: usize, window: usize) -> Option<(Vec<f64>, Vec<f64>)> {
    (k > 0 && history.len() == window * 2 * k).then(|| {
        let p = history.iter().take(k).copied().collect();
        let std = history.iter().skip(k).take(k).copied().collect();
        (p, std)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::DataSet;
    use crate::testdata::{case_data, robot};

    fn run(data: &DataSet, cfg: EstimatorConfig) -> Vec<Estimate> {
        let model = Arc::new(robot());
        let mut est = Estimator::new("test", model, cfg);
        (0..data.len())
            .map(|k| est.step_data(data, k, true).unwrap())
            .collect()
    }

    /// Rows of the peer's sliding run: (θ̂, σ̂) at each M.
    fn peer(case: &str) -> Vec<(f64, f64)> {
        let text = match case {
            "a" => include_str!("../../../tests/data/case_a_seed1.peer-results.csv"),
            _ => include_str!("../../../tests/data/case_b_seed1.peer-results.csv"),
        };
        text.lines()
            .skip(1)
            .map(|l| {
                let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                (f[2], f[3])
            })
            .collect()
    }

    #[test]
    fn running_prior_reproduces_the_peer_sliding_run() {
        for (case, n) in [("a", 30), ("b", 10)] {
            let cfg = EstimatorConfig {
                window: n,
                prior: PriorMode::Running,
                ..Default::default()
            };
            let ests = run(&case_data(case), cfg);
            let peer = peer(case);
            let mut worst: (f64, usize) = (0.0, 0);
            for (k, (e, (th, sg))) in ests.iter().zip(&peer).enumerate() {
                if k < n - 1 {
                    assert!(e.fit.is_none() && e.parameters["theta"] == 0.3);
                    continue;
                }
                let d = ((e.parameters["theta"] / th - 1.0).abs())
                    .max((e.parameters["sigma"] / sg - 1.0).abs());
                if d > worst.0 {
                    worst = (d, k);
                }
            }
            eprintln!(
                "case {case}: worst relative difference to the peer {:.2e} at M = {}",
                worst.0, worst.1
            );
            assert!(worst.0 < 1e-3, "case {case}: {worst:?}");
        }
    }

    #[test]
    fn a_learnt_baseline_absorbs_the_zoh_model_error_of_case_b() {
        // Case b held by zoh: the sinusoid held over 0.1 s is a model error, and the LRT against
        // nominal alarms on many normal windows. Learning 8 s: no fault while learning, none in
        // the normal windows after it, the fault at 10 s raised within 1 s.
        let data = case_data("b");
        let base = EstimatorConfig {
            window: 10,
            hold: Hold::Zoh,
            ..Default::default()
        };
        let nominal = run(&data, base.clone());
        let learn = run(
            &data,
            EstimatorConfig {
                baseline: BaselineChoice::Learn,
                baseline_s: 8.0,
                ..base
            },
        );
        let normal = |e: &&Estimate| e.fit.is_some() && e.t < 10.0 - 1e-9;
        let alarms = |es: &[Estimate], from: f64| {
            es.iter()
                .filter(normal)
                .filter(|e| e.t >= from && e.fault.active)
                .count()
        };
        assert!(alarms(&nominal, 0.0) >= 10, "{}", alarms(&nominal, 0.0));
        for e in &learn {
            let learning = e.t < 8.0 - 1e-9;
            let want = if learning {
                BaselineStatus::Learning
            } else {
                BaselineStatus::Learnt
            };
            assert_eq!(e.baseline, want, "t = {}", e.t);
            if learning {
                assert!(!e.fault.active, "t = {}", e.t);
            }
        }
        assert_eq!(alarms(&learn, 8.0), 0);
        let first = learn
            .iter()
            .find(|e| e.t >= 10.0 - 1e-9 && e.fault.active)
            .expect("the fault is raised");
        assert!(first.t <= 11.0, "raised at {}", first.t);
        // Nominal mode: the estimate leaves the field out.
        let j = serde_json::to_value(&nominal[50]).unwrap();
        assert!(j.get("baseline").is_none());
        assert_eq!(
            serde_json::to_value(&learn[50]).unwrap()["baseline"],
            "learning"
        );
    }

    #[test]
    fn relearning_starts_over_and_a_given_baseline_is_used_at_once() {
        let data = case_data("b");
        let cfg = EstimatorConfig {
            window: 10,
            baseline: BaselineChoice::Learn,
            baseline_s: 3.0,
            ..Default::default()
        };
        let model = Arc::new(robot());
        let mut est = Estimator::new("s", model.clone(), cfg.clone());
        let mut learnt = None;
        for k in 0..60 {
            est.step_data(&data, k, true).unwrap();
            if let Some(b) = est.take_learnt() {
                assert!(learnt.is_none(), "learnt once");
                learnt = Some(b);
            }
        }
        let b = learnt.expect("learnt within 6 s");
        assert_eq!(est.baseline_status(), BaselineStatus::Learnt);
        assert!(b.learning.t_end < 3.0 && b.windows > 10, "{:?}", b.learning);
        assert_eq!(b.settings.window, Some(10));
        est.relearn();
        let e = est.step_data(&data, 60, true).unwrap();
        assert_eq!(e.baseline, BaselineStatus::Learning);
        assert!(!e.fault.active);
        // A given baseline is in force from the first window.
        let mut given = Estimator::new(
            "s",
            model,
            EstimatorConfig {
                baseline: BaselineChoice::File("b.json".into()),
                reference: Some(b.clone()),
                ..cfg
            },
        );
        let e = given.step_data(&data, 0, true).unwrap();
        assert_eq!(e.baseline, BaselineStatus::File);
        assert_eq!(given.reference(), b.reference());
    }

    #[test]
    fn rejected_samples_change_nothing() {
        let data = case_data("a");
        let model = Arc::new(robot());
        let mut a = Estimator::new("a", model.clone(), EstimatorConfig::default());
        let mut b = Estimator::new("b", model, EstimatorConfig::default());
        for k in 0..40 {
            let (t, u, y) = (data.t[k], &data.u[k..k + 1], &data.y[2 * k..2 * k + 2]);
            if k == 35 {
                assert!(matches!(
                    b.step(t, &[], y, true),
                    Err(SampleError::InputDimension { .. })
                ));
                assert!(matches!(
                    b.step(t, u, &[1.0], true),
                    Err(SampleError::OutputDimension { .. })
                ));
                assert!(matches!(
                    b.step(t, u, &[f64::NAN, 0.0], true),
                    Err(SampleError::NonFinite("y"))
                ));
                assert!(matches!(
                    b.step(data.t[k - 1], u, y, true),
                    Err(SampleError::TimeOrder { .. })
                ));
            }
            let ea = a.step(t, u, y, true).unwrap();
            let eb = b.step(t, u, y, true).unwrap();
            assert_eq!(ea.parameters, eb.parameters);
            assert_eq!(ea.seq, eb.seq);
            assert_eq!(ea.state, eb.state);
        }
    }

    #[test]
    fn a_failed_fit_keeps_the_last_good_estimate_and_says_so() {
        let data = case_data("a");
        let model = Arc::new(robot());
        let mut est = Estimator::new("s", model, EstimatorConfig::default());
        let mut last_good = vec![];
        for k in 0..40 {
            let e = est
                .step(
                    data.t[k],
                    &data.u[k..k + 1],
                    &data.y[2 * k..2 * k + 2],
                    true,
                )
                .unwrap();
            if k == 39 {
                last_good = e.parameters.values().copied().collect();
            }
        }
        // One BFGS iteration cannot converge from a cold start: the fit fails, p̂ stays.
        est.cfg.fit.max_iters = 1;
        est.inv_hessian_z = None;
        est.p_hat = vec![0.3, 0.9];
        let e = est
            .step(data.t[40], &data.u[40..41], &data.y[80..82], true)
            .unwrap();
        let fit = e.fit.unwrap();
        assert!(!fit.converged, "{fit:?}");
        assert_eq!(est.fit_error(), Some(&FitError::IterationCap));
        // The estimate's text, as before the failures were typed.
        assert_eq!(
            fit.error.as_deref(),
            Some("BFGS stopped without converging: Terminated(MaxItersReached)")
        );
        assert_eq!(
            e.parameters.values().copied().collect::<Vec<_>>(),
            vec![0.3, 0.9]
        );
        assert_eq!(est.failed_fits(), 1);
        assert_ne!(last_good, vec![0.3, 0.9]);
    }

    #[test]
    fn irregular_sampling_is_handled_exactly() {
        // Case a with jittered sample times: every fit converges and θ̂ stays accurate. Windows
        // over the input step at 5 s are left out: with jitter the step falls between samples,
        // where the zero-order hold of the sampled input is a model error, not a filter error.
        let text = include_str!("../../../config/scenarios/case-a.json");
        let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
        v["jitter"] = serde_json::json!(0.01);
        let sc = crate::sim::Scenario::from_json(&v.to_string(), "jitter.json").unwrap();
        let model = Arc::new(robot());
        let data = crate::sim::simulate(&model, &sc, 3).unwrap();
        let dts: Vec<f64> = data.t.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(
            dts.iter().any(|&d| (d - 0.1).abs() > 1e-3),
            "sampling must be irregular"
        );
        let ests = run(&data, EstimatorConfig::default());
        let errs: Vec<f64> = ests[82..100]
            .iter()
            .map(|e| (e.parameters["theta"] - 1.0).abs())
            .collect();
        assert!(ests[29..].iter().all(|e| e.fit.as_ref().unwrap().converged));
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        assert!(mean < 0.01, "mean |θ̂ − 1| = {mean}");
        assert!(est_cache_grew(&model, &data));
    }

    fn est_cache_grew(model: &Arc<Model>, data: &DataSet) -> bool {
        let mut d = Discretizer::new(true);
        let sys = model.matrices(&[1.0, 1.0]);
        for w in data.t.windows(2) {
            d.discretize(&sys, w[1] - w[0]);
        }
        d.cached_intervals() > 1
    }

    #[test]
    fn the_fit_at_a_fault_onset_takes_few_filter_passes() {
        // Case a, k = 101: the first window with the fault (θ 1 → 1.5, σ 1 → 10 at 10 s). The
        // warm step from k = 100 is capped (σ̂ more than e² times too small); the capped step's
        // line search and the Fisher information after it converge in 8 passes (17 with a
        // plain BFGS), to the optimum: the same estimate as the slow heap path's to 1e-6 (the
        // two paths may hand over to the Newton finish one iteration apart: its residual).
        let data = case_data("a");
        let model = Arc::new(robot());
        let cfg = EstimatorConfig::default();
        let mut fast = Estimator::new("s", model.clone(), cfg.clone());
        let mut slow = Estimator::new("s", model, cfg).heap_only();
        for k in 0..=101 {
            let a = fast.step_data(&data, k, true).unwrap();
            let b = slow.step_data(&data, k, true).unwrap();
            if k == 101 {
                let f = a.fit.as_ref().unwrap();
                assert!(f.converged && f.evaluations <= 12, "{f:?}");
                assert!(a.parameters["sigma"] > 1.5, "{:?}", a.parameters);
                for (x, y) in a.parameters.values().zip(b.parameters.values()) {
                    assert!((x / y - 1.0).abs() < 1e-6, "{x} vs {y}");
                }
            }
        }
    }

    /// The NIS at p̂ on healthy windows of case a (N = 30, r = 2; 12 seeds, windows ending
    /// before the fault at 10 s): its mean is N·r = 60, not N·r − k = 58 (measured 59.4 over 60
    /// seeds), and its variance about half χ²₆₀'s 120 (measured 54: the fitted σ takes up the
    /// rest), so χ²_{N·r} holds both tails at or below α.
    #[test]
    fn nis_at_the_estimate_is_chi_square_n_r() {
        let model = Arc::new(robot());
        let sc = crate::sim::Scenario::from_json(
            include_str!("../../../config/scenarios/case-a.json"),
            "case-a.json",
        )
        .unwrap();
        let mut nis = vec![];
        for seed in 1..=12 {
            let data = crate::sim::simulate(&model, &sc, seed).unwrap();
            let mut est = Estimator::new("s", model.clone(), EstimatorConfig::default());
            for k in 0..100 {
                let e = est.step_data(&data, k, true).unwrap();
                let a = est.adequacy();
                assert_eq!(a.is_some(), k >= 29, "k = {k}");
                if let Some(a) = a {
                    assert_eq!((a.nis.dof, a.whiteness.len()), (60, 2));
                    assert_eq!(e.adequacy.as_ref().unwrap().nis.statistic, a.nis.statistic);
                    nis.push(a.nis.statistic);
                }
            }
        }
        let n = nis.len() as f64;
        let mean = nis.iter().sum::<f64>() / n;
        let var = nis.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
        eprintln!(
            "NIS at p̂: {} windows, mean {mean:.2}, variance {var:.1}",
            nis.len()
        );
        assert!((mean - 60.0).abs() < (mean - 58.0).abs(), "mean {mean}");
        assert!((mean - 60.0).abs() < 1.0, "mean {mean}");
        assert!(var < 120.0, "variance {var}");
    }

    #[test]
    fn no_adequacy_without_a_fit_and_a_failed_fit_has_none() {
        let data = case_data("a");
        let mut est = Estimator::new("s", Arc::new(robot()), EstimatorConfig::default());
        for k in 0..40 {
            let e = est.step_data(&data, k, k != 35).unwrap();
            let warm = k < 29 || k == 35;
            assert_eq!(e.adequacy.is_none(), warm, "k = {k}");
            assert_eq!(est.adequacy().is_none(), warm, "k = {k}");
        }
        est.cfg.fit.max_iters = 1;
        est.inv_hessian_z = None;
        est.p_hat = vec![0.3, 0.9];
        let e = est.step_data(&data, 40, true).unwrap();
        assert!(!e.fit.as_ref().unwrap().converged);
        assert!(e.adequacy.is_none() && est.adequacy().is_none());
        let json = serde_json::to_value(&e).unwrap();
        assert!(json.get("adequacy").is_none(), "{json}");
        assert!(json["fault"].get("kind").is_none(), "{json}");
    }

    #[test]
    fn stack_kernel_leaves_the_estimates_unchanged() {
        // The optimised path (stack kernel, fused multiply-adds) against the heap path, whole
        // sliding runs, within the 1e-6 the issue asks. Both land on the optimum by the Newton
        // finish, to ≤ 3e-7 (where rounding makes them hand over to it one BFGS iteration
        // apart, they differ by that residual).
        for (case, n) in [("a", 30), ("b", 10)] {
            let data = case_data(case);
            let model = Arc::new(robot());
            let cfg = EstimatorConfig {
                window: n,
                ..Default::default()
            };
            let mut fast = Estimator::new("s", model.clone(), cfg.clone());
            let mut slow = Estimator::new("s", model, cfg).heap_only();
            let mut worst = 0.0f64;
            for k in 0..data.len() {
                let a = fast.step_data(&data, k, true).unwrap();
                let b = slow.step_data(&data, k, true).unwrap();
                for (x, y) in a.parameters.values().zip(b.parameters.values()) {
                    worst = worst.max((x / y - 1.0).abs());
                }
            }
            assert!(
                worst <= 1e-6,
                "case {case}: worst relative difference {worst:e}"
            );
        }
    }

    #[test]
    fn deferred_searches_wait_for_a_later_alarm_window_but_not_for_ever() {
        // Case a (θ and σ change at 10 s), the searches deferred on every alarm window, as by a
        // daemon that stays behind: at most MAX_DEFERRED_WINDOWS in a row are passed over
        // (meanwhile the fault is active with nothing named), then a search runs; the faults are
        // named as in the undeferred run.
        let data = case_data("a");
        let model = Arc::new(robot());
        let cfg = EstimatorConfig::default();
        let plain = run(&data, cfg.clone());
        let mut est = Estimator::new("test", model, cfg);
        let (mut in_a_row, mut longest, mut searches) = (0, 0, 0);
        let mut last = None;
        for k in 0..data.len() {
            est.defer_search(true);
            let deferred_before = est.deferred_searches();
            let e = est.step_data(&data, k, true).unwrap();
            if est.deferred_searches() > deferred_before {
                in_a_row += 1;
                longest = longest.max(in_a_row);
                assert!(!est.searched(), "k = {k}");
            } else if e.fault.active {
                // An alarm window on which the search was not deferred: the isolator's turn.
                in_a_row = 0;
                searches += usize::from(est.searched());
            }
            last = Some(e);
        }
        assert!(searches >= 2, "{searches} searches");
        assert_eq!(
            longest, MAX_DEFERRED_WINDOWS,
            "alarm windows deferred in a row"
        );
        assert!(est.deferred_searches() >= MAX_DEFERRED_WINDOWS as u64);
        let (last, plain_last) = (last.unwrap(), plain.last().unwrap());
        assert!(last.fault.active);
        assert_eq!(last.fault.parameters, plain_last.fault.parameters);
        assert_eq!(last.fault.parameters, vec!["theta", "sigma"]);
    }
}
