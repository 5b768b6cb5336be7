//! A learnt healthy baseline: the reference parameters that the model, with its own errors, fits
//! to one machine, and how far p̂ strays from them from window to window while it is healthy.
//!
//! No real machine matches its model file exactly. A constant slightly off, an unmodelled
//! friction or an input the model holds differently from the machine makes p̂ sit off the model
//! file's `nominal` and wander more than the fit's own standard error says, so a test against
//! `nominal` alarms forever. With `--baseline learn` the first S seconds of a stream are taken
//! as healthy: no fault is raised meanwhile, and the [`Learner`] collects each window's p̂ and
//! standard errors. From then on the decision tests p̂ against the learnt [`Baseline`].
//!
//! ## The rule
//!
//! Everything is computed in the fit's unconstrained coordinate zᵢ of each parameter (log for a
//! positive one, logit for an interval: [`crate::model::Domain`]), where p̂'s spread is closer to
//! normal; sᵢ is the fit's standard error carried there (sᵢ = std(p̂ᵢ) / |dp/dz|).
//!
//! Learning, over the n windows of the learning period:
//! - the reference z̄ᵢ is the mean of ẑᵢ (reported in natural coordinates, `reference`);
//! - the effective number of windows: consecutive windows share N − 1 of their N samples, so the
//!   n estimates are far from independent; n_eff = (samples the windows cover) / N, at most n
//!   (the number of disjoint windows in the learning period);
//! - the excess variance eᵢ ≥ 0 is what the model does not explain: the solution of
//!   mean((ẑᵢ − z̄ᵢ)² / (sᵢ² + eᵢ)) = 1 − 1/n_eff (0 when the fits' own errors already explain the
//!   spread; 1 − 1/n_eff is the expected shrinkage of a spread taken around its own mean).
//!
//! After learning, each window's p̂ is scored per parameter:
//! - vᵢ = sᵢ² + eᵢ + (s̄ᵢ² + eᵢ)/n_eff (the window's own variance, the excess, and the
//!   uncertainty of the reference; s̄ᵢ² is the mean sᵢ² of the learning windows);
//! - tᵢ = (ẑᵢ − z̄ᵢ) / √vᵢ has a Student t distribution whose degrees of freedom follow from the
//!   learnt share qᵢ = eᵢ + (s̄ᵢ² + eᵢ)/n_eff of vᵢ (Welch–Satterthwaite, the learnt share
//!   estimated with n_eff − 1 degrees of freedom): dfᵢ = (n_eff − 1)(vᵢ/qᵢ)²;
//! - uᵢ = Φ⁻¹(F_t(tᵢ; dfᵢ)) is its normal score, and W = Σ uᵢ² the joint statistic.
//!
//! The decision methods then run on the scores as they run on p̂ against nominal: `lrt` raises
//! the fault when W > χ²_k(1 − α) and names the parameters with |uᵢ| > z_{1−α_name/2}; `wald`
//! fires parameter i when |uᵢ| > z_{1−α/2}; `threshold` applies the paper's band around the
//! reference instead of nominal ([`Baseline::evidence`]). On data the model explains (eᵢ = 0)
//! the score is the Wald statistic against the reference with the reference's own uncertainty;
//! with a learnt excess it is a t statistic with few degrees of freedom, so a short learning
//! period widens the test instead of underestimating the spread.
//!
//! The correlation between parameters is left out: estimated from a handful of effective windows
//! it made the test worse (measured, see the README).

use std::fmt;
use std::str::FromStr;

use indexmap::IndexMap;
use serde::{Deserialize, Serialize};
use statrs::distribution::{ChiSquared, ContinuousCDF, FisherSnedecor, Normal, StudentsT};

use crate::detect::WindowEvidence;
use crate::model::{Domain, Model};
use crate::settings::EstimatorSettings;

/// Default learning period `baseline_s`, seconds.
pub const DEFAULT_BASELINE_S: f64 = 10.0;

/// Fewest effective windows a baseline is learnt from: learning goes on past S until there are
/// this many (two disjoint windows, one degree of freedom for the spread).
pub const MIN_EFFECTIVE_WINDOWS: f64 = 2.0;

/// What the decision tests p̂ against (`--baseline`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum BaselineChoice {
    /// The model file's `nominal` values (no baseline).
    #[default]
    Nominal,
    /// Learn the baseline from the first `baseline_s` seconds of each stream.
    Learn,
    /// A baseline file (from `kfml calibrate` or a daemon's `--baseline-dir`).
    File(String),
}

impl FromStr for BaselineChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nominal" => Ok(BaselineChoice::Nominal),
            "learn" => Ok(BaselineChoice::Learn),
            "" => Err("empty baseline (expected nominal, learn or a baseline file)".into()),
            path => Ok(BaselineChoice::File(path.to_string())),
        }
    }
}

