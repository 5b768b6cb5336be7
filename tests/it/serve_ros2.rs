//! The daemon's ROS 2 side over real Zenoh: JointState CDR in on the key the bridge or
//! rmw_zenoh uses, DiagnosticArray CDR out. The keys and hashes are written out here, not taken
//! from kfml, so a change of either is caught. (The test with real ROS 2 nodes is `ros2_real`.)

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kfml::ros2::config::Ros2File;
use kfml::ros2::msgs::{from_cdr, to_cdr, DiagnosticArray, DiagnosticStatus, JointState, Time};
use kfml_core::data::{parse_csv, DataSet};
use kfml_core::model::Model;
use kfml_core::wire::Estimate;

use crate::common::*;

const JOINT_STATE_HASH: &str =
    "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e";
const DIAGNOSTIC_ARRAY_HASH: &str =
    "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e";

fn model() -> Arc<Model> {
    kfml_io::files::load_model(&repo("config/models/robot-joint.json")).unwrap()
}

fn case_a(model: &Model) -> DataSet {
    let path = repo("tests/data/case_a_seed1.data.csv");
    parse_csv(&std::fs::read_to_string(&path).unwrap(), model, "case a").unwrap()
}

/// Joint `joint1` → stream `arm-1`: encoder ← position, tacho ← velocity / 2, i_c ← effort × 4.
fn ros2_section(extra: serde_json::Value) -> Ros2File {
    let mut v = serde_json::json!({
        "joint_states": [{
            "topic": "/joint_states",
            "joints": {"joint1": "arm-1"},
            "outputs": {"encoder": {"field": "position"},
                        "tacho": {"field": "velocity", "scale": 2.0}},
            "inputs": {"i_c": {"field": "effort", "scale": 0.25}}
        }],
        "diagnostics": {"hardware_id": "arm"}
    });
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    serde_json::from_value(v).unwrap()
}

/// Row `k` of `data` as a JointState of `joint1` (and a second joint that maps nowhere).
fn joint_state(data: &DataSet, k: usize) -> JointState {
    let mut m = JointState::default();
    m.header.stamp = Time::from_seconds(data.t[k]).unwrap();
    m.name = vec!["other".into(), "joint1".into()];
    m.position = vec![0.0, data.y[2 * k]];
    m.velocity = vec![0.0, data.y[2 * k + 1] / 2.0];
    m.effort = vec![0.0, data.u[k] * 4.0];
    m
}

type Arrays = Arc<Mutex<Vec<(Instant, DiagnosticArray, Option<Vec<u8>>)>>>;

async fn collect_arrays(
    session: &zenoh::Session,
    key: &str,
) -> (zenoh::pubsub::Subscriber<()>, Arrays) {
    let got: Arrays = Arc::default();
    let sink = got.clone();
    let sub = session
        .declare_subscriber(key.to_string())
        .callback(move |s| {
            let a: DiagnosticArray = from_cdr(&s.payload().to_bytes()).expect("DiagnosticArray");
            let att = s.attachment().map(|a| a.to_bytes().into_owned());
            sink.lock().unwrap().push((Instant::now(), a, att));
        })
        .await
        .unwrap();
    (sub, got)
}

fn value<'a>(s: &'a DiagnosticStatus, key: &str) -> &'a str {
    s.values
        .iter()
        .find(|kv| kv.key == key)
        .map(|kv| kv.value.as_str())
        .unwrap_or_else(|| panic!("no key {key} in {:?}", s.values))
}

fn num(s: &DiagnosticStatus, key: &str) -> f64 {
    value(s, key).parse().unwrap()
}

