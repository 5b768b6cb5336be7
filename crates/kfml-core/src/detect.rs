//! The fault decision (paper §3.3, SPEC §3), per parameter, with persistence.
//!
//! Each window yields, per parameter, whether its test fires. A parameter's flag becomes active
//! after `persistence` consecutive firing windows and clears after as many quiet windows; the
//! stream's fault is active while any parameter's flag is. Methods:
//! - `threshold` (the paper): |p̂ − p_nom| / |p_nom| > threshold, or p̂ moved by more than
//!   threshold relative to the mean of its last N estimates;
//! - `wald`: |p̂ − p_nom| / std(p̂) > z_{1−α/2};
//! - `lrt`: the joint likelihood ratio 2·(NLL(p_nom) − NLL(p̂)) > χ²_k(1 − α) raises the stream's
//!   fault; while it is raised, the parameters are named by a second-stage Wald test at
//!   `alpha_name` (the largest |z| when none passes), so a deterministic fault (θ) and a noise
//!   fault (σ) are told apart without naming anything on a normal window. The estimator replaces
//!   this naming by the change-point search of [`crate::isolate`] where the model has exact
//!   gradients (a window straddling a change fits best with more noise, so the Wald stage names σ
//!   first on a θ fault).
//!
//! Besides the method's test, every window's model adequacy at p̂ ([`crate::adequacy`]) takes
//! part: a window that the model fails to explain is a `mismatch` ([`judged_mismatch`]), with a
//! flag of its own under the same persistence. While the mismatch flag is active the stream's
//! fault is active with [`FaultKind::Mismatch`] and names no parameter; otherwise a fault raised
//! by the method's test is [`FaultKind::Parameter`] and names its parameters as before.

use std::collections::VecDeque;
use std::fmt;
use std::str::FromStr;

use statrs::distribution::{ChiSquared, ContinuousCDF, Normal};

use crate::adequacy::{Adequacy, DEFAULT_ALPHA_MODEL};

/// Which test decides that a parameter deviates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The paper's relative threshold on p̂ (against nominal and against recent history).
    Threshold,
    /// Wald test of p̂ against nominal with the fit's standard error.
    Wald,
    /// Joint likelihood-ratio test of the nominal point; Wald tests name the parameters (the
    /// default: measured with `kfml eval`, the only rule near its nominal false-alarm rate).
    #[default]
    Lrt,
}

impl FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "threshold" => Ok(Method::Threshold),
            "wald" => Ok(Method::Wald),
            "lrt" => Ok(Method::Lrt),
            _ => Err(format!(
                "unknown detection method {s:?} (expected threshold, wald or lrt)"
            )),
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Method::Threshold => "threshold",
            Method::Wald => "wald",
            Method::Lrt => "lrt",
        })
    }
}

/// Settings of the decision.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectConfig {
    /// The test.
    pub method: Method,
    /// Relative band of the threshold rule (0.10 = 10 %).
    pub threshold: f64,
    /// Per-window false-alarm rate of the calibrated tests.
    pub alpha: f64,
    /// Second-stage rate of the `lrt` method's naming of parameters (after the joint test fired).
    pub alpha_name: f64,
    /// Consecutive windows a test must fire (or be quiet) to raise (or clear) a flag.
    pub persistence: usize,
    /// Level of each model-adequacy test at p̂ (NIS, whiteness per output).
    pub alpha_model: f64,
}

impl Default for DetectConfig {
    fn default() -> Self {
        DetectConfig {
            method: Method::Lrt,
            threshold: 0.10,
            alpha: 1e-3,
            alpha_name: 0.01,
            persistence: 1,
            alpha_model: DEFAULT_ALPHA_MODEL,
        }
    }
}

/// What kind of fault is active.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultKind {
    /// Parameters deviate from nominal while the model at p̂ explains the data.
    Parameter,
    /// The model at p̂ does not explain the data (no parameter is named).
    Mismatch,
}

impl fmt::Display for FaultKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FaultKind::Parameter => "parameter",
            FaultKind::Mismatch => "mismatch",
        })
    }
}

