//! Isolation by change point: which parameters changed, and when.
//!
//! When the decision holds a fault, the window is tested against the hypotheses "the parameters
//! J changed at τ inside the window", for every single parameter J = {i} and every pair
//! J = {i, j}, with τ over the window's sample times: the hypothesis (J, j) says that the
//! parameters of J took new values between t_{j−1} and t_j, so the filter's prediction from
//! t_{j−1} to t_j and everything after it run with the new values; its onset is τ = t_{j−1}.
//!
//! **The split fit.** Hypothesis (J, j) has the window's parameters *before* the change up to
//! sample j − 1 and, from the prediction to t_j on, the values *after* it: p_J fitted, the others
//! unchanged. One value pass of the whole filter span (lead-in and window) at the before point
//! gives, for every j at once, the NLL of the window's samples before j and the filtered state at
//! j − 1; the part after the change is [`WindowLikelihood::nll_grad_of`] (the sensitivities of
//! p_J alone) over the samples [j, end) from the prior "filtered at j − 1, predicted from
//! t_{j−1}", minimised over p_J by Fisher
//! scoring in the unconstrained coordinates of the parameters' domains (the Fisher information
//! of that sub-span is the Gauss–Newton matrix of the NLL; for a parameter of the means alone it
//! is exactly the Hessian). Each (J, j) starts from the solution at j − 1 (the first j from the
//! current estimate p̂) and takes one or two passes: once the predicted decrease ½ gᵀ I⁻¹ g is
//! below 0.05 the quadratic model's minimum is taken without another pass.
//!
//! **Deviation from a full split fit.** The before values are not refitted per hypothesis:
//! they are an independent pre-change estimate, the estimator's p̂ of the window that ended where
//! this window begins (N samples earlier), which sees none of a change inside this window. A
//! full split fit would also free the before values of J and the unchanged parameters on both
//! sides; this search fixes both at the pre-change estimate, so the compared hypotheses differ
//! only in which parameters the samples after τ may move, and a search costs one filter pass
//! over the span plus a few passes over sub-spans per hypothesis and onset, not a fit of 2|J| + 1
//! coordinates per onset.
//!
//! **The rule comparing hypotheses** (likelihood-ratio statistics 2·ΔNLL, each hypothesis at
//! its best onset; α = `alpha_name`): the preferred hypothesis is the best pair when it beats the
//! best single parameter by χ²₁(1 − α/10) — the second-stage LR test at `alpha_name`, with a
//! Bonferroni factor for the (about ten) searches one fault may take — else the best single
//! parameter. It is *decisive* when it also beats "no change in the window" by χ²₁(1 − α/10) and
//! every other hypothesis of its size by χ²₁(1 − α²) (15.1 at α = 0.01: hypotheses of one size
//! are not nested, and a burst of process noise over a few samples can look like a step of an
//! input gain, so one parameter is named over another only on strong evidence). Until a search
//! is decisive nothing is named; the fault stays active meanwhile.
//!
//! **Onset interval.** The profile likelihood over τ of a hypothesis: the onsets whose NLL is
//! within ½ χ²₁(level) of its best (level 0.95 by default), from the earliest to the latest.
//!
//! **Across windows** ([`Isolator`]): the search runs on the window that raises the fault; then,
//! while the onset is inside the window, again on every alarm window while undecided, and once
//! decided whenever the samples after the onset have grown by half since the last search (after
//! 2, 3, 5, 8, 12, 18, 27 samples: a handful of searches per fault). A later search of the same
//! change tries only the onsets of the last one's intervals and three samples either side,
//! warm-started from its after values. A decisive result replaces the named set, an undecided one
//! keeps it. An onset whose interval reaches the window's start (the change may be at or before
//! it) is searched again on every window, up to N. When the onset leaves the window the named
//! set is kept (the last search's preferred hypothesis, if none was decisive); once it has left
//! the filter span too, each alarm window is tested against that window's estimate, and a
//! likelihood ratio above χ²_k(1 − `alpha`) — a new change — starts a new search, whose decisive
//! result replaces the named set.

use nalgebra::{DMatrix, DVector};
use statrs::distribution::{ChiSquared, ContinuousCDF, Normal};

use crate::filter::FilterError;
use crate::likelihood::{Observed, Span, Trace, WindowLikelihood, WindowPrior};
use crate::model::{Domain, Model};

/// Settings of the change-point search and of its decision rule.
#[derive(Debug, Clone, PartialEq)]
pub struct IsolateConfig {
    /// The naming rate α (the decision's `alpha_name`): a pair is named over a single parameter
    /// when their likelihood-ratio statistic exceeds χ²₁(1 − α/10), and a single parameter over
    /// every other single when theirs exceeds χ²₁(1 − α²).
    pub alpha: f64,
    /// The detection rate of the decision (its `alpha`): once a fault has settled, a window
    /// whose p̂ differs from the settled estimate by more than χ²_k(1 − alpha) in likelihood
    /// ratio starts a new search.
    pub alpha_reopen: f64,
    /// Coverage of the onset's profile-likelihood interval.
    pub interval_level: f64,
    /// Filter passes per hypothesis and onset (Fisher-scoring steps with their backtracking).
    pub max_passes: usize,
    /// Fisher scoring stops when the predicted decrease ½ gᵀ I⁻¹ g is below this (NLL units),
    /// taking the quadratic model's step and minimum.
    pub tol: f64,
    /// Between two searches of a decided fault, the samples after the onset grow by this factor.
    pub growth: f64,
    /// A later search of the same change tries the onsets of the last one's intervals and this
    /// many samples either side.
    pub widen: usize,
}

impl Default for IsolateConfig {
    fn default() -> Self {
        IsolateConfig {
            alpha: 0.01,
            alpha_reopen: 1e-3,
            interval_level: 0.95,
            max_passes: 6,
            tol: 0.05,
            growth: 1.5,
            widen: 3,
        }
    }
}

