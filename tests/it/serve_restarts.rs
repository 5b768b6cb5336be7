//! Restarts around `kfml serve` (child processes, Zenoh on loopback): the daemon SIGKILLed and
//! restarted mid-stream, the publisher restarted (same clock, and a clock back at 0 under both
//! `on_time_reset` policies), and a `zenohd` router killed and restarted under client-mode
//! sessions. In each, no estimate of an accepted measurement is lost while the daemon is up.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::common::*;
use kfml_core::data::DataSet;
use kfml_core::estimator::Estimator;
use kfml_core::sim::simulate;
use kfml_core::wire::Estimate;
use kfml_io::files::load_scenario;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

/// Samples after the restarted daemon is ready within which its first estimate must come.
const RESUME_SAMPLES: usize = 10;

/// Case a's samples as measurement payloads with their input, sample k at t = t0 + 0.1 k.
struct Samples {
    data: DataSet,
    m: usize,
    r: usize,
}

impl Samples {
    fn new(seed: u64) -> Samples {
        let (scenario, model) = load_scenario(&repo("config/scenarios/case-a.json")).unwrap();
        let data = simulate(&model, &scenario, seed).unwrap();
        Samples {
            data,
            m: model.m(),
            r: model.r(),
        }
    }

    /// (t, u, y) of sample k (the data repeat after their end; t keeps going).
    fn get(&self, k: usize, t0: f64) -> (f64, Vec<f64>, Vec<f64>) {
        let j = k % self.data.len();
        let (m, r) = (self.m, self.r);
        (
            t0 + 0.1 * k as f64,
            self.data.u[j * m..(j + 1) * m].to_vec(),
            self.data.y[j * r..(j + 1) * r].to_vec(),
        )
    }

    fn payload(&self, k: usize, t0: f64) -> String {
        let (t, u, y) = self.get(k, t0);
        measurement_with_u(t, &y, &u)
    }
}

async fn publisher(session: &zenoh::Session) -> zenoh::pubsub::Publisher<'static> {
    session
        .declare_publisher("kfml/robot/measurement")
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap()
}

/// Publishes samples `from..to` one at a time, each after the previous one's estimate arrived
/// (so none is in flight when this returns).
async fn lockstep(
    p: &zenoh::pubsub::Publisher<'static>,
    s: &Samples,
    t0: f64,
    range: std::ops::Range<usize>,
    got: &Mutex<Vec<Estimate>>,
) {
    for k in range {
        let before = got.lock().unwrap().len();
        p.put(s.payload(k, t0)).await.unwrap();
        wait_count(got, before + 1, Duration::from_secs(10)).await;
    }
}

