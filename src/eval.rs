//! Monte-Carlo evaluation (`kfml eval`): K seeded runs of a scenario through the estimator, with
//! accuracy per regime beside the Cramér–Rao bound and the detection of every method side by side.
//!
//! For each run and each window from the first full one on, the estimator's p̂ and standard
//! errors are recorded with the window NLL at p̂ and at the nominal point, and the window's
//! expected information at the true parameters (its inverse is the Cramér–Rao bound). A window
//! is *normal* when it ends before the first fault and *faulty* when it starts at or after the
//! last one; windows over a change count for detection only. The three decision methods run
//! over the same fits, so their rows differ only by the decision. Each window's model-adequacy
//! tests at p̂ are recorded too: how often each rejects per regime, and per method the windows
//! whose decision is a `mismatch`. A scenario with a `truth_model` is simulated from that model
//! and estimated with its `model`. The estimator's own method names parameters as the estimator did (under `lrt`, by its change-point search); its row also
//! reports the isolation: whether the first named set is the changed one, the delay to naming
//! exactly that set, the faulty windows naming a parameter that did not change, and the onset
//! error |τ̂ − τ| at the first window naming parameters.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use kfml_core::adequacy::Adequacy;
use kfml_core::baseline::{Baseline, BaselineChoice, EvidenceScratch};
use kfml_core::detect::{DetectConfig, FaultKind, Method, WindowEvidence};
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::fit::Information;
use kfml_core::likelihood::WindowLikelihood;
use kfml_core::model::Model;
use kfml_core::sim::{simulate, Scenario, SimError};
use kfml_core::stats::quantile as percentile;
use kfml_core::wire::BaselineStatus;

/// The windows of one run, its number of failed fits, the wall times of its change-point
/// searches (µs) and the baseline it tested against.
type RunResult = (Vec<WindowRecord>, u64, Vec<f64>, Option<Arc<Baseline>>);

/// One window of one run.
#[derive(Debug, Clone)]
struct WindowRecord {
    t: f64,
    t_start: f64,
    p_hat: Vec<f64>,
    std: Vec<Option<f64>>,
    nll_hat: Option<f64>,
    nll_nominal: Option<f64>,
    /// √diag(I⁻¹) at the true parameters.
    crlb_sd: Vec<Option<f64>>,
    /// √diag(I⁻¹) at p̂: the standard errors the expected (Fisher) information gives (the
    /// published ones under `information: fisher`).
    fisher_std: Vec<Option<f64>>,
    p_true: Vec<f64>,
    /// The model's adequacy at p̂ (None where the fit failed), as the estimator judged it (against
    /// the learnt healthy levels once a baseline is learnt).
    adequacy: Option<Adequacy>,
    /// The estimator's own decision: the parameters it names and the onset.
    named: Vec<bool>,
    onset: Option<f64>,
    /// The estimator's own fault kind.
    kind: Option<FaultKind>,
    /// Whether the stream was learning its baseline (no decision).
    learning: bool,
}

/// Accuracy of one parameter in one regime.
#[derive(Debug, Clone, Serialize)]
pub struct ParameterAccuracy {
    /// The parameter.
    pub name: String,
    /// The true value in the regime.
    pub truth: f64,
    /// Number of windows (all runs).
    pub windows: usize,
    /// Mean of p̂ − truth over all windows.
    pub bias: f64,
    /// Pooled across-run standard deviation of p̂ at each window index.
    pub sd: f64,
    /// Root-mean-square Cramér–Rao standard deviation at the truth.
    pub crlb_sd: Option<f64>,
    /// sd / crlb_sd.
    pub sd_ratio: Option<f64>,
    /// |bias| / crlb_sd.
    pub bias_ratio: Option<f64>,
    /// Share of windows with p̂ within ±5 % of the truth.
    pub within_5pct: f64,
    /// Share of windows whose p̂ ± 2 std (the published std, of the `information` setting)
    /// covers the truth; 95.4 % for a normal estimate with the right std. None where no std
    /// was published.
    pub covered_2std: Option<f64>,
    /// The same with the std from the expected (Fisher) information at p̂ of the final estimate.
    pub covered_2std_fisher: Option<f64>,
}

