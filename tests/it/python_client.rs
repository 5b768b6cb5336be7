//! The Python client `examples/python/watch.py` (eclipse-zenoh 1.10.2 from PyPI) against
//! `kfml serve` and `sim-publisher`: it receives every estimate of case a, in order, and the
//! fault events.
//!
//! The interpreter is `$KFML_PYTHON` (`.ci/run` makes a virtual environment and sets it); without
//! it the test makes its own venv under cargo's target tmp dir and pip-installs eclipse-zenoh
//! there. A failed install fails the test: the client is part of what is tested.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;
use serde_json::Value;

const ZENOH_PY: &str = "1.10.2";

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}): {}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A Python with eclipse-zenoh 1.10.2: `$KFML_PYTHON`, else a venv made here.
fn python() -> PathBuf {
    let py = match std::env::var_os("KFML_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => {
            let venv = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("py-venv");
            let py = venv.join("bin").join("python");
            if !py.exists() {
                run(Command::new("python3").args(["-m", "venv"]).arg(&venv));
            }
            let has = Command::new(&py)
                .args(["-c", "import zenoh"])
                .status()
                .is_ok_and(|s| s.success());
            if !has {
                run(Command::new(&py).args([
                    "-m",
                    "pip",
                    "install",
                    "--quiet",
                    &format!("eclipse-zenoh=={ZENOH_PY}"),
                ]));
            }
            py
        }
    };
    let version = run(Command::new(&py).args([
        "-c",
        "import importlib.metadata as m; print(m.version('eclipse-zenoh'))",
    ]));
    assert_eq!(
        version.trim(),
        ZENOH_PY,
        "eclipse-zenoh version of {}",
        py.display()
    );
    py
}

#[test]
fn watch_py_sees_every_estimate_and_the_fault() {
    let py = python();
    // Built (on first use) before anything with a timeout starts.
    let sim = sim_publisher_bin();
    let mut daemon = DaemonProc::spawn(&[]);
    let dir = std::env::temp_dir().join(format!("kfml-py-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let summary_path = dir.join("summary.json");
    let mut watch = Command::new(&py)
        .arg(repo("examples/python/watch.py"))
        .args([
            "-m",
            "peer",
            "-e",
            &format!("tcp/127.0.0.1:{}", daemon.port),
        ])
        .args([
            "--no-multicast-scouting",
            "--count",
            "315",
            "--timeout",
            "60",
        ])
        .args(["--every", "10", "--json-summary"])
        .arg(&summary_path)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start watch.py");
    // Wait for "watching …": its subscriptions have then reached the daemon.
    let mut stderr = BufReader::new(watch.stderr.take().unwrap());
    let mut line = String::new();
    let start = Instant::now();
    while !line.starts_with("watching ") {
        line.clear();
        let n = stderr.read_line(&mut line).unwrap();
        assert!(n > 0, "watch.py ended before subscribing");
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "watch.py never got ready"
        );
    }
    let rest = std::thread::spawn(move || {
        let mut s = String::new();
        for l in stderr.lines().map_while(Result::ok) {
            s.push_str(&l);
            s.push('\n');
        }
        s
    });

    let out = Command::new(&sim)
        .arg("--scenario")
        .arg(repo("config/scenarios/case-a.json"))
        .args([
            "--seed",
            "2",
            "--speed",
            "0",
            "--in-flight",
            "1",
            "--wait",
            "10",
        ])
        .args([
            "-m",
            "peer",
            "-e",
            &format!("tcp/127.0.0.1:{}", daemon.port),
        ])
        .arg("--no-multicast-scouting")
        .output()
        .expect("run sim-publisher");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let start = Instant::now();
    let status = loop {
        if let Some(s) = watch.try_wait().unwrap() {
            break s;
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = watch.kill();
            panic!("watch.py did not stop after --count 315");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut table = String::new();
    std::io::Read::read_to_string(&mut watch.stdout.take().unwrap(), &mut table).unwrap();
    let log = rest.join().unwrap();
    assert!(status.success(), "watch.py exit {status}: {log}\n{table}");

    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(&summary_path).unwrap()).unwrap();
    assert_eq!(summary["estimates"], 315, "{summary}");
    assert_eq!(summary["count_reached"], true);
    assert_eq!(summary["bad_payloads"], 0);
    let robot = &summary["streams"]["robot"];
    assert_eq!(robot["estimates"], 315);
    assert_eq!(robot["first_seq"], 0);
    assert_eq!(robot["last_seq"], 314);
    assert_eq!(robot["contiguous"], true, "{robot}");
    assert_eq!(robot["gaps"], serde_json::json!([]));
    // The last estimate is of the faulty regime: θ̂ near 1.5.
    let theta = robot["last"]["parameters"]["theta"].as_f64().unwrap();
    assert!((theta / 1.5 - 1.0).abs() < 0.1, "last theta {theta}");

    // Fault events: the first is raised after the change at t = 10 s, and one names theta
    // within 1.2 s of it (as tests/serve_sim.rs asserts for the Rust subscriber).
    let faults = summary["faults"].as_array().unwrap();
    assert!(!faults.is_empty(), "no fault event");
    let first = &faults[0];
    assert_eq!(first["active"], true);
    assert_eq!(first["stream"], "robot");
    let t0 = first["t"].as_f64().unwrap();
    assert!(
        (10.0 - 1e-9..=11.2).contains(&t0),
        "first fault event at {t0}"
    );
    let theta_at = faults
        .iter()
        .find(|f| f["parameters"].get("theta").is_some())
        .and_then(|f| f["t"].as_f64())
        .expect("an event naming theta");
    assert!(theta_at <= 11.2, "theta named at {theta_at}");
    assert_eq!(robot["faults"].as_u64(), Some(faults.len() as u64));

    // The live table: a header and every 10th estimate of the stream.
    assert!(
        table.lines().next().unwrap().starts_with("stream"),
        "{table}"
    );
    assert_eq!(
        table.lines().filter(|l| l.starts_with("robot ")).count(),
        32,
        "{table}"
    );
    assert!(
        table.contains("FAULT active: stream robot at t = "),
        "{table}"
    );

    daemon.sigterm();
    assert!(daemon
        .wait_exit(Duration::from_secs(5))
        .is_some_and(|s| s.success()));
    std::fs::remove_dir_all(&dir).ok();
}
