//! Distribution of the warm window-fit time over whole sliding runs (issue 5's fit targets).
//!
//!     cargo bench --bench fits [-- ROUNDS]
//!
//! Runs the estimator over the shipped reference data (case a, N = 30; case b, N = 10), with
//! both window priors, ROUNDS times (default 5), and prints the median, p90, p99 and max of each
//! fit's own wall time (`fit.micros`, cold first windows excluded), of the whole step (fit,
//! window pass, smoother, decision) and of the whole step of windows without an alarm. Compare
//! with the peer's 7.8–8.0 ms CPU per fit.
//!
//! Then the change-point search of the `lrt` decision (`kfml_core::isolate`): the wall time of
//! every search over the same runs and over seeds 1–5 of the θ-only and σ-only fault scenarios
//! (refilter prior, N = 30), and the searches per run.

use std::sync::Arc;
use std::time::Instant;

use kfml_core::data::{parse_csv, DataSet};
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::model::Model;
use kfml_core::sim::{simulate, Scenario};

fn quantiles(mut v: Vec<f64>) -> (f64, f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    let q = |q: f64| kfml_core::stats::quantile_sorted(&v, q).unwrap_or(f64::NAN);
    (q(0.5), q(0.9), q(0.99), q(1.0))
}

fn main() {
    let rounds: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(5);
    let model = Arc::new(
        Model::from_json(
            include_str!("../config/models/robot-joint.json"),
            "robot-joint.json",
        )
        .unwrap(),
    );
    let cases = [
        ("a", 30, include_str!("../tests/data/case_a_seed1.data.csv")),
        ("b", 10, include_str!("../tests/data/case_b_seed1.data.csv")),
    ];
    println!("warm window fits, {rounds} rounds; µs: median / p90 / p99 / max");
    for (case, n, csv) in cases {
        let data = parse_csv(csv, &model, case).unwrap();
        for prior in ["running", "refilter"] {
            let (mut fits, mut steps, mut quiet) = (Vec::new(), Vec::new(), Vec::new());
            for _ in 0..rounds {
                let cfg = EstimatorConfig {
                    window: n,
                    prior: prior.parse().unwrap(),
                    ..Default::default()
                };
                let mut est = Estimator::new("bench", model.clone(), cfg);
                for k in 0..data.len() {
                    let started = Instant::now();
                    let e = est.step_data(&data, k, true).unwrap();
                    let step = started.elapsed().as_secs_f64() * 1e6;
                    // The first fit of a run is cold (no warm start): not counted.
                    if k >= n {
                        if let Some(f) = &e.fit {
                            fits.push(f.micros as f64);
                            steps.push(step);
                            if !e.fault.active {
                                quiet.push(step);
                            }
                        }
                    }
                }
            }
            let (f50, f90, f99, fmax) = quantiles(fits.clone());
            let (s50, s90, s99, smax) = quantiles(steps);
            let (q50, ..) = quantiles(quiet);
            println!(
                "case {case} N = {n:>2} {prior:>8}: fit {f50:>6.1} / {f90:>6.1} / {f99:>6.1} / {fmax:>7.1}   step {s50:>6.1} / {s90:>6.1} / {s99:>6.1} / {smax:>7.1}   no-alarm step median {q50:>6.1}   ({} fits)",
                fits.len()
            );
        }
    }

    println!("change-point searches (refilter, default decision); µs: median / p90 / p99 / max");
    let mut runs: Vec<(String, usize, DataSet)> = cases
        .iter()
        .map(|(case, n, csv)| {
            (
                format!("case {case}"),
                *n,
                parse_csv(csv, &model, case).unwrap(),
            )
        })
        .collect();
    for (name, text) in [
        (
            "theta-fault",
            include_str!("../config/scenarios/theta-fault.json"),
        ),
        (
            "sigma-fault",
            include_str!("../config/scenarios/sigma-fault.json"),
        ),
    ] {
        let sc = Scenario::from_json(text, name).unwrap();
        for seed in 1..=5 {
            runs.push((
                format!("{name} seed {seed}"),
                30,
                simulate(&model, &sc, seed).unwrap(),
            ));
        }
    }
    let mut all = Vec::new();
    for (name, n, data) in &runs {
        let mut micros = Vec::new();
        for _ in 0..rounds {
            let cfg = EstimatorConfig {
                window: *n,
                ..Default::default()
            };
            let mut est = Estimator::new("bench", model.clone(), cfg);
            for k in 0..data.len() {
                est.step_data(data, k, true).unwrap();
                if est.searched() {
                    micros.push(est.isolation().unwrap().micros as f64);
                }
            }
        }
        let per_run = micros.len() as f64 / rounds as f64;
        all.extend(micros.iter().copied());
        let (m50, m90, m99, mmax) = quantiles(micros);
        println!(
            "{name:>20}: {per_run:>4.1} searches per run, {m50:>6.0} / {m90:>6.0} / {m99:>6.0} / {mmax:>6.0}"
        );
    }
    let count = all.len();
    let (m50, m90, m99, mmax) = quantiles(all);
    println!(
        "{:>20}: {count} searches, {m50:>6.0} / {m90:>6.0} / {m99:>6.0} / {mmax:>6.0}",
        "all"
    );
}