/// Accuracy in one regime.
#[derive(Debug, Clone, Serialize)]
pub struct RegimeAccuracy {
    /// `normal` or `faulty`.
    pub regime: String,
    /// Per parameter.
    pub parameters: Vec<ParameterAccuracy>,
}

/// How often the model-adequacy tests at p̂ reject, in one regime.
#[derive(Debug, Clone, Serialize)]
pub struct AdequacyRates {
    /// `normal` or `faulty`.
    pub regime: String,
    /// Windows with an adequacy result (all runs).
    pub windows: usize,
    /// Share of them judged inadequate (some test rejects).
    pub inadequate: f64,
    /// Share in which the NIS test rejects.
    pub nis: f64,
    /// Per output: share in which its whiteness test rejects.
    pub whiteness: Vec<(String, f64)>,
}

/// Detection by one method.
#[derive(Debug, Clone, Serialize)]
pub struct DetectionRow {
    /// The method, with its settings.
    pub method: String,
    /// Median delay from the fault to the first active fault, seconds (detected runs).
    pub delay_median: Option<f64>,
    /// 95th percentile of the delay.
    pub delay_p95: Option<f64>,
    /// Share of runs detected within the reference delay given to the evaluation.
    pub detected_share: f64,
    /// Runs in which the fault was never raised after it happened.
    pub misses: usize,
    /// Share of normal windows with an active fault.
    pub false_alarm_rate: f64,
    /// Per changed parameter: median delay until that parameter is named.
    pub named_delay_median: Vec<(String, Option<f64>)>,
    /// Per unchanged parameter: share of faulty windows in which it is (wrongly) named.
    pub misnamed_share: Vec<(String, f64)>,
    /// Share of normal windows whose decision is a `mismatch` fault.
    pub mismatch_normal: f64,
    /// Share of faulty windows whose decision is a `mismatch` fault.
    pub mismatch_faulty: f64,
    /// The change-point search's isolation (the estimator's own method, when it searches).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub isolation: Option<IsolationRow>,
}

/// How the change-point search named the fault, over the runs.
#[derive(Debug, Clone, Serialize)]
pub struct IsolationRow {
    /// The parameters that change at the fault.
    pub changed: Vec<String>,
    /// Share of runs whose first named set (from the fault on) equals the changed set.
    pub first_named_correct: f64,
    /// Median delay from the fault to the first window naming exactly the changed set, seconds.
    pub correct_delay_median: Option<f64>,
    /// 95th percentile of that delay.
    pub correct_delay_p95: Option<f64>,
    /// Runs that never named exactly the changed set.
    pub never_correct: usize,
    /// Share of faulty windows naming a parameter that did not change.
    pub wrongly_named_share: f64,
    /// Median |τ̂ − τ| at the first window (from the fault on) naming parameters, seconds.
    pub onset_error_median: Option<f64>,
    /// 95th percentile of |τ̂ − τ|.
    pub onset_error_p95: Option<f64>,
    /// Change-point searches per run (mean).
    pub searches_per_run: f64,
    /// Median wall time of a search, µs.
    pub search_micros_median: Option<f64>,
    /// 95th percentile of the search's wall time, µs.
    pub search_micros_p95: Option<f64>,
    /// Each run's isolation, in seed order.
    pub per_seed: Vec<SeedIsolation>,
}

/// How the change-point search named the fault in one run.
#[derive(Debug, Clone, Serialize)]
pub struct SeedIsolation {
    /// The run's seed.
    pub seed: u64,
    /// The first set of parameters named from the fault on (empty: none named).
    pub first_named: Vec<String>,
    /// Whether it equals the changed set.
    pub first_named_correct: bool,
    /// Delay from the fault to the first window naming exactly the changed set, seconds.
    pub correct_delay: Option<f64>,
    /// |τ̂ − τ| at the first window naming parameters, seconds.
    pub onset_error: Option<f64>,
    /// Faulty windows naming a parameter that did not change.
    pub wrongly_named_windows: usize,
}