impl IsolateConfig {
    /// The search settings of a decision with naming rate `alpha_name` and detection rate
    /// `alpha`.
    pub fn new(alpha_name: f64, alpha: f64) -> Self {
        IsolateConfig {
            alpha: alpha_name,
            alpha_reopen: alpha,
            ..IsolateConfig::default()
        }
    }

    /// The likelihood-ratio statistic by which a pair must beat the best single parameter (and
    /// a named hypothesis "no change"): χ²₁(1 − α/10), the second-stage test at `alpha_name`
    /// with a Bonferroni factor for the (about ten) searches of one fault.
    pub fn pair_critical(&self) -> f64 {
        chi2(1, 1.0 - self.alpha.clamp(1e-15, 0.5) / 10.0)
    }

    /// The likelihood-ratio statistic by which the best hypothesis must beat every other one of
    /// the same size to be decisive: χ²₁(1 − α²).
    pub fn separation_critical(&self) -> f64 {
        let a = self.alpha.clamp(1e-7, 0.5);
        chi2(1, 1.0 - a * a)
    }
}

/// The χ²_k quantile at `q`.
fn chi2(k: usize, q: f64) -> f64 {
    ChiSquared::new(k as f64)
        .map(|c| c.inverse_cdf(q))
        .unwrap_or(f64::INFINITY)
}

/// One hypothesis "the parameters `changed` changed at `onset`", at its best onset.
#[derive(Debug, Clone, PartialEq)]
pub struct Hypothesis {
    /// Indices of the parameters that change (one or two), ascending.
    pub changed: Vec<usize>,
    /// Index in the filter span of the first sample after the change (its prediction from
    /// the sample before it already runs with the new values).
    pub onset_index: usize,
    /// The onset τ̂ = t_{j−1}: the change happened after this sample time (and at or before the
    /// next one).
    pub onset: f64,
    /// Whether the onset interval reaches the first candidate onset: the change may have
    /// happened at or before the window's start (the search cannot place it there or earlier).
    pub censored: bool,
    /// The profile-likelihood interval of the onset, [earliest, latest] sample time.
    pub interval: [f64; 2],
    /// The parameters after the change: the before point with the changed ones refitted.
    pub after: Vec<f64>,
    /// The window NLL of the split fit.
    pub nll: f64,
    /// The window NLL at each candidate onset, from [`Search::first_onset_index`] on.
    pub profile: Vec<f64>,
}

/// The result of one change-point search over one window.
#[derive(Debug, Clone, PartialEq)]
pub struct Search {
    /// The parameters before the change (the pre-change estimate the search was given).
    pub before: Vec<f64>,
    /// The window NLL at the before point throughout (no change in the window); also its score.
    pub nll_unchanged: f64,
    /// Index in the filter span of the first candidate onset's first sample after the change
    /// (where the hypotheses' profiles start).
    pub first_onset_index: usize,
    /// One per tested set of parameters (singles in parameter order, then pairs), each at its
    /// best onset.
    pub hypotheses: Vec<Hypothesis>,
    /// Index into `hypotheses` of the hypothesis the rule prefers: the best pair when it beats
    /// the best single parameter by [`IsolateConfig::pair_critical`], else the best single.
    pub best: usize,
    /// Whether the preferred hypothesis is decisive: it beats "no change" by
    /// [`IsolateConfig::pair_critical`] and every other hypothesis of its size by
    /// [`IsolateConfig::separation_critical`] (likelihood-ratio statistics 2·ΔNLL).
    pub decided: bool,
    /// The best hypothesis's standardised innovations over the window's samples (window
    /// samples × outputs, sample-major): the before point up to its onset, its after values
    /// from there.
    pub standardised: Vec<f64>,
    /// Filter passes the search took (all lengths).
    pub passes: u64,
    /// Wall time of the search, microseconds.
    pub micros: u64,
}

impl Search {
    /// The best change hypothesis.
    pub fn best(&self) -> &Hypothesis {
        &self.hypotheses[self.best]
    }
}

/// Why a search could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IsolateError {
    /// The window has fewer than two samples, or no candidate onset.
    #[error("the window has no candidate onset (span of {len} samples, window from {nll_from})")]
    NoOnset {
        /// Samples in the span.
        len: usize,
        /// First window sample.
        nll_from: usize,
    },
    /// The filter failed at the before point.
    #[error("filter at the before point {p:?}: {source}")]
    Before {
        /// The before point.
        p: Vec<f64>,
        /// What the filter reported.
        source: FilterError,
    },
    /// The model has no exact gradient (its A depends on a parameter, or it lacks symbolic
    /// derivatives).
    #[error("the change-point search needs the model's exact gradient")]
    NoExactGradient,
}

/// Scratch storage of the search, reused between windows.
#[derive(Debug, Clone, Default)]
pub struct Workspace {
    trace: Trace,
    cum: Vec<f64>,
    grad: Vec<f64>,
    info: DMatrix<f64>,
    p: Vec<f64>,
}

/// The parameter sets tested for a model of `k` parameters: every single, then every pair.
pub fn parameter_sets(k: usize) -> Vec<Vec<usize>> {
    let mut sets: Vec<Vec<usize>> = (0..k).map(|i| vec![i]).collect();
    for i in 0..k {
        for j in i + 1..k {
            sets.push(vec![i, j]);
        }
    }
    sets
}

/// The split at span index `j`: the after part's samples [j, end) and its prior, the filtered
/// state at j − 1 of the pass at the before point, predicted from t_{j−1}.
fn after_part<'a>(
    span: Span<'a>,
    trace: &Trace,
    j: usize,
    m: usize,
    r: usize,
) -> (Span<'a>, WindowPrior) {
    let sub = Span {
        t: &span.t[j..],
        u: &span.u[j * m..],
        y: &span.y[j * r..],
        nll_from: 0,
    };
    let prior = WindowPrior {
        state: trace.filtered[j - 1].clone(),
        predict_from: Some((
            span.t[j - 1],
            DVector::from_column_slice(&span.u[(j - 1) * m..j * m]),
        )),
    };
    (sub, prior)
}

