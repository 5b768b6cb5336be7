//! What users expect of the commands: `--version`, `--log-format json`, `kfml check`,
//! `kfml report`, and a README config reference that matches the config struct.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use crate::common::*;
use kfml::cli::EstimatorSettings;
use kfml_core::estimator::EstimatorConfig;
use serde_json::Value;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("kfml-ux-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn kfml(args: &[&str]) -> Output {
    Command::new(kfml_bin())
        .args(args)
        .output()
        .expect("run kfml")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn version_flags() {
    let out = kfml(&["--version"]);
    assert!(out.status.success());
    assert_eq!(
        text(&out.stdout).trim(),
        format!("kfml {}", env!("CARGO_PKG_VERSION"))
    );
    let out = Command::new(sim_publisher_bin())
        .arg("--version")
        .output()
        .unwrap();
    assert!(out.status.success());
    assert_eq!(
        text(&out.stdout).trim(),
        format!("sim-publisher {}", env!("CARGO_PKG_VERSION"))
    );
}

/// `kfml serve --log-format json`: every stderr line is one JSON object with timestamp,
/// level, target and fields; the start-up line names the model.
#[test]
fn serve_logs_json_lines() {
    let mut daemon = DaemonProc::spawn(&["--log-format", "json"]);
    let start = std::time::Instant::now();
    while !daemon.logs().contains("serving") {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "no start-up log: {}",
            daemon.logs()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    daemon.sigterm();
    let exit = daemon.wait_exit(Duration::from_secs(5)).expect("exits");
    assert!(exit.success(), "{}", daemon.logs());
    let logs = daemon.logs();
    let lines: Vec<&str> = logs.lines().filter(|l| !l.trim().is_empty()).collect();
    assert!(lines.len() >= 2, "{logs}");
    for line in &lines {
        let v: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"));
        for key in ["timestamp", "level", "target", "fields"] {
            assert!(v.get(key).is_some(), "no {key} in {line}");
        }
    }
    let serving: Value = lines
        .iter()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        // The service's modules log under `kfml::service::…` (`RUST_LOG=kfml::service=debug`).
        .find(|v| {
            v["target"]
                .as_str()
                .is_some_and(|t| t.starts_with("kfml::service") && v["fields"]["model"].is_string())
        })
        .expect("a kfml::service start-up line");
    assert_eq!(serving["fields"]["model"], "robot-joint", "{serving}");
    assert_eq!(serving["fields"]["window"], 30, "{serving}");
    assert_eq!(serving["level"], "INFO");
}

#[test]
fn check_prints_dimensions_matrices_and_discretisation() {
    let model = repo("config/models/dc-motor.json");
    let out = kfml(&["check", model.to_str().unwrap(), "--dt", "0.01"]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(stdout.contains("model \"dc-motor\" is valid"), "{stdout}");
    assert!(
        stdout.contains("n = 2 states [i, w], m = 1 inputs [V], r = 2 outputs [speed, current]"),
        "{stdout}"
    );
    // A at the nominal b = 0.001: [[-Ra/L, -K/L], [K/J, -b/J]] = [[-200, -5], [250, -5]].
    let rows: Vec<&str> = stdout.lines().collect();
    let a = rows.iter().position(|l| l.starts_with("A  (2×2)")).unwrap();
    let cells = |l: &str| -> Vec<String> { l.split_whitespace().map(str::to_string).collect() };
    assert_eq!(cells(rows[a + 2]), ["i", "-200", "-5"]);
    assert_eq!(cells(rows[a + 3]), ["w", "250", "-5"]);
    for section in [
        "B  (2×1)",
        "G  (2×2)",
        "Qc = G Gᵀ",
        "C  (2×2)",
        "D  (2×1)",
        "R  (2×2)",
    ] {
        assert!(stdout.contains(section), "{section} missing:\n{stdout}");
    }
    assert!(stdout.contains("exact discretisation at dt = 0.01 s"));
    // Φ = e^{A dt}: its (1,1) entry, by an independent 2×2 closed form (Sylvester).
    let (a11, a12, a21, a22) = (-200.0f64, -5.0, 250.0, -5.0);
    let dt = 0.01;
    let tr = a11 + a22;
    let det = a11 * a22 - a12 * a21;
    let disc = (tr * tr / 4.0 - det).sqrt();
    let (l1, l2) = (tr / 2.0 + disc, tr / 2.0 - disc);
    let phi11 = ((a11 - l2) * (l1 * dt).exp() - (a11 - l1) * (l2 * dt).exp()) / (l1 - l2);
    let p = rows
        .iter()
        .position(|l| l.starts_with("Φ = e^{A dt}"))
        .unwrap();
    let got: f64 = cells(rows[p + 2])[1].parse().unwrap();
    assert!((got - phi11).abs() < 1e-6, "Φ11 {got} vs {phi11}");
    assert!(stdout.contains("observability rank of (A, C): 2 of 2 (observable)"));

    // A bad model: exit 2, the message names the file, the matrix and the entry.
    let dir = temp_dir("check");
    let bad = dir.join("bad-motor.json");
    let text_model = std::fs::read_to_string(&model)
        .unwrap()
        .replace("\"-b/J\"", "\"-friction/J\"");
    std::fs::write(&bad, text_model).unwrap();
    let out = kfml(&["check", bad.to_str().unwrap()]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("bad-motor.json") && err.contains("matrix A, entry (2,2)"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Asserts that `path` is an SVG document with line series and `labels`.
fn assert_svg(path: &Path, labels: &[&str]) {
    let svg = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    assert!(svg.contains("xmlns=\"http://www.w3.org/2000/svg\""));
    for label in labels {
        assert!(svg.contains(label), "{}: no {label:?}", path.display());
    }
}

/// `kfml report` on a real case-a run (simulate → fit → report): the four figures, with the
/// series and axis labels, and a bad input line is a usage error naming the file and line.
#[test]
fn report_draws_the_figures_of_a_fit() {
    let dir = temp_dir("report");
    let data = dir.join("case-a.csv");
    let scenario = repo("config/scenarios/case-a.json");
    let model = repo("config/models/robot-joint.json");
    let out = kfml(&[
        "simulate",
        "--scenario",
        scenario.to_str().unwrap(),
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let out = kfml(&[
        "fit",
        "--model",
        model.to_str().unwrap(),
        data.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let estimates = dir.join("estimates.jsonl");
    std::fs::write(&estimates, &out.stdout).unwrap();
    let figs = dir.join("figures");
    let out = kfml(&[
        "report",
        estimates.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--out",
        figs.to_str().unwrap(),
    ]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    assert_eq!(stdout.matches("written: ").count(), 4, "{stdout}");
    assert_svg(
        &figs.join("parameters.svg"),
        &[
            "<polyline",
            "<polygon",
            "t [s]",
            "theta estimate",
            "theta true",
            "sigma estimate",
            "± 2 std",
            "true change, t = 10",
        ],
    );
    assert_svg(
        &figs.join("state-error.svg"),
        &[
            "<polyline",
            "error in Omega",
            "error in deps",
            "fixed-lag smoothed",
        ],
    );
    assert_svg(
        &figs.join("outputs.svg"),
        &["<polyline", "measured y", "encoder", "tacho", "t [s]"],
    );
    assert_svg(
        &figs.join("fault-timeline.svg"),
        &[
            "<rect",
            "fault active",
            "theta named",
            "theta changed at 10.00 s, named at",
        ],
    );
    // One polyline per series at least: θ̂, θ, σ̂, σ and the change markers in parameters.svg.
    let svg = std::fs::read_to_string(figs.join("parameters.svg")).unwrap();
    assert!(svg.matches("<polyline").count() >= 6);

    // Without model and data: parameters and timeline only; the rest is said to be skipped.
    let out = kfml(&[
        "report",
        estimates.to_str().unwrap(),
        "--out",
        dir.join("bare").to_str().unwrap(),
    ]);
    let stdout = text(&out.stdout);
    assert!(out.status.success());
    assert!(
        stdout.contains("skipped: ") && stdout.contains("outputs.svg (needs --model and --data)")
    );

    // A bad second line: exit 2, naming the file and the line.
    let bad = dir.join("bad.jsonl");
    let first = text(&std::fs::read(&estimates).unwrap())
        .lines()
        .next()
        .unwrap()
        .to_string();
    std::fs::write(
        &bad,
        format!("{first}\n{{\"stream\": \"robot\", \"t\": 1}}\n"),
    )
    .unwrap();
    let out = kfml(&[
        "report",
        bad.to_str().unwrap(),
        "--out",
        figs.to_str().unwrap(),
    ]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("bad.jsonl:2: not an estimate object"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Dotted keys of a JSON object: `a`, `estimator.window`, …
fn keys(v: &Value, prefix: &str, out: &mut BTreeSet<String>) {
    if let Value::Object(map) = v {
        for (k, v) in map {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            if v.is_object() {
                keys(v, &key, out);
            } else {
                out.insert(key);
            }
        }
    }
}

/// The README's config table has one row per field of the config file (nested estimator keys
/// included), no more, no fewer; its estimator defaults are the built-in ones, and its list of
/// estimator flags has every flag of the estimator settings.
#[test]
fn readme_config_reference_matches_the_config_struct() {
    let mut want = BTreeSet::new();
    keys(
        &serde_json::to_value(kfml::config::ConfigFile::default()).unwrap(),
        "",
        &mut want,
    );
    assert!(want.contains("estimator.window") && want.contains("model"));
    // The `ros2` section, every optional field set: one row per field, `joint_states[]` for the
    // fields of each topic.
    let ros2: kfml::ros2::config::Ros2File = serde_json::from_value(serde_json::json!({
        "keys": "ros2dds", "domain_id": 0,
        "joint_states": [{"topic": "/j", "key": "j", "joints": {}, "outputs": {}, "inputs": {},
                          "time": "header"}],
        "diagnostics": {"enabled": true, "topic": "/d", "key": "d", "period_ms": 1,
                        "stale_after_ms": 1, "hardware_id": ""}
    }))
    .unwrap();
    let ros2 = serde_json::to_value(ros2).unwrap();
    for (k, v) in ros2.as_object().unwrap() {
        match k.as_str() {
            "joint_states" => {
                for f in v[0].as_object().unwrap().keys() {
                    want.insert(format!("ros2.joint_states[].{f}"));
                }
            }
            "diagnostics" => {
                for f in v.as_object().unwrap().keys() {
                    want.insert(format!("ros2.diagnostics.{f}"));
                }
            }
            _ => {
                want.insert(format!("ros2.{k}"));
            }
        }
    }
    let readme = std::fs::read_to_string(repo("README.md")).unwrap();
    let section = readme
        .split("\n## ")
        .find(|s| s.starts_with("Configuration (`config/kfml.json`)"))
        .expect("README section \"Configuration (`config/kfml.json`)\"");
    let rows: Vec<Vec<&str>> = section
        .lines()
        .filter(|l| l.starts_with("| `"))
        .map(|l| l.trim_matches('|').split(" | ").map(str::trim).collect())
        .collect();
    let got: BTreeSet<String> = rows
        .iter()
        .map(|r| r[0].trim_matches('`').to_string())
        .collect();
    let missing: Vec<_> = want.difference(&got).collect();
    let extra: Vec<_> = got.difference(&want).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "README config table: missing rows {missing:?}, rows for no field {extra:?}"
    );
    // The estimator rows' defaults are the built-in ones (`null (= N)` reads as null).
    let defaults =
        serde_json::to_value(EstimatorSettings::from(&EstimatorConfig::default())).unwrap();
    for row in rows.iter().filter(|r| r[0].starts_with("`estimator.")) {
        let key = row[0].trim_matches('`');
        let field = key.trim_start_matches("estimator.");
        let cell = row[1].split(' ').next().unwrap().trim_matches('`');
        let readme: Value = serde_json::from_str(cell).unwrap_or_else(|_| Value::from(cell));
        let want = &defaults[field];
        let same = match (readme.as_f64(), want.as_f64()) {
            (Some(a), Some(b)) => a == b,
            _ => readme == *want,
        };
        assert!(
            same,
            "README: {key} defaults to {readme}, the estimator to {want}"
        );
    }
    // Every estimator setting with a flag is in the README's list of estimator flags.
    let flags = readme
        .split("Estimator flags shared by")
        .nth(1)
        .and_then(|s| s.split("\n\n").next())
        .expect("README paragraph \"Estimator flags shared by\"");
    for field in defaults.as_object().unwrap().keys() {
        let flag = kfml::cli::flag(field);
        assert!(
            !flag.starts_with("--")
                || flags.contains(&format!("`{flag}`"))
                || flags.contains(&format!("`{flag} ")),
            "README's estimator flags miss {flag}"
        );
    }
    // The shipped config sets only fields of the table (it loads with deny_unknown_fields).
    let shipped: Value =
        serde_json::from_str(&std::fs::read_to_string(repo("config/kfml.json")).unwrap()).unwrap();
    let mut set = BTreeSet::new();
    keys(&shipped, "", &mut set);
    assert!(set.is_subset(&want), "{:?}", set.difference(&want));
}
