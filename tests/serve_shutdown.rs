//! SIGTERM ends `kfml serve` cleanly: exit 0 within 2 s, and the estimates of the samples it
//! accepted are all published before it goes.

mod common;

use std::time::{Duration, Instant};

use common::*;
use kfml::io::load_scenario;
use kfml::sim::simulate;
use kfml::wire::{InputSample, MeasurementSample};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_on_an_idle_daemon_exits_0_within_2_s() {
    let mut daemon = DaemonProc::spawn(&[]);
    let session = connect(daemon.port).await;
    wait_ready(&session, Duration::from_secs(10)).await;
    session.close().await.unwrap();
    let t0 = Instant::now();
    daemon.sigterm();
    let exit = daemon
        .wait_exit(Duration::from_secs(2))
        .unwrap_or_else(|| panic!("still running 2 s after SIGTERM: {}", daemon.logs()));
    assert!(exit.success(), "exit {exit}: {}", daemon.logs());
    eprintln!(
        "exited {:.0} ms after SIGTERM",
        t0.elapsed().as_secs_f64() * 1e3
    );
}

/// SIGTERM while samples are queued and fits in flight: exit 0 within 2 s, and every accepted
/// measurement's estimate was published (seq contiguous up to the count in the final log).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_mid_stream_publishes_what_was_accepted() {
    let (scenario, model) = load_scenario(&repo("config/scenarios/case-a.json")).unwrap();
    let data = simulate(&model, &scenario, 5).unwrap();
    let mut daemon = DaemonProc::spawn(&[]);
    let session = connect(daemon.port).await;
    let (_sub, got) = collect(&session, "kfml/robot/estimate").await;
    let publisher = |key: &'static str| {
        session
            .declare_publisher(key)
            .encoding(Encoding::APPLICATION_JSON)
            .congestion_control(CongestionControl::Block)
    };
    let input = publisher("kfml/robot/input").await.unwrap();
    let meas = publisher("kfml/robot/measurement").await.unwrap();
    wait_ready(&session, Duration::from_secs(10)).await;

    let (m, r) = (model.m(), model.r());
    for k in 0..data.len() {
        let t = data.t[k];
        let u = data.u[k * m..(k + 1) * m].to_vec();
        let y = data.y[k * r..(k + 1) * r].to_vec();
        input
            .put(serde_json::to_string(&InputSample { t, u }).unwrap())
            .await
            .unwrap();
        meas.put(serde_json::to_string(&MeasurementSample { t, y, u: None }).unwrap())
            .await
            .unwrap();
        if k == 60 {
            // Let a few windows be fitted, then stop it with work queued.
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    let t0 = Instant::now();
    daemon.sigterm();
    let exit = daemon
        .wait_exit(Duration::from_secs(2))
        .unwrap_or_else(|| panic!("still running 2 s after SIGTERM: {}", daemon.logs()));
    let took = t0.elapsed();
    assert!(exit.success(), "exit {exit}: {}", daemon.logs());
    tokio::time::sleep(Duration::from_millis(200)).await;
    let logs = daemon.logs();
    let field = |name: &str| -> u64 {
        let line = logs
            .lines()
            .find(|l| l.contains(" stopped "))
            .unwrap_or_else(|| panic!("no final log line: {logs}"));
        let v = line
            .split_whitespace()
            .find_map(|w| w.strip_prefix(&format!("{name}=")))
            .unwrap_or_else(|| panic!("no {name}= in {line}"));
        v.parse().unwrap()
    };
    let (accepted, published) = (field("accepted"), field("published"));
    assert_eq!(accepted, published, "{logs}");
    assert!(accepted > 60, "accepted {accepted}");
    let est = got.lock().unwrap().clone();
    assert_contiguous(&est, accepted as usize);
    session.close().await.unwrap();
    eprintln!(
        "accepted {accepted}, all published; exited {:.0} ms after SIGTERM",
        took.as_secs_f64() * 1e3
    );
}