/// The evaluation's result.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// The scenario's name or file.
    pub scenario: String,
    /// Number of runs.
    pub runs: usize,
    /// Window length N.
    pub window: usize,
    /// Estimator settings, as text.
    pub settings: String,
    /// Time of the first fault.
    pub fault_time: Option<f64>,
    /// Accuracy per regime.
    pub accuracy: Vec<RegimeAccuracy>,
    /// Rejections of the model-adequacy tests per regime.
    pub adequacy: Vec<AdequacyRates>,
    /// Detection per method.
    pub detection: Vec<DetectionRow>,
    /// Fits that did not converge, all runs.
    pub failed_fits: u64,
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Estimator settings (its own detection is replaced by the methods below).
    pub estimator: EstimatorConfig,
    /// The decision methods to compare (with their settings).
    pub methods: Vec<DetectConfig>,
    /// Seeds of the runs.
    pub seeds: Vec<u64>,
    /// Worker threads.
    pub threads: usize,
}

/// Runs one seed, simulated from `truth` and estimated with `model`, and records its windows.
fn run_one(
    model: &Arc<Model>,
    truth: &Model,
    scenario: &Scenario,
    cfg: &EstimatorConfig,
    seed: u64,
) -> Result<RunResult, SimError> {
    let data = simulate(truth, scenario, seed)?;
    let mut est = Estimator::new("eval", model.clone(), cfg.clone());
    let np = model.n_params();
    let nominal = model.nominal();
    let exact = WindowLikelihood::has_exact_gradient(model);
    let p_true = data
        .p
        .as_ref()
        .expect("the simulator records the true parameters");
    let mut out = vec![];
    let mut search_micros = vec![];
    for k in 0..data.len() {
        let e = est
            .step_data(&data, k, true)
            .expect("simulated samples are valid");
        if est.searched() {
            if let Some(s) = est.isolation() {
                search_micros.push(s.micros as f64);
            }
        }
        let Some(fit) = &e.fit else { continue };
        let truth = p_true[k * np..(k + 1) * np].to_vec();
        let mut inverse_sd = |p: &[f64]| match est.fisher_at(p).and_then(|i| i.cholesky()) {
            Some(ch) => {
                let cov = ch.inverse();
                (0..np).map(|i| Some(cov[(i, i)].sqrt())).collect()
            }
            None => vec![None; np],
        };
        let crlb_sd = inverse_sd(&truth);
        let p_hat: Vec<f64> = e.parameters.values().copied().collect();
        let std: Vec<Option<f64>> = e.std.values().copied().collect();
        // Under `information: fisher` the published std is the Fisher one already (a pass
        // fewer per window); under `observed`, the Fisher std at p̂ to compare with (none for a
        // model without exact gradients, whose std is always the observed one).
        let fisher_std = if cfg.fit.information == Information::Fisher && exact {
            std.clone()
        } else {
            inverse_sd(&p_hat)
        };
        out.push(WindowRecord {
            t: e.t,
            t_start: e.window.t_start,
            p_hat,
            std,
            nll_hat: fit.nll,
            nll_nominal: est.nll_at(&nominal),
            crlb_sd,
            fisher_std,
            p_true: truth,
            adequacy: est.adequacy().cloned(),
            named: est.fault().deviating.clone(),
            onset: e.fault.onset,
            kind: e.fault.kind,
            learning: e.baseline == BaselineStatus::Learning,
        });
    }
    Ok((
        out,
        est.failed_fits(),
        search_micros,
        est.baseline().cloned(),
    ))
}

