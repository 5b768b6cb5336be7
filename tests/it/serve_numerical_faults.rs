//! Numerical faults through the daemon (run in-process, real Zenoh sessions on loopback): a
//! measurement whose likelihood overflows and a gap of 10 minutes. The stream keeps running —
//! one estimate per measurement, in order — the failed fits and the window reset are counted in
//! status, and the estimates equal an in-process run of the same data.

use std::time::Duration;

use crate::common::*;
use kfml_core::sim::simulate;
use kfml_core::wire::{InputSample, MeasurementSample};
use kfml_io::files::load_scenario;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overflowing_likelihood_and_a_long_gap_are_counted_and_survived() {
    let (scenario, model) = load_scenario(&repo("config/scenarios/case-a.json")).unwrap();
    let mut data = simulate(&model, &scenario, 5).unwrap();
    // y = 1e200 at k = 60 (every window over it fails), a 10-minute pause after k = 149.
    data.y[2 * 60] = 1e200;
    for t in &mut data.t[150..] {
        *t += 600.0;
    }
    let cfg = shipped_estimator_config();
    let daemon = InProcessDaemon::start(model.clone(), |_| {}).await;

    let session = connect(daemon.port).await;
    let (_sub, got) = collect(&session, "kfml/robot/estimate").await;
    let input = json_publisher(&session, "kfml/robot/input").await;
    let meas = json_publisher(&session, "kfml/robot/measurement").await;
    wait_ready(&session, Duration::from_secs(10)).await;
    for k in 0..data.len() {
        let (t, u, y) = (
            data.t[k],
            vec![data.u[k]],
            data.y[2 * k..2 * k + 2].to_vec(),
        );
        let i = serde_json::to_string(&InputSample { t, u }).unwrap();
        input.put(i).await.unwrap();
        let m = serde_json::to_string(&MeasurementSample { t, y, u: None }).unwrap();
        meas.put(m).await.unwrap();
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    wait_count(&got, data.len(), Duration::from_secs(30)).await;
    let est = got.lock().unwrap().clone();
    assert_contiguous(&est, data.len());

    let c = status(&session, "robot").await.counts;
    assert_eq!(c.accepted, data.len() as u64);
    assert_eq!(c.rejected.values().sum::<u64>(), 0);
    assert_eq!(c.window_resets, 1);
    let failed = est
        .iter()
        .filter(|e| e.fit.as_ref().is_some_and(|f| !f.skipped && !f.converged))
        .count() as u64;
    assert_eq!(c.failed_fits, failed);
    assert!(failed >= 1, "{c:?}");
    // Windows the model does not explain at p̂, and estimates whose fault is a mismatch.
    let inadequate = est
        .iter()
        .filter(|e| e.adequacy.as_ref().is_some_and(|a| !a.adequate))
        .count() as u64;
    let mismatch = est
        .iter()
        .filter(|e| e.fault.kind == Some(kfml_core::detect::FaultKind::Mismatch))
        .count() as u64;
    assert_eq!(
        (c.inadequate_windows, c.mismatch_windows),
        (inadequate, mismatch)
    );
    let totals = daemon_status(&session).await.totals;
    assert_eq!(
        (totals.inadequate_windows, totals.mismatch_windows),
        (inadequate, mismatch)
    );
    // The window restarts after the gap: 1, 2, … samples long, no fit until 30 are in.
    for (i, e) in est[150..179].iter().enumerate() {
        assert_eq!(e.window.len, i + 1);
        assert!(e.fit.is_none());
    }
    for e in &est {
        assert!(e.parameters.values().all(|v| v.is_finite()));
        assert!(e.state.var.iter().all(|v| v.is_finite()));
    }
    let want = reference("robot", model.clone(), cfg, &data, &est);
    assert_same_estimates(&est, &want, 1e-9);
    eprintln!(
        "failed fits {failed}, fits {}, skipped {}, inadequate {inadequate}, mismatch {mismatch}",
        c.fits, c.skipped_fits
    );

    session.close().await.unwrap();
    let report = daemon.stop().await;
    assert_eq!(report.estimates, data.len() as u64);
}
