//! Bad samples injected mid-stream into the daemon (run in-process through the library's
//! `Daemon`, over real Zenoh sessions on loopback) are counted by reason and change nothing:
//! the stream's estimates equal a clean in-process run of the same data.

use std::time::{Duration, Instant};

use crate::common::*;
use kfml_core::sim::simulate;
use kfml_core::wire::{InputSample, MeasurementSample};
use kfml_io::files::load_scenario;

async fn put(p: &zenoh::pubsub::Publisher<'static>, text: String) {
    p.put(text).await.unwrap()
}

use crate::common::json_publisher as publisher;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_samples_are_counted_and_change_nothing() {
    let started = Instant::now();
    let (scenario, model) = load_scenario(&repo("config/scenarios/case-a.json")).unwrap();
    let data = simulate(&model, &scenario, 3).unwrap();
    let cfg = shipped_estimator_config();
    let daemon = InProcessDaemon::start(model.clone(), |_| {}).await;

    let session = connect(daemon.port).await;
    let (_sub, got) = collect(&session, "kfml/robot/estimate").await;
    let input = publisher(&session, "kfml/robot/input").await;
    let meas = publisher(&session, "kfml/robot/measurement").await;
    let wild = publisher(&session, "kfml/*/measurement").await;
    wait_ready(&session, Duration::from_secs(10)).await;

    let mut injected = 0;
    for k in 0..data.len() {
        let t = data.t[k];
        let (m, r) = (model.m(), model.r());
        let u = data.u[k * m..(k + 1) * m].to_vec();
        let y = data.y[k * r..(k + 1) * r].to_vec();
        put(
            &input,
            serde_json::to_string(&InputSample { t, u }).unwrap(),
        )
        .await;
        let m = MeasurementSample { t, y, u: None };
        put(&meas, serde_json::to_string(&m).unwrap()).await;
        if k == 120 {
            let tn = t + 0.05;
            let bad_meas = [
                "this is not json".to_string(),
                format!(r#"{{"t": {tn}, "y": [0.1]}}"#),
                format!(r#"{{"t": {tn}, "y": [1e999, 0.0]}}"#),
                format!(r#"{{"t": {tn}, "y": ["NaN", 0.0]}}"#),
                format!(r#"{{"t": {t}, "y": [0.5, 0.5]}}"#),
                format!(r#"{{"t": {}, "y": [0.5, 0.5]}}"#, data.t[k - 5]),
                format!(r#"{{"t": {tn}}}"#),
                format!(
                    r#"{{"t": {tn}, "y": [0.1, 0.2], "pad": "{}"}}"#,
                    "x".repeat(1 << 20)
                ),
                format!(r#"{{"t": {tn}, "y": [0.1, 0.2], "u": [1, 2]}}"#),
            ];
            let bad_inputs = [
                "{\"t\": ".to_string(),
                format!(r#"{{"t": {tn}, "u": [1.0, 2.0]}}"#),
                format!(r#"{{"t": {t}, "u": [9.0]}}"#),
                format!(r#"{{"t": {tn}, "u": [9.0], "why": 1}}"#),
                format!(r#"{{"t": {tn}, "u": "9"}}"#),
            ];
            for b in &bad_meas {
                put(&meas, b.clone()).await;
            }
            for b in &bad_inputs {
                put(&input, b.clone()).await;
            }
            put(&wild, format!(r#"{{"t": {tn}, "y": [0.1, 0.2]}}"#)).await;
            injected = bad_meas.len() + bad_inputs.len();
        }
        // Faster than the fits: the newest window wins, and skipped fits get exercised.
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    wait_count(&got, data.len(), Duration::from_secs(20)).await;
    let est = got.lock().unwrap().clone();
    assert_contiguous(&est, data.len());

    let st = status(&session, "robot").await;
    let c = &st.counts;
    assert_eq!(c.accepted, data.len() as u64);
    assert_eq!(c.inputs, data.len() as u64);
    let r = |k: &str| c.rejected[k];
    assert_eq!(r("not_json"), 2, "{c:?}");
    assert_eq!(r("wrong_dimension"), 3, "{c:?}");
    assert_eq!(r("non_finite"), 2, "{c:?}");
    assert_eq!(r("time_order"), 3, "{c:?}");
    assert_eq!(r("missing_field"), 1, "{c:?}");
    assert_eq!(r("too_large"), 1, "{c:?}");
    assert_eq!(r("unknown_field"), 1, "{c:?}");
    assert_eq!(r("wrong_type"), 1, "{c:?}");
    assert_eq!(c.rejected.values().sum::<u64>(), injected as u64);
    assert_eq!(st.daemon.bad_key, 1);
    assert_eq!(st.daemon.streams, 1);
    let skipped = est
        .iter()
        .filter(|e| e.fit.as_ref().is_some_and(|f| f.skipped))
        .count() as u64;
    assert_eq!(c.skipped_fits, skipped);
    assert_eq!(c.fits + c.skipped_fits, data.len() as u64 - 29);
    eprintln!("fits {} skipped {}", c.fits, c.skipped_fits);

    let want = reference("robot", model.clone(), cfg, &data, &est);
    assert_same_estimates(&est, &want, 1e-9);

    // An unknown stream's status is an error reply; a wildcard query lists the streams.
    let unknown = get(&session, "kfml/nobody/status").await;
    assert!(
        matches!(&unknown[..], [Err(e)] if e.contains("unknown stream")),
        "{unknown:?}"
    );
    let all = get(&session, "kfml/*/status").await;
    assert_eq!(all.len(), 1);

    session.close().await.unwrap();
    let report = daemon.stop().await;
    assert_eq!(report.accepted, data.len() as u64);
    assert_eq!(report.estimates, data.len() as u64);
    eprintln!(
        "bad_samples_are_counted_and_change_nothing: {:.1} s",
        started.elapsed().as_secs_f64()
    );
}

/// Measurements whose input never comes are processed after `input_wait` with the last input
/// held (zero before any input) and say so; a measurement carrying `"u"` needs no input; the
/// stream limit refuses and counts further streams.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn held_inputs_and_refused_streams() {
    let (_, model) = load_scenario(&repo("config/scenarios/case-a.json")).unwrap();
    let daemon = InProcessDaemon::start(model.clone(), |c| {
        c.estimator = kfml_core::estimator::EstimatorConfig::default();
        c.input_wait = Duration::from_millis(20);
        c.max_streams = 1;
    })
    .await;
    let session = connect(daemon.port).await;
    let (_sub, got) = collect(&session, "kfml/r1/estimate").await;
    let input = publisher(&session, "kfml/r1/input").await;
    let meas = publisher(&session, "kfml/r1/measurement").await;
    let other = publisher(&session, "kfml/r2/measurement").await;
    wait_ready(&session, Duration::from_secs(10)).await;

    // t = 0, 0.1: no input yet (zero, held); t = 0.2: u in the measurement; t = 0.3: an input
    // at 0.25 arrived but none at 0.3 (held 0.25's value after the wait); t = 0.4: in time.
    put(&meas, r#"{"t": 0.0, "y": [0.01, 0.0]}"#.into()).await;
    put(&meas, r#"{"t": 0.1, "y": [0.01, 0.0]}"#.into()).await;
    put(&meas, r#"{"t": 0.2, "y": [0.01, 0.0], "u": [0.3]}"#.into()).await;
    put(&input, r#"{"t": 0.25, "u": [0.5]}"#.into()).await;
    put(&meas, r#"{"t": 0.3, "y": [0.01, 0.0]}"#.into()).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    put(&input, r#"{"t": 0.4, "u": [0.7]}"#.into()).await;
    put(&meas, r#"{"t": 0.4, "y": [0.01, 0.0]}"#.into()).await;
    put(&other, r#"{"t": 0.0, "y": [0.01, 0.0]}"#.into()).await;
    put(&other, r#"{"t": 0.1, "y": [0.01, 0.0]}"#.into()).await;
    wait_count(&got, 5, Duration::from_secs(10)).await;
    let est = got.lock().unwrap().clone();
    assert_contiguous(&est, 5);
    let held: Vec<bool> = est.iter().map(|e| e.input_held).collect();
    assert_eq!(held, [true, true, false, true, false]);

    let st = status(&session, "r1").await;
    assert_eq!(st.counts.input_held, 3);
    assert_eq!(st.counts.inputs, 2);
    assert_eq!(st.daemon.refused_streams, 1);
    assert_eq!(st.daemon.refused_samples, 2);
    assert!(get(&session, "kfml/r2/status").await[0].is_err());

    session.close().await.unwrap();
    daemon.stop().await;
}
