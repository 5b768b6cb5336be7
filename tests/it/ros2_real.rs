//! ROS 2 on both ends, as child processes: an rclpy node plays case a as
//! `sensor_msgs/msg/JointState` on `/joint_states` (Fast DDS), zenohd with zenoh-plugin-ros2dds
//! bridges DDS and Zenoh, `kfml serve -c config/kfml-ros2.json` estimates, and an rclpy node
//! listens on `/diagnostics`. All DDS traffic stays on loopback (`ROS_AUTOMATIC_DISCOVERY_RANGE=
//! LOCALHOST` for Fast DDS, `ros_automatic_discovery_range: "LOCALHOST"` for the bridge), in a
//! ROS domain of its own.
//!
//! Needs the ROS 2 wheels' venv (`KFML_ROS_PYTHON`, else `~/.cache/kfml/ros-venv/bin/python`),
//! the plugin (`KFML_ROS2DDS_PLUGINS`, else `~/.cache/kfml/ros2dds/lib`) and zenohd; all are
//! installed by `scripts/install-ros2.sh` (run by `.ci/run`). Missing: a failure under CI, else a
//! skip.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

use kfml::ros2::msgs::{DiagnosticStatus, KeyValue};

use crate::common::*;
use crate::serve_ros2::assert_matches_estimate;

/// CycloneDDS (inside the bridge) on the loopback interface only.
const CYCLONEDDS_LOOPBACK: &str = "<CycloneDDS><Domain><General><Interfaces>\
    <NetworkInterface address=\"127.0.0.1\"/></Interfaces></General></Domain></CycloneDDS>";

/// A child whose stdout lines (JSON) are gathered; killed on drop.
struct Node {
    child: Child,
    lines: Arc<Mutex<Vec<Value>>>,
    stderr: Arc<Mutex<String>>,
}

