//! Numerical faults (issue 6, item 3), one test each: data that make the window likelihood
//! non-finite, a non-positive innovation covariance S, an optimiser that runs off to the edge of
//! a parameter's domain, the iteration cap, a huge input outlier, a frozen sensor, a gap of
//! minutes and a gap no discretisation survives. In every case the stream keeps running: each
//! sample gets an estimate, a failed fit keeps the last good estimate and says `converged:
//! false`, the estimator counts it, and no NaN reaches an estimate.

use std::sync::Arc;

use kfml_core::data::{parse_csv, DataSet};
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::filter::FilterError;
use kfml_core::fit::FitError;
use kfml_core::model::Model;
use kfml_core::wire::Estimate;

fn robot() -> Arc<Model> {
    let text = include_str!("../../config/models/robot-joint.json");
    Arc::new(Model::from_json(text, "robot-joint.json").unwrap())
}

/// Case a, seed 1 (the peer's data): 315 samples, dt = 0.1 s.
fn case_a(model: &Model) -> DataSet {
    parse_csv(
        include_str!("../data/case_a_seed1.data.csv"),
        model,
        "case a",
    )
    .unwrap()
}

/// Runs the robot estimator over case a, `alter(k, t, u, y)` changing sample k first.
fn run(
    cfg: EstimatorConfig,
    alter: impl Fn(usize, &mut f64, &mut [f64], &mut [f64]),
) -> (Vec<Estimate>, Estimator) {
    let (ests, _, est) = run_typed(cfg, alter);
    (ests, est)
}

/// [`run`], with each sample's typed fit failure beside its estimate.
fn run_typed(
    cfg: EstimatorConfig,
    alter: impl Fn(usize, &mut f64, &mut [f64], &mut [f64]),
) -> (Vec<Estimate>, Vec<Option<FitError>>, Estimator) {
    let model = robot();
    let data = case_a(&model);
    let mut est = Estimator::new("s", model, cfg);
    let (mut ests, mut errors) = (vec![], vec![]);
    for k in 0..data.len() {
        let (mut t, mut u, mut y) = (
            data.t[k],
            data.u[k..k + 1].to_vec(),
            data.y[2 * k..2 * k + 2].to_vec(),
        );
        alter(k, &mut t, &mut u, &mut y);
        let e = est.step(t, &u, &y, true).expect("a valid sample");
        let error = est.fit_error().cloned();
        // The estimate says the same in words.
        assert_eq!(
            e.fit.as_ref().and_then(|f| f.error.clone()),
            error.as_ref().map(ToString::to_string)
        );
        ests.push(e);
        errors.push(error);
    }
    (ests, errors, est)
}

fn params(e: &Estimate) -> Vec<f64> {
    e.parameters.values().copied().collect()
}

fn converged(e: &Estimate) -> bool {
    e.fit.as_ref().is_some_and(|f| f.converged)
}

/// Every number in every estimate is finite.
fn assert_finite(ests: &[Estimate]) {
    for e in ests {
        let nums = params(e)
            .into_iter()
            .chain(e.state.x.iter().copied())
            .chain(e.state.var.iter().copied());
        for v in nums {
            assert!(v.is_finite(), "seq {}: non-finite number in {e:?}", e.seq);
        }
        if let Some(nll) = e.fit.as_ref().and_then(|f| f.nll) {
            assert!(nll.is_finite());
        }
    }
}

/// Every fit that did not converge kept the estimate of the sample before; returns how many.
fn assert_failed_fits_keep_the_estimate(ests: &[Estimate]) -> u64 {
    let mut failed = 0;
    for w in ests.windows(2) {
        if w[1].fit.is_some() && !converged(&w[1]) {
            assert_eq!(params(&w[1]), params(&w[0]), "seq {}", w[1].seq);
            assert!(w[1].fit.as_ref().unwrap().error.is_some());
            failed += 1;
        }
    }
    failed
}

#[test]
fn a_non_finite_likelihood_keeps_the_last_good_estimate() {
    // y = 1e200 is a finite number (the intake accepts it), but its squared innovation
    // overflows: the window NLL is non-finite for every candidate while the sample is in the
    // filter span (lead-in L = N plus window N = 60 samples).
    let (ests, errors, est) = run_typed(EstimatorConfig::default(), |k, _, _, y| {
        if k == 50 {
            y[0] = 1e200;
        }
    });
    assert_finite(&ests);
    let good = params(&ests[49]);
    assert!(converged(&ests[49]));
    for (e, error) in ests[50..110].iter().zip(&errors[50..110]) {
        let f = e.fit.as_ref().unwrap();
        assert!(!f.converged && f.nll.is_none(), "seq {}: {f:?}", e.seq);
        // At the start (warm from the last good estimate) or, where the search got under way
        // and every point it tried was infeasible, at its end.
        assert!(
            matches!(
                error,
                Some(FitError::Nll {
                    source: FilterError::NonFinite,
                    ..
                }) | Some(FitError::NonFiniteOptimum(_))
            ),
            "seq {}: {error:?}",
            e.seq
        );
        assert_eq!(params(e), good, "seq {}", e.seq);
    }
    assert!(
        converged(&ests[110]),
        "the fits resume once the sample left the span"
    );
    assert_eq!(
        assert_failed_fits_keep_the_estimate(&ests),
        est.failed_fits()
    );
    assert_eq!(est.failed_fits(), 60);
    assert_eq!(ests.len(), 315);
}