/// What the decision needs from one window's fit.
#[derive(Debug, Clone, Copy)]
pub struct WindowEvidence<'a> {
    /// Sample time of the window's newest measurement.
    pub t: f64,
    /// The estimate p̂.
    pub estimate: &'a [f64],
    /// Standard errors of p̂ (None where unavailable).
    pub std: &'a [Option<f64>],
    /// Nominal parameter values.
    pub nominal: &'a [f64],
    /// NLL at p̂ and at the nominal point, when the method needs them.
    pub nll: Option<(f64, f64)>,
    /// The model's adequacy at p̂ on this window (`None`: not tested).
    pub adequacy: Option<&'a Adequacy>,
}

/// **The mismatch rule's first half**: whether the detector's mismatch flag fires on a window —
/// the model at p̂ fails the adequacy test. The change-point search, which runs only once a
/// fault is raised, is the alternative explanation: the estimator turns a mismatch into a
/// parameter fault when a decisive change-point hypothesis explains the window (see
/// `Estimator::isolate`), or, for a model without a search, when the parameter test flags it.
pub fn judged_mismatch(ev: &WindowEvidence<'_>) -> bool {
    ev.adequacy.is_some_and(|a| !a.adequate)
}

/// The decision after a window.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FaultStatus {
    /// Whether the stream's fault is active.
    pub active: bool,
    /// When it became active (sample time), while it is.
    pub since: Option<f64>,
    /// Per parameter: whether its flag is active (none while the fault is a mismatch; under
    /// `lrt` with a change-point search: whether the search names it).
    pub deviating: Vec<bool>,
    /// The active fault's kind (`None` while none is active).
    pub kind: Option<FaultKind>,
    /// The onset of the change and its interval, from the change-point search
    /// ([`crate::isolate`]), while the fault is active.
    pub onset: Option<(f64, [f64; 2])>,
}

#[derive(Debug, Clone, Default)]
struct Flag {
    active: bool,
    fired_run: usize,
    quiet_run: usize,
}

impl Flag {
    fn observe(&mut self, fired: bool, persistence: usize) {
        if fired {
            self.fired_run += 1;
            self.quiet_run = 0;
            if self.fired_run >= persistence {
                self.active = true;
            }
        } else {
            self.quiet_run += 1;
            self.fired_run = 0;
            if self.quiet_run >= persistence {
                self.active = false;
            }
        }
    }
}

/// The per-stream decision state.
#[derive(Debug, Clone)]
pub struct Detector {
    cfg: DetectConfig,
    flags: Vec<Flag>,
    stream_flag: Flag,
    /// The mismatch flag ([`judged_mismatch`] windows, with persistence).
    mismatch_flag: Flag,
    /// Whether the method's test holds a parameter fault.
    parameter_active: bool,
    /// Length of the threshold rule's history (at least 1).
    history_len: usize,
    history: VecDeque<Vec<f64>>,
    since: Option<f64>,
    z_crit: f64,
    z_name: f64,
    chi2_crit: f64,
    /// |z| of each parameter on the last window (for naming under `lrt`).
    last_z: Vec<f64>,
}