impl fmt::Display for BaselineChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BaselineChoice::Nominal => f.write_str("nominal"),
            BaselineChoice::Learn => f.write_str("learn"),
            BaselineChoice::File(p) => f.write_str(p),
        }
    }
}

impl Serialize for BaselineChoice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for BaselineChoice {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// One parameter's part of a baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParameterBaseline {
    /// The reference value p_ref (natural coordinates): the parameter at the mean of ẑ.
    pub reference: f64,
    /// Standard deviation of p̂ over the learning windows (natural coordinates).
    pub spread: f64,
    /// Root mean square of the fits' own standard errors over the learning windows.
    pub fit_std: f64,
    /// The reference in the fit's unconstrained coordinate, z̄.
    pub z_reference: f64,
    /// Mean of the fits' own variance sᵢ² in z.
    pub z_fit_var: f64,
    /// The learnt excess variance eᵢ in z: the spread the model does not explain.
    pub z_excess_var: f64,
}

/// The level of a statistic over the learning windows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatisticLevel {
    /// Mean over the learning windows.
    pub mean: f64,
    /// Standard deviation over the learning windows, corrected by 1/(1 − 1/n_eff) in variance.
    pub sd: f64,
    /// Largest value.
    pub max: f64,
    /// Windows it was learnt from.
    pub windows: usize,
}

/// The learning period.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearningPeriod {
    /// Sample time of the stream's first measurement while learning.
    pub t_start: f64,
    /// Sample time of the last learning window's newest measurement.
    pub t_end: f64,
    /// The learning time asked for (`baseline_s`).
    pub seconds: f64,
}

/// A stream's learnt healthy baseline (the file of `kfml calibrate`, `--baseline FILE`, the
/// payload of `<prefix>/<stream>/baseline`).
/// Unknown fields are ignored when reading one, so that fields can be added to the format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Baseline {
    /// The model's name.
    pub model: String,
    /// The stream it was learnt on, when it was learnt by a daemon.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stream: Option<String>,
    /// Per parameter (in the model's order): reference, spread and learnt excess.
    pub parameters: IndexMap<String, ParameterBaseline>,
    /// The decision's statistic W over the learning windows (in-sample; about k when the rule's
    /// assumptions hold).
    pub statistic: StatisticLevel,
    /// The learning period.
    pub learning: LearningPeriod,
    /// Windows used (converged fits with standard errors).
    pub windows: usize,
    /// Their effective number n_eff (overlapping windows are not independent).
    pub effective_windows: f64,
    /// The estimator settings it was learnt with (window, prior, hold, … matter).
    pub settings: EstimatorSettings,
    /// Healthy levels of named model-adequacy statistics, when the estimator reports any.
    #[serde(default, skip_serializing_if = "IndexMap::is_empty")]
    pub adequacy: IndexMap<String, StatisticLevel>,
}

/// Why a baseline cannot be learnt or used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BaselineError {
    /// Too few windows to learn from.
    #[error("{windows} windows ({effective:.2} effective) are too few to learn a baseline (at least {MIN_EFFECTIVE_WINDOWS} effective)")]
    TooFewWindows {
        /// Windows collected.
        windows: usize,
        /// Their effective number.
        effective: f64,
    },
    /// The baseline was learnt with another model or other settings.
    #[error("baseline does not fit: {0}")]
    Mismatch(String),
}

/// One parameter's score against a baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParameterScore {
    /// The t statistic (ẑ − z̄)/√v.
    pub t: f64,
    /// Its degrees of freedom.
    pub df: f64,
    /// Its normal score Φ⁻¹(F_t(t; df)).
    pub u: f64,
}

/// A window's scores against a baseline.
#[derive(Debug, Clone, PartialEq)]
pub struct Score {
    /// Per parameter.
    pub parameters: Vec<ParameterScore>,
    /// The joint statistic W = Σ uᵢ² (χ²_k on healthy data).
    pub statistic: f64,
}

/// The normal score of t under Student's t with `df` degrees of freedom, accurate in both tails.
pub fn normal_score(t: f64, df: f64) -> f64 {
    let normal = Normal::standard();
    let lower = if df > 1e7 {
        normal.cdf(-t.abs())
    } else {
        match StudentsT::new(0.0, 1.0, df.max(1e-3)) {
            Ok(d) => d.cdf(-t.abs()),
            Err(_) => return f64::NAN,
        }
    };
    let u = if lower <= 0.0 {
        // Beyond the smallest tail probability: as far out as a double can say.
        38.5
    } else {
        -normal.inverse_cdf(lower)
    };
    u.copysign(t)
}

