//! Issue acceptance on simulated data: estimation accuracy and fault detection of the default
//! estimator on the paper's cases a and b, seeds 1–5 (simulated by kfml's own simulator).

use std::path::Path;

use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::wire::Estimate;
use kfml_io::files::load_scenario;

struct Run {
    estimates: Vec<Estimate>,
    theta_true: Vec<f64>,
}

fn run_case(scenario: &str, seed: u64) -> Run {
    let (sc, model) = load_scenario(Path::new(scenario)).unwrap();
    let data = kfml_core::sim::simulate(&model, &sc, seed).unwrap();
    let cfg = EstimatorConfig {
        window: sc.window.unwrap(),
        ..Default::default()
    };
    let mut est = Estimator::new("robot", model.clone(), cfg);
    let np = model.n_params();
    let estimates = (0..data.len())
        .map(|k| est.step_data(&data, k, true).unwrap())
        .collect();
    let p = data.p.clone().unwrap();
    Run {
        estimates,
        theta_true: (0..data.len()).map(|k| p[k * np]).collect(),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Relative θ̂ errors of the windows entirely before (normal) and entirely after (faulty) 10 s.
fn regime_errors(run: &Run, window: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut normal, mut faulty) = (vec![], vec![]);
    for (k, e) in run.estimates.iter().enumerate() {
        if k + 1 < window {
            continue;
        }
        let rel = (e.parameters["theta"] / run.theta_true[k] - 1.0).abs();
        if e.t < 10.0 - 1e-9 {
            normal.push(rel);
        } else if e.window.t_start >= 10.0 - 1e-9 {
            faulty.push(rel);
        }
    }
    (normal, faulty)
}

fn theta_flag(e: &Estimate) -> bool {
    e.fault.parameters.iter().any(|p| p == "theta")
}

#[test]
fn case_a_accuracy_and_detection_seeds_1_to_5() {
    let (mut normal, mut faulty) = (vec![], vec![]);
    for seed in 1..=5 {
        let run = run_case("config/scenarios/case-a.json", seed);
        let (n, f) = regime_errors(&run, 30);
        normal.extend(n);
        faulty.extend(f);
        let false_alarms: Vec<f64> = run
            .estimates
            .iter()
            .filter(|e| e.t < 10.0 - 1e-9 && theta_flag(e))
            .map(|e| e.t)
            .collect();
        assert!(
            false_alarms.is_empty(),
            "seed {seed}: θ false alarms at {false_alarms:?}"
        );
        let raised = run
            .estimates
            .iter()
            .find(|e| e.t >= 10.0 - 1e-9 && theta_flag(e))
            .map(|e| e.t);
        let delay = raised.map(|t| t - 10.0);
        eprintln!("case a seed {seed}: θ fault raised at {raised:?} (delay {delay:?} s)");
        assert!(
            delay.is_some_and(|d| d <= 1.2 + 1e-9),
            "seed {seed}: θ fault raised at {raised:?}"
        );
    }
    let (mn, mf) = (median(normal), median(faulty));
    eprintln!("case a: θ̂ median relative error normal {mn:.4}, faulty {mf:.4}");
    assert!(mn <= 0.01, "normal regime median error {mn}");
    assert!(mf <= 0.03, "faulty regime median error {mf}");
}

#[test]
fn case_b_accuracy_seeds_1_to_5() {
    let mut all = vec![];
    for seed in 1..=5 {
        let run = run_case("config/scenarios/case-b.json", seed);
        let (n, f) = regime_errors(&run, 10);
        all.extend(n);
        all.extend(f);
    }
    let m = median(all);
    eprintln!("case b: θ̂ median relative error {m:.4}");
    assert!(m <= 0.04, "case b median error {m}");
}