/// The isolation figures of the estimator's own decision over `runs`, for a fault at `tf`
/// changing the parameters marked in `changed`.
fn isolation_row(
    runs: &[Vec<WindowRecord>],
    names: &[&str],
    changed: &[bool],
    tf: f64,
    is_faulty: &dyn Fn(&WindowRecord) -> bool,
    (searches, search_micros): (&[usize], &mut [f64]),
    seeds: &[u64],
) -> IsolationRow {
    let eps = 1e-9;
    let mut faulty = 0usize;
    let per_seed: Vec<SeedIsolation> = runs
        .iter()
        .zip(seeds)
        .map(|(run, &seed)| {
            let after: Vec<&WindowRecord> = run.iter().filter(|w| w.t >= tf - eps).collect();
            let first = after.iter().find(|w| w.named.iter().any(|&n| n));
            let faulty_windows: Vec<&WindowRecord> = run.iter().filter(|w| is_faulty(w)).collect();
            faulty += faulty_windows.len();
            SeedIsolation {
                seed,
                first_named: first.map_or(vec![], |w| {
                    names
                        .iter()
                        .zip(&w.named)
                        .filter(|(_, &n)| n)
                        .map(|(n, _)| n.to_string())
                        .collect()
                }),
                first_named_correct: first.is_some_and(|w| w.named == changed),
                correct_delay: after.iter().find(|w| w.named == changed).map(|w| w.t - tf),
                onset_error: first.and_then(|w| w.onset).map(|onset| (onset - tf).abs()),
                wrongly_named_windows: faulty_windows
                    .iter()
                    .filter(|w| w.named.iter().zip(changed).any(|(&n, &c)| n && !c))
                    .count(),
            }
        })
        .collect();
    let first_ok = per_seed.iter().filter(|p| p.first_named_correct).count();
    let mut delays: Vec<f64> = per_seed.iter().filter_map(|p| p.correct_delay).collect();
    let never = per_seed.len() - delays.len();
    let mut onset_errors: Vec<f64> = per_seed.iter().filter_map(|p| p.onset_error).collect();
    let wrong: usize = per_seed.iter().map(|p| p.wrongly_named_windows).sum();
    IsolationRow {
        changed: names
            .iter()
            .zip(changed)
            .filter(|(_, &c)| c)
            .map(|(n, _)| n.to_string())
            .collect(),
        first_named_correct: first_ok as f64 / runs.len().max(1) as f64,
        correct_delay_median: percentile(&mut delays.clone(), 0.5),
        correct_delay_p95: percentile(&mut delays, 0.95),
        never_correct: never,
        wrongly_named_share: wrong as f64 / faulty.max(1) as f64,
        onset_error_median: percentile(&mut onset_errors.clone(), 0.5),
        onset_error_p95: percentile(&mut onset_errors, 0.95),
        searches_per_run: searches.iter().sum::<usize>() as f64 / runs.len().max(1) as f64,
        search_micros_median: percentile(&mut search_micros.to_vec(), 0.5),
        search_micros_p95: percentile(search_micros, 0.95),
        per_seed,
    }
}

/// The label of a decision method with its settings.
pub fn method_label(d: &DetectConfig) -> String {
    let base = match d.method {
        Method::Threshold => format!("threshold {:.0}% (paper)", d.threshold * 100.0),
        Method::Wald => format!("wald α={}", d.alpha),
        Method::Lrt => format!("lrt α={} (naming α={})", d.alpha, d.alpha_name),
    };
    if d.persistence > 1 {
        format!("{base}, persistence {}", d.persistence)
    } else {
        base
    }
}