impl Baseline {
    /// Checks that this baseline was learnt with `model` and window `window`.
    pub fn check(&self, model: &Model, window: usize) -> Result<(), BaselineError> {
        if self.model != model.name {
            return Err(BaselineError::Mismatch(format!(
                "learnt with model {:?}, the estimator has {:?}",
                self.model, model.name
            )));
        }
        let names: Vec<&str> = self.parameters.keys().map(String::as_str).collect();
        if names != model.parameter_names() {
            return Err(BaselineError::Mismatch(format!(
                "parameters {names:?}, the model has {:?}",
                model.parameter_names()
            )));
        }
        if let Some(n) = self.settings.window.filter(|&n| n != window) {
            return Err(BaselineError::Mismatch(format!(
                "learnt with window {n}, the estimator has {window}"
            )));
        }
        Ok(())
    }

    /// The reference values p_ref in the model's parameter order.
    pub fn reference(&self) -> Vec<f64> {
        self.parameters.values().map(|p| p.reference).collect()
    }

    /// The scores of p̂ (natural coordinates) with standard errors `std` against this baseline;
    /// `None` where a standard error is missing or p̂ is outside its domain.
    pub fn score(&self, domains: &[Domain], p: &[f64], std: &[Option<f64>]) -> Option<Score> {
        let n_eff = self.effective_windows;
        let nu = (n_eff - 1.0).max(1e-3);
        let mut parameters = Vec::with_capacity(p.len());
        for ((b, d), (&p, s)) in self.parameters.values().zip(domains).zip(p.iter().zip(std)) {
            let (z, var) = z_and_var(d, p, (*s)?)?;
            let learnt = b.z_excess_var + (b.z_fit_var + b.z_excess_var) / n_eff;
            let v = var + learnt;
            let t = (z - b.z_reference) / v.sqrt();
            let df = if learnt > 0.0 {
                nu * (v / learnt).powi(2)
            } else {
                f64::INFINITY
            };
            parameters.push(ParameterScore {
                t,
                df,
                u: normal_score(t, df),
            });
        }
        let statistic = parameters.iter().map(|s| s.u * s.u).sum();
        Some(Score {
            parameters,
            statistic,
        })
    }

    /// The decision's evidence of a window against this baseline: for `lrt` and `wald` the
    /// scores uᵢ as estimates against 0 with unit standard errors and W as the likelihood-ratio
    /// statistic, so that [`crate::detect::Detector`] runs unchanged; for `threshold`, p̂ against
    /// the reference. `scratch` holds the transformed values; `None` when p̂ cannot be scored.
    pub fn evidence<'a>(
        &self,
        method: crate::detect::Method,
        domains: &[Domain],
        ev: WindowEvidence<'a>,
        scratch: &'a mut EvidenceScratch,
    ) -> Option<WindowEvidence<'a>> {
        let k = ev.estimate.len();
        // The scratch's buffers are refilled in place: this runs on every window.
        scratch.nominal.clear();
        if method == crate::detect::Method::Threshold {
            scratch
                .nominal
                .extend(self.parameters.values().map(|b| b.reference));
            return Some(WindowEvidence {
                nominal: &scratch.nominal,
                ..ev
            });
        }
        let score = self.score(domains, ev.estimate, ev.std)?;
        scratch.estimate.clear();
        scratch
            .estimate
            .extend(score.parameters.iter().map(|s| s.u));
        scratch.std.clear();
        scratch.std.resize(k, Some(1.0));
        scratch.nominal.resize(k, 0.0);
        Some(WindowEvidence {
            t: ev.t,
            estimate: &scratch.estimate,
            std: &scratch.std,
            nominal: &scratch.nominal,
            nll: Some((0.0, score.statistic / 2.0)),
            adequacy: ev.adequacy,
        })
    }

    /// The threshold of a named adequacy statistic at false-alarm rate `alpha` (upper tail),
    /// given that on data the model explains it is χ² with `dof` degrees of freedom: the learnt
    /// level's predictive quantile m̄·F⁻¹_{dof, n_eff·dof}(1 − α) (see [`Baseline::judge`]),
    /// never below the model's own χ²_dof(1 − α). `None` when the statistic was not learnt.
    pub fn adequacy_threshold(&self, name: &str, dof: f64, alpha: f64) -> Option<f64> {
        let level = self.adequacy.get(name)?;
        let own = ChiSquared::new(dof)
            .map(|c| c.inverse_cdf(1.0 - alpha))
            .unwrap_or(f64::INFINITY);
        let learnt = self
            .predictive(level, dof)
            .map_or(0.0, |(m, f)| m * f.inverse_cdf(1.0 - alpha));
        Some(own.max(learnt))
    }

    /// The learnt mean m̄ of a statistic and the predictive distribution of a fresh window's
    /// value over it, Q / m̄ ~ F(dof, n_eff·dof); `None` without a positive level.
    fn predictive(&self, level: &StatisticLevel, dof: f64) -> Option<(f64, FisherSnedecor)> {
        let n_eff = self.effective_windows.max(1.0);
        let f = FisherSnedecor::new(dof, n_eff * dof).ok()?;
        (level.mean > 0.0 && level.mean.is_finite()).then_some((level.mean, f))
    }

    /// Judges a window's adequacy tests against the learnt healthy levels: a mismatch already
    /// present while learning is this machine's normal.
    ///
    /// A statistic with `dof` degrees of freedom (χ²_dof where the model explains the data) is
    /// taken as a·χ²_dof on this machine, the scale a ≥ 0 being what the model does not explain;
    /// its learnt mean m̄ over n_eff effective windows estimates a·dof with n_eff·dof degrees of
    /// freedom, so a fresh window's Q / m̄ is F(dof, n_eff·dof) — a predictive test whose
    /// uncertainty about a shrinks with the learning period, like the parameters' t test. A test
    /// then rejects only where both the model's own χ² and the learnt level reject at the test's
    /// level (its p-value becomes the larger of the two), so a baseline never makes a test
    /// stricter than the model's own. The NIS test stays two-sided, whiteness upper-tailed.
    /// Statistics the baseline did not learn are left as they are.
    pub fn judge(&self, a: &mut crate::adequacy::Adequacy) {
        let alpha = a.alpha;
        a.each_mut(|name, test| {
            let Some((m, f)) = self
                .adequacy
                .get(name)
                .and_then(|level| self.predictive(level, test.dof as f64))
            else {
                return;
            };
            let x = test.statistic / m;
            let learnt = if name == "nis" {
                (2.0 * f.cdf(x).min(f.sf(x))).min(1.0)
            } else {
                f.sf(x)
            };
            test.p_value = test.p_value.max(learnt);
            test.rejects = test.p_value < alpha;
        });
    }
}

