//! The README's "Writing your own model" walk-through, step by step, on the second shipped
//! model (`config/models/dc-motor.json`, fault parameter: the viscous friction b):
//! `kfml check`, `kfml simulate`, `kfml fit`, `kfml report`, then `kfml serve --model` with
//! `sim-publisher` on the same scenario.

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use crate::common::*;
use kfml_core::sim::simulate;
use kfml_core::wire::Estimate;
use kfml_io::files::load_scenario;

const MODEL: &str = "config/models/dc-motor.json";
const SCENARIO: &str = "config/scenarios/dc-motor.json";
/// The scenario's friction before and after the fault at t = 5 s.
const B0: f64 = 0.001;
const B1: f64 = 0.002;
const FAULT_T: f64 = 5.0;

fn kfml(args: &[&str]) -> Output {
    let out = Command::new(kfml_bin())
        .args(args)
        .output()
        .expect("run kfml");
    assert!(
        out.status.success(),
        "kfml {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The friction estimates and the fault decision of a run, against the scenario's truth.
fn assert_diagnosis(est: &[Estimate]) {
    assert_eq!(est.len(), 1001);
    let b = |from: f64, to: f64| {
        median(
            est.iter()
                .filter(|e| e.t >= from && e.t < to)
                .map(|e| e.parameters["b"])
                .collect(),
        )
    };
    // After the first window (N = 50, 0.5 s) and before the fault; then after the window has
    // passed the fault. Measured (seed 1): 0.99992e-3 and 2.0021e-3.
    let before = b(0.5, FAULT_T);
    let after = b(FAULT_T + 0.5, 10.01);
    assert!(
        (before / B0 - 1.0).abs() < 0.01,
        "b̂ before the fault {before}"
    );
    assert!((after / B1 - 1.0).abs() < 0.01, "b̂ after the fault {after}");
    let named = |e: &&Estimate| e.fault.parameters.iter().any(|p| p == "b");
    assert_eq!(
        est.iter().filter(|e| e.t < FAULT_T).filter(named).count(),
        0,
        "b named before the fault"
    );
    let first = est.iter().find(named).expect("b never named").t;
    assert!(
        (FAULT_T..FAULT_T + 0.2).contains(&first),
        "b first named at {first}"
    );
    // Once the window is past the fault, b stays named.
    let late = est.iter().filter(|e| e.t >= FAULT_T + 0.5);
    assert!(late.clone().all(|e| e.fault.active));
    assert!(late.clone().filter(named).count() as f64 >= 0.98 * late.count() as f64);
}

#[test]
fn walk_through_check_simulate_fit_report() {
    let dir = std::env::temp_dir().join(format!("kfml-motor-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = repo(MODEL);
    let scenario = repo(SCENARIO);

    // 1. kfml check config/models/dc-motor.json --dt 0.01
    let out = kfml(&["check", path(&model), "--dt", "0.01"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("n = 2 states [i, w]"), "{text}");
    assert!(text.contains("    b          nominal 0.001"), "{text}");
    assert!(
        text.contains("observability rank of (A, C): 2 of 2"),
        "{text}"
    );

    // 2. kfml simulate --scenario config/scenarios/dc-motor.json --seed 1 --out motor.csv
    let csv = dir.join("motor.csv");
    kfml(&[
        "simulate",
        "--scenario",
        path(&scenario),
        "--seed",
        "1",
        "--out",
        path(&csv),
    ]);
    let header = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(
        header.lines().next().unwrap(),
        "t,V,speed,current,x.i,x.w,p.b,p.sigma"
    );

    // 3. kfml fit --model config/models/dc-motor.json --window 50 motor.csv > motor.jsonl
    let out = kfml(&["fit", "--model", path(&model), "--window", "50", path(&csv)]);
    let jsonl = dir.join("motor.jsonl");
    std::fs::write(&jsonl, &out.stdout).unwrap();
    let est: Vec<Estimate> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_diagnosis(&est);

    // 4. kfml report motor.jsonl --model … --data motor.csv --out motor-figures
    let figs = dir.join("motor-figures");
    let out = kfml(&[
        "report",
        path(&jsonl),
        "--model",
        path(&model),
        "--data",
        path(&csv),
        "--out",
        path(&figs),
    ]);
    assert_eq!(
        String::from_utf8_lossy(&out.stdout)
            .matches("written: ")
            .count(),
        4
    );
    let svg = std::fs::read_to_string(figs.join("parameters.svg")).unwrap();
    assert!(svg.contains("b estimate") && svg.contains("<polyline"));
    std::fs::remove_dir_all(&dir).ok();
}

/// 5. kfml serve --model config/models/dc-motor.json --window 50, and sim-publisher on the
///    scenario into stream "motor": the daemon's estimates equal the offline fit of the same
///    data, and diagnose the friction fault.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn walk_through_serve_and_sim_publisher() {
    let model = repo(MODEL);
    // Built (on first use) before anything with a timeout starts.
    let sim = sim_publisher_bin();
    let mut daemon = DaemonProc::spawn(&["--model", path(&model), "--window", "50"]);
    let session = connect(daemon.port).await;
    let (_sub, got) = collect(&session, "kfml/motor/estimate").await;
    wait_ready(&session, Duration::from_secs(10)).await;
    let port = daemon.port;
    let out = tokio::task::spawn_blocking(move || {
        Command::new(sim)
            .arg("--scenario")
            .arg(repo(SCENARIO))
            .args(["--stream", "motor", "--seed", "1"])
            // Lockstep (as fast as the daemon fits) so that every window is fitted.
            .args(["--speed", "0", "--in-flight", "1", "--wait", "10"])
            .args([
                "-e",
                &format!("tcp/127.0.0.1:{port}"),
                "--no-multicast-scouting",
            ])
            .output()
            .expect("run sim-publisher")
    })
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    wait_count(&got, 1001, Duration::from_secs(30)).await;
    let est = got.lock().unwrap().clone();
    assert_contiguous(&est, 1001);
    assert_diagnosis(&est);

    let (scenario, model) = load_scenario(&repo(SCENARIO)).unwrap();
    let data = simulate(&model, &scenario, 1).unwrap();
    let mut cfg = shipped_estimator_config();
    cfg.window = 50;
    let want = reference("motor", model, cfg, &data, &est);
    assert_same_estimates(&est, &want, 1e-9);
    let st = status(&session, "motor").await;
    assert_eq!(st.model, "dc-motor");
    assert_eq!(st.window, 50);
    session.close().await.unwrap();
    daemon.sigterm();
    let exit = daemon.wait_exit(Duration::from_secs(5)).expect("exits");
    assert!(exit.success(), "{}", daemon.logs());
}