/// Runs the evaluation, simulating from `truth` and estimating with `model` (the same model
/// unless the scenario has a `truth_model`); `progress` is called once per finished run.
pub fn evaluate(
    model: &Arc<Model>,
    truth: &Model,
    scenario: &Scenario,
    cfg: &EvalConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<EvalReport, SimError> {
    let runs: Mutex<Vec<Option<RunResult>>> = Mutex::new(vec![None; cfg.seeds.len()]);
    let next = AtomicUsize::new(0);
    let error: Mutex<Option<SimError>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..cfg.threads.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= cfg.seeds.len() {
                    break;
                }
                match run_one(model, truth, scenario, &cfg.estimator, cfg.seeds[i]) {
                    Ok(r) => runs.lock().expect("no poisoned lock")[i] = Some(r),
                    Err(e) => *error.lock().expect("no poisoned lock") = Some(e),
                }
                progress();
            });
        }
    });
    if let Some(e) = error.into_inner().expect("no poisoned lock") {
        return Err(e);
    }
    let runs: Vec<RunResult> = runs
        .into_inner()
        .expect("no poisoned lock")
        .into_iter()
        .flatten()
        .collect();
    let failed_fits = runs.iter().map(|r| r.1).sum();
    let searches: Vec<usize> = runs.iter().map(|r| r.2.len()).collect();
    let mut search_micros: Vec<f64> = runs.iter().flat_map(|r| r.2.iter().copied()).collect();
    let baselines: Vec<Option<Arc<Baseline>>> = runs.iter().map(|r| r.3.clone()).collect();
    let unlearnt = baselines.iter().filter(|b| b.is_none()).count();
    let runs: Vec<Vec<WindowRecord>> = runs.into_iter().map(|r| r.0).collect();
    let domains: Vec<kfml_core::model::Domain> =
        model.parameters.iter().map(|p| p.domain).collect();
    let mut scratch = EvidenceScratch::default();

    let names = model.parameter_names();
    let np = names.len();
    let t_first = scenario.faults.iter().map(|f| f.t).reduce(f64::min);
    let t_last = scenario.faults.iter().map(|f| f.t).reduce(f64::max);
    let eps = 1e-9;
    let is_normal = |w: &WindowRecord| t_first.is_none_or(|tf| w.t < tf - eps);
    let is_faulty = |w: &WindowRecord| t_last.is_some_and(|tl| w.t_start >= tl - eps);

    let share = |(hit, n): (usize, usize)| (n > 0).then(|| hit as f64 / n as f64);
    let mut accuracy = vec![];
    for (regime, select) in [
        ("normal", &is_normal as &dyn Fn(&WindowRecord) -> bool),
        ("faulty", &is_faulty),
    ] {
        let mut params = vec![];
        for i in 0..np {
            // Group by window index (the same M in every run) for the across-run spread.
            let n_idx = runs.iter().map(Vec::len).max().unwrap_or(0);
            let (mut sum_var, mut n_var, mut crlb2, mut n_crlb) = (0.0, 0usize, 0.0, 0usize);
            let (mut bias, mut n, mut within, mut truth) = (0.0, 0usize, 0usize, f64::NAN);
            // (covered, windows with a std) for the observed and the Fisher std.
            let (mut cov_obs, mut cov_fisher) = ((0usize, 0usize), (0usize, 0usize));
            for idx in 0..n_idx {
                let ws: Vec<&WindowRecord> = runs
                    .iter()
                    .filter_map(|r| r.get(idx))
                    .filter(|w| select(w))
                    .collect();
                if ws.is_empty() {
                    continue;
                }
                let vals: Vec<f64> = ws.iter().map(|w| w.p_hat[i]).collect();
                let mean = vals.iter().sum::<f64>() / vals.len() as f64;
                if vals.len() > 1 {
                    sum_var += vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>()
                        / (vals.len() - 1) as f64;
                    n_var += 1;
                }
                for w in &ws {
                    truth = w.p_true[i];
                    bias += w.p_hat[i] - w.p_true[i];
                    n += 1;
                    if ((w.p_hat[i] - w.p_true[i]) / w.p_true[i]).abs() <= 0.05 {
                        within += 1;
                    }
                    if let Some(c) = w.crlb_sd[i] {
                        crlb2 += c * c;
                        n_crlb += 1;
                    }
                    let err = (w.p_hat[i] - w.p_true[i]).abs();
                    for (std, tally) in
                        [(w.std[i], &mut cov_obs), (w.fisher_std[i], &mut cov_fisher)]
                    {
                        if let Some(sd) = std {
                            tally.1 += 1;
                            tally.0 += usize::from(err <= 2.0 * sd);
                        }
                    }
                }
            }
            if n == 0 {
                continue;
            }
            let bias = bias / n as f64;
            let sd = if n_var > 0 {
                (sum_var / n_var as f64).sqrt()
            } else {
                f64::NAN
            };
            let crlb_sd = (n_crlb > 0).then(|| (crlb2 / n_crlb as f64).sqrt());
            params.push(ParameterAccuracy {
                name: names[i].to_string(),
                truth,
                windows: n,
                bias,
                sd,
                crlb_sd,
                sd_ratio: crlb_sd.map(|c| sd / c),
                bias_ratio: crlb_sd.map(|c| bias.abs() / c),
                within_5pct: within as f64 / n as f64,
                covered_2std: share(cov_obs),
                covered_2std_fisher: share(cov_fisher),
            });
        }
        if !params.is_empty() {
            accuracy.push(RegimeAccuracy {
                regime: regime.into(),
                parameters: params,
            });
        }
    }

    let mut adequacy = vec![];
    for (regime, select) in [
        ("normal", &is_normal as &dyn Fn(&WindowRecord) -> bool),
        ("faulty", &is_faulty),
    ] {
        let tested: Vec<&Adequacy> = runs
            .iter()
            .flatten()
            .filter(|w| select(w))
            .filter_map(|w| w.adequacy.as_ref())
            .collect();
        if tested.is_empty() {
            continue;
        }
        let share = |f: &dyn Fn(&Adequacy) -> bool| {
            tested.iter().filter(|a| f(a)).count() as f64 / tested.len() as f64
        };
        adequacy.push(AdequacyRates {
            regime: regime.into(),
            windows: tested.len(),
            inadequate: share(&|a| !a.adequate),
            nis: share(&|a| a.nis.rejects),
            whiteness: model
                .outputs
                .iter()
                .enumerate()
                .map(|(j, name)| (name.clone(), share(&|a| a.whiteness[j].rejects)))
                .collect(),
        });
    }

    // Which parameters change at the (first) fault.
    let nominal = model.nominal();
    let changed: Vec<bool> = (0..np)
        .map(|i| {
            scenario.faults.iter().any(|f| {
                f.parameters
                    .iter()
                    .any(|(n, v)| n == names[i] && (*v - nominal[i]).abs() > 0.0)
            })
        })
        .collect();
    // The estimator's own method names by its change-point search (under lrt), not by the
    // replayed detector's second stage: its rows take the recorded names.
    let isolates = cfg.estimator.detect.method == Method::Lrt
        && kfml_core::likelihood::WindowLikelihood::has_exact_gradient(model);
    let mut detection = vec![];
    for (row, dcfg) in cfg.methods.iter().enumerate() {
        let own = row == 0 && isolates;
        let (mut delays, mut misses, mut fa, mut n_normal) = (vec![], 0usize, 0usize, 0usize);
        let mut named: Vec<Vec<f64>> = vec![vec![]; np];
        let (mut misnamed, mut n_faulty) = (vec![0usize; np], 0usize);
        let (mut mismatch_normal, mut mismatch_faulty) = (0usize, 0usize);
        for (run, baseline) in runs.iter().zip(&baselines) {
            let mut det = cfg.estimator.detector(dcfg.clone(), np);
            let mut first: Option<f64> = None;
            let mut first_named: Vec<Option<f64>> = vec![None; np];
            for w in run {
                let ev = WindowEvidence {
                    t: w.t,
                    estimate: &w.p_hat,
                    std: &w.std,
                    nominal: &nominal,
                    nll: w.nll_hat.zip(w.nll_nominal),
                    adequacy: w.adequacy.as_ref(),
                };
                if w.learning {
                    // No decision while learning: neither alarms nor normal windows.
                    continue;
                }
                let ev = match baseline {
                    Some(b) => match b.evidence(dcfg.method, &domains, ev, &mut scratch) {
                        Some(ev) => ev,
                        None => continue,
                    },
                    None => ev,
                };
                let mut st = det.observe(ev);
                if own {
                    st.deviating.clone_from(&w.named);
                    st.kind = w.kind;
                }
                let mismatch = st.kind == Some(FaultKind::Mismatch);
                if is_normal(w) {
                    n_normal += 1;
                    fa += st.active as usize;
                    mismatch_normal += mismatch as usize;
                }
                if let Some(tf) = t_first {
                    if w.t >= tf - eps {
                        if st.active && first.is_none() {
                            first = Some(w.t - tf);
                        }
                        for i in 0..np {
                            if st.deviating[i] && first_named[i].is_none() {
                                first_named[i] = Some(w.t - tf);
                            }
                        }
                    }
                }
                if is_faulty(w) {
                    n_faulty += 1;
                    mismatch_faulty += mismatch as usize;
                    for i in 0..np {
                        if !changed[i] && st.deviating[i] {
                            misnamed[i] += 1;
                        }
                    }
                }
            }
            match first {
                Some(d) => delays.push(d),
                None if t_first.is_some() => misses += 1,
                None => {}
            }
            for i in 0..np {
                if let Some(d) = first_named[i] {
                    named[i].push(d);
                }
            }
        }
        let detected = delays.len();
        detection.push(DetectionRow {
            method: method_label(dcfg),
            delay_median: percentile(&mut delays.clone(), 0.5),
            delay_p95: percentile(&mut delays, 0.95),
            detected_share: detected as f64 / runs.len().max(1) as f64,
            misses,
            false_alarm_rate: fa as f64 / n_normal.max(1) as f64,
            named_delay_median: (0..np)
                .filter(|&i| changed[i])
                .map(|i| (names[i].to_string(), percentile(&mut named[i], 0.5)))
                .collect(),
            misnamed_share: (0..np)
                .filter(|&i| !changed[i])
                .map(|i| {
                    (
                        names[i].to_string(),
                        misnamed[i] as f64 / n_faulty.max(1) as f64,
                    )
                })
                .collect(),
            mismatch_normal: mismatch_normal as f64 / n_normal.max(1) as f64,
            mismatch_faulty: mismatch_faulty as f64 / n_faulty.max(1) as f64,
            isolation: None,
        });
    }
    if isolates {
        if let (Some(tf), Some(first_row)) = (t_first, detection.first_mut()) {
            first_row.isolation = Some(isolation_row(
                &runs,
                &names,
                &changed,
                tf,
                &is_faulty,
                (&searches, &mut search_micros),
                &cfg.seeds,
            ));
        }
    }
    Ok(EvalReport {
        scenario: scenario
            .name
            .clone()
            .unwrap_or_else(|| scenario.origin.clone()),
        runs: runs.len(),
        window: cfg.estimator.window,
        settings: format!(
            "prior {}, hold {}, N {}, alpha_model {}{}",
            cfg.estimator.prior,
            cfg.estimator.hold,
            cfg.estimator.window,
            cfg.estimator.detect.alpha_model,
            match &cfg.estimator.baseline {
                BaselineChoice::Nominal => String::new(),
                BaselineChoice::Learn => format!(
                    ", baseline learnt over {} s (normal windows counted after it; {unlearnt} runs never learnt)",
                    cfg.estimator.baseline_s
                ),
                BaselineChoice::File(p) => format!(", baseline {p}"),
            }
        ),
        fault_time: t_first,
        accuracy,
        adequacy,
        detection,
        failed_fits,
    })
}

