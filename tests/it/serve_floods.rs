//! Floods against `kfml serve` (a child process, over Zenoh on loopback): 100 000 distinct
//! stream ids, idle streams, and measurements at 10× the daemon's fit capacity.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::common::*;
use kfml_core::sim::simulate;
use kfml_io::files::load_scenario;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

/// Peak resident set of the daemon after the id flood, MB (the README quotes the figure; the
/// daemon is a peer, so it declares no stream keys, see `declare_keys`).
const RSS_LIMIT_MB: f64 = 100.0;

/// The floods run one at a time: each measures the daemon alone on the machine's cores.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

async fn put(session: &zenoh::Session, key: String, payload: String) {
    session
        .put(key, payload)
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
}

/// 100 000 distinct stream ids, one measurement each: 1024 (`max_streams`) get state and an
/// estimate, the other 98 976 are refused and counted exactly, and the daemon's peak RSS
/// stays under [`RSS_LIMIT_MB`].
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hundred_thousand_stream_ids_are_capped_and_counted() {
    const IDS: u64 = 100_000;
    let _serial = SERIAL.lock().await;
    let daemon = DaemonProc::spawn(&[]);
    let pid = daemon.child.id();
    let session = connect(daemon.port).await;
    // Status from another session (its own link), as a monitoring client would ask.
    let monitor = connect(daemon.port).await;
    wait_ready(&session, Duration::from_secs(10)).await;
    wait_ready(&monitor, Duration::from_secs(10)).await;
    let idle_kb = proc_status_kb(pid, "VmHWM");

    let t0 = Instant::now();
    let payload = measurement_with_u(0.0, &[0.01, 0.0], &[0.1]);
    for i in 0..IDS {
        put(
            &session,
            format!("kfml/flood-{i}/measurement"),
            payload.clone(),
        )
        .await;
    }
    let sent = t0.elapsed();
    let max = 1024;
    let s = wait_daemon(&monitor, Duration::from_secs(60), |s| {
        s.daemon.refused_samples + s.totals.accepted >= IDS && s.totals.estimates >= max
    })
    .await;
    let took = t0.elapsed();
    assert_eq!(s.daemon.streams, max as usize);
    assert_eq!(s.daemon.max_streams, max as usize);
    assert_eq!(s.totals.accepted, max);
    assert_eq!(s.totals.estimates, max);
    assert_eq!(s.daemon.refused_streams, IDS - max);
    assert_eq!(s.daemon.refused_samples, IDS - max);

    // A refused id that comes back is refused again, and not counted as a new id.
    put(&session, "kfml/flood-99999/measurement".into(), payload).await;
    let s = wait_daemon(&monitor, Duration::from_secs(10), |s| {
        s.daemon.refused_samples == IDS - max + 1
    })
    .await;
    assert_eq!(s.daemon.refused_streams, IDS - max);
    let replies = get(&monitor, "kfml/flood-99999/status").await;
    assert!(
        matches!(replies.as_slice(), [Err(_)]),
        "a refused stream has no status: {replies:?}"
    );

    let hwm_kb = proc_status_kb(pid, "VmHWM");
    let rss_kb = proc_status_kb(pid, "VmRSS");
    eprintln!(
        "{IDS} ids sent in {:.2} s, all handled after {:.2} s; daemon VmHWM {:.1} MB \
         (idle {:.1} MB), VmRSS {:.1} MB",
        sent.as_secs_f64(),
        took.as_secs_f64(),
        hwm_kb as f64 / 1024.0,
        idle_kb as f64 / 1024.0,
        rss_kb as f64 / 1024.0
    );
    assert!(
        (hwm_kb as f64 / 1024.0) < RSS_LIMIT_MB,
        "peak RSS {hwm_kb} kB over {RSS_LIMIT_MB} MB"
    );
    session.close().await.unwrap();
    monitor.close().await.unwrap();
}