impl Detector {
    /// A detector for `k` parameters whose threshold rule compares p̂ with the mean of its last
    /// `history` estimates (the estimator's window N: [`crate::estimator::EstimatorConfig::detector`]).
    pub fn new(cfg: DetectConfig, k: usize, history: usize) -> Self {
        let alpha = cfg.alpha.clamp(1e-15, 0.5);
        let z_crit = Normal::standard().inverse_cdf(1.0 - alpha / 2.0);
        let z_name = Normal::standard().inverse_cdf(1.0 - cfg.alpha_name.clamp(1e-15, 0.5) / 2.0);
        let chi2_crit = ChiSquared::new(k.max(1) as f64)
            .map(|c| c.inverse_cdf(1.0 - alpha))
            .unwrap_or(f64::INFINITY);
        Detector {
            flags: vec![Flag::default(); k],
            stream_flag: Flag::default(),
            mismatch_flag: Flag::default(),
            parameter_active: false,
            history_len: history.max(1),
            history: VecDeque::with_capacity(history.max(1) + 1),
            since: None,
            z_crit,
            z_name,
            chi2_crit,
            last_z: vec![0.0; k],
            cfg,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &DetectConfig {
        &self.cfg
    }

    /// Whether the method needs NLL(p_nominal) besides NLL(p̂).
    pub fn needs_nominal_nll(&self) -> bool {
        self.cfg.method == Method::Lrt
    }

    /// The Wald critical value z_{1−α/2}.
    pub fn z_critical(&self) -> f64 {
        self.z_crit
    }

    /// The status without a new window (before the first fit, or after a failed one).
    pub fn status(&self) -> FaultStatus {
        self.status_with(self.mismatch_flag.active)
    }

    /// The status as the method's parameter test alone has it, the mismatch flag aside: what
    /// an inadequate window is reported as where a parameter change explains it (see
    /// [`judged_mismatch`]). Inactive when only the mismatch flag holds the fault.
    pub fn parameter_status(&self) -> FaultStatus {
        let mut st = self.status_with(false);
        if st.kind.is_none() {
            st.active = false;
            st.since = None;
        }
        st
    }

    fn status_with(&self, mismatch: bool) -> FaultStatus {
        let active = self.since.is_some();
        let mut deviating: Vec<bool> = self.flags.iter().map(|f| f.active).collect();
        if mismatch {
            // A model that does not explain the data names no parameter.
            deviating.iter_mut().for_each(|d| *d = false);
        } else if self.cfg.method == Method::Lrt {
            // Name only while the joint test holds the fault; name the most deviating parameter
            // when no single one passes the second stage.
            if !self.parameter_active {
                deviating.iter_mut().for_each(|d| *d = false);
            } else if !deviating.iter().any(|&d| d) {
                if let Some(i) = (0..self.last_z.len())
                    .max_by(|&a, &b| self.last_z[a].total_cmp(&self.last_z[b]))
                {
                    deviating[i] = true;
                }
            }
        }
        let kind = if mismatch {
            Some(FaultKind::Mismatch)
        } else if self.parameter_active {
            Some(FaultKind::Parameter)
        } else {
            None
        };
        FaultStatus {
            active,
            since: self.since,
            deviating,
            kind,
            onset: None,
        }
    }

    /// Per-parameter firing of the method's parameter test on this window.
    fn fires(&self, ev: &WindowEvidence<'_>) -> Vec<bool> {
        let k = self.flags.len();
        (0..k)
            .map(|i| {
                let (p, nom) = (ev.estimate[i], ev.nominal[i]);
                match self.cfg.method {
                    Method::Threshold => {
                        let scale = nom.abs().max(f64::MIN_POSITIVE);
                        let off_nominal = (p - nom).abs() / scale > self.cfg.threshold;
                        let moved = if self.history.is_empty() {
                            false
                        } else {
                            let mean = self.history.iter().map(|h| h[i]).sum::<f64>()
                                / self.history.len() as f64;
                            (p - mean).abs() / mean.abs().max(f64::MIN_POSITIVE)
                                > self.cfg.threshold
                        };
                        off_nominal || moved
                    }
                    Method::Wald => match ev.std[i] {
                        Some(s) if s > 0.0 => (p - nom).abs() / s > self.z_crit,
                        _ => false,
                    },
                    Method::Lrt => match ev.std[i] {
                        Some(s) if s > 0.0 => (p - nom).abs() / s > self.z_name,
                        _ => false,
                    },
                }
            })
            .collect()
    }

    /// Takes one window's evidence and returns the decision.
    // Out of line so that a profile attributes the step's parts (scripts/callgrind-parts.py).
    #[inline(never)]
    pub fn observe(&mut self, ev: WindowEvidence<'_>) -> FaultStatus {
        let fired = self.fires(&ev);
        for (i, z) in self.last_z.iter_mut().enumerate() {
            *z = match ev.std[i] {
                Some(s) if s > 0.0 => (ev.estimate[i] - ev.nominal[i]).abs() / s,
                _ => 0.0,
            };
        }
        let persistence = self.cfg.persistence.max(1);
        for (flag, &f) in self.flags.iter_mut().zip(&fired) {
            flag.observe(f, persistence);
        }
        self.parameter_active = match self.cfg.method {
            Method::Lrt => {
                let joint = ev
                    .nll
                    .is_some_and(|(hat, nom)| 2.0 * (nom - hat) > self.chi2_crit);
                self.stream_flag.observe(joint, persistence);
                self.stream_flag.active
            }
            _ => self.flags.iter().any(|f| f.active),
        };
        self.mismatch_flag
            .observe(judged_mismatch(&ev), persistence);
        let stream_active = self.parameter_active || self.mismatch_flag.active;
        if stream_active {
            self.since.get_or_insert(ev.t);
        } else {
            self.since = None;
        }
        if self.cfg.method == Method::Threshold {
            self.history.push_back(ev.estimate.to_vec());
            while self.history.len() > self.history_len {
                self.history.pop_front();
            }
        }
        self.status()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev<'a>(t: f64, p: &'a [f64], std: &'a [Option<f64>], nom: &'a [f64]) -> WindowEvidence<'a> {
        WindowEvidence {
            t,
            estimate: p,
            std,
            nominal: nom,
            nll: None,
            adequacy: None,
        }
    }

    #[test]
    fn threshold_rule_against_nominal_and_history() {
        let mut d = Detector::new(
            DetectConfig {
                method: Method::Threshold,
                ..Default::default()
            },
            2,
            3,
        );
        let nom = [1.0, 1.0];
        let s = [None, None];
        assert!(!d.observe(ev(0.0, &[1.05, 0.95], &s, &nom)).active);
        let st = d.observe(ev(0.1, &[1.11, 1.0], &s, &nom));
        assert!(st.active && st.deviating == vec![true, false] && st.since == Some(0.1));
        // Back inside the band and close to the history mean: clears.
        d.observe(ev(0.2, &[1.06, 1.0], &s, &nom));
        let st = d.observe(ev(0.3, &[1.06, 1.0], &s, &nom));
        assert!(!st.active && st.since.is_none(), "{st:?}");
        // Inside the nominal band but a jump against history (mean 1.06 → 0.91 is −14 %).
        let st = d.observe(ev(0.4, &[0.91, 1.0], &s, &nom));
        assert!(st.active && st.deviating[0]);
    }

    #[test]
    fn persistence_delays_raise_and_clear() {
        let cfg = DetectConfig {
            method: Method::Wald,
            persistence: 3,
            ..Default::default()
        };
        let mut d = Detector::new(cfg, 1, 30);
        let (nom, s) = ([1.0], [Some(0.01)]);
        let seq = [1.5, 1.5, 1.5, 1.0, 1.0, 1.0];
        let active: Vec<bool> = seq
            .iter()
            .enumerate()
            .map(|(i, &p)| d.observe(ev(i as f64, &[p], &s, &nom)).active)
            .collect();
        assert_eq!(active, vec![false, false, true, true, true, false]);
    }

    #[test]
    fn wald_uses_the_normal_quantile() {
        let cfg = DetectConfig {
            method: Method::Wald,
            alpha: 0.05,
            ..Default::default()
        };
        let mut d = Detector::new(cfg, 1, 30);
        assert!((d.z_critical() - 1.959963984540054).abs() < 1e-9);
        assert!(!d.observe(ev(0.0, &[1.19], &[Some(0.1)], &[1.0])).active);
        assert!(d.observe(ev(0.1, &[1.21], &[Some(0.1)], &[1.0])).active);
        // No standard error: the test cannot fire.
        let mut d = Detector::new(
            DetectConfig {
                method: Method::Wald,
                ..Default::default()
            },
            1,
            30,
        );
        assert!(!d.observe(ev(0.0, &[9.0], &[None], &[1.0])).active);
    }

    #[test]
    fn lrt_uses_the_chi_square_quantile() {
        let cfg = DetectConfig {
            method: Method::Lrt,
            alpha: 0.05,
            ..Default::default()
        };
        let mut d = Detector::new(cfg, 2, 30);
        // χ²₂(0.95) = 5.991.
        let mut e = ev(0.0, &[1.0, 1.0], &[None, None], &[1.0, 1.0]);
        e.nll = Some((-100.0, -100.0 + 5.99 / 2.0));
        assert!(!d.observe(e).active);
        e.nll = Some((-100.0, -100.0 + 6.0 / 2.0));
        let st = d.observe(e);
        assert!(st.active);
        // No standard errors: the joint test still names one parameter.
        assert_eq!(st.deviating.iter().filter(|&&d| d).count(), 1);
    }

    /// An adequacy result with the given verdict (the statistics do not matter to the rule).
    fn adequacy(adequate: bool) -> Adequacy {
        let t = crate::adequacy::TestResult {
            statistic: 0.0,
            dof: 1,
            p_value: 1.0,
            rejects: !adequate,
        };
        Adequacy {
            alpha: 1e-3,
            nis: t,
            whiteness: vec![t],
            adequate,
        }
    }

    #[test]
    fn an_inadequate_window_is_a_mismatch_that_names_nothing() {
        let cfg = DetectConfig {
            method: Method::Lrt,
            alpha: 1e-3,
            alpha_name: 0.05,
            persistence: 2,
            ..Default::default()
        };
        let mut d = Detector::new(cfg, 2, 30);
        let std = [Some(0.01), Some(0.1)];
        let (good, bad) = (adequacy(true), adequacy(false));
        let mut e = ev(0.0, &[1.1, 1.0], &std, &[1.0, 1.0]);
        e.nll = Some((-100.0, -90.0));
        // (joint test fires, adequate) per window; persistence 2.
        let windows = [
            (false, false),
            (false, false), // mismatch raised: persistence met
            (true, false),  // θ deviates too: still a mismatch, nothing named
            (true, true),   // adequate once: the mismatch flag holds (persistence)
            (true, true),   // cleared: the parameter fault shows, θ named
            (false, true),
            (false, true), // everything quiet twice: cleared
        ];
        let mut got = vec![];
        for (i, (joint, adequate)) in windows.iter().enumerate() {
            e.t = i as f64;
            e.nll = Some((-100.0, if *joint { -90.0 } else { -99.9 }));
            e.adequacy = Some(if *adequate { &good } else { &bad });
            assert_eq!(judged_mismatch(&e), !adequate);
            let st = d.observe(e);
            got.push((st.active, st.kind, st.deviating.clone(), st.since));
        }
        use FaultKind::{Mismatch, Parameter};
        let none = vec![false, false];
        let theta = vec![true, false];
        assert_eq!(
            got,
            vec![
                (false, None, none.clone(), None),
                (true, Some(Mismatch), none.clone(), Some(1.0)),
                (true, Some(Mismatch), none.clone(), Some(1.0)),
                (true, Some(Mismatch), none.clone(), Some(1.0)),
                (true, Some(Parameter), theta.clone(), Some(1.0)),
                (true, Some(Parameter), theta, Some(1.0)),
                (false, None, none, None),
            ]
        );
        // Untested windows (no adequacy) are never a mismatch.
        e.adequacy = None;
        assert!(!judged_mismatch(&e));
    }

    #[test]
    fn lrt_names_parameters_only_while_the_joint_test_fires() {
        let cfg = DetectConfig {
            method: Method::Lrt,
            alpha: 1e-3,
            alpha_name: 0.05,
            ..Default::default()
        };
        let mut d = Detector::new(cfg, 2, 30);
        let std = [Some(0.01), Some(0.1)];
        // θ off by 2.5 sd (passes the 5 % naming stage), σ inside: joint test quiet → nothing named.
        let mut e = ev(0.0, &[1.025, 1.0], &std, &[1.0, 1.0]);
        e.nll = Some((-100.0, -99.0));
        let st = d.observe(e);
        assert!(!st.active && st.deviating == vec![false, false]);
        // Joint test fires: θ named, σ not.
        e.nll = Some((-100.0, -90.0));
        let st = d.observe(e);
        assert!(st.active && st.deviating == vec![true, false], "{st:?}");
    }
}