impl EvalReport {
    /// The report as a text table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "scenario {}: {} runs, {}; failed fits {}",
            self.scenario, self.runs, self.settings, self.failed_fits
        );
        let _ = writeln!(s, "\n| regime | parameter | truth | windows | bias | sd | CRLB sd | sd/CRLB | abs(bias)/CRLB | within ±5 % | ±2 std covers (published / Fisher at p̂) |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
        let pct = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{:.1} %", 100.0 * v));
        let f = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.4}"));
        for r in &self.accuracy {
            for p in &r.parameters {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} | {:+.4} | {:.4} | {} | {} | {} | {:.1} % | {} / {} |",
                    r.regime,
                    p.name,
                    p.truth,
                    p.windows,
                    p.bias,
                    p.sd,
                    f(p.crlb_sd),
                    f(p.sd_ratio),
                    f(p.bias_ratio),
                    100.0 * p.within_5pct,
                    pct(p.covered_2std),
                    pct(p.covered_2std_fisher)
                );
            }
        }
        if !self.adequacy.is_empty() {
            let _ = writeln!(
                s,
                "\n| regime | windows | inadequate | NIS rejects | whiteness rejects |"
            );
            let _ = writeln!(s, "|---|---|---|---|---|");
            for a in &self.adequacy {
                let white: Vec<String> = a
                    .whiteness
                    .iter()
                    .map(|(n, v)| format!("{n} {:.2} %", 100.0 * v))
                    .collect();
                let _ = writeln!(
                    s,
                    "| {} | {} | {:.2} % | {:.2} % | {} |",
                    a.regime,
                    a.windows,
                    100.0 * a.inadequate,
                    100.0 * a.nis,
                    white.join(", ")
                );
            }
        }
        let _ = writeln!(s, "\n| method | delay median [s] | delay p95 [s] | misses | false alarms / normal window | mismatch normal / faulty | named (median delay) | wrongly named share |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
        for d in &self.detection {
            let named: Vec<String> = d
                .named_delay_median
                .iter()
                .map(|(n, v)| format!("{n} {}", f(*v)))
                .collect();
            let mis: Vec<String> = d
                .misnamed_share
                .iter()
                .map(|(n, v)| format!("{n} {:.1} %", 100.0 * v))
                .collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {:.2} % | {:.2} % / {:.2} % | {} | {} |",
                d.method,
                f(d.delay_median),
                f(d.delay_p95),
                d.misses,
                100.0 * d.false_alarm_rate,
                100.0 * d.mismatch_normal,
                100.0 * d.mismatch_faulty,
                named.join(", "),
                mis.join(", ")
            );
        }
        for d in &self.detection {
            let Some(i) = &d.isolation else { continue };
            let _ = writeln!(
                s,
                "\nIsolation by change point ({}; changed: {}):\n",
                d.method,
                i.changed.join(", ")
            );
            let _ = writeln!(s, "| first named set = changed | delay to the correct name median / p95 [s] | never correct | wrongly named faulty windows | onset error median / p95 [s] | searches per run | search µs median / p95 |");
            let _ = writeln!(s, "|---|---|---|---|---|---|---|");
            let _ = writeln!(
                s,
                "| {:.1} % | {} / {} | {} | {:.2} % | {} / {} | {:.1} | {} / {} |",
                100.0 * i.first_named_correct,
                f(i.correct_delay_median),
                f(i.correct_delay_p95),
                i.never_correct,
                100.0 * i.wrongly_named_share,
                f(i.onset_error_median),
                f(i.onset_error_p95),
                i.searches_per_run,
                i.search_micros_median
                    .map_or("–".into(), |v| format!("{v:.0}")),
                i.search_micros_p95
                    .map_or("–".into(), |v| format!("{v:.0}")),
            );
        }
        s
    }
}

