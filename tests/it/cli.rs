//! The `kfml serve` and `kfml demo` command lines: exit codes, error messages, outputs.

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