/// Buffers for [`Baseline::evidence`].
#[derive(Debug, Clone, Default)]
pub struct EvidenceScratch {
    estimate: Vec<f64>,
    std: Vec<Option<f64>>,
    nominal: Vec<f64>,
}

/// p in the unconstrained coordinate of `d`, with the variance of the standard error `s`
/// carried there; `None` outside the domain or for a non-finite or non-positive error.
fn z_and_var(d: &Domain, p: f64, s: f64) -> Option<(f64, f64)> {
    if !(d.contains(p) && s.is_finite() && s > 0.0) {
        return None;
    }
    let z = d.to_unconstrained(p);
    let slope = d.dp_dz(z).abs();
    let var = (s / slope).powi(2);
    (z.is_finite() && var.is_finite() && var > 0.0).then_some((z, var))
}

/// One learning window.
#[derive(Debug, Clone, PartialEq)]
struct Observation {
    seq: u64,
    t: f64,
    p: Vec<f64>,
    std: Vec<f64>,
    z: Vec<f64>,
    var: Vec<f64>,
}

/// Collects a stream's windows while it learns, then makes its [`Baseline`].
#[derive(Debug, Clone, PartialEq)]
pub struct Learner {
    names: Vec<String>,
    domains: Vec<Domain>,
    model: String,
    window: usize,
    seconds: f64,
    t_first: Option<f64>,
    windows: Vec<Observation>,
    statistics: IndexMap<String, Vec<f64>>,
}

impl Learner {
    /// A learner for `model`'s parameters, windows of `window` samples, learning for `seconds`
    /// (infinite: until [`Learner::finish`] is called).
    pub fn new(model: &Model, window: usize, seconds: f64) -> Learner {
        Learner {
            names: model
                .parameter_names()
                .iter()
                .map(|s| s.to_string())
                .collect(),
            domains: model.parameters.iter().map(|p| p.domain).collect(),
            model: model.name.clone(),
            window: window.max(1),
            seconds,
            t_first: None,
            windows: vec![],
            statistics: IndexMap::new(),
        }
    }

    /// Takes an accepted sample's time: the first one starts the learning period.
    pub fn sample(&mut self, t: f64) {
        self.t_first.get_or_insert(t);
    }

    /// The end of the learning period (the first sample's time + S), once a sample came.
    pub fn until(&self) -> Option<f64> {
        self.t_first.map(|t| t + self.seconds)
    }

