//! The learnt baseline through `kfml serve` (child processes, Zenoh on loopback): a stream
//! learns its baseline (estimates say `learning`, then `learnt`), the daemon publishes it on
//! `kfml/<stream>/baseline`, answers gets there and writes it to `--baseline-dir`; a restarted
//! daemon reloads it (no `learning` after the restart); `kfml baseline relearn` makes the
//! stream learn anew and deletes the file.

use std::path::PathBuf;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::common::*;
use kfml_core::baseline::Baseline;
use kfml_core::data::DataSet;
use kfml_core::sim::simulate;
use kfml_core::wire::{BaselineStatus, Estimate};
use kfml_io::files::load_scenario;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

/// A fresh folder under the system's temporary directory.
fn temp_dir(tag: &str) -> PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    let d = std::env::temp_dir().join(format!("kfml-{tag}-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Publishes samples `range` of `data` (t = 0.1 k) one at a time, each after the previous
/// one's estimate arrived.
async fn lockstep(
    session: &zenoh::Session,
    data: &DataSet,
    range: std::ops::Range<usize>,
    got: &Mutex<Vec<Estimate>>,
) {
    let p = session
        .declare_publisher("kfml/robot/measurement")
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    for k in range {
        let before = got.lock().unwrap().len();
        let j = k % data.len();
        let payload =
            measurement_with_u(0.1 * k as f64, &data.y[2 * j..2 * j + 2], &data.u[j..j + 1]);
        p.put(payload).await.unwrap();
        wait_count(got, before + 1, Duration::from_secs(10)).await;
    }
}

/// Collects every baseline published on `kfml/*/baseline`.
async fn baselines(
    session: &zenoh::Session,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Vec<Baseline>>>) {
    let got = Arc::new(Mutex::new(Vec::new()));
    let sink = got.clone();
    let sub = session
        .declare_subscriber("kfml/*/baseline")
        .callback(move |s| {
            let b: Baseline = serde_json::from_slice(&s.payload().to_bytes()).expect("baseline");
            sink.lock().unwrap().push(b);
        })
        .await
        .unwrap();
    (sub, got)
}

fn relearn(port: u16, stream: &str) -> std::process::Output {
    Command::new(kfml_bin())
        .args(["baseline", "relearn", "--stream", stream, "--timeout", "3"])
        .args([
            "-e",
            &format!("tcp/127.0.0.1:{port}"),
            "--no-multicast-scouting",
        ])
        .output()
        .expect("run kfml baseline relearn")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learnt_published_reloaded_after_a_restart_and_relearnt_on_request() {
    let (scenario, model) = load_scenario(&repo("config/scenarios/case-b.json")).unwrap();
    let data = simulate(&model, &scenario, 3).unwrap();
    let dir = temp_dir("baselines");
    let dir_arg = dir.display().to_string();
    let flags = [
        "--window",
        "10",
        "--baseline",
        "learn",
        "--baseline-s",
        "2",
        "--baseline-dir",
        dir_arg.as_str(),
    ];

    // 1. Learn: 2 s of learning, then learnt; the baseline is published, answered and written.
    let mut daemon = DaemonProc::spawn(&flags);
    let session = connect(daemon.port).await;
    let (_est_sub, got) = collect(&session, "kfml/robot/estimate").await;
    let (_bl_sub, published) = baselines(&session).await;
    wait_ready(&session, Duration::from_secs(20)).await;
    lockstep(&session, &data, 0..40, &got).await;
    let ests = got.lock().unwrap().clone();
    assert_contiguous(&ests, 40);
    for e in &ests {
        let learning = e.t < 2.0 - 1e-9;
        assert_eq!(
            e.baseline,
            if learning {
                BaselineStatus::Learning
            } else {
                BaselineStatus::Learnt
            },
            "t = {}",
            e.t
        );
        assert!(
            !(learning && e.fault.active),
            "a fault while learning at {}",
            e.t
        );
    }
    let b = {
        let start = std::time::Instant::now();
        while published.lock().unwrap().is_empty() {
            assert!(
                start.elapsed() < Duration::from_secs(5),
                "no baseline published"
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        published.lock().unwrap()[0].clone()
    };
    assert_eq!(published.lock().unwrap().len(), 1);
    assert_eq!(b.stream.as_deref(), Some("robot"));
    assert_eq!(b.settings.window, Some(10));
    assert!(
        b.learning.t_end < 2.0 && b.windows >= 10,
        "{:?}",
        b.learning
    );
    let replies = get(&session, "kfml/robot/baseline").await;
    assert_eq!(replies.len(), 1, "{replies:?}");
    let answered: Baseline = serde_json::from_str(replies[0].as_ref().unwrap()).unwrap();
    assert_eq!(answered, b);
    let file = dir.join("robot.json");
    let written: Baseline =
        serde_json::from_str(&std::fs::read_to_string(&file).expect("the baseline file")).unwrap();
    assert_eq!(written, b);
    daemon.sigterm();
    assert!(daemon
        .wait_exit(Duration::from_secs(5))
        .is_some_and(|s| s.success()));
    drop(session);

    // 2. Restart with the same folder: the baseline is answered before any sample, and the
    // stream is tested against it from its first window (no learning).
    let mut daemon = DaemonProc::spawn(&flags);
    let session = connect(daemon.port).await;
    let (_est_sub, got) = collect(&session, "kfml/robot/estimate").await;
    wait_ready(&session, Duration::from_secs(20)).await;
    let replies = get(&session, "kfml/robot/baseline").await;
    assert_eq!(replies.len(), 1, "{replies:?}");
    assert_eq!(
        serde_json::from_str::<Baseline>(replies[0].as_ref().unwrap()).unwrap(),
        b
    );
    lockstep(&session, &data, 40..70, &got).await;
    let ests = got.lock().unwrap().clone();
    assert!(
        ests.iter().all(|e| e.baseline == BaselineStatus::Learnt),
        "{:?}",
        ests.iter().map(|e| e.baseline).collect::<Vec<_>>()
    );

    // 3. Relearn on request: the answer says learning, the file and the answer are gone, the
    // next estimates learn again.
    let out = relearn(daemon.port, "robot");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reply: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(
        reply,
        serde_json::json!({"stream": "robot", "baseline": "learning"})
    );
    assert!(!file.exists(), "the baseline file is deleted");
    let replies = get(&session, "kfml/robot/baseline").await;
    assert!(replies.len() == 1 && replies[0].is_err(), "{replies:?}");
    lockstep(&session, &data, 70..80, &got).await;
    let last = got.lock().unwrap().last().cloned().unwrap();
    assert_eq!(last.baseline, BaselineStatus::Learning);
    assert!(!last.fault.active);
    // An unknown stream: an error reply, exit code 1.
    let out = relearn(daemon.port, "no-such-robot");
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown stream"));
    // A browsing get on everything relearns nothing.
    let _ = get(&session, "kfml/**").await;
    daemon.sigterm();
    assert!(daemon
        .wait_exit(Duration::from_secs(5))
        .is_some_and(|s| s.success()));
    let _ = std::fs::remove_dir_all(&dir);
}