/// The NLL of the after part at `p` with `changed` replaced by the unconstrained `z`, and its
/// gradient and Fisher information in those coordinates (|J| entries, |J|×|J|).
#[allow(clippy::too_many_arguments)]
pub fn after_nll_z(
    model: &Model,
    lik: &mut WindowLikelihood,
    prior: &WindowPrior,
    sub: Span<'_>,
    p: &mut [f64],
    changed: &[usize],
    z: &[f64],
    ws_grad: &mut Vec<f64>,
    ws_info: &mut DMatrix<f64>,
) -> Result<(f64, Vec<f64>, DMatrix<f64>), FilterError> {
    let domains: Vec<Domain> = changed
        .iter()
        .map(|&i| model.parameters[i].domain)
        .collect();
    for ((&i, d), &zi) in changed.iter().zip(&domains).zip(z) {
        p[i] = d.from_unconstrained(zi);
    }
    let jn = changed.len();
    ws_grad.resize(jn, 0.0);
    let f = lik.nll_grad_of(model, p, Some(changed), prior, sub, ws_grad, Some(ws_info))?;
    let dpdz: Vec<f64> = domains.iter().zip(z).map(|(d, &zi)| d.dp_dz(zi)).collect();
    let g: Vec<f64> = (0..jn).map(|a| ws_grad[a] * dpdz[a]).collect();
    let info = DMatrix::from_fn(jn, jn, |a, b| ws_info[(a, b)] * dpdz[a] * dpdz[b]);
    Ok((f, g, info))
}

/// Minimises the after part's NLL over the parameters `changed` (unconstrained coordinates `z`,
/// updated in place to the solution) by Fisher scoring; returns the NLL there and the passes
/// taken. An after part the filter cannot run at any tried point scores +∞.
#[allow(clippy::too_many_arguments)]
fn fit_after(
    model: &Model,
    lik: &mut WindowLikelihood,
    prior: &WindowPrior,
    sub: Span<'_>,
    p: &mut [f64],
    changed: &[usize],
    z: &mut [f64],
    cfg: &IsolateConfig,
    grad: &mut Vec<f64>,
    info: &mut DMatrix<f64>,
) -> (f64, u64) {
    let jn = changed.len();
    let mut best: Option<(f64, Vec<f64>)> = None;
    let mut passes = 0;
    let mut cur = z.to_vec();
    for _ in 0..cfg.max_passes.max(1) {
        passes += 1;
        let eval = after_nll_z(model, lik, prior, sub, p, changed, &cur, grad, info);
        let (f, g, fz) = match eval {
            Ok(v) if v.0.is_finite() => v,
            _ => match &best {
                // Back off halfway towards the best point so far.
                Some((_, zb)) => {
                    cur.iter_mut()
                        .zip(zb)
                        .for_each(|(c, b)| *c = 0.5 * (*c + b));
                    continue;
                }
                None => return (f64::INFINITY, passes),
            },
        };
        if let Some((fb, zb)) = &best {
            if f > *fb + 1e-9 {
                cur.iter_mut()
                    .zip(zb)
                    .for_each(|(c, b)| *c = 0.5 * (*c + b));
                continue;
            }
        }
        best = Some((f, cur.clone()));
        // Fisher-scoring step Δ = −I⁻¹ g, with its predicted decrease ½ gᵀ I⁻¹ g.
        let step = match fz.clone().cholesky() {
            Some(ch) => {
                let gv = DVector::from_column_slice(&g);
                -ch.solve(&gv)
            }
            None => DVector::from_iterator(jn, g.iter().map(|gi| -gi.signum() * 0.1)),
        };
        let decrease = -0.5 * step.iter().zip(&g).map(|(s, gi)| s * gi).sum::<f64>();
        if decrease.abs() < cfg.tol {
            // Close enough for the quadratic model: take its step and its minimum without
            // another pass.
            for (c, s) in cur.iter_mut().zip(step.iter()) {
                *c += s;
            }
            z.copy_from_slice(&cur);
            return (f - decrease.abs(), passes);
        }
        for (c, s) in cur.iter_mut().zip(step.iter()) {
            *c += s.clamp(-2.0, 2.0);
        }
    }
    match best {
        Some((f, zb)) => {
            z.copy_from_slice(&zb);
            (f, passes)
        }
        None => (f64::INFINITY, passes),
    }
}

/// Where a search looks and starts.
#[derive(Debug, Clone, Copy, Default)]
pub struct Restart<'a> {
    /// Only onsets τ in [lo, hi] (sample times); `None`: every candidate of the window.
    pub onsets: Option<[f64; 2]>,
    /// A previous search whose hypotheses' after values start this one's (else `start`).
    pub warm: Option<&'a Search>,
}

