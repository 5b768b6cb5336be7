//! Helpers shared by the daemon's integration tests: loopback Zenoh sessions on free ports
//! (multicast scouting off), the daemon and sim-publisher as child processes, status queries,
//! and the in-process reference run an estimate stream is compared with.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kfml::config::ConfigFile;
use kfml::service::stream::StreamStatus;
use kfml_core::data::DataSet;
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::model::Model;
use kfml_core::wire::Estimate;
use kfml_io::zenoh_args::{free_local_port, ZenohArgs};
use serde_json::Value;

/// A path in the repository.
pub fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// Case a's scenario (`config/scenarios/case-a.json`, its fault at 10 s) lasting `seconds` of
/// data, written to a file of this process (the tests' and the e2e bench's runs of other
/// lengths).
pub fn case_a_lasting(seconds: f64) -> PathBuf {
    let text = std::fs::read_to_string(repo("config/scenarios/case-a.json")).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    v["duration"] = serde_json::json!(seconds);
    v["model"] = serde_json::json!(repo("config/models/robot-joint.json"));
    let path = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("case-a-{seconds}s-{}.json", std::process::id()));
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    path
}

/// A free port on 127.0.0.1.
pub fn free_port() -> u16 {
    free_local_port().expect("a free port")
}

/// The `kfml` binary under test.
pub fn kfml_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_kfml"))
}

/// The `sim-publisher` binary, built next to `kfml` by the same cargo and profile on first use:
/// it is another package of the workspace, so `cargo test` does not build it for this test
/// binary, and a binary left from an earlier build would test old code.
pub fn sim_publisher_bin() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            let kfml = kfml_bin();
            let profile_dir = kfml.parent().expect("the profile dir");
            let target_dir = profile_dir.parent().expect("the target dir");
            let profile = match profile_dir.file_name().and_then(|n| n.to_str()) {
                Some("debug") => "dev",
                Some(other) => other,
                None => panic!("no profile dir above {}", kfml.display()),
            };
            let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
            let status = Command::new(cargo)
                .args([
                    "build",
                    "--quiet",
                    "-p",
                    "sim-publisher",
                    "--bin",
                    "sim-publisher",
                ])
                .args(["--profile", profile])
                .arg("--target-dir")
                .arg(target_dir)
                .current_dir(env!("CARGO_MANIFEST_DIR"))
                .status()
                .expect("run cargo to build sim-publisher");
            assert!(status.success(), "building sim-publisher failed: {status}");
            let p = kfml.with_file_name(format!("sim-publisher{}", std::env::consts::EXE_SUFFIX));
            assert!(p.exists(), "{} not found after building it", p.display());
            p
        })
        .clone()
}

/// The daemon's estimator settings from `config/kfml.json` (what `kfml serve -c` uses).
pub fn shipped_estimator_config() -> EstimatorConfig {
    ConfigFile::load(&repo("config/kfml.json"))
        .expect("config/kfml.json")
        .estimator
        .apply(EstimatorConfig::default())
}

/// The text a child writes on `pipe`, gathered by a thread as it comes.
pub fn gather_text(pipe: impl std::io::Read + Send + 'static) -> Arc<Mutex<String>> {
    let text = Arc::new(Mutex::new(String::new()));
    let sink = text.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(pipe).lines().map_while(Result::ok) {
            let mut s = sink.lock().unwrap();
            s.push_str(&line);
            s.push('\n');
        }
    });
    text
}

/// A `kfml serve` child process; killed on drop if still running.
pub struct DaemonProc {
    /// The child.
    pub child: Child,
    /// Its listen port.
    pub port: u16,
    /// Its stderr so far (logs).
    pub stderr: Arc<Mutex<String>>,
}

impl DaemonProc {
    /// Starts `kfml serve -c config/kfml.json -l tcp/127.0.0.1:<port>` plus `extra`.
    pub fn spawn(extra: &[&str]) -> DaemonProc {
        let port = free_port();
        let listen = format!("tcp/127.0.0.1:{port}");
        let args: Vec<&str> = ["-l", listen.as_str()]
            .into_iter()
            .chain(extra.iter().copied())
            .collect();
        DaemonProc::spawn_with(port, &args)
    }

    /// Sends SIGTERM.
    pub fn sigterm(&self) {
        let ok = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .expect("run kill")
            .success();
        assert!(ok, "kill -TERM failed");
    }