#[test]
fn a_non_positive_innovation_covariance_fails_the_fits_not_the_stream() {
    // No process noise, an exactly known start (P0 = 0) and R = rho with rho = 0 at the initial
    // guess: S = 0 at every sample, so no measurement update and no NLL can be computed.
    let model = Model::from_json(
        r#"{"name": "negative-r", "states": ["x"], "inputs": [], "outputs": ["y"],
            "parameters": {"a": {"nominal": 1, "initial": 1, "positive": true},
                           "rho": {"nominal": 0.1, "initial": 0, "min": -1, "max": 1}},
            "A": [["-a"]], "G": [[0]], "C": [[1]], "R": [["rho"]],
            "x0": [0], "P0": [[0]]}"#,
        "negative-r.json",
    )
    .unwrap();
    let cfg = EstimatorConfig {
        window: 10,
        ..Default::default()
    };
    let mut est = Estimator::new("s", Arc::new(model), cfg);
    let mut errors = vec![];
    let ests: Vec<Estimate> = (0..40)
        .map(|k| {
            let y = [(0.7 * k as f64).sin()];
            let e = est.step(0.1 * k as f64, &[], &y, true).unwrap();
            errors.push(est.fit_error().cloned());
            e
        })
        .collect();
    assert_finite(&ests);
    // The running filter cannot take a measurement either: after N = 10 samples of only
    // predicting it restarts with a new window (k = 10, 20, 30), so one fit per 10 samples.
    let fitted: Vec<u64> = ests
        .iter()
        .filter(|e| e.fit.is_some())
        .map(|e| e.seq)
        .collect();
    assert_eq!(fitted, vec![9, 19, 29, 39]);
    assert_eq!((est.failed_fits(), est.window_resets()), (4, 3));
    for (e, error) in ests.iter().zip(&errors).filter(|(e, _)| e.fit.is_some()) {
        let f = e.fit.as_ref().unwrap();
        assert!(!f.converged, "{f:?}");
        assert!(
            matches!(
                error,
                Some(FitError::Nll {
                    source: FilterError::NotPositiveDefinite,
                    ..
                })
            ),
            "{error:?}"
        );
        assert!(f
            .error
            .as_deref()
            .unwrap()
            .ends_with("not positive definite"));
        assert_eq!(params(e), vec![1.0, 0.0]);
    }
}

#[test]
fn an_optimiser_running_off_to_the_edge_of_a_domain_is_refused() {
    // An encoder spike of 1e6 rad at k = 50 ruins the running filter's state for a long time;
    // the later fits "converge" with theta = 0 or 10 or sigma = 0, the edges of their domains
    // (z → ±∞ in the optimiser's coordinates). They are refused as diverged, and p̂ is kept.
    // Which of the ruined windows' fits end at an edge and which stall is chaotic (it moves with
    // the last bit of a rounding): the test holds the invariants, not those counts (measured:
    // 101–102 of 107 refused as diverged, the rest stalled).
    let (ests, errors, est) = run_typed(EstimatorConfig::default(), |k, _, _, y| {
        if k == 50 {
            y[0] = 1e6;
        }
    });
    assert_finite(&ests);
    let diverged: Vec<u64> = ests
        .iter()
        .zip(&errors)
        .filter(|(_, error)| matches!(error, Some(FitError::Diverged { .. })))
        .map(|(e, _)| e.seq)
        .collect();
    let recovered = 50 + ests[50..].iter().position(converged).unwrap();
    // Every fit from the spike until the window has cleared it fails, most as diverged.
    assert!((140..=170).contains(&recovered), "recovered at {recovered}");
    assert!(diverged
        .iter()
        .all(|&k| (50..recovered as u64).contains(&k)));
    assert!(diverged.len() >= 40, "{} diverged", diverged.len());
    let good = params(&ests[49]);
    for e in &ests[50..recovered] {
        assert_eq!(params(e), good, "seq {}", e.seq);
    }
    assert_eq!(
        assert_failed_fits_keep_the_estimate(&ests),
        est.failed_fits()
    );
    assert_eq!(est.failed_fits() as usize, recovered - 50);
}