/// Searches the window for the best change-point hypothesis.
///
/// `prior` and `span` are the window fit's (lead-in and window, `span.nll_from` the first window
/// sample); `before` the parameters before the change (a pre-change estimate); `start` where the
/// after values start (the window's p̂). Candidate onsets: every sample of the window (from the
/// first window sample, or the second sample of the span when there is no lead-in) to the
/// newest, the first meaning "at or before the window's start"; `restart` narrows them and
/// warm-starts the after values.
#[allow(clippy::too_many_arguments)]
pub fn search(
    model: &Model,
    lik: &mut WindowLikelihood,
    prior: &WindowPrior,
    span: Span<'_>,
    before: &[f64],
    start: &[f64],
    restart: Restart<'_>,
    cfg: &IsolateConfig,
    ws: &mut Workspace,
) -> Result<Search, IsolateError> {
    let started = std::time::Instant::now();
    if !WindowLikelihood::has_exact_gradient(model) {
        return Err(IsolateError::NoExactGradient);
    }
    let (n, m, r, k) = (span.len(), model.m(), model.r(), model.n_params());
    let j0 = span.nll_from.max(1);
    if j0 >= n {
        return Err(IsolateError::NoOnset {
            len: n,
            nll_from: span.nll_from,
        });
    }
    // The before point over the whole span: each window sample's NLL term and the filtered
    // states.
    ws.cum.clear();
    ws.cum.resize(n + 1, 0.0);
    {
        let cum = &mut ws.cum;
        let mut observe = |o: &Observed<'_>| {
            if o.in_nll {
                cum[o.sample + 1] = o.nll;
            }
        };
        lik.nll_observed(
            model,
            before,
            prior,
            span,
            Some(&mut ws.trace),
            &mut observe,
        )
        .map_err(|source| IsolateError::Before {
            p: before.to_vec(),
            source,
        })?;
    }
    for s in 0..n {
        ws.cum[s + 1] += ws.cum[s];
    }
    let nll_unchanged = ws.cum[n];
    let mut passes = 1u64;

    let sets = parameter_sets(k);
    let domains: Vec<Domain> = model.parameters.iter().map(|p| p.domain).collect();
    let mut zs: Vec<Vec<f64>> = sets
        .iter()
        .map(|set| {
            let from = restart
                .warm
                .and_then(|w| w.hypotheses.iter().find(|h| &h.changed == set))
                .filter(|h| h.after.len() == k)
                .map_or(start, |h| h.after.as_slice());
            set.iter()
                .map(|&i| domains[i].to_unconstrained(from[i]))
                .collect()
        })
        .collect();
    // Candidate onsets j (τ = t_{j−1}) within the range asked for.
    let (mut first, mut last) = (j0, n);
    if let Some([lo, hi]) = restart.onsets {
        first = (j0..n).find(|&j| span.t[j - 1] >= lo - 1e-9).unwrap_or(j0);
        last = (first..n)
            .find(|&j| span.t[j - 1] > hi + 1e-9)
            .unwrap_or(n)
            .max(first + 1);
    }
    let mut profiles: Vec<Vec<f64>> = vec![Vec::with_capacity(last - first); sets.len()];
    // A set whose fits all fail (NaN or infinite at every onset) keeps the before point as its
    // after values: its hypothesis then has an infinite NLL and is never preferred, and a warm
    // restart from it has values for every parameter (an empty one panicked in a daemon, for
    // every window of that stream).
    let mut bests: Vec<(f64, usize, Vec<f64>)> =
        vec![(f64::INFINITY, first, before.to_vec()); sets.len()];
    for j in first..last {
        let (sub, prior_j) = after_part(span, &ws.trace, j, m, r);
        for (h, set) in sets.iter().enumerate() {
            ws.p.clear();
            ws.p.extend_from_slice(before);
            let (f, used) = fit_after(
                model,
                lik,
                &prior_j,
                sub,
                &mut ws.p,
                set,
                &mut zs[h],
                cfg,
                &mut ws.grad,
                &mut ws.info,
            );
            passes += used;
            let total = ws.cum[j] + f;
            profiles[h].push(total);
            if total < bests[h].0 {
                let after: Vec<f64> = (0..k)
                    .map(|i| match set.iter().position(|&c| c == i) {
                        Some(a) => domains[i].from_unconstrained(zs[h][a]),
                        None => before[i],
                    })
                    .collect();
                bests[h] = (total, j, after);
            }
        }
    }

    let half_level = 0.5 * chi2(1, cfg.interval_level);
    let hypotheses: Vec<Hypothesis> = sets
        .into_iter()
        .zip(profiles)
        .zip(bests)
        .map(|((changed, profile), (nll, j, after))| {
            let within: Vec<usize> = profile
                .iter()
                .enumerate()
                .filter(|(_, v)| **v - nll <= half_level)
                .map(|(i, _)| i + first)
                .collect();
            let lo = within.first().copied().unwrap_or(j);
            let hi = within.last().copied().unwrap_or(j);
            Hypothesis {
                onset_index: j,
                onset: span.t[j - 1],
                censored: lo == j0,
                interval: [span.t[lo - 1], span.t[hi - 1]],
                after,
                nll,
                profile,
                changed,
            }
        })
        .collect();
    let (best, decided) = prefer(&hypotheses, nll_unchanged, cfg);
    let mut out = Search {
        before: before.to_vec(),
        nll_unchanged,
        first_onset_index: first,
        hypotheses,
        best,
        decided,
        standardised: vec![],
        passes,
        micros: 0,
    };
    if let Ok(e) = split_standardised(model, lik, prior, span, before, out.best(), ws) {
        out.standardised = e;
        out.passes += 2;
    }
    out.micros = started.elapsed().as_micros() as u64;
    Ok(out)
}

/// The rule comparing hypotheses: (index of the preferred one, whether it is decisive); see
/// [`Search::best`] and [`Search::decided`].
fn prefer(hyps: &[Hypothesis], nll_unchanged: f64, cfg: &IsolateConfig) -> (usize, bool) {
    let best_of = |size: usize| {
        (0..hyps.len())
            .filter(|&h| hyps[h].changed.len() == size)
            .min_by(|&a, &b| hyps[a].nll.total_cmp(&hyps[b].nll))
    };
    let single = best_of(1).expect("at least one parameter");
    let lr = |a: usize, b: usize| 2.0 * (hyps[a].nll - hyps[b].nll);
    let best = match best_of(2) {
        Some(pair) if lr(single, pair) >= cfg.pair_critical() => pair,
        _ => single,
    };
    let size = hyps[best].changed.len();
    let decided = hyps[best].nll.is_finite()
        && 2.0 * (nll_unchanged - hyps[best].nll) >= cfg.pair_critical()
        && (0..hyps.len())
            .filter(|&h| h != best && hyps[h].changed.len() == size)
            .all(|h| lr(h, best) >= cfg.separation_critical());
    (best, decided)
}

