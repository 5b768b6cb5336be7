//! The command lines of `kfml serve`, `fit`, `eval` and `demo`: exit codes, error messages
//! (a bad estimator setting names its flag, or its file and key, in every command), outputs.

use std::process::Command;

use crate::common::*;

/// A config with a misspelt key: exit 2, the message names the file and the key.
#[test]
fn bad_config_is_a_usage_error_naming_file_and_field() {
    let dir = std::env::temp_dir().join(format!("kfml-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.json");
    std::fs::write(&path, r#"{"model": "m.json", "estimator": {"windw": 3}}"#).unwrap();
    let out = Command::new(kfml_bin())
        .args(["serve", "-c"])
        .arg(&path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("bad.json") && err.contains("windw"), "{err}");

    let out = Command::new(kfml_bin()).args(["serve"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--model"));

    let out = Command::new(kfml_bin())
        .args(["serve", "-c"])
        .arg(repo("config/kfml.json"))
        .args(["--alpha", "3"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--alpha"));
    std::fs::remove_dir_all(&dir).ok();
}

fn run(args: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new(kfml_bin()).args(args).output().unwrap();
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    (out.status.code(), text(&out.stdout), text(&out.stderr))
}

/// Asserts exit code 2 with a message on stderr that names `what`, and nothing on stdout.
fn assert_usage_error(args: &[&str], what: &str) {
    let (code, stdout, stderr) = run(args);
    assert_eq!(code, Some(2), "{args:?}: {stderr}");
    assert!(stderr.contains(what), "{args:?}: no {what:?} in {stderr}");
    assert!(stdout.is_empty(), "{args:?}: {stdout}");
}

/// A bad estimator flag is a usage error naming the flag in `fit`, `eval` and `serve`, as a
/// bad value in a config file names the file and the key.
#[test]
fn bad_estimator_settings_are_usage_errors_in_every_command() {
    let model = repo("config/models/robot-joint.json");
    let data = repo("tests/data/case_a_seed1.data.csv");
    let scenario = repo("config/scenarios/case-b.json");
    let (model, data, scenario) = (
        model.to_str().unwrap(),
        data.to_str().unwrap(),
        scenario.to_str().unwrap(),
    );
    let fit = |flags: &[&str], what: &str| {
        let mut v = vec!["fit", "--model", model];
        v.extend_from_slice(flags);
        v.push(data);
        assert_usage_error(&v, what);
    };
    fit(&["--alpha=-1"], "--alpha: -1 must be in (0, 0.5)");
    fit(&["--persistence", "0"], "--persistence: must be at least 1");
    fit(&["--window", "1"], "--window: 1 is too short");
    fit(&["--max-gap", "nan"], "--max-gap: NaN must be a number ≥ 0");
    fit(&["--inflate", "0.5"], "--inflate");
    fit(
        &["--alpha-model", "0.5"],
        "--alpha-model: 0.5 must be in (0, 0.5)",
    );
    fit(
        &["--baseline-s", "0"],
        "--baseline-s: 0 must be a positive number",
    );
    fit(
        &["--baseline", "no-such-baseline.json"],
        "no-such-baseline.json",
    );
    let eval = |flags: &[&str], what: &str| {
        let mut v = vec!["eval", "--scenario", scenario, "--seeds", "1"];
        v.extend_from_slice(flags);
        assert_usage_error(&v, what);
    };
    eval(&["--persistence", "0"], "--persistence: must be at least 1");
    eval(&["--alpha-name", "0.5"], "--alpha-name");
    let serve = |flags: &[&str], what: &str| {
        let mut v = vec!["serve", "--model", model];
        v.extend_from_slice(flags);
        assert_usage_error(&v, what);
    };
    serve(&["--persistence", "0"], "--persistence");
    serve(&["--alpha=-1"], "--alpha");
    serve(&["--window", "1"], "--window");
    serve(&["--alpha-model", "0"], "--alpha-model");
    serve(&["--baseline-s=-1"], "--baseline-s");

    // In a file: the file and the key; a bad flag over the file's value is named as the flag.
    let dir = std::env::temp_dir().join(format!("kfml-cli-settings-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad-alpha.json");
    std::fs::write(
        &cfg,
        format!(r#"{{"model": {model:?}, "estimator": {{"alpha": 2}}}}"#),
    )
    .unwrap();
    let cfg = cfg.to_str().unwrap();
    assert_usage_error(
        &["serve", "-c", cfg],
        "bad-alpha.json: field estimator.alpha: 2 must be in (0, 0.5)",
    );
    assert_usage_error(
        &["serve", "-c", cfg, "--alpha", "0.7"],
        "--alpha: 0.7 must be",
    );
    assert_usage_error(
        &["serve", "-c", cfg, "--max-iters", "0"],
        "bad-alpha.json: field estimator.alpha",
    );
    let bad_model = dir.join("bad-alpha-model.json");
    std::fs::write(
        &bad_model,
        format!(r#"{{"model": {model:?}, "estimator": {{"alpha_model": 0.6}}}}"#),
    )
    .unwrap();
    assert_usage_error(
        &["serve", "-c", bad_model.to_str().unwrap()],
        "bad-alpha-model.json: field estimator.alpha_model: 0.6 must be in (0, 0.5)",
    );
    // A scenario's suggested window is checked like a flag, and named by the scenario file.
    let sc = dir.join("short-window.json");
    let text = std::fs::read_to_string(scenario)
        .unwrap()
        .replace("\"window\": 10", "\"window\": 1")
        .replace("\"../models/robot-joint.json\"", &format!("{model:?}"));
    assert!(text.contains("\"window\": 1,"), "{text}");
    std::fs::write(&sc, text).unwrap();
    let sc = sc.to_str().unwrap();
    assert_usage_error(
        &["eval", "--scenario", sc, "--seeds", "1"],
        "short-window.json: field window: 1 is too short",
    );
    // … and the flag overrides the suggestion.
    let json = dir.join("eval.json");
    let (code, _, stderr) = run(&[
        "eval",
        "--scenario",
        sc,
        "--seeds",
        "1",
        "--window",
        "10",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(0), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `kfml calibrate` learns a baseline from a data file with the estimator of `kfml fit`;
/// `kfml fit --baseline FILE` tests against it from the first window; a baseline learnt with
/// another window is refused as bad usage, naming the file.
#[test]
fn calibrate_writes_a_baseline_that_fit_uses() {
    let dir = std::env::temp_dir().join(format!("kfml-calibrate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = repo("config/models/robot-joint.json");
    let data = repo("tests/data/case_b_seed1.data.csv");
    let (model, data) = (model.to_str().unwrap(), data.to_str().unwrap());
    let out = dir.join("b.json");
    let out_s = out.to_str().unwrap();
    let (code, _, stderr) = run(&[
        "calibrate",
        "--model",
        model,
        "--window",
        "10",
        "--hold",
        "zoh",
        "--baseline-s",
        "8",
        "--out",
        out_s,
        data,
    ]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stderr.contains("71 windows (8.0 effective)"), "{stderr}");
    let b: kfml_core::baseline::Baseline =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!((b.windows, b.settings.window), (71, Some(10)));
    assert!(b.learning.t_end < 8.0);
    let (code, stdout, stderr) = run(&[
        "fit",
        "--model",
        model,
        "--window",
        "10",
        "--hold",
        "zoh",
        "--baseline",
        out_s,
        data,
    ]);
    assert_eq!(code, Some(0), "{stderr}");
    let ests: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(ests.iter().all(|e| e["baseline"] == "file"));
    // Case b held by zoh alarms on many normal windows against nominal, on none against the
    // baseline learnt from its first 8 s; the fault at 10 s is raised within 1 s.
    let active = |e: &serde_json::Value| e["fault"]["active"] == true;
    let normal = |e: &&serde_json::Value| e["t"].as_f64().unwrap() < 10.0 - 1e-9;
    assert!(!ests.iter().filter(normal).any(active));
    let first = ests
        .iter()
        .find(|e| active(e))
        .expect("the fault is raised");
    assert!(first["t"].as_f64().unwrap() <= 11.0, "{first}");
    assert_usage_error(
        &[
            "fit",
            "--model",
            model,
            "--window",
            "30",
            "--baseline",
            out_s,
            data,
        ],
        "learnt with window 10, the estimator has 30",
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `kfml demo` with a bad estimator flag fails as bad usage before it starts the daemon or any
/// Zenoh session: nothing is served, printed or written.
#[test]
fn demo_refuses_a_bad_estimator_flag_before_starting() {
    let dir = std::env::temp_dir().join(format!("kfml-demo-bad-{}", std::process::id()));
    let out = dir.to_str().unwrap();
    for (flag, value) in [
        ("--window", "1"),
        ("--persistence", "0"),
        ("--alpha", "0.5"),
    ] {
        let args = ["demo", "-q", "--out", out, flag, value];
        let (code, stdout, stderr) = run(&args);
        assert_eq!(code, Some(2), "{args:?}: {stderr}");
        assert!(stderr.starts_with(&format!("kfml: {flag}: ")), "{stderr}");
        assert!(!stderr.contains("serving"), "the daemon started: {stderr}");
        assert!(stdout.is_empty(), "{stdout}");
        assert!(!dir.exists(), "{} was created", dir.display());
    }
}

/// The demo runs case b end to end and writes its JSON lines.
#[test]
fn demo_case_b_writes_estimates_and_truth() {
    let dir = std::env::temp_dir().join(format!("kfml-demo-{}", std::process::id()));
    let out = Command::new(kfml_bin())
        .args(["demo", "--case", "b", "-q", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("summary: 315 samples"), "{stdout}");
    assert!(
        stdout.contains("theta: changed at t = 10.0 s, detected at"),
        "{stdout}"
    );
    let lines = |f: &str| {
        std::fs::read_to_string(dir.join(f))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(lines("estimates.jsonl"), 315);
    assert_eq!(lines("truth.jsonl"), 315);
    assert_eq!(lines("data.csv"), 316);
    for fig in ["parameters", "state-error", "outputs", "fault-timeline"] {
        let svg = std::fs::read_to_string(dir.join(format!("{fig}.svg"))).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("t [s]"),
            "{fig}.svg"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