    /// Takes a window: `seq` of its newest sample, its time, p̂ and standard errors. A window
    /// with a missing standard error or p̂ at its domain's edge is left out (returns false).
    pub fn window(&mut self, seq: u64, t: f64, p: &[f64], std: &[Option<f64>]) -> bool {
        let mut obs = Observation {
            seq,
            t,
            p: p.to_vec(),
            std: Vec::with_capacity(p.len()),
            z: Vec::with_capacity(p.len()),
            var: Vec::with_capacity(p.len()),
        };
        for ((d, &p), s) in self.domains.iter().zip(p).zip(std) {
            let Some(s) = *s else { return false };
            let Some((z, var)) = z_and_var(d, p, s) else {
                return false;
            };
            obs.std.push(s);
            obs.z.push(z);
            obs.var.push(var);
        }
        self.windows.push(obs);
        true
    }

    /// Takes a window's value of a named statistic (a model-adequacy statistic), whose healthy
    /// level the baseline then carries ([`Baseline::adequacy_threshold`]).
    pub fn statistic(&mut self, name: &str, value: f64) {
        if value.is_finite() {
            self.statistics
                .entry(name.to_string())
                .or_default()
                .push(value);
        }
    }

    /// Windows collected.
    pub fn windows(&self) -> usize {
        self.windows.len()
    }

    /// The effective number of the windows collected: the samples they cover over N, at most
    /// their number.
    pub fn effective_windows(&self) -> f64 {
        match (self.windows.first(), self.windows.last()) {
            (Some(a), Some(b)) => {
                let covered = (b.seq - a.seq) as f64 + self.window as f64;
                (covered / self.window as f64).min(self.windows.len() as f64)
            }
            _ => 0.0,
        }
    }

    /// Whether learning is over at a window ending at `t`: the period has passed and enough
    /// effective windows are in.
    pub fn done(&self, t: f64) -> bool {
        self.until().is_some_and(|end| t >= end)
            && self.effective_windows() >= MIN_EFFECTIVE_WINDOWS
    }

