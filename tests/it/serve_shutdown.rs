//! SIGTERM ends `kfml serve` cleanly: exit 0 within 2 s, and the estimates of the samples it
//! accepted are all published before it goes — or, under a load the drain timeout cannot
//! finish, dropped and counted; either way only whole estimates are published.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::common::*;
use kfml_core::sim::simulate;
use kfml_core::wire::{InputSample, MeasurementSample};
use kfml_io::files::load_scenario;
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
    let input = json_publisher(&session, "kfml/robot/input").await;
    let meas = json_publisher(&session, "kfml/robot/measurement").await;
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
    let (accepted, published) = (
        final_count(&logs, "accepted"),
        final_count(&logs, "published"),
    );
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

/// A count from the daemon's final log line (`... stopped streams=… accepted=…`).
fn final_count(logs: &str, name: &str) -> u64 {
    let line = logs
        .lines()
        .find(|l| l.contains(" stopped "))
        .unwrap_or_else(|| panic!("no final log line: {logs}"));
    let v = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix(&format!("{name}=")))
        .unwrap_or_else(|| panic!("no {name}= in {line}"));
    v.parse().unwrap()
}

/// SIGTERM while 100 streams flood one fit worker with measurements (`extra` flags added):
/// exit 0 within 2 s; every estimate received is whole JSON; per stream the seqs received are
/// 0, 1, … without a hole; received = published, and published + dropped = accepted.
/// Returns (accepted, published, dropped, exit time).
async fn sigterm_under_load(extra: &[&str]) -> (u64, u64, u64, Duration) {
    const STREAMS: usize = 100;
    let mut args = vec!["--workers", "1"];
    args.extend_from_slice(extra);
    let mut daemon = DaemonProc::spawn(&args);
    let session = connect(daemon.port).await;
    let raw: Arc<Mutex<Vec<Vec<u8>>>> = Arc::default();
    let sink = raw.clone();
    let _sub = session
        .declare_subscriber("kfml/*/estimate")
        .callback(move |s| {
            sink.lock()
                .unwrap()
                .push(s.payload().to_bytes().into_owned())
        })
        .await
        .unwrap();
    wait_ready(&session, Duration::from_secs(10)).await;
    let stop = Arc::new(AtomicBool::new(false));
    let flood = {
        let (session, stop) = (session.clone(), stop.clone());
        tokio::spawn(async move {
            let mut k = 0usize;
            while !stop.load(Ordering::Relaxed) {
                for i in 0..STREAMS {
                    let p = measurement_with_u(0.1 * k as f64, &[0.01, 0.0], &[0.1]);
                    // After SIGTERM nobody subscribes any more: puts may then fail.
                    let _ = session
                        .put(format!("kfml/load-{i}/measurement"), p)
                        .encoding(Encoding::APPLICATION_JSON)
                        .congestion_control(CongestionControl::Block)
                        .await;
                }
                k += 1;
                tokio::task::yield_now().await;
            }
        })
    };
    // Run until the windows are full and the fits have fallen behind.
    let start = Instant::now();
    while raw.lock().unwrap().len() < STREAMS * 40 {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no load built up"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let t0 = Instant::now();
    daemon.sigterm();
    let exit = daemon
        .wait_exit(Duration::from_secs(2))
        .unwrap_or_else(|| panic!("still running 2 s after SIGTERM: {}", daemon.logs()));
    let took = t0.elapsed();
    stop.store(true, Ordering::Relaxed);
    flood.await.unwrap();
    assert!(exit.success(), "exit {exit}: {}", daemon.logs());
    tokio::time::sleep(Duration::from_millis(300)).await;
    let logs = daemon.logs();
    let accepted = final_count(&logs, "accepted");
    let published = final_count(&logs, "published");
    let dropped = final_count(&logs, "dropped");

    let raw = raw.lock().unwrap().clone();
    let mut seqs: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for (i, bytes) in raw.iter().enumerate() {
        let e: kfml_core::wire::Estimate = serde_json::from_slice(bytes).unwrap_or_else(|err| {
            panic!(
                "estimate {i} is not whole JSON ({err}): {}",
                String::from_utf8_lossy(bytes)
            )
        });
        seqs.entry(e.stream).or_default().push(e.seq);
    }
    for (stream, s) in &seqs {
        let want: Vec<u64> = (0..s.len() as u64).collect();
        assert_eq!(s, &want, "{stream}: a hole or disorder in seq");
    }
    assert_eq!(raw.len() as u64, published, "received = published");
    assert_eq!(published + dropped, accepted, "{logs}");
    session.close().await.unwrap();
    (accepted, published, dropped, took)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_load_finishes_the_fits_in_flight() {
    let (accepted, published, dropped, took) = sigterm_under_load(&[]).await;
    eprintln!(
        "under load: accepted {accepted}, published {published}, dropped {dropped}; \
         exited {:.0} ms after SIGTERM",
        took.as_secs_f64() * 1e3
    );
}

/// With a drain timeout too short for the backlog (heavier fits: N = 100), the queued
/// measurements are dropped and counted, the fits in flight complete, nothing partial goes out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_past_the_drain_timeout_drops_cleanly() {
    let (accepted, published, dropped, took) =
        sigterm_under_load(&["--drain-timeout-ms", "1", "--window", "100"]).await;
    assert!(dropped > 0, "nothing was left to drop: accepted {accepted}");
    eprintln!(
        "drain timeout 1 ms: accepted {accepted}, published {published}, dropped {dropped}; \
         exited {:.0} ms after SIGTERM",
        took.as_secs_f64() * 1e3
    );
}
