//! Distribution of the warm window-fit time over whole sliding runs (issue 5's fit targets).
//!
//!     cargo bench --bench fits [-- ROUNDS]
//!
//! Runs the estimator over the shipped reference data (case a, N = 30; case b, N = 10), with
//! both window priors, ROUNDS times (default 5), and prints the median, p90, p99 and max of each
//! fit's own wall time (`fit.micros`, cold first windows excluded) and of the whole step
//! (fit, window pass, smoother, decision). Compare with the peer's 7.8–8.0 ms CPU per fit.

use std::sync::Arc;
use std::time::Instant;

use kfml_core::data::parse_csv;
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::model::Model;

fn quantiles(mut v: Vec<f64>) -> (f64, f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    let q = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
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
            let (mut fits, mut steps) = (Vec::new(), Vec::new());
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
                        }
                    }
                }
            }
            let (f50, f90, f99, fmax) = quantiles(fits.clone());
            let (s50, s90, s99, smax) = quantiles(steps);
            println!(
                "case {case} N = {n:>2} {prior:>8}: fit {f50:>6.1} / {f90:>6.1} / {f99:>6.1} / {fmax:>7.1}   step {s50:>6.1} / {s90:>6.1} / {s99:>6.1} / {smax:>7.1}   ({} fits)",
                fits.len()
            );
        }
    }
}