/// With `--idle-timeout-ms 1000`, streams without samples are evicted after 1 s (not before),
/// their counts stay in the daemon totals, and the freed room takes a new stream.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_streams_are_evicted() {
    let _serial = SERIAL.lock().await;
    let daemon = DaemonProc::spawn(&["--idle-timeout-ms", "1000", "--max-streams", "10"]);
    let session = connect(daemon.port).await;
    wait_ready(&session, Duration::from_secs(10)).await;
    for i in 0..10 {
        let p = measurement_with_u(0.0, &[0.01, 0.0], &[0.1]);
        put(&session, format!("kfml/idle-{i}/measurement"), p).await;
    }
    let filled = Instant::now();
    let extra = measurement_with_u(0.0, &[0.01, 0.0], &[0.1]);
    put(&session, "kfml/late/measurement".into(), extra.clone()).await;
    let s = wait_daemon(&session, Duration::from_secs(10), |s| {
        s.totals.estimates == 10 && s.daemon.refused_samples == 1
    })
    .await;
    assert_eq!(s.daemon.streams, 10);
    assert_eq!(s.idle_timeout_ms, Some(1000));

    // Keep idle-0 alive; the other nine go quiet.
    let mut t = 0.0;
    let mut early = None;
    let mut evicted_at = None;
    while filled.elapsed() < Duration::from_secs(10) {
        t += 0.1;
        let p = measurement_with_u(t, &[0.01, 0.0], &[0.1]);
        put(&session, "kfml/idle-0/measurement".into(), p).await;
        let s = daemon_status(&session).await;
        if filled.elapsed() < Duration::from_millis(700) {
            early.get_or_insert(s.daemon.streams);
            assert_eq!(s.daemon.streams, 10, "evicted before the idle time: {s:?}");
        }
        if s.daemon.evicted_streams == 9 {
            assert_eq!(s.daemon.streams, 1);
            evicted_at = Some(filled.elapsed());
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let evicted_at = evicted_at.expect("the nine idle streams were not evicted within 10 s");
    assert!(early.is_some(), "no status read before 700 ms");
    assert!(evicted_at >= Duration::from_millis(1000), "{evicted_at:?}");
    let replies = get(&session, "kfml/idle-5/status").await;
    assert!(
        matches!(replies.as_slice(), [Err(_)]),
        "an evicted stream has no status: {replies:?}"
    );
    assert_eq!(
        status(&session, "idle-0").await.counts.accepted,
        1 + t_steps(t)
    );

    // The room is free again: the late stream gets state now.
    put(&session, "kfml/late/measurement".into(), extra).await;
    let s = wait_daemon(&session, Duration::from_secs(10), |s| s.daemon.streams == 2).await;
    assert_eq!(s.daemon.refused_samples, 1);
    assert_eq!(
        s.totals.accepted,
        10 + t_steps(t) + 1,
        "evicted streams' counts stay in the totals"
    );
    eprintln!(
        "nine idle streams evicted {:.2} s after their last sample (idle timeout 1 s)",
        evicted_at.as_secs_f64()
    );
    session.close().await.unwrap();
}

/// Samples of idle-0 after the first (t = 0.1, 0.2, … up to `t`).
fn t_steps(t: f64) -> u64 {
    (t / 0.1).round() as u64
}

/// Measurements at 10× the daemon's fit capacity (one worker, N = 100 so that a fit is
/// expensive next to the per-sample work; capacity = 1 / mean fit time):
/// every measurement gets its estimate in order, the newest window wins (skips counted), the
/// latency stays bounded, and `status` answers within 100 ms throughout (99 % of the gets, to
/// tolerate a box shared with other jobs; all within 1 s).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn measurements_at_ten_times_fit_capacity() {
    let _serial = SERIAL.lock().await;
    let (scenario, model) = load_scenario(&repo("config/scenarios/case-a.json")).unwrap();
    let data = simulate(&model, &scenario, 11).unwrap();
    let (m, r) = (model.m(), model.r());
    let sample = |k: usize| {
        let j = k % data.len();
        measurement_with_u(
            0.1 * k as f64,
            &data.y[j * r..(j + 1) * r],
            &data.u[j * m..(j + 1) * m],
        )
    };
    let daemon = DaemonProc::spawn(&["--workers", "1", "--window", "100"]);
    let session = connect(daemon.port).await;
    let sent_at: Arc<Mutex<Vec<Instant>>> = Arc::default();
    let latency: Arc<Mutex<Vec<(u64, f64)>>> = Arc::default();
    let (sent, lat) = (sent_at.clone(), latency.clone());
    let _sub = session
        .declare_subscriber("kfml/hot/estimate")
        .callback(move |s| {
            let now = Instant::now();
            let e: kfml_core::wire::Estimate =
                serde_json::from_slice(&s.payload().to_bytes()).expect("a whole estimate");
            let at = sent.lock().unwrap()[e.seq as usize];
            lat.lock()
                .unwrap()
                .push((e.seq, now.duration_since(at).as_secs_f64()));
        })
        .await
        .unwrap();
    let publisher = session
        .declare_publisher("kfml/hot/measurement")
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    wait_ready(&session, Duration::from_secs(10)).await;

    // Warm-up, one sample at a time: the fit time, hence the capacity.
    let warm = 200;
    let mut k = 0;
    while k < warm {
        sent_at.lock().unwrap().push(Instant::now());
        publisher.put(sample(k)).await.unwrap();
        k += 1;
        wait_count(&latency, k, Duration::from_secs(10)).await;
    }
    let st = status(&session, "hot").await;
    let fit_us = st.counts.mean_fit_micros.expect("fits ran");
    let capacity = 1e6 / fit_us;
    // A little over 10× so that the pacing's granularity cannot drop it under.
    let rate = 10.5 * capacity;

    // The flood, paced at 10× capacity in 1 ms slices, with status gets alongside.
    let flood = Duration::from_secs(3);
    // Status from another session (its own link, as a monitoring client has): on the
    // flooding session's link a get would queue behind the measurements.
    let probe_session = connect(daemon.port).await;
    wait_ready(&probe_session, Duration::from_secs(10)).await;
    let probe = tokio::spawn(async move {
        let mut rtts = vec![];
        let start = Instant::now();
        while start.elapsed() < flood {
            for key in ["kfml/hot/status", "kfml/status"] {
                let t = Instant::now();
                let replies = get(&probe_session, key).await;
                rtts.push(t.elapsed().as_secs_f64());
                assert!(matches!(replies.as_slice(), [Ok(_)]), "{key}: {replies:?}");
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        rtts
    });
    let start = Instant::now();
    while start.elapsed() < flood {
        let due = warm + (start.elapsed().as_secs_f64() * rate) as usize;
        while k < due {
            sent_at.lock().unwrap().push(Instant::now());
            publisher.put(sample(k)).await.unwrap();
            k += 1;
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    let flooded = start.elapsed().as_secs_f64();
    let achieved = (k - warm) as f64 / flooded;
    let rtts = probe.await.unwrap();
    wait_count(&latency, k, Duration::from_secs(30)).await;

    let st = status(&session, "hot").await;
    let c = &st.counts;
    let mut lat: Vec<f64> = latency.lock().unwrap().iter().map(|(_, l)| *l).collect();
    let seqs: Vec<u64> = latency.lock().unwrap().iter().map(|(s, _)| *s).collect();
    assert_eq!(
        seqs,
        (0..k as u64).collect::<Vec<_>>(),
        "seq not 0..{k} in order"
    );
    let flood_lat = &mut lat[warm..];
    flood_lat.sort_by(f64::total_cmp);
    let q = |p: f64| flood_lat[((flood_lat.len() - 1) as f64 * p) as usize] * 1e3;
    let rtt_max = rtts.iter().copied().fold(0.0, f64::max) * 1e3;
    let mut rtts_sorted = rtts.clone();
    rtts_sorted.sort_by(f64::total_cmp);
    eprintln!(
        "fit {fit_us:.0} µs → capacity {capacity:.0}/s; flood {achieved:.0}/s for {flooded:.1} s \
         ({} measurements): fits {}, skipped {}, latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; \
         {} status gets: median {:.1} ms, max {rtt_max:.1} ms, {} ≥ 100 ms",
        k - warm,
        c.fits,
        c.skipped_fits,
        q(0.5),
        q(0.99),
        q(1.0),
        rtts.len(),
        rtts_sorted[rtts_sorted.len() / 2] * 1e3,
        rtts.iter().filter(|&&r| r >= 0.1).count(),
    );
    assert!(
        achieved >= 10.0 * capacity,
        "flooded at {achieved:.0}/s, not 10× the capacity {capacity:.0}/s"
    );
    assert_eq!(c.accepted, k as u64);
    assert_eq!(c.estimates, k as u64);
    assert_eq!(
        c.fits + c.skipped_fits,
        k as u64 - (st.window as u64 - 1),
        "every full window fitted or skipped"
    );
    assert!(
        c.skipped_fits as f64 >= 0.5 * (k - warm) as f64,
        "the newest window should win most of the time: {c:?}"
    );
    assert!(q(1.0) < 1000.0, "latency max {:.1} ms", q(1.0));
    // Every get answered (within the get's 2 s timeout, checked above) and at least 99 % in
    // 100 ms: what the daemon controls. The rest is left to a box whose two cores other jobs
    // share (single gets of 110–115 ms were seen at load 6).
    let slow = rtts.iter().filter(|&&r| r >= 0.1).count();
    assert!(
        slow * 100 <= rtts.len(),
        "{slow} of {} status gets took 100 ms or more (max {rtt_max:.1} ms)",
        rtts.len()
    );
    assert!(rtt_max < 1000.0, "a status get took {rtt_max:.1} ms");
    session.close().await.unwrap();
}