/// The standardised innovations L⁻¹ r of `hyp`'s split fit over the window's samples (window
/// samples × outputs, sample-major): the before point up to the onset, the after values from it.
pub fn split_standardised(
    model: &Model,
    lik: &mut WindowLikelihood,
    prior: &WindowPrior,
    span: Span<'_>,
    before: &[f64],
    hyp: &Hypothesis,
    ws: &mut Workspace,
) -> Result<Vec<f64>, FilterError> {
    let (m, r) = (model.m(), model.r());
    let j = hyp.onset_index;
    let mut e = Vec::with_capacity((span.len() - span.nll_from) * r);
    {
        let mut observe = |o: &Observed<'_>| {
            if o.in_nll && o.sample < j {
                o.push_standardised(&mut e);
            }
        };
        lik.nll_observed(
            model,
            before,
            prior,
            span,
            Some(&mut ws.trace),
            &mut observe,
        )?;
    }
    let (sub, prior_j) = after_part(span, &ws.trace, j, m, r);
    let mut observe = |o: &Observed<'_>| o.push_standardised(&mut e);
    lik.nll_observed(model, &hyp.after, &prior_j, sub, None, &mut observe)?;
    Ok(e)
}

/// One stream's isolation across windows: when to search (see the module's rule), the named
/// set it keeps and the onset it reports.
#[derive(Debug, Clone)]
pub struct Isolator {
    cfg: IsolateConfig,
    ws: Workspace,
    /// The last search of the current change.
    last: Option<Search>,
    /// The decided hypothesis whose parameters are named.
    kept: Option<Hypothesis>,
    /// The pre-change estimate of the search that decided `kept`, and its standard errors
    /// (NaN where unknown).
    kept_before: Vec<f64>,
    kept_before_std: Vec<f64>,
    /// The standard errors of the last search's pre-change estimate.
    last_before_std: Vec<f64>,
    /// Window samples after the onset at the last search.
    after_at_last: usize,
    /// Whether the onset has left the window (the named set is kept).
    settled: bool,
    /// Alarm windows of the current change so far.
    windows: usize,
    /// Once the onset has left the filter span too (lead-in and window): the estimate of the
    /// first such window, against which later windows are tested for a new change.
    reference: Option<Vec<f64>>,
    searches: u64,
    /// χ²_k(1 − `alpha_reopen`) for the model's k parameters, computed once (a settled fault
    /// tests every alarm window against it, and a χ² quantile costs as much as a short filter
    /// pass).
    reopen_critical: Option<f64>,
}

impl Isolator {
    /// An isolator with settings `cfg`.
    pub fn new(cfg: IsolateConfig) -> Isolator {
        Isolator {
            cfg,
            ws: Workspace::default(),
            last: None,
            kept: None,
            kept_before: Vec::new(),
            kept_before_std: Vec::new(),
            last_before_std: Vec::new(),
            after_at_last: 0,
            settled: false,
            windows: 0,
            reference: None,
            searches: 0,
            reopen_critical: None,
        }
    }

    /// The settings.
    pub fn config(&self) -> &IsolateConfig {
        &self.cfg
    }

    /// Forgets the current fault (it cleared): the next alarm starts a new search.
    pub fn clear(&mut self) {
        self.last = None;
        self.kept = None;
        self.after_at_last = 0;
        self.settled = false;
        self.windows = 0;
        self.reference = None;
    }

    /// The last search of the current change.
    pub fn last(&self) -> Option<&Search> {
        self.last.as_ref()
    }

    /// Searches run so far (all faults).
    pub fn searches(&self) -> u64 {
        self.searches
    }

    /// The named parameters (indices), once decided.
    pub fn named(&self) -> Option<&[usize]> {
        self.kept.as_ref().map(|h| h.changed.as_slice())
    }

    /// The onset and its interval: the named hypothesis's, else the last search's preferred one.
    pub fn onset(&self) -> Option<(f64, [f64; 2])> {
        self.kept
            .as_ref()
            .or_else(|| self.last.as_ref().map(Search::best))
            .map(|h| (h.onset, h.interval))
    }

    /// Window samples (from `span.nll_from`) after `onset`.
    fn after(span: Span<'_>, onset: f64) -> usize {
        span.t[span.nll_from..]
            .iter()
            .filter(|&&t| t > onset)
            .count()
    }

    /// Once the onset has left the filter span, the window's p̂ is an estimate of the parameters
    /// after the change alone: a named pair keeps a member only where that estimate differs
    /// from the pre-change estimate its search started from by more than z_{1−α/2} standard
    /// errors of the difference, √(sᵢ² + s_beforeᵢ²) (the two windows are disjoint; s_before is
    /// the pre-change window's own error, taken as 0 where unknown). A window straddling a change
    /// can make a pair's split fit win by a burst of noise; the whole window after it says which
    /// member moved. A single named parameter, or a member without a standard error, is kept.
    fn confirm(&mut self, p_hat: &[f64], std: &[Option<f64>]) {
        let Some(h) = self.kept.as_mut() else {
            return;
        };
        if h.changed.len() < 2 || self.kept_before.len() != p_hat.len() {
            return;
        }
        let z = Normal::standard().inverse_cdf(1.0 - self.cfg.alpha / 2.0);
        let (before, before_std) = (&self.kept_before, &self.kept_before_std);
        let moved = |i: usize| match std.get(i).copied().flatten() {
            Some(s) if s > 0.0 => {
                let sb = before_std
                    .get(i)
                    .copied()
                    .filter(|v| v.is_finite())
                    .unwrap_or(0.0);
                (p_hat[i] - before[i]).abs() > z * (s * s + sb * sb).sqrt()
            }
            _ => true,
        };
        let kept: Vec<usize> = h.changed.iter().copied().filter(|&i| moved(i)).collect();
        if !kept.is_empty() {
            h.changed = kept;
        }
    }