/// The status's numbers equal those of the estimate with its `seq`, and its level is that of
/// the estimate's decision.
pub(crate) fn assert_matches_estimate(s: &DiagnosticStatus, estimates: &[Estimate]) {
    let seq: u64 = value(s, "seq").parse().unwrap();
    let e = estimates
        .iter()
        .find(|e| e.seq == seq)
        .expect("its estimate");
    assert_eq!(num(s, "t"), e.t);
    for (name, v) in &e.parameters {
        assert_eq!(num(s, name), *v, "{name} at seq {seq}");
        if let Some(std) = e.std.get(name).copied().flatten() {
            assert_eq!(num(s, &format!("{name}.std")), std, "{name}.std");
        }
    }
    if let Some(a) = &e.adequacy {
        assert_eq!(num(s, "nis.p_value"), a.nis.p_value);
        for (out, w) in &a.whiteness {
            assert_eq!(num(s, &format!("whiteness.{out}.p_value")), w.p_value);
        }
        assert_eq!(value(s, "adequate"), a.adequate.to_string());
    }
    if let Some(onset) = e.fault.onset {
        assert_eq!(num(s, "onset"), onset);
    }
    assert_eq!(
        value(s, "fault.parameters"),
        e.fault.parameters.join(","),
        "seq {seq}"
    );
    // The level of the decision's kind, unless the status went STALE after the run's end.
    let level = match (e.fault.active, e.fault.kind) {
        (false, _) => 0,
        (true, Some(kfml_core::detect::FaultKind::Mismatch)) => 1,
        (true, _) => 2,
    };
    let stale = s.level == 3 && s.message.starts_with("no estimate for");
    assert!(s.level == level || stale, "level {} at seq {seq}", s.level);
}

/// Plays case a (θ 1 → 1.5, σ 1 → 10 at t = 10 s) as JointStates on `in_key`, plus a message
/// without the joint, one with a NaN and one that is not CDR; returns the daemon's estimates
/// and the arrays received on `out_key`.
async fn play_case_a(
    daemon: &InProcessDaemon,
    in_key: &str,
    out_key: &str,
) -> (Vec<Estimate>, Arrays, Instant, Kept) {
    let model = model();
    let data = case_a(&model);
    let session = connect(daemon.port).await;
    let (est_sub, estimates) = collect(&session, "kfml/arm-1/estimate").await;
    let (arr_sub, arrays) = collect_arrays(&session, out_key).await;
    wait_ready(&session, Duration::from_secs(10)).await;
    let mut fault_sent = None;
    for k in 0..data.len() {
        let mut msg = joint_state(&data, k);
        if k == 50 {
            // Not this joint's message: rejected, counted, and the stream goes on.
            let mut other = msg.clone();
            other.name = vec!["other".into(), "joint9".into()];
            session.put(in_key, to_cdr(&other).unwrap()).await.unwrap();
            let mut nan = msg.clone();
            nan.velocity[1] = f64::NAN;
            session.put(in_key, to_cdr(&nan).unwrap()).await.unwrap();
            session.put(in_key, b"{\"t\": 1}".to_vec()).await.unwrap();
        }
        if data.t[k] >= 10.0 && fault_sent.is_none() {
            fault_sent = Some(Instant::now());
        }
        msg.header.frame_id = "base".into();
        session.put(in_key, to_cdr(&msg).unwrap()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(4)).await;
    }
    wait_count(&estimates, data.len(), Duration::from_secs(30)).await;
    let st = status(&session, "arm-1").await;
    assert_eq!(
        st.counts.accepted,
        data.len() as u64,
        "every JointState accepted"
    );
    assert_eq!(st.counts.rejected["missing_joint"], 1);
    assert_eq!(st.counts.rejected["non_finite"], 1);
    assert_eq!(st.counts.rejected["not_cdr"], 1);
    let est = estimates.lock().unwrap().clone();
    assert_contiguous(&est, data.len());
    (
        est,
        arrays,
        fault_sent.unwrap(),
        (session, est_sub, arr_sub),
    )
}

/// The session and subscribers that must outlive [`play_case_a`].
type Kept = (
    zenoh::Session,
    zenoh::pubsub::Subscriber<()>,
    zenoh::pubsub::Subscriber<()>,
);