/// Publishes sample after sample every 10 ms from `next` in the background, until `stop`.
fn background(
    p: Arc<zenoh::pubsub::Publisher<'static>>,
    s: Arc<Samples>,
    next: Arc<AtomicUsize>,
    stop: Arc<AtomicBool>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        while !stop.load(Ordering::Relaxed) {
            let k = next.fetch_add(1, Ordering::Relaxed);
            // Puts with nobody to deliver to (daemon or router down) may fail: that is the test.
            let _ = p.put(s.payload(k, 0.0)).await;
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
}

/// The status counts of stream robot, once `accepted == estimates` (nothing pending).
async fn settled(session: &zenoh::Session) -> kfml::service::stream::Counts {
    let start = Instant::now();
    loop {
        let c = status(session, "robot").await.counts;
        if c.accepted == c.estimates || start.elapsed() > Duration::from_secs(10) {
            return c;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// SIGKILL mid-stream, restart: the new daemon starts the stream afresh (seq from 0), its
/// first estimate comes within [`RESUME_SAMPLES`] samples of its readiness, its first fit
/// at the N-th accepted sample, and every measurement it accepted has its estimate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn daemon_sigkilled_and_restarted_resumes() {
    let samples = Arc::new(Samples::new(21));
    // The test's session listens; the daemon connects to it (so a restarted daemon is
    // connected as soon as it runs).
    let port = free_port();
    let session = open_mode("peer", None, Some(port)).await;
    let (_sub, got) = collect(&session, "kfml/robot/estimate").await;
    let p = Arc::new(publisher(&session).await);
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut daemon = DaemonProc::spawn_with(port, &["-e", &endpoint]);
    wait_ready(&session, Duration::from_secs(10)).await;
    lockstep(&p, &samples, 0.0, 0..100, &got).await;
    assert_contiguous(&got.lock().unwrap(), 100);
    let window = status(&session, "robot").await.window;

    daemon.sigkill();
    let killed = Instant::now();
    got.lock().unwrap().clear();
    let next = Arc::new(AtomicUsize::new(100));
    let stop = Arc::new(AtomicBool::new(false));
    let pubtask = background(p.clone(), samples.clone(), next.clone(), stop.clone());
    tokio::time::sleep(Duration::from_millis(300)).await;
    let _daemon = DaemonProc::spawn_with(port, &["-e", &endpoint]);
    wait_ready(&session, Duration::from_secs(10)).await;
    let ready_k = next.load(Ordering::Relaxed);
    let down = killed.elapsed();
    wait_count(&got, window + 20, Duration::from_secs(20)).await;
    stop.store(true, Ordering::Relaxed);
    pubtask.await.unwrap();
    let c = settled(&session).await;

    let est = got.lock().unwrap().clone();
    assert_eq!(c.accepted, c.estimates, "{c:?}");
    assert_contiguous(&est, c.accepted as usize);
    let first_k = (est[0].t / 0.1).round() as usize;
    let first_fit = est.iter().position(|e| e.fit.is_some()).unwrap();
    assert_eq!(
        first_fit,
        window - 1,
        "the first fit comes with the N-th sample"
    );
    assert!(
        first_k < ready_k + RESUME_SAMPLES,
        "first estimate for sample {first_k}, ready at sample {ready_k}"
    );
    eprintln!(
        "daemon down {:.2} s (kill → restarted and answering); samples published meanwhile \
         lost: {}; first estimate {} samples after ready, first fit {} samples after it \
         (N = {window}); {} accepted, {} estimates",
        down.as_secs_f64(),
        first_k - 100,
        first_k as i64 - ready_k as i64,
        first_fit,
        c.accepted,
        c.estimates
    );
    session.close().await.unwrap();
}

/// The in-process estimates of samples `range` of `s` (clock from t0), seq from `seq0`.
fn fresh_run(s: &Samples, t0: f64, range: std::ops::Range<usize>, seq0: u64) -> Vec<Estimate> {
    let (_, model) = load_scenario(&repo("config/scenarios/case-a.json")).unwrap();
    let mut est = Estimator::new("robot", model, shipped_estimator_config());
    range
        .map(|k| {
            let (t, u, y) = s.get(k, t0);
            let mut e = est.step(t, &u, &y, true).unwrap();
            e.seq += seq0;
            e
        })
        .collect()
}

/// A publisher that restarts with the same clock: the stream goes on (seq contiguous, nothing
/// rejected). One that restarts its clock at 0: under `reject` (the default) every sample is a
/// time-order error and nothing changes; under `restart` the stream starts over: its
/// estimates equal a fresh estimator's on the new sequence, `seq` goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn publisher_restarts() {
    let samples = Samples::new(22);
    for policy in ["reject", "restart"] {
        let daemon = DaemonProc::spawn(&["--on-time-reset", policy]);
        let watcher = connect(daemon.port).await;
        let (_sub, got) = collect(&watcher, "kfml/robot/estimate").await;
        wait_ready(&watcher, Duration::from_secs(10)).await;

        // The first publisher process, then a second one that picks up the same clock.
        for range in [0..60, 60..120] {
            let session = connect(daemon.port).await;
            let p = publisher(&session).await;
            wait_ready(&session, Duration::from_secs(10)).await;
            lockstep(&p, &samples, 0.0, range, &got).await;
            session.close().await.unwrap();
        }
        assert_contiguous(&got.lock().unwrap(), 120);
        let c = status(&watcher, "robot").await.counts;
        assert_eq!(c.rejected["time_order"], 0);

        // A third one whose clock starts again at 0 (the last t was 11.9 s).
        let session = connect(daemon.port).await;
        let p = publisher(&session).await;
        wait_ready(&session, Duration::from_secs(10)).await;
        if policy == "reject" {
            for k in 0..40 {
                p.put(samples.payload(k, 0.0)).await.unwrap();
            }
            let start = Instant::now();
            let c = loop {
                let c = status(&watcher, "robot").await.counts;
                if c.rejected["time_order"] == 40 || start.elapsed() > Duration::from_secs(10) {
                    break c;
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            };
            assert_eq!(c.rejected["time_order"], 40, "{c:?}");
            assert_eq!((c.accepted, c.estimates, c.time_resets), (120, 120, 0));
            assert_eq!(got.lock().unwrap().len(), 120);
        } else {
            lockstep(&p, &samples, 0.0, 0..80, &got).await;
            let est = got.lock().unwrap().clone();
            assert_contiguous(&est, 200);
            let c = status(&watcher, "robot").await.counts;
            assert_eq!((c.accepted, c.estimates, c.time_resets), (200, 200, 1));
            assert_eq!(c.rejected["time_order"], 0);
            let window = status(&watcher, "robot").await.window;
            assert!(est[120..120 + window - 1].iter().all(|e| e.fit.is_none()));
            assert_same_estimates(&est[120..], &fresh_run(&samples, 0.0, 0..80, 120), 1e-9);
        }
        session.close().await.unwrap();
        watcher.close().await.unwrap();
        eprintln!("on_time_reset {policy}: as expected");
    }
}

/// Daemon and test in client mode through zenohd; the router SIGKILLed mid-stream and
/// restarted: the sessions reconnect, estimates resume, and every measurement the daemon
/// accepted has its estimate at the subscriber (seq contiguous over the whole run).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn router_killed_and_restarted() {
    let Some(bin) = zenohd() else {
        return;
    };
    let samples = Arc::new(Samples::new(23));
    let port = free_port();
    let router = Router::start(&bin, port);
    wait_listening(port).await;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let _daemon = DaemonProc::spawn_with(port, &["-m", "client", "-e", &endpoint]);
    let session = open_mode("client", Some(port), None).await;
    let (_sub, got) = collect(&session, "kfml/robot/estimate").await;
    let p = Arc::new(publisher(&session).await);
    wait_ready(&session, Duration::from_secs(10)).await;
    lockstep(&p, &samples, 0.0, 0..60, &got).await;

    drop(router); // SIGKILL
    let killed = Instant::now();
    let next = Arc::new(AtomicUsize::new(60));
    let stop = Arc::new(AtomicBool::new(false));
    let pubtask = background(p.clone(), samples.clone(), next.clone(), stop.clone());
    tokio::time::sleep(Duration::from_secs(1)).await;
    let _router = Router::start(&bin, port);
    let restarted = Instant::now();
    wait_count(&got, 61, Duration::from_secs(30)).await;
    let resumed = restarted.elapsed();
    let at = got.lock().unwrap().len();
    wait_count(&got, at + 50, Duration::from_secs(20)).await;
    stop.store(true, Ordering::Relaxed);
    pubtask.await.unwrap();
    let c = settled(&session).await;

    let est = got.lock().unwrap().clone();
    assert_eq!(c.accepted, c.estimates, "{c:?}");
    assert_eq!(c.publish_errors, 0);
    assert_contiguous(&est, c.accepted as usize);
    let first_after = (est[60].t / 0.1).round() as usize;
    eprintln!(
        "router down {:.2} s; estimates resumed {:.2} s after its restart (sample {first_after}, \
         {} published while unreachable); {} accepted = {} estimates received, seq contiguous",
        (restarted - killed).as_secs_f64(),
        resumed.as_secs_f64(),
        first_after - 60,
        c.accepted,
        est.len()
    );
    session.close().await.unwrap();
}