    /// Takes one alarm window (`prior` and `span` the window fit's, `before` the pre-change
    /// estimate, `p_hat` and `nll_hat` the window's estimate and its NLL): searches when the rule
    /// asks for it and updates the named set; returns whether it searched.
    #[allow(clippy::too_many_arguments)]
    pub fn on_alarm(
        &mut self,
        model: &Model,
        lik: &mut WindowLikelihood,
        prior: &WindowPrior,
        span: Span<'_>,
        (before, before_std): (&[f64], &[f64]),
        p_hat: &[f64],
        std: &[Option<f64>],
        nll_hat: f64,
    ) -> Result<bool, IsolateError> {
        if span.nll_from >= span.len() {
            return Ok(false);
        }
        let window_start = span.t[span.nll_from];
        if self.settled {
            let Some(reference) = &self.reference else {
                // The estimate is free of the change once its filter span is.
                if self.onset().is_some_and(|(onset, _)| onset < span.t[0]) {
                    self.reference = Some(p_hat.to_vec());
                    self.confirm(p_hat, std);
                }
                return Ok(false);
            };
            // A new change against the settled estimate reopens the search.
            let nll_ref = lik
                .nll(model, reference, prior, span, None)
                .unwrap_or(f64::INFINITY);
            let alpha = self.cfg.alpha_reopen.clamp(1e-15, 0.5);
            let critical = *self
                .reopen_critical
                .get_or_insert_with(|| chi2(p_hat.len().max(1), 1.0 - alpha));
            if !(2.0 * (nll_ref - nll_hat) > critical) {
                return Ok(false);
            }
            self.last = None;
            self.after_at_last = 0;
            self.settled = false;
            self.windows = 0;
            self.reference = None;
        }
        self.windows += 1;
        let current = self
            .kept
            .as_ref()
            .or_else(|| self.last.as_ref().map(Search::best));
        if let Some(h) = current {
            let onset = h.onset;
            // A censored onset (at or before the window's start) is searched again on every
            // window until it is placed inside one, or for N windows.
            let window_len = span.len() - span.nll_from;
            if h.censored && self.windows <= window_len {
            } else if onset < window_start {
                // The onset left the window: name the last search's preferred hypothesis if
                // still undecided, and keep it.
                if self.kept.is_none() {
                    if let Some(s) = &self.last {
                        self.kept = Some(s.best().clone());
                        self.kept_before.clone_from(&s.before);
                        self.kept_before_std.clone_from(&self.last_before_std);
                    }
                }
                self.settled = true;
                return Ok(false);
            } else {
                let grown =
                    Self::after(span, onset) as f64 >= self.cfg.growth * self.after_at_last as f64;
                if self.kept.is_some() && !grown {
                    return Ok(false);
                }
            }
        }
        let restart = match &self.last {
            // A search of the same change looks again around the onsets it found, from the after
            // values it found.
            Some(prev) if !prev.best().censored => {
                let window = &span.t[span.nll_from..];
                let dt = (window[window.len() - 1] - window[0]) / (window.len().max(2) - 1) as f64;
                let widen = self.cfg.widen as f64 * dt;
                let lo = prev
                    .hypotheses
                    .iter()
                    .map(|h| h.interval[0])
                    .fold(f64::INFINITY, f64::min);
                let hi = prev
                    .hypotheses
                    .iter()
                    .map(|h| h.interval[1])
                    .fold(f64::NEG_INFINITY, f64::max);
                Restart {
                    onsets: Some([lo - widen, hi + widen]),
                    warm: Some(prev),
                }
            }
            _ => Restart::default(),
        };
        let s = search(
            model,
            lik,
            prior,
            span,
            before,
            p_hat,
            restart,
            &self.cfg,
            &mut self.ws,
        )?;
        self.searches += 1;
        self.last_before_std.clear();
        self.last_before_std.extend_from_slice(before_std);
        self.after_at_last = Self::after(span, s.best().onset);
        if s.decided {
            self.kept = Some(s.best().clone());
            self.kept_before.clone_from(&s.before);
            self.kept_before_std.clone_from(&self.last_before_std);
        }
        self.last = Some(s);
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::DataSet;
    use crate::filter::Gaussian;
    use crate::fit::{fit_window, FitOptions};
    use crate::sim::{simulate, Scenario};
    use crate::testdata::robot;

    /// Case a's input with `change` at 12 s.
    fn scenario(change: &str) -> Scenario {
        let text = format!(
            r#"{{"model": "robot-joint.json", "duration": 16, "dt": 0.1, "substeps": 100,
                "input": {{"i_c": {{"steps": [[0, 0.1], [5, -0.5], [20, 0.2]]}}}},
                "faults": [{{"t": 12.0, "parameters": {change}}}]}}"#
        );
        Scenario::from_json(&text, "test.json").unwrap()
    }

    /// The filter span of the window ending at sample `k` (N = 30 and a lead-in of 30, like
    /// the estimator's default), its prior (the true state before the lead-in, covariance
    /// 1e-5 I) and p̂ fitted on it.
    struct Window {
        t: Vec<f64>,
        u: Vec<f64>,
        y: Vec<f64>,
        prior: WindowPrior,
        p_hat: Vec<f64>,
    }

    impl Window {
        fn new(model: &Model, data: &DataSet, k: usize) -> Window {
            let s = k + 1 - 60;
            let x = data.x.as_ref().unwrap();
            let prior = WindowPrior {
                state: Gaussian::new(
                    DVector::from_column_slice(&x[4 * (s - 1)..4 * s]),
                    DMatrix::identity(4, 4) * 1e-5,
                ),
                predict_from: Some((data.t[s - 1], DVector::from_element(1, data.u[s - 1]))),
            };
            let mut w = Window {
                t: data.t[s..=k].to_vec(),
                u: data.u[s..=k].to_vec(),
                y: data.y[2 * s..2 * (k + 1)].to_vec(),
                prior,
                p_hat: vec![],
            };
            let mut lik = WindowLikelihood::new(model);
            let fit = fit_window(
                model,
                &mut lik,
                &w.prior,
                w.span(),
                &[1.0, 1.0],
                None,
                &FitOptions::default(),
            );
            assert!(fit.converged, "{fit:?}");
            w.p_hat = fit.p;
            w
        }
        fn span(&self) -> Span<'_> {
            Span {
                t: &self.t,
                u: &self.u,
                y: &self.y,
                nll_from: 30,
            }
        }
    }

    fn run(change: &str, seed: u64, k: usize, before: &[f64]) -> Search {
        let model = robot();
        let data = simulate(&model, &scenario(change), seed).unwrap();
        let w = Window::new(&model, &data, k);
        let mut lik = WindowLikelihood::new(&model);
        search(
            &model,
            &mut lik,
            &w.prior,
            w.span(),
            before,
            &w.p_hat,
            Restart::default(),
            &IsolateConfig::default(),
            &mut Workspace::default(),
        )
        .unwrap()
    }

    /// The search on windows 1.2 s after a known change (seeds 1–5, before point = the truth):
    /// the changed set, τ̂ and the decision, printed, and what the module promises asserted.
    #[test]
    fn a_settled_pair_keeps_only_the_members_that_moved() {
        // θ 1 → 0.8 (s = 0.004 after, 0.005 before), σ 1 → 0.93 (s = 0.12 and 0.11): z(θ) ≈ 31,
        // z(σ) ≈ 0.43 < z_{0.995} = 2.58, so σ is dropped; a tenfold σ with θ 1 → 1.44 whose
        // error the noise inflated (0.128 against 0.005 before) keeps both (z(θ) ≈ 3.4).
        let pair = |before: &[f64], before_std: &[f64]| {
            let mut iso = Isolator::new(IsolateConfig::default());
            iso.kept = Some(Hypothesis {
                changed: vec![0, 1],
                onset_index: 1,
                onset: 12.0,
                censored: false,
                interval: [12.0, 12.0],
                after: vec![0.8, 1.0],
                nll: 0.0,
                profile: vec![],
            });
            iso.kept_before = before.to_vec();
            iso.kept_before_std = before_std.to_vec();
            iso
        };
        let mut iso = pair(&[1.0, 1.0], &[0.005, 0.11]);
        iso.confirm(&[0.8, 0.93], &[Some(0.004), Some(0.12)]);
        assert_eq!(iso.named(), Some(&[0usize][..]));
        let mut iso = pair(&[1.0, 1.0], &[0.005, 0.11]);
        iso.confirm(&[1.44, 11.5], &[Some(0.128), Some(1.51)]);
        assert_eq!(iso.named(), Some(&[0usize, 1][..]));
        // Neither moved: the pair stays (a named set is never emptied here).
        let mut iso = pair(&[1.0, 1.0], &[0.005, 0.11]);
        iso.confirm(&[1.001, 1.01], &[Some(0.004), Some(0.12)]);
        assert_eq!(iso.named(), Some(&[0usize, 1][..]));
        // Without a standard error a member is kept.
        let mut iso = pair(&[1.0, 1.0], &[0.005, f64::NAN]);
        iso.confirm(&[0.8, 0.93], &[Some(0.004), None]);
        assert_eq!(iso.named(), Some(&[0usize, 1][..]));
    }

    #[test]
    fn finds_the_changed_parameters_and_the_onset() {
        for (change, truth) in [
            (r#"{"theta": 0.8}"#, vec![0usize]),
            (r#"{"sigma": 5}"#, vec![1]),
            (r#"{"theta": 1.5, "sigma": 10}"#, vec![0, 1]),
        ] {
            let (mut right, mut near) = (0, 0);
            for seed in 1..=5 {
                let s = run(change, seed, 132, &[1.0, 1.0]);
                let b = s.best();
                eprintln!(
                    "{change} seed {seed}: {:?} at {:.1} [{:.1}, {:.1}], decided {}, {} passes",
                    b.changed, b.onset, b.interval[0], b.interval[1], s.decided, s.passes
                );
                right += (b.changed == truth && s.decided) as usize;
                near += ((b.onset - 12.0).abs() <= 0.2 + 1e-9) as usize;
                // The interval holds τ̂ and the best hypothesis has the highest likelihood of
                // its size.
                assert!(b.interval[0] <= b.onset && b.onset <= b.interval[1]);
                assert!(s
                    .hypotheses
                    .iter()
                    .all(|h| h.changed.len() != b.changed.len() || h.nll >= b.nll));
            }
            assert_eq!(
                right, 5,
                "{change}: right set decided in {right} of 5 seeds"
            );
            assert!(
                near >= 4,
                "{change}: onset within two samples in {near} of 5 seeds"
            );
        }
    }

    /// The after part's gradient and Fisher information in the unconstrained coordinates of the
    /// changed parameters, against central differences of its NLL.
    #[test]
    fn the_after_gradient_matches_central_differences() {
        let model = robot();
        let data = simulate(&model, &scenario(r#"{"theta": 0.8, "sigma": 3}"#), 2).unwrap();
        let w = Window::new(&model, &data, 130);
        let mut lik = WindowLikelihood::new(&model);
        let mut ws = Workspace::default();
        lik.nll(&model, &[1.0, 1.0], &w.prior, w.span(), Some(&mut ws.trace))
            .unwrap();
        let (sub, prior) = after_part(w.span(), &ws.trace, 50, 1, 2);
        for changed in parameter_sets(2) {
            let z0: Vec<f64> = changed
                .iter()
                .map(|&i| model.parameters[i].domain.to_unconstrained([0.9, 2.0][i]))
                .collect();
            let mut p = vec![1.0, 1.0];
            let (mut g, mut info) = (vec![], DMatrix::zeros(0, 0));
            let (f, grad, fisher) = after_nll_z(
                &model, &mut lik, &prior, sub, &mut p, &changed, &z0, &mut g, &mut info,
            )
            .unwrap();
            assert_eq!(fisher.shape(), (changed.len(), changed.len()));
            assert!(fisher.clone().cholesky().is_some(), "{fisher}");
            for a in 0..changed.len() {
                let h = 1e-6;
                let (mut lo, mut hi) = (z0.clone(), z0.clone());
                lo[a] -= h;
                hi[a] += h;
                let at = |z: &[f64], lik: &mut WindowLikelihood| {
                    let mut p = vec![1.0, 1.0];
                    after_nll_z(
                        &model,
                        lik,
                        &prior,
                        sub,
                        &mut p,
                        &changed,
                        z,
                        &mut vec![],
                        &mut DMatrix::zeros(0, 0),
                    )
                    .unwrap()
                    .0
                };
                let fd = (at(&hi, &mut lik) - at(&lo, &mut lik)) / (2.0 * h);
                assert!(
                    (grad[a] - fd).abs() <= 1e-5 * fd.abs().max(1.0),
                    "{changed:?} dNLL/dz{a}: {} vs {fd} (NLL {f})",
                    grad[a]
                );
            }
        }
    }

    /// The window ending 1.0 s after a θ-only change (θ 1 → 0.8 at 12 s, seed 3).
    fn theta_fault_window() -> (Model, Window) {
        let model = robot();
        let data = simulate(&model, &scenario(r#"{"theta": 0.8}"#), 3).unwrap();
        let w = Window::new(&model, &data, 130);
        (model, w)
    }

    /// A warm restart from a search whose hypotheses have no after values (a set whose fits
    /// all failed, before they kept the before point) starts those sets cold: the same result
    /// as a cold search, not an index out of bounds (which a daemon hit on every window of one
    /// stream).
    #[test]
    fn a_warm_restart_without_after_values_starts_cold() {
        let (model, w) = theta_fault_window();
        let mut lik = WindowLikelihood::new(&model);
        let cfg = IsolateConfig::default();
        let go = |lik: &mut WindowLikelihood, restart: Restart<'_>| {
            search(
                &model,
                lik,
                &w.prior,
                w.span(),
                &[1.0, 1.0],
                &w.p_hat,
                restart,
                &cfg,
                &mut Workspace::default(),
            )
            .unwrap()
        };
        let cold = go(&mut lik, Restart::default());
        assert!(cold.hypotheses.iter().all(|h| h.after.len() == 2));
        let mut broken = cold.clone();
        for h in &mut broken.hypotheses {
            h.after.clear();
        }
        let warm = go(
            &mut lik,
            Restart {
                onsets: None,
                warm: Some(&broken),
            },
        );
        assert_eq!(warm.hypotheses, cold.hypotheses);
        assert_eq!((warm.best, warm.decided), (cold.best, cold.decided));
    }

    /// The best hypothesis's standardised innovations: one per window sample and output, the
    /// same as [`split_standardised`] gives, and unit-variance-like where the constant before
    /// point is not.
    #[test]
    fn the_best_split_fit_has_white_standardised_innovations() {
        let (model, w) = theta_fault_window();
        let mut lik = WindowLikelihood::new(&model);
        let mut ws = Workspace::default();
        let cfg = IsolateConfig::default();
        let s = search(
            &model,
            &mut lik,
            &w.prior,
            w.span(),
            &[1.0, 1.0],
            &w.p_hat,
            Restart::default(),
            &cfg,
            &mut ws,
        )
        .unwrap();
        assert_eq!(s.best().changed, vec![0]);
        assert_eq!(s.standardised.len(), 30 * 2);
        let again = split_standardised(
            &model,
            &mut lik,
            &w.prior,
            w.span(),
            &s.before,
            s.best(),
            &mut ws,
        )
        .unwrap();
        assert_eq!(again, s.standardised);
        let mean_sq = |e: &[f64]| e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64;
        let mut unchanged = vec![];
        let mut observe = |o: &Observed<'_>| {
            if o.in_nll {
                unchanged.extend(o.standardised());
            }
        };
        lik.nll_observed(&model, &[1.0, 1.0], &w.prior, w.span(), None, &mut observe)
            .unwrap();
        let (split, constant) = (mean_sq(&s.standardised), mean_sq(&unchanged));
        eprintln!("mean square of the standardised innovations: split {split:.2}, before point {constant:.2}");
        assert!((0.5..1.6).contains(&split), "{split}");
        assert!(constant > 3.0 * split, "{constant} vs {split}");
    }

    /// The estimator with its change-point search over whole runs (seeds 1–5 of each change):
    /// the first named set is the changed one, kept to the end, its onset within 0.3 s, the
    /// fault raised at the alarm (`since`) and a handful of searches per fault.
    #[test]
    fn the_estimator_names_the_changed_set_first_and_keeps_it() {
        use crate::estimator::{Estimator, EstimatorConfig};
        use std::sync::Arc;
        let model = Arc::new(robot());
        for (change, truth) in [
            (r#"{"theta": 0.8}"#, vec![true, false]),
            (r#"{"sigma": 5}"#, vec![false, true]),
            (r#"{"theta": 1.5, "sigma": 10}"#, vec![true, true]),
        ] {
            let sc = scenario(change);
            for seed in 1..=5 {
                let data = simulate(&model, &sc, seed).unwrap();
                let mut est = Estimator::new("s", model.clone(), EstimatorConfig::default());
                let mut first: Option<(f64, Vec<bool>, f64)> = None;
                for k in 0..data.len() {
                    est.step_data(&data, k, true).unwrap();
                    let f = est.fault().clone();
                    if data.t[k] < 12.0 {
                        continue;
                    }
                    if let Some(search) = est.isolation() {
                        assert_eq!(search.standardised.len(), 30 * 2);
                    }
                    if first.is_none() && f.deviating.iter().any(|&d| d) {
                        first = Some((data.t[k], f.deviating.clone(), f.onset.unwrap().0));
                    }
                    if k == data.len() - 1 {
                        assert!(
                            f.active && f.since.is_some_and(|s| (12.0..13.0).contains(&s)),
                            "{change} seed {seed}: {f:?}"
                        );
                        assert_eq!(f.deviating, truth, "{change} seed {seed}: last window");
                    }
                }
                let (t, named, onset) = first.expect("a named set");
                if truth != [true, true] {
                    assert_eq!(named, truth, "{change} seed {seed}: first named at {t}");
                }
                assert!(
                    (onset - 12.0).abs() <= 0.3 + 1e-9,
                    "{change} seed {seed}: onset {onset}"
                );
                assert!(
                    est.searches() <= 15,
                    "{change} seed {seed}: {} searches",
                    est.searches()
                );
            }
        }
    }
}
