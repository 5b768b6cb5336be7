//! `kfml fit` through the built binary, against the independent peer implementation's sliding
//! runs (tests/data/*.peer-results.csv, statsmodels), with the paper's `running` prior.

use std::process::Command;

use kfml_core::wire::{Estimate, FaultEvent};

fn fit(data: &str, window: &str, extra: &[&str]) -> Vec<Estimate> {
    parse_lines(&fit_stdout(data, window, extra))
}

/// One JSON value per line.
fn parse_lines<T: serde::de::DeserializeOwned>(text: &str) -> Vec<T> {
    text.lines()
        .map(|l| serde_json::from_str(l).expect("each line is one JSON object"))
        .collect()
}

/// The stdout of `kfml fit`, the fits' wall times blanked.
fn fit_stdout(data: &str, window: &str, extra: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_kfml"))
        .args([
            "fit",
            "--model",
            "config/models/robot-joint.json",
            "--window",
            window,
        ])
        .args(extra)
        .arg(data)
        .output()
        .expect("run kfml fit");
    assert!(
        out.status.success(),
        "kfml fit failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut blanked = String::with_capacity(text.len());
    let mut rest = text.as_str();
    while let Some(i) = rest.find("\"micros\":") {
        let (head, tail) = rest.split_at(i + "\"micros\":".len());
        blanked.push_str(head);
        blanked.push('0');
        rest = tail.trim_start_matches(|c: char| c.is_ascii_digit());
    }
    blanked.push_str(rest);
    blanked
}

fn peer_rows(path: &str) -> Vec<(f64, f64)> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            (f[2], f[3])
        })
        .collect()
}

fn compare(case: &str, window: usize) {
    let ests = fit(
        &format!("tests/data/case_{case}_seed1.data.csv"),
        &window.to_string(),
        &["--prior", "running"],
    );
    let peer = peer_rows(&format!("tests/data/case_{case}_seed1.peer-results.csv"));
    assert_eq!(ests.len(), 315);
    assert_eq!(peer.len(), 315);
    let mut worst = (0.0f64, 0);
    for (k, (e, (th, sg))) in ests.iter().zip(&peer).enumerate() {
        assert_eq!(e.seq, k as u64);
        if k + 1 < window {
            assert!(e.fit.is_none(), "no fit before the first window");
            continue;
        }
        let d = (e.parameters["theta"] / th - 1.0)
            .abs()
            .max((e.parameters["sigma"] / sg - 1.0).abs());
        if d > worst.0 {
            worst = (d, k);
        }
        let fit = e.fit.as_ref().unwrap();
        assert!(fit.converged, "M = {k}: {fit:?}");
    }
    eprintln!(
        "case {case}: worst relative difference of θ̂, σ̂ to the peer {:.2e} at M = {}",
        worst.0, worst.1
    );
    assert!(worst.0 < 1e-3, "case {case}: {worst:?}");
}

#[test]
fn running_prior_matches_peer_case_a() {
    compare("a", 30);
}

#[test]
fn running_prior_matches_peer_case_b() {
    compare("b", 10);
}

#[test]
fn estimates_follow_the_wire_schema() {
    let ests = fit("tests/data/case_a_seed1.data.csv", "30", &[]);
    let raw = serde_json::to_value(&ests[100]).unwrap();
    for key in [
        "stream",
        "t",
        "seq",
        "parameters",
        "std",
        "fault",
        "state",
        "smoothed",
        "fit",
        "window",
    ] {
        assert!(raw.get(key).is_some(), "missing {key}");
    }
    let keys: Vec<&String> = raw["parameters"].as_object().unwrap().keys().collect();
    assert_eq!(
        keys,
        ["theta", "sigma"],
        "parameters keep the model's order"
    );
    assert_eq!(raw["smoothed"]["t"].as_array().unwrap().len(), 30);
    assert_eq!(raw["smoothed"]["x"][0].as_array().unwrap().len(), 4);
    assert_eq!(raw["window"]["len"], 30);
    assert!((raw["window"]["t_start"].as_f64().unwrap() - 7.1).abs() < 1e-9);
    assert!(serde_json::to_value(&ests[0]).unwrap()["fit"].is_null());
}