/// The `kfml eval` command line.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// The scenario file.
    #[arg(long)]
    pub scenario: std::path::PathBuf,
    /// Number of seeded runs (seeds 1..=K).
    #[arg(long, default_value_t = 40)]
    pub seeds: u64,
    /// Worker threads (default: the machine's cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where to write the report as JSON (default `out/eval-<scenario>.json`).
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
    #[command(flatten)]
    /// Estimator flags (window, prior, hold, detection settings of the first row).
    pub estimator: crate::cli::EstimatorSettings,
}

/// What `kfml eval` runs, resolved from its flags before any run starts.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// The scenario.
    pub scenario: Scenario,
    /// Its model (the one the estimator is given).
    pub model: Arc<Model>,
    /// The model it is simulated from (its `truth_model`, else `model`).
    pub truth: Arc<Model>,
    /// The estimator settings, the methods compared, the seeds and the threads.
    pub cfg: EvalConfig,
}

impl EvalArgs {
    /// Loads the scenario and resolves the settings (the scenario's suggestions, then the
    /// flags); an error here is bad usage or a bad file.
    pub fn plan(&self) -> anyhow::Result<EvalPlan> {
        let (scenario, model) = kfml_io::files::load_scenario(&self.scenario)?;
        let truth = kfml_io::files::load_truth_model(&self.scenario, &scenario, &model)?;
        let estimator = crate::cli::scenario_estimator_config(&scenario, &model, &self.estimator)?;
        let chosen = estimator.detect.clone();
        let mut methods = vec![chosen.clone()];
        for m in [Method::Lrt, Method::Wald, Method::Threshold] {
            if m != chosen.method {
                methods.push(DetectConfig {
                    method: m,
                    ..chosen.clone()
                });
            }
        }
        let threads = self
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
        let cfg = EvalConfig {
            estimator,
            methods,
            seeds: (1..=self.seeds).collect(),
            threads,
        };
        Ok(EvalPlan {
            scenario,
            model,
            truth,
            cfg,
        })
    }
}

/// Runs `kfml eval` as `plan`ned from `args`: prints the table and writes the JSON report.
pub fn run_cli(args: &EvalArgs, plan: EvalPlan) -> anyhow::Result<()> {
    use anyhow::Context;
    use std::io::IsTerminal;
    let EvalPlan {
        scenario,
        model,
        truth,
        cfg,
    } = plan;
    let bar = if std::io::stderr().is_terminal() {
        let b = indicatif::ProgressBar::new(args.seeds);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} runs, {elapsed} (eta {eta})",
            )
            .expect("valid template"),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let report = evaluate(&model, &truth, &scenario, &cfg, &|| bar.inc(1))?;
    bar.finish_and_clear();
    print!("{}", report.table());
    let path = args.json.clone().unwrap_or_else(|| {
        let stem = args
            .scenario
            .file_stem()
            .map_or("scenario".into(), |s| s.to_string_lossy().into_owned());
        std::path::PathBuf::from(format!("out/eval-{stem}.json"))
    });
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    eprintln!("report written to {}", path.display());
    Ok(())
}