    /// Waits for the exit, at most `limit`; None if it is still running.
    pub fn wait_exit(&mut self, limit: Duration) -> Option<ExitStatus> {
        let start = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                return Some(s);
            }
            if start.elapsed() >= limit {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The logs so far.
    pub fn logs(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }
}

impl Drop for DaemonProc {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// A peer session connecting to 127.0.0.1:`port`, listening nowhere, no multicast.
pub async fn connect(port: u16) -> zenoh::Session {
    let config = ZenohArgs::loopback(None, Some(port)).to_config().unwrap();
    zenoh::open(config).await.expect("open a Zenoh session")
}

/// The replies to a status get on `key` (Ok payloads and Err payloads as text).
pub async fn get(session: &zenoh::Session, key: &str) -> Vec<Result<String, String>> {
    let replies = session
        .get(key)
        .with(kfml_io::replies())
        .timeout(Duration::from_secs(2))
        .await
        .expect("get");
    let mut out = vec![];
    while let Ok(reply) = replies.recv_async().await {
        out.push(match reply.result() {
            Ok(s) => Ok(s.payload().try_to_string().unwrap().into_owned()),
            Err(e) => Err(e.payload().try_to_string().unwrap().into_owned()),
        });
    }
    out
}

/// Waits until the daemon answers status queries (it replies an error for an unknown stream).
/// Also a barrier: declarations made on `session` before this call have reached the daemon.
pub async fn wait_ready(session: &zenoh::Session, timeout: Duration) {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if !get(session, "kfml/no-such-stream/status").await.is_empty() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("the daemon did not answer status queries within {timeout:?}");
}

/// The status of `stream`.
pub async fn status(session: &zenoh::Session, stream: &str) -> StreamStatus {
    let replies = get(session, &format!("kfml/{stream}/status")).await;
    assert_eq!(replies.len(), 1, "one status reply expected: {replies:?}");
    let text = replies[0].as_ref().expect("status ok");
    serde_json::from_str(text).expect("status JSON")
}

/// Collects every estimate published on `key` (kept alive by the returned subscriber).
pub async fn collect(
    session: &zenoh::Session,
    key: &str,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Vec<Estimate>>>) {
    let got = Arc::new(Mutex::new(Vec::new()));
    let sink = got.clone();
    let sub = session
        .declare_subscriber(key)
        .callback(move |s| {
            let e: Estimate = serde_json::from_slice(&s.payload().to_bytes()).expect("estimate");
            sink.lock().unwrap().push(e);
        })
        .await
        .expect("subscribe");
    (sub, got)
}

/// Waits until `got` holds `n` items (panics after `timeout`).
pub async fn wait_count<T>(got: &Mutex<Vec<T>>, n: usize, timeout: Duration) {
    let start = Instant::now();
    while got.lock().unwrap().len() < n {
        assert!(
            start.elapsed() < timeout,
            "only {} of {n} after {timeout:?}",
            got.lock().unwrap().len()
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Asserts seq 0, 1, …, n−1 in order, none missing or doubled.
pub fn assert_contiguous(estimates: &[Estimate], n: usize) {
    let seqs: Vec<u64> = estimates.iter().map(|e| e.seq).collect();
    let expected: Vec<u64> = (0..n as u64).collect();
    assert_eq!(seqs, expected, "estimate seq not 0..{n} in order");
}

/// The in-process run of `data` through an `Estimator`, fitting where the daemon fitted
/// (`fit = !skipped`), for comparison with what the daemon published.
pub fn reference(
    stream: &str,
    model: Arc<Model>,
    cfg: EstimatorConfig,
    data: &DataSet,
    published: &[Estimate],
) -> Vec<Estimate> {
    let (m, r) = (model.m(), model.r());
    let mut est = Estimator::new(stream, model, cfg);
    (0..data.len())
        .map(|k| {
            let skipped = published
                .get(k)
                .and_then(|e| e.fit.as_ref())
                .is_some_and(|f| f.skipped);
            est.step(
                data.t[k],
                &data.u[k * m..(k + 1) * m],
                &data.y[k * r..(k + 1) * r],
                !skipped,
            )
            .unwrap()
        })
        .collect()
}

/// JSON of an estimate without what legitimately differs between runs (fit wall time).
fn comparable(e: &Estimate) -> Value {
    let mut v = serde_json::to_value(e).unwrap();
    if let Some(fit) = v.get_mut("fit").and_then(Value::as_object_mut) {
        fit.remove("micros");
    }
    v
}

fn close(a: &Value, b: &Value, tol: f64, path: &str) -> Result<(), String> {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            if (x - y).abs() <= tol * x.abs().max(y.abs()).max(1.0) {
                Ok(())
            } else {
                Err(format!("{path}: {x} vs {y}"))
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x
            .iter()
            .zip(y)
            .enumerate()
            .try_for_each(|(i, (x, y))| close(x, y, tol, &format!("{path}[{i}]"))),
        (Value::Object(x), Value::Object(y)) if x.len() == y.len() => {
            x.iter().try_for_each(|(k, xv)| {
                let yv = y.get(k).ok_or_else(|| format!("{path}.{k}: missing"))?;
                close(xv, yv, tol, &format!("{path}.{k}"))
            })
        }
        _ if a == b => Ok(()),
        _ => Err(format!("{path}: {a} vs {b}")),
    }
}

/// Asserts that two estimate streams agree to `tol` (relative, 1 for small numbers) in every
/// field but the fit's wall time.
pub fn assert_same_estimates(got: &[Estimate], want: &[Estimate], tol: f64) {
    assert_eq!(got.len(), want.len(), "number of estimates");
    for (g, w) in got.iter().zip(want) {
        if let Err(e) = close(&comparable(g), &comparable(w), tol, "") {
            panic!("estimate seq {} (t = {}) differs: {e}", w.seq, w.t);
        }
    }
}

/// The daemon's own status (`kfml/status`); panics unless exactly one daemon answers.
pub async fn daemon_status(session: &zenoh::Session) -> kfml::service::stream::DaemonStatus {
    try_daemon_status(session)
        .await
        .expect("one daemon status reply")
}

/// The daemon's own status, None when no daemon answered within 2 s.
pub async fn try_daemon_status(
    session: &zenoh::Session,
) -> Option<kfml::service::stream::DaemonStatus> {
    let replies = get(session, "kfml/status").await;
    match replies.as_slice() {
        [] | [Err(_)] => None,
        [Ok(text)] => Some(serde_json::from_str(text).expect("status JSON")),
        _ => panic!("one daemon status reply expected: {replies:?}"),
    }
}

/// Polls the daemon's status until `done` holds (panics after `timeout`, with the last one).
pub async fn wait_daemon(
    session: &zenoh::Session,
    timeout: Duration,
    done: impl Fn(&kfml::service::stream::DaemonStatus) -> bool,
) -> kfml::service::stream::DaemonStatus {
    let start = Instant::now();
    loop {
        let s = try_daemon_status(session).await;
        if let Some(s) = s.as_ref().filter(|s| done(s)) {
            return s.clone();
        }
        assert!(
            start.elapsed() < timeout,
            "daemon status not as expected after {timeout:?}: {s:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A field of `/proc/<pid>/status` in kB (e.g. `VmHWM`, the peak resident set).
pub fn proc_status_kb(pid: u32, field: &str) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc status");
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{field}:")))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or_else(|| panic!("no {field} in /proc/{pid}/status"))
}

/// A measurement payload with its input, `{"t", "y", "u"}` (needs no input sample).
pub fn measurement_with_u(t: f64, y: &[f64], u: &[f64]) -> String {
    serde_json::to_string(&kfml_core::wire::MeasurementSample {
        t,
        y: y.to_vec(),
        u: Some(u.to_vec()),
    })
    .unwrap()
}

impl DaemonProc {
    /// Starts `kfml serve -c config/kfml.json --no-multicast-scouting` plus `args` (which give
    /// the endpoints); `port` is recorded as the daemon's port.
    pub fn spawn_with(port: u16, args: &[&str]) -> DaemonProc {
        DaemonProc::spawn_in(&[], port, args)
    }

    /// As [`DaemonProc::spawn_with`], the command run by `wrapper` (e.g. `ip netns exec NS`).
    pub fn spawn_in(wrapper: &[&str], port: u16, args: &[&str]) -> DaemonProc {
        DaemonProc::spawn_config(wrapper, &repo("config/kfml.json"), port, args)
    }

    /// As [`DaemonProc::spawn_in`], with the config file `config`.
    pub fn spawn_config(wrapper: &[&str], config: &Path, port: u16, args: &[&str]) -> DaemonProc {
        let mut cmd = match wrapper.split_first() {
            Some((first, rest)) => {
                let mut c = Command::new(first);
                c.args(rest).arg(kfml_bin());
                c
            }
            None => Command::new(kfml_bin()),
        };
        let mut child = cmd
            .arg("serve")
            .arg("-c")
            .arg(config)
            .arg("--no-multicast-scouting")
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn kfml serve");
        let stderr = gather_text(child.stderr.take().expect("stderr piped"));
        DaemonProc {
            child,
            port,
            stderr,
        }
    }

    /// SIGKILL, and waits for the process to be gone.
    pub fn sigkill(&mut self) {
        self.child.kill().expect("kill");
        self.child.wait().expect("wait");
    }
}

/// A session of `mode` ("peer" or "client") that connects to 127.0.0.1:`port`, no multicast.
pub async fn open_mode(mode: &str, connect: Option<u16>, listen: Option<u16>) -> zenoh::Session {
    let mut args = ZenohArgs::loopback(listen, connect);
    args.mode = Some(if mode == "client" {
        kfml_io::zenoh_args::Mode::Client
    } else {
        kfml_io::zenoh_args::Mode::Peer
    });
    zenoh::open(args.to_config().unwrap())
        .await
        .expect("open a Zenoh session")
}

/// A JSON publisher with `CongestionControl::Block` (what a robot's client would declare).
pub async fn json_publisher(
    session: &zenoh::Session,
    key: &str,
) -> zenoh::pubsub::Publisher<'static> {
    session
        .declare_publisher(key.to_string())
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .unwrap()
}

/// The daemon run in this process (`kfml::service::Daemon`) on its own loopback port.
pub struct InProcessDaemon {
    /// Its listen port.
    pub port: u16,
    stop: tokio::sync::oneshot::Sender<()>,
    handle: tokio::task::JoinHandle<anyhow::Result<kfml::service::Report>>,
}

impl InProcessDaemon {
    /// Starts it with `model`, the shipped estimator settings, and `tweak` applied last.
    pub async fn start(
        model: Arc<Model>,
        tweak: impl FnOnce(&mut kfml::config::ServeConfig),
    ) -> InProcessDaemon {
        let port = free_port();
        let mut config = kfml::config::ServeConfig::new(
            model,
            ZenohArgs::loopback(Some(port), None).to_config().unwrap(),
        );
        config.estimator = shipped_estimator_config();
        tweak(&mut config);
        let daemon = kfml::service::Daemon::start(config).await.unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let handle = tokio::spawn(daemon.run(async {
            let _ = stopped.await;
        }));
        InProcessDaemon { port, stop, handle }
    }

    /// Shuts it down cleanly and returns its report.
    pub async fn stop(self) -> kfml::service::Report {
        let _ = self.stop.send(());
        self.handle.await.unwrap().unwrap()
    }
}

/// The zenohd binary: `KFML_ZENOHD`, else `~/.cache/kfml/zenohd-linger1/bin/zenohd` (where `.ci/run`
/// installs it, outside the clone). Missing: a failure under CI (`CI` or `KFML_ZENOHD` set),
/// else a skip.
pub fn zenohd() -> Option<PathBuf> {
    installed(
        "KFML_ZENOHD",
        ".cache/kfml/zenohd-linger1/bin/zenohd",
        ".ci/run (TCP_LINGER_TIMEOUT=1 cargo install zenohd --version 1.10.2)",
    )
}

/// A part of a test that lives outside the clone: `$var`, else `~/<default>`, when it exists.
/// Missing: a failure when `var` or `CI` is set, else a skip (None) with a message naming
/// `installer`, what installs it.
pub fn installed(var: &str, default: &str, installer: &str) -> Option<PathBuf> {
    let explicit = std::env::var_os(var).map(PathBuf::from);
    let path = explicit.clone().unwrap_or_else(|| {
        PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(default)
    });
    if path.exists() {
        return Some(path);
    }
    if explicit.is_some() || std::env::var_os("CI").is_some() {
        panic!(
            "{} not found ({var}); {installer} installs it",
            path.display()
        );
    }
    eprintln!(
        "SKIPPED: {} not found; run {installer} or set {var}",
        path.display()
    );
    None
}

/// The folder of zenohd's storage manager plugin, which `config/fleet-zenohd.json5` needs:
/// `KFML_STORAGE_PLUGINS`, else `~/.cache/kfml/storage/lib` (where `scripts/install-storage.sh`,
/// run by `.ci/run`, puts it). Missing: a failure under CI, else a skip.
pub fn storage_plugins() -> Option<PathBuf> {
    installed(
        "KFML_STORAGE_PLUGINS",
        ".cache/kfml/storage/lib",
        "scripts/install-storage.sh",
    )
}

/// A zenohd child, killed on drop.
pub struct Router(pub std::process::Child);

impl Router {
    /// Starts zenohd listening on 127.0.0.1:`port`, no multicast scouting.
    pub fn start(bin: &PathBuf, port: u16) -> Router {
        Router::start_with(bin, &["-l", &format!("tcp/127.0.0.1:{port}")])
    }

    /// Starts zenohd with `args`, no multicast scouting.
    pub fn start_with(bin: &PathBuf, args: &[&str]) -> Router {
        let child = std::process::Command::new(bin)
            .args(args)
            .arg("--no-multicast-scouting")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn zenohd");
        Router(child)
    }
}

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Waits until something accepts TCP connections on 127.0.0.1:`port`.
pub async fn wait_listening(port: u16) {
    let start = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "nothing on {port}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}