#[test]
fn fault_events_are_written_offline_as_the_daemon_publishes_them() {
    // Case a: θ 1 → 1.5 and σ 1 → 10 at t = 10 s; the default decision (lrt) raises the fault
    // at 10.1 s with its onset at 10.0 s and nothing named yet, then its change-point search
    // names σ (10.2 s) and both (10.5 s, while the window's p̂ still straddles the change).
    let data = "tests/data/case_a_seed1.data.csv";
    let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("fit-faults.jsonl");
    let _ = std::fs::remove_file(&path);
    let with = fit_stdout(data, "30", &["--faults", path.to_str().unwrap()]);
    assert_eq!(
        with,
        fit_stdout(data, "30", &[]),
        "--faults leaves stdout as it was"
    );
    let ests: Vec<Estimate> = parse_lines(&with);
    let events: Vec<FaultEvent> = parse_lines(&std::fs::read_to_string(&path).unwrap());
    let first = events.first().expect("a fault event");
    assert!(first.active && (10.0..11.0).contains(&first.t), "{first:?}");
    assert_eq!(first.onset, Some(10.0), "{first:?}");
    let both = events
        .iter()
        .find(|e| e.parameters.contains_key("theta") && e.parameters.contains_key("sigma"))
        .expect("an event naming theta and sigma");
    assert!((10.0..11.0).contains(&both.t), "{both:?}");
    assert!(both.parameters["theta"].deviation > 0.05, "{both:?}");
    assert!(both.parameters["sigma"].deviation > 2.0, "{both:?}");
    // Each event is a change of the estimates' decision, at its estimate, with its numbers.
    let mut decision = (false, vec![], None);
    let mut seen = 0;
    for e in &ests {
        let now = (e.fault.active, e.fault.parameters.clone(), e.fault.kind);
        if now != decision {
            let ev = &events[seen];
            seen += 1;
            assert_eq!(
                (ev.stream.as_str(), ev.t, ev.active, ev.kind, ev.onset),
                ("robot", e.t, e.fault.active, e.fault.kind, e.fault.onset)
            );
            let named: Vec<&String> = ev.parameters.keys().collect();
            assert_eq!(named, e.fault.parameters.iter().collect::<Vec<_>>());
            for (name, d) in &ev.parameters {
                assert_eq!((d.estimate, d.nominal), (e.parameters[name], 1.0));
                assert_eq!(d.deviation, d.estimate - 1.0);
            }
            decision = now;
        }
    }
    assert_eq!(seen, events.len());
}

#[test]
fn an_unwritable_fault_file_exits_with_1_and_names_it() {
    let out = Command::new(env!("CARGO_BIN_EXE_kfml"))
        .args(["fit", "--model", "config/models/robot-joint.json"])
        .args(["--faults", "no-such-dir/faults.jsonl"])
        .arg("tests/data/case_a_seed1.data.csv")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no-such-dir/faults.jsonl"), "{err}");
}

#[test]
fn bad_usage_exits_with_2_and_names_the_file() {
    let out = Command::new(env!("CARGO_BIN_EXE_kfml"))
        .args([
            "fit",
            "--model",
            "config/scenarios/case-a.json",
            "tests/data/case_a_seed1.data.csv",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("case-a.json"), "{err}");
}

#[test]
fn simulate_is_deterministic_per_seed() {
    let sim = |seed: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_kfml"))
            .args([
                "simulate",
                "--scenario",
                "config/scenarios/case-b.json",
                "--seed",
                seed,
            ])
            .output()
            .unwrap();
        assert!(out.status.success());
        out.stdout
    };
    let a = sim("7");
    assert_eq!(a, sim("7"));
    assert_ne!(a, sim("8"));
    let text = String::from_utf8(a).unwrap();
    assert!(text.starts_with("t,i_c,encoder,tacho,x.Omega,x.dOmega,x.eps,x.deps,p.theta,p.sigma\n"));
    assert_eq!(text.lines().count(), 316);
}

#[test]
fn a_mismatch_scenario_is_simulated_from_its_truth_model_and_reported_as_mismatch() {
    // The encoder reads through a 5 ms lag (a fifth state, `enc`) that the estimator's model
    // lacks: many windows fail the adequacy test at p̂, and each such window is a `mismatch`
    // fault that names no parameter.
    let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("encoder-lag.csv");
    let out = Command::new(env!("CARGO_BIN_EXE_kfml"))
        .args([
            "simulate",
            "--scenario",
            "config/scenarios/mismatch-encoder-lag.json",
            "--seed",
            "1",
            "--out",
        ])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = std::fs::read_to_string(&path).unwrap();
    assert!(
        csv.starts_with(
            "t,i_c,encoder,tacho,x.Omega,x.dOmega,x.eps,x.deps,x.enc,p.theta,p.sigma\n"
        ),
        "{}",
        &csv[..100]
    );
    let ests = fit(path.to_str().unwrap(), "30", &[]);
    let normal: Vec<&Estimate> = ests
        .iter()
        .filter(|e| e.fit.is_some() && e.t < 20.0)
        .collect();
    let inadequate: Vec<&&Estimate> = normal
        .iter()
        .filter(|e| !e.adequacy.as_ref().unwrap().adequate)
        .collect();
    eprintln!(
        "{} of {} healthy windows inadequate",
        inadequate.len(),
        normal.len()
    );
    assert!(inadequate.len() * 4 > normal.len(), "{}", inadequate.len());
    for e in ests
        .iter()
        .filter(|e| e.adequacy.as_ref().is_some_and(|a| !a.adequate))
    {
        // Before the fault at 20 s an inadequate window is a mismatch naming nothing; from it on
        // it may instead be the parameter fault that a decisive change-point hypothesis explains
        // (then with the search's onset).
        let explained = e.t >= 20.0
            && e.fault.kind == Some(kfml_core::detect::FaultKind::Parameter)
            && e.fault.onset.is_some();
        if !explained {
            assert_eq!(
                e.fault.kind,
                Some(kfml_core::detect::FaultKind::Mismatch),
                "t = {}",
                e.t
            );
            assert!(
                e.fault.active && e.fault.parameters.is_empty(),
                "t = {}",
                e.t
            );
        }
    }
}