fn check_arrays(est: &[Estimate], arrays: &Arrays, fault_sent: Instant) {
    let got = arrays.lock().unwrap();
    let named =
        |s: &DiagnosticStatus| s.level == 2 && value(s, "fault.parameters").contains("theta");
    assert!(est
        .iter()
        .any(|e| e.fault.parameters.iter().any(|p| p == "theta")));
    let (at, array, _) = got
        .iter()
        .find(|(_, a, _)| a.status.iter().any(named))
        .expect("an ERROR status naming theta");
    let s = array.status.iter().find(|s| named(s)).unwrap();
    assert_eq!(s.name, "kfml/arm-1");
    assert_eq!(s.hardware_id, "arm");
    assert!(s.message.contains("theta"), "{}", s.message);
    assert_eq!(value(s, "fault.kind"), "parameter");
    let latency = at.duration_since(fault_sent);
    eprintln!(
        "first ERROR naming theta {:.0} ms after the first sample past the change (seq {})",
        latency.as_secs_f64() * 1e3,
        value(s, "seq")
    );
    assert!(latency < Duration::from_secs(1), "{latency:?}");
    for (_, a, _) in got.iter() {
        for s in &a.status {
            assert_eq!(s.name, "kfml/arm-1", "one stream only");
            assert_matches_estimate(s, est);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joint_states_in_and_diagnostics_out_on_the_bridges_keys() {
    let ros2 = ros2_section(serde_json::json!({}));
    let daemon = InProcessDaemon::start(model(), |c| {
        c.ros2 = Some(ros2.resolve(&c.model, "test").unwrap());
    })
    .await;
    let (est, arrays, fault_sent, _kept) =
        play_case_a(&daemon, "joint_states", "diagnostics").await;
    // The next full array (every second) has the last estimate.
    let last = (est.len() - 1).to_string();
    let start = Instant::now();
    while !arrays
        .lock()
        .unwrap()
        .iter()
        .any(|(_, a, _)| a.status.iter().any(|s| value(s, "seq") == last))
    {
        assert!(
            start.elapsed() < Duration::from_millis(2500),
            "no array with seq {last}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    daemon.stop().await;
    check_arrays(&est, &arrays, fault_sent);
    let got = arrays.lock().unwrap();
    assert!(
        got.iter().all(|(_, _, att)| att.is_none()),
        "no attachment on the bridge's keys"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rmw_zenoh_keys_attachment_and_graph_tokens() {
    let ros2 = ros2_section(serde_json::json!({"keys": "rmw_zenoh", "domain_id": 7}));
    let daemon = InProcessDaemon::start(model(), |c| {
        c.ros2 = Some(ros2.resolve(&c.model, "test").unwrap());
    })
    .await;
    let in_key = format!("7/joint_states/sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_HASH}");
    let out_key = format!(
        "7/diagnostics/diagnostic_msgs::msg::dds_::DiagnosticArray_/{DIAGNOSTIC_ARRAY_HASH}"
    );
    let session = connect(daemon.port).await;
    let tokens = session
        .liveliness()
        .get("@ros2_lv/7/**")
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let mut keys = vec![];
    while let Ok(reply) = tokens.recv_async().await {
        keys.push(reply.result().unwrap().key_expr().as_str().to_string());
    }
    keys.sort();
    let zid = keys[0].split('/').nth(2).unwrap().to_string();
    let node = format!("kfml_{zid}");
    let publisher = format!(
        "@ros2_lv/7/{zid}/0/1/MP/%/%/{node}/%diagnostics/\
         diagnostic_msgs::msg::dds_::DiagnosticArray_/{DIAGNOSTIC_ARRAY_HASH}/1:2:1,10:,:,:,,"
    );
    let mut want = vec![
        format!("@ros2_lv/7/{zid}/0/0/NN/%/%/{node}"),
        publisher.clone(),
        format!(
            "@ros2_lv/7/{zid}/0/2/MS/%/%/{node}/%joint_states/\
             sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_HASH}/1:2:1,10:,:,:,,"
        ),
    ];
    want.sort();
    assert_eq!(keys, want);

    let (est, arrays, fault_sent, _kept) = play_case_a(&daemon, &in_key, &out_key).await;
    daemon.stop().await;
    check_arrays(&est, &arrays, fault_sent);
    let got = arrays.lock().unwrap();
    let gid = kfml::ros2::rmw::gid(&publisher);
    let mut first = None;
    for (i, (_, _, att)) in got.iter().enumerate() {
        let a = att.as_ref().expect("every sample has the attachment");
        assert_eq!(a.len(), 33);
        let seq = i64::from_le_bytes(a[0..8].try_into().unwrap());
        let first = *first.get_or_insert(seq);
        assert!(first >= 1);
        assert_eq!(seq, first + i as i64, "sequence numbers +1 per sample");
        let ns = i64::from_le_bytes(a[8..16].try_into().unwrap());
        assert!(
            ns > 1_700_000_000_000_000_000,
            "source time in ns since the epoch"
        );
        assert_eq!(a[16], 16);
        assert_eq!(a[17..], gid, "the gid of the publisher's token");
    }
}