    /// The baseline of the windows collected, learnt with `settings`.
    pub fn finish(&self, settings: EstimatorSettings) -> Result<Baseline, BaselineError> {
        let n = self.windows.len();
        let n_eff = self.effective_windows();
        if n < 2 || n_eff < MIN_EFFECTIVE_WINDOWS {
            return Err(BaselineError::TooFewWindows {
                windows: n,
                effective: n_eff,
            });
        }
        let target = 1.0 - 1.0 / n_eff;
        let mut parameters = IndexMap::new();
        for (i, name) in self.names.iter().enumerate() {
            let z: Vec<f64> = self.windows.iter().map(|w| w.z[i]).collect();
            let var: Vec<f64> = self.windows.iter().map(|w| w.var[i]).collect();
            let z_ref = mean(&z);
            let d2: Vec<f64> = z.iter().map(|z| (z - z_ref).powi(2)).collect();
            let excess = solve_excess(&d2, &var, target);
            let p: Vec<f64> = self.windows.iter().map(|w| w.p[i]).collect();
            let s2: Vec<f64> = self.windows.iter().map(|w| w.std[i].powi(2)).collect();
            let p_mean = mean(&p);
            let spread =
                (p.iter().map(|v| (v - p_mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
            parameters.insert(
                name.clone(),
                ParameterBaseline {
                    reference: self.domains[i].from_unconstrained(z_ref),
                    spread,
                    fit_std: mean(&s2).sqrt(),
                    z_reference: z_ref,
                    z_fit_var: mean(&var),
                    z_excess_var: excess,
                },
            );
        }
        let mut b = Baseline {
            model: self.model.clone(),
            stream: None,
            parameters,
            statistic: StatisticLevel {
                mean: 0.0,
                sd: 0.0,
                max: 0.0,
                windows: 0,
            },
            learning: LearningPeriod {
                t_start: self.t_first.unwrap_or(self.windows[0].t),
                t_end: self.windows[n - 1].t,
                seconds: self.seconds,
            },
            windows: n,
            effective_windows: n_eff,
            settings,
            adequacy: IndexMap::new(),
        };
        let w: Vec<f64> = self
            .windows
            .iter()
            .filter_map(|o| {
                let std: Vec<Option<f64>> = o.std.iter().map(|&s| Some(s)).collect();
                b.score(&self.domains, &o.p, &std).map(|s| s.statistic)
            })
            .collect();
        b.statistic = level(&w, n_eff);
        b.adequacy = self
            .statistics
            .iter()
            .map(|(k, v)| (k.clone(), level(v, n_eff)))
            .collect();
        Ok(b)
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The level of `v`, its variance corrected for n_eff.
fn level(v: &[f64], n_eff: f64) -> StatisticLevel {
    let m = mean(v);
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64;
    let shrink = (1.0 - 1.0 / n_eff).max(1e-3);
    StatisticLevel {
        mean: m,
        sd: (var / shrink).sqrt(),
        max: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        windows: v.len(),
    }
}

/// The e ≥ 0 with mean(d2 / (var + e)) = target (0 when the spread is already explained).
fn solve_excess(d2: &[f64], var: &[f64], target: f64) -> f64 {
    let f = |e: f64| {
        d2.iter().zip(var).map(|(d, v)| d / (v + e)).sum::<f64>() / d2.len() as f64 - target
    };
    if f(0.0) <= 0.0 {
        return 0.0;
    }
    let mut hi = mean(d2).max(f64::MIN_POSITIVE);
    while f(hi) > 0.0 {
        hi *= 4.0;
    }
    let mut lo = 0.0;
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if f(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-14 * hi {
            break;
        }
    }
    hi
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testdata::robot;

    /// A deterministic N(0, 1) sequence (Box–Muller over a linear congruential generator).
    fn gaussians(seed: u64, n: usize) -> Vec<f64> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                let (a, b) = (next(), next());
                (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
            })
            .collect()
    }

    #[test]
    fn choices_parse_and_print() {
        assert_eq!("nominal".parse(), Ok(BaselineChoice::Nominal));
        assert_eq!("learn".parse(), Ok(BaselineChoice::Learn));
        assert_eq!(
            "b/robot.json".parse(),
            Ok(BaselineChoice::File("b/robot.json".into()))
        );
        assert!("".parse::<BaselineChoice>().is_err());
        let j = serde_json::to_string(&BaselineChoice::Learn).unwrap();
        assert_eq!(j, "\"learn\"");
        let back: BaselineChoice = serde_json::from_str("\"x.json\"").unwrap();
        assert_eq!(back, BaselineChoice::File("x.json".into()));
    }

    #[test]
    fn the_normal_score_is_the_t_quantile_mapped_to_the_normal() {
        // Infinite df: the identity.
        for t in [-3.0, -0.5, 0.0, 1.0, 4.0] {
            assert!((normal_score(t, f64::INFINITY) - t).abs() < 1e-9, "{t}");
        }
        // t₅(0.975) = 2.5706: its normal score is z(0.975) = 1.95996.
        assert!((normal_score(2.570_582, 5.0) - 1.959_964).abs() < 1e-5);
        assert!((normal_score(-2.570_582, 5.0) + 1.959_964).abs() < 1e-5);
        // Far tails stay finite and keep their sign.
        assert!(normal_score(1e6, 3.0) > 8.0 && normal_score(-1e6, 3.0) < -8.0);
    }

    #[test]
    fn the_excess_solves_its_equation() {
        let d2 = [4.0, 1.0, 0.25, 9.0];
        let var = [1.0, 0.5, 0.1, 2.0];
        let e = solve_excess(&d2, &var, 0.75);
        let lhs: f64 = d2.iter().zip(&var).map(|(d, v)| d / (v + e)).sum::<f64>() / 4.0;
        assert!((lhs - 0.75).abs() < 1e-9, "{e} {lhs}");
        // Explained spread: no excess.
        assert_eq!(solve_excess(&[0.1, 0.2], &[1.0, 1.0], 0.5), 0.0);
    }

    /// Windows of a synthetic stream: p̂ = truth + fit error (sd s) + a model-error term (sd x)
    /// that is shared by `block` consecutive windows (an autocorrelated excess).
    fn learner_with(s: f64, x: f64, block: usize, n: usize, seed: u64) -> Learner {
        let model = robot();
        let mut l = Learner::new(&model, block, 1e9);
        let g = gaussians(seed, 2 * n);
        let excess = gaussians(seed + 1000, n / block + 2);
        l.sample(0.0);
        for k in 0..n {
            // θ in z: logit(θ/10); σ in z: log σ.
            let z_theta = (0.1f64 / 0.9).ln() + s * g[2 * k] + x * excess[k / block];
            let z_sigma = s * g[2 * k + 1];
            let theta = 10.0 / (1.0 + (-z_theta).exp());
            let sigma = z_sigma.exp();
            let std = [
                Some(s * Domain::Interval(0.0, 10.0).dp_dz(z_theta)),
                Some(s * sigma),
            ];
            assert!(l.window(k as u64, k as f64 * 0.1, &[theta, sigma], &std));
        }
        l
    }

    #[test]
    fn a_spread_the_fits_explain_learns_no_excess() {
        // Independent windows (block 1): the fits' own errors explain everything.
        let l = learner_with(0.01, 0.0, 1, 4000, 7);
        let b = l.finish(EstimatorSettings::default()).unwrap();
        let th = &b.parameters["theta"];
        assert!(th.z_excess_var < 0.05 * th.z_fit_var, "{th:?}");
        assert!((th.reference - 1.0).abs() < 1e-3, "{th:?}");
        assert!((b.effective_windows - 4000.0).abs() < 1e-9);
        // W is χ²₂ in-sample: mean ≈ 2.
        assert!((b.statistic.mean - 2.0).abs() < 0.15, "{:?}", b.statistic);
    }

    #[test]
    fn an_excess_is_learnt_and_the_effective_windows_follow_the_overlap() {
        // Fit error 0.01, excess 0.05 shared by 10 consecutive windows (N = 10).
        let l = learner_with(0.01, 0.05, 10, 2000, 3);
        assert!((l.effective_windows() - 200.9).abs() < 1e-9);
        let b = l.finish(EstimatorSettings::default()).unwrap();
        let th = &b.parameters["theta"];
        let learnt = th.z_excess_var.sqrt();
        assert!((learnt - 0.05).abs() < 0.01, "excess sd {learnt}");
        assert!(b.parameters["sigma"].z_excess_var < 1e-5);
    }

    #[test]
    fn the_scores_hold_their_false_alarm_rate_on_data_like_the_learning_period() {
        // 60 learning periods of 80 windows (N = 10: 8.9 effective) with an excess 3× the fits'
        // own error, each tested on 2000 fresh windows at α = 1e-2. The predictive rule fires on
        // 0.43 % of them (at most α: the Welch degrees of freedom count the reference's own
        // uncertainty as learnt, which errs on the safe side); the plug-in rule (the learnt
        // variance taken as exact, χ²₂) on 1.8 %, about twice α.
        let model = robot();
        let domains: Vec<Domain> = model.parameters.iter().map(|p| p.domain).collect();
        let crit = ChiSquared::new(2.0).unwrap().inverse_cdf(0.99);
        let (mut fired, mut plug_in, mut total) = (0usize, 0usize, 0usize);
        for seed in 0..60 {
            let l = learner_with(0.01, 0.03, 10, 80, 100 + seed);
            let b = l.finish(EstimatorSettings::default()).unwrap();
            let fresh = learner_with(0.01, 0.03, 10, 2000, 5000 + seed);
            for o in &fresh.windows {
                let std: Vec<Option<f64>> = o.std.iter().map(|&s| Some(s)).collect();
                let s = b.score(&domains, &o.p, &std).unwrap();
                fired += (s.statistic > crit) as usize;
                let w: f64 = b
                    .parameters
                    .values()
                    .zip(o.z.iter().zip(&o.var))
                    .map(|(p, (z, v))| (z - p.z_reference).powi(2) / (v + p.z_excess_var))
                    .sum();
                plug_in += (w > crit) as usize;
                total += 1;
            }
        }
        let rate = fired as f64 / total as f64;
        let plug_in = plug_in as f64 / total as f64;
        eprintln!("false-alarm rate at α = 1e-2: predictive {rate}, plug-in {plug_in}");
        assert!((0.002..=0.01).contains(&rate), "predictive {rate}");
        assert!(plug_in > 0.015, "plug-in {plug_in}");
    }

    #[test]
    fn a_deviation_scores_far_out_and_evidence_drives_the_detector() {
        let l = learner_with(0.01, 0.0, 1, 400, 11);
        let b = l.finish(EstimatorSettings::default()).unwrap();
        let model = robot();
        let domains: Vec<Domain> = model.parameters.iter().map(|p| p.domain).collect();
        let std = [Some(0.01), Some(0.01)];
        let s = b.score(&domains, &[0.5, 1.0], &std).unwrap();
        assert!(
            s.parameters[0].u < -20.0 && s.parameters[1].u.abs() < 4.0,
            "{s:?}"
        );
        let nominal = model.nominal();
        let ev = WindowEvidence {
            t: 1.0,
            estimate: &[0.5, 1.0],
            std: &std,
            nominal: &nominal,
            nll: None,
            adequacy: None,
        };
        let mut scratch = EvidenceScratch::default();
        let e = b
            .evidence(crate::detect::Method::Lrt, &domains, ev, &mut scratch)
            .unwrap();
        let mut det = crate::detect::Detector::new(Default::default(), 2, 10);
        let st = det.observe(e);
        assert!(st.active && st.deviating == vec![true, false], "{st:?}");
        // Threshold: the reference replaces nominal.
        let e = b
            .evidence(crate::detect::Method::Threshold, &domains, ev, &mut scratch)
            .unwrap();
        assert_eq!(e.nominal, b.reference().as_slice());
    }

    #[test]
    fn adequacy_levels_set_their_thresholds() {
        let mut l = learner_with(0.01, 0.0, 1, 100, 5);
        // A NIS-like statistic with 20 dof whose healthy level is twice the model's (mismatch
        // present while learning): mean 40.
        let g = gaussians(77, 100);
        for x in &g {
            l.statistic("nis", 40.0 + 2.0 * 40f64.sqrt() * x);
        }
        let b = l.finish(EstimatorSettings::default()).unwrap();
        let m = b.adequacy["nis"].mean;
        let own = ChiSquared::new(20.0).unwrap().inverse_cdf(1.0 - 1e-3);
        let th = b.adequacy_threshold("nis", 20.0, 1e-3).unwrap();
        // m̄ · F⁻¹_{20, 100·20}(0.999), near 2·χ²₂₀(0.999) = 90.6 with 100 effective windows.
        let f = FisherSnedecor::new(20.0, 2000.0).unwrap();
        assert!(
            (th - m * f.inverse_cdf(1.0 - 1e-3)).abs() < 1e-9 * th,
            "{th}"
        );
        assert!((th / (2.0 * own) - 1.0).abs() < 0.1, "{th} vs {own}");
        assert!(b.adequacy_threshold("other", 20.0, 1e-3).is_none());
        // A level below the model's own: the model's threshold.
        let mut l = learner_with(0.01, 0.0, 1, 100, 5);
        for x in &g {
            l.statistic("nis", 15.0 + 0.5 * x);
        }
        let b = l.finish(EstimatorSettings::default()).unwrap();
        assert_eq!(b.adequacy_threshold("nis", 20.0, 1e-3), Some(own));
    }

    /// χ²_dof draws scaled by `scale`, from `gaussians`.
    fn chi2_draws(seed: u64, n: usize, dof: usize, scale: f64) -> Vec<f64> {
        let g = gaussians(seed, n * dof);
        g.chunks(dof)
            .map(|c| scale * c.iter().map(|v| v * v).sum::<f64>())
            .collect()
    }

    #[test]
    fn judged_adequacy_holds_its_level_on_data_like_the_learning_periods() {
        // A whiteness statistic (2 lags) three times the model's level on this machine, learnt
        // from 8 independent windows (case b's 8 s at N = 10); fresh windows judged against each
        // learnt baseline reject at about α, the model's own test on nearly all of them.
        let alpha = 0.01;
        let (periods, fresh) = (400, 500);
        let (mut rejected, mut own_rejected) = (0usize, 0usize);
        for p in 0..periods as u64 {
            let mut l = learner_with(0.01, 0.0, 1, 8, 100 + p);
            for q in chi2_draws(5000 + p, 8, 2, 3.0) {
                l.statistic("ljung_box.0", q);
            }
            let b = l.finish(EstimatorSettings::default()).unwrap();
            assert!((b.effective_windows - 8.0).abs() < 1e-9);
            for q in chi2_draws(90_000 + p, fresh, 2, 3.0) {
                let test = crate::adequacy::TestResult {
                    statistic: q,
                    dof: 2,
                    p_value: crate::adequacy::chi2_sf(q, 2),
                    rejects: crate::adequacy::chi2_sf(q, 2) < alpha,
                };
                own_rejected += test.rejects as usize;
                let mut a = crate::adequacy::Adequacy {
                    alpha,
                    nis: crate::adequacy::TestResult {
                        statistic: 20.0,
                        dof: 20,
                        p_value: 1.0,
                        rejects: false,
                    },
                    whiteness: vec![test],
                    adequate: !test.rejects,
                };
                b.judge(&mut a);
                rejected += !a.adequate as usize;
            }
        }
        let n = (periods * fresh) as f64;
        let rate = rejected as f64 / n;
        // 3·χ²₂ against χ²₂ at α = 1 %: the model's own test rejects 21 % (e^{−9.21/6}).
        let own_rate = own_rejected as f64 / n;
        assert!((own_rate - 0.215).abs() < 0.01, "{own_rate}");
        assert!(rate > 0.5 * alpha && rate < 1.3 * alpha, "{rate}");
    }

    #[test]
    fn too_few_windows_are_refused_and_mismatches_named() {
        let l = learner_with(0.01, 0.0, 30, 20, 1);
        assert!(matches!(
            l.finish(EstimatorSettings::default()),
            Err(BaselineError::TooFewWindows { .. })
        ));
        assert!(!l.done(1e12));
        let l = learner_with(0.01, 0.0, 10, 100, 1);
        let mut b = l
            .finish(EstimatorSettings {
                window: Some(10),
                ..Default::default()
            })
            .unwrap();
        let model = robot();
        assert!(b.check(&model, 10).is_ok());
        let e = b.check(&model, 30).unwrap_err().to_string();
        assert!(e.contains("window 10"), "{e}");
        b.model = "other".into();
        assert!(b
            .check(&model, 10)
            .unwrap_err()
            .to_string()
            .contains("other"));
        // The file round-trips.
        let text = serde_json::to_string(&b).unwrap();
        assert_eq!(serde_json::from_str::<Baseline>(&text).unwrap(), b);
    }
}