#[test]
fn the_iteration_cap_keeps_the_last_good_estimate() {
    // One BFGS iteration from the cold start (0.3, 0.9) never meets the gradient test.
    let mut cfg = EstimatorConfig::default();
    cfg.fit.max_iters = 1;
    let (ests, errors, est) = run_typed(cfg, |_, _, _, _| {});
    assert_finite(&ests);
    for (e, error) in ests.iter().zip(&errors).skip(29) {
        let f = e.fit.as_ref().unwrap();
        assert!(!f.converged && f.iterations == 1, "{f:?}");
        assert_eq!(error, &Some(FitError::IterationCap), "{f:?}");
        assert_eq!(params(e), vec![0.3, 0.9]);
    }
    assert_eq!(est.failed_fits(), 315 - 29);
}

#[test]
fn a_huge_input_outlier_keeps_the_last_good_estimate() {
    // u = 1e300 at k = 50 drives the predicted state to ~1e297: every window containing it has
    // a non-finite NLL.
    let (ests, est) = run(EstimatorConfig::default(), |k, _, u, _| {
        if k == 50 {
            u[0] = 1e300;
        }
    });
    assert_finite(&ests);
    // The running filter cannot take the measurements after it: once it has only predicted for
    // N = 30 samples it restarts from (x0, P0) with a new window (k = 81), and the fits resume
    // when that window is full (k = 110), tracking the fault of case a (θ = 1.5, σ = 10).
    let good = params(&ests[50]);
    for e in &ests[51..110] {
        assert!(!converged(e), "seq {}", e.seq);
        assert_eq!(params(e), good, "seq {}", e.seq);
    }
    let restart = 51 + ests[51..].iter().position(|e| e.window.len == 1).unwrap();
    assert_eq!((restart, est.window_resets()), (81, 1));
    assert!(ests[110..].iter().all(converged));
    assert!(
        (params(&ests[200])[0] - 1.5).abs() < 0.1,
        "{:?}",
        params(&ests[200])
    );
    assert_eq!(
        assert_failed_fits_keep_the_estimate(&ests),
        est.failed_fits()
    );
    assert_eq!(est.failed_fits(), 30);
}

#[test]
fn a_frozen_sensor_is_not_fitted() {
    // The tacho sticks at its k = 45 reading. Once the whole window (N = 30) holds that value
    // the fits are refused as frozen and p̂ stays where the last converged fit left it.
    let (ests, errors, est) = run_typed(EstimatorConfig::default(), |k, _, _, y| {
        if k >= 45 {
            y[1] = -0.1234;
        }
    });
    assert_finite(&ests);
    let frozen_from = 45 + 30 - 1;
    let kept = params(&ests[frozen_from - 1]);
    for (e, error) in ests.iter().zip(&errors).skip(frozen_from) {
        let f = e.fit.as_ref().unwrap();
        assert!(!f.converged, "{f:?}");
        assert!(
            matches!(error, Some(FitError::FrozenSensor { output }) if output == "tacho"),
            "{error:?}"
        );
        assert_eq!(params(e), kept);
    }
    assert_eq!(
        assert_failed_fits_keep_the_estimate(&ests),
        est.failed_fits()
    );
    // The 241 frozen windows (k ≥ 74), and some of the partly frozen ones (k = 45–73), whose
    // fits can drive θ to its domain edge: refused as diverged, the estimate kept (measured: 2–4
    // of them; which ones moves with the last bit of a rounding).
    let failed = est.failed_fits();
    assert!((241..241 + 29).contains(&failed), "{failed} failed fits");
}

#[test]
fn a_gap_of_minutes_resets_the_window() {
    // The sensor goes quiet for 10 minutes after k = 49 (6000 sampling intervals; max_gap is
    // 50): the window restarts at k = 50, no fit runs until N = 30 samples after the gap are
    // in, and p̂ stays at its value before the gap.
    let (ests, est) = run(EstimatorConfig::default(), |k, t, _, _| {
        if k >= 50 {
            *t += 600.0;
        }
    });
    assert_finite(&ests);
    assert_eq!(est.window_resets(), 1);
    let before = params(&ests[49]);
    assert!(converged(&ests[49]));
    for (i, e) in ests[50..79].iter().enumerate() {
        assert!(e.fit.is_none(), "seq {}", e.seq);
        assert_eq!((e.window.len, e.window.t_start), (i + 1, ests[50].t));
        assert_eq!(params(e), before);
    }
    assert_eq!(ests[79].window.len, 30);
    assert!(converged(&ests[79]), "{:?}", ests[79].fit);
    assert!(ests[79..].iter().all(converged));
}

#[test]
fn a_gap_too_long_to_discretise_never_puts_nan_in_an_estimate() {
    // With the gap rule off, a gap of 1e12 s overflows e^{A dt}: the running filter restarts
    // from the model's (x0, P0) and counts a reset, instead of publishing NaN variances.
    let cfg = EstimatorConfig {
        max_gap: 0.0,
        ..Default::default()
    };
    let (ests, est) = run(cfg, |k, t, _, _| {
        if k >= 50 {
            *t += 1e12;
        }
    });
    assert_finite(&ests);
    assert_eq!(est.window_resets(), 1);
    assert_eq!(ests[50].window.len, 1);
    assert_eq!(ests[79].window.len, 30);
}