impl Node {
    fn spawn(mut cmd: Command) -> Node {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn a ROS node");
        let lines: Arc<Mutex<Vec<Value>>> = Arc::default();
        let stderr = gather_text(child.stderr.take().unwrap());
        let out = child.stdout.take().unwrap();
        let sink = lines.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str(&line) {
                    sink.lock().unwrap().push(v);
                }
            }
        });
        Node {
            child,
            lines,
            stderr,
        }
    }

    fn lines(&self) -> Vec<Value> {
        self.lines.lock().unwrap().clone()
    }

    async fn wait_for(&self, what: &str, timeout: Duration, found: impl Fn(&[Value]) -> bool) {
        let start = Instant::now();
        while !found(&self.lines()) {
            assert!(
                start.elapsed() < timeout,
                "{what} not within {timeout:?}; stderr:\n{}",
                self.stderr.lock().unwrap()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn ros_node(python: &PathBuf, domain: u32, script: &str, args: &[&str]) -> Command {
    let mut cmd = Command::new(python);
    cmd.arg(repo(&format!("tests/ros2/{script}")))
        .args(args)
        .env("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        .env("PYTHONUNBUFFERED", "1");
    cmd
}

/// A status as the listener printed it (`values` as an object).
fn status_of(v: &Value) -> DiagnosticStatus {
    let text = |k: &str| v[k].as_str().unwrap_or_default().to_string();
    DiagnosticStatus {
        level: v["level"].as_u64().expect("a level") as u8,
        name: text("name"),
        message: text("message"),
        hardware_id: text("hardware_id"),
        values: v["values"]
            .as_object()
            .expect("values")
            .iter()
            .map(|(key, value)| KeyValue {
                key: key.clone(),
                value: value.as_str().unwrap_or_default().to_string(),
            })
            .collect(),
    }
}

fn kv<'a>(status: &'a Value, key: &str) -> &'a str {
    status["values"][key]
        .as_str()
        .unwrap_or_else(|| panic!("no {key} in {status}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joint_states_from_rclpy_reach_diagnostics_in_rclpy_through_the_bridge() {
    let (Some(python), Some(plugins), Some(zenohd)) = (
        installed(
            "KFML_ROS_PYTHON",
            ".cache/kfml/ros-venv/bin/python",
            "scripts/install-ros2.sh",
        ),
        installed(
            "KFML_ROS2DDS_PLUGINS",
            ".cache/kfml/ros2dds/lib",
            "scripts/install-ros2.sh",
        ),
        zenohd(),
    ) else {
        return;
    };
    // A domain of this run's own (DDS discovery is per domain; 0 is everyone's default).
    let domain = 100 + std::process::id() % 100;
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let domain_cfg = format!("plugins/ros2dds/domain:{domain}");
    let bridge = std::process::Command::new(&zenohd)
        .arg("--plugin-search-dir")
        .arg(&plugins)
        .arg("-c")
        .arg(repo("config/ros2dds-bridge.json5"))
        .args(["-l", &listen, "--cfg", &domain_cfg])
        // CycloneDDS would otherwise announce the first non-loopback interface, which Fast DDS
        // nodes on LOCALHOST never reach (config/ros2dds-bridge.json5).
        .env("CYCLONEDDS_URI", CYCLONEDDS_LOOPBACK)
        .env("ROS_DISTRO", "kilted")
        .env("ROS_DOMAIN_ID", domain.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn zenohd with the ros2dds plugin");
    let _bridge = Router(bridge);
    wait_listening(port).await;

    let connect_to = format!("tcp/127.0.0.1:{port}");
    let daemon = DaemonProc::spawn_config(
        &[],
        &repo("config/kfml-ros2.json"),
        port,
        &["-m", "client", "-e", &connect_to],
    );
    // Clients of the bridge's router, as a user's daemon and watcher would be.
    let session = open_mode("client", Some(port), None).await;
    let (_est_sub, estimates) = collect(&session, "kfml/arm-1/estimate").await;
    let start = Instant::now();
    while try_daemon_status(&session).await.is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "kfml serve does not answer; its log:\n{}",
            daemon.logs()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    let listener = Node::spawn(ros_node(&python, domain, "diagnostics_sub.py", &[]));
    // The first array through the bridge: the DDS reader is matched and the route is up.
    listener
        .wait_for("a first /diagnostics array", Duration::from_secs(30), |l| {
            l.iter().any(|v| v.get("status").is_some())
        })
        .await;

    let data = repo("tests/data/case_a_seed1.data.csv");
    let n = std::fs::read_to_string(&data).unwrap().lines().count() - 1;
    let player = Node::spawn(ros_node(
        &python,
        domain,
        "joint_states_pub.py",
        &[data.to_str().unwrap()],
    ));
    player
        .wait_for("the recorded run played", Duration::from_secs(90), |l| {
            l.iter().any(|v| v.get("done").is_some())
        })
        .await;
    wait_count(&estimates, n, Duration::from_secs(10)).await;
    let st = status(&session, "arm-1").await;
    assert_eq!(st.counts.accepted, n as u64, "every JointState accepted");
    let rejected: u64 = st.counts.rejected.values().sum();
    assert_eq!(rejected, 0, "{:?}", st.counts.rejected);
    let est = estimates.lock().unwrap().clone();
    assert_contiguous(&est, n);

    // The change is at t = 10 s of the run: its wall time is when the player sent that row.
    let sent = player.lines();
    let change_wall = sent
        .iter()
        .find(|v| v["t"].as_f64().is_some_and(|t| t >= 10.0 - 1e-9))
        .and_then(|v| v["wall"].as_f64())
        .expect("the row at the change");
    let arrays = listener.lines();
    let (wall, s) = arrays
        .iter()
        .filter_map(|a| Some((a["wall"].as_f64()?, a["status"].as_array()?)))
        .flat_map(|(w, ss)| ss.iter().map(move |s| (w, s)))
        .find(|(_, s)| s["level"] == 2 && kv(s, "fault.parameters").contains("theta"))
        .expect("an ERROR status naming theta on /diagnostics");
    let latency = wall - change_wall;
    eprintln!(
        "ERROR naming theta on /diagnostics {:.0} ms after the change was published (seq {})",
        latency * 1e3,
        kv(s, "seq")
    );
    assert!(latency < 1.0, "{latency} s");
    assert_eq!(s["name"], "kfml/arm-1");
    assert_eq!(s["hardware_id"], "arm");
    assert!(s["message"].as_str().unwrap().contains("theta"));

    // Every status the ROS node received carries the numbers of the JSON estimate it names.
    let mut checked = 0;
    for a in &arrays {
        for s in a["status"].as_array().into_iter().flatten() {
            assert_matches_estimate(&status_of(s), &est);
            checked += 1;
        }
    }
    assert!(checked >= 30, "only {checked} statuses received");
    drop(daemon);
}
