//! End-to-end benchmarks over Zenoh on loopback (issue 5, item 3). Not a criterion bench: each
//! run starts the real daemon (`kfml serve`) as a child process and prints a table.
//!
//!     cargo build --release --workspace --bins       # sim-publisher is another crate
//!     cargo bench --bench e2e -- latency [--seconds S]
//!     cargo bench --bench e2e -- floor [--seconds S]
//!     cargo bench --bench e2e -- capacity [--streams 100,200,400,...] [--seconds S] [--stagger]
//!     cargo bench --bench e2e -- dashboard [--streams K] [--seconds S] [--all-outputs | --no-model] [--source estimates]
//!
//! `latency`: one stream of case a at 10 Hz published by this process; for every measurement,
//! the time from its `put` to the receipt of its estimate, and the same minus the estimate's own
//! `fit.micros` (the daemon's added latency).
//!
//! `floor`: the same schedule against an echo peer in a child process (this binary, `echo
//! PORT`) that answers each measurement with an estimate-shaped message at once: what the two
//! Zenoh hops alone cost on this machine, the floor under `latency`'s added latency.
//!
//! With `--cpu-latency-us US` (any of them), the daemon runs with `--cpu-latency-us US` and the
//! echo peer holds the same request (Linux PM QoS, root needed): CPU wake-ups from idle within
//! US µs, the deployment setting for low latency at low rates (see `kfml::service::wakeup`).
//!
//! `capacity`: `sim-publisher --streams K --speed 1 [--stagger]` (case a, K streams at 10 Hz
//! each, in phase or spread over the sample period) against a
//! fresh daemon, for each K of the list until one fails: lost or skipped estimates (from the
//! daemon's per-stream status: accepted = estimates, no skipped fit), or a p99 latency above
//! 20 ms. Latency is sampled on the streams `robot-1…` (`robot-1$*`): from the receipt of the
//! measurement to the receipt of its estimate, both seen by this process, in the steady state
//! (t ≥ 3.5 s: after the streams' creation and their first, cold fits). Prints the daemon's
//! CPU share and peak RSS (VmHWM) and the publisher's CPU share, the change-point searches the
//! daemon deferred, and how long after case a's fault the sampled streams named θ and σ.
//!
//! `dashboard [--streams K] [--seconds S] [--all-outputs | --no-model] [--source estimates]`: `kfml dashboard
//! --model …` (with `--outputs all`, or without a model) as a child process fed by this process,
//! which plays a daemon and its robots: K streams (default 1000) at 10 Hz, spread over the sample
//! period, each step an input, a measurement and the estimate the estimator made of case a's
//! simulated data (≈ 3.7 kB with its smoothed window), and every 100 ms the digest of those
//! estimates on `kfml/@digest/bench` (through the daemon's own digest publisher), which the
//! dashboard reads (`--source estimates`: it subscribes to the estimates instead) — the daemon
//! itself is out of the budget.
//! Two Server-Sent Events clients read the fleet view's and one stream view's push channels, as
//! a page would. Prints the dashboard's CPU share after a 10 s warm-up and its RSS, and the
//! latency from an estimate's `put` to its arrival in each push channel. `--client`: the
//! dashboard in Zenoh client mode, connecting to this process.
//!
//! `fleet [--daemons 1,2,3] [--streams 200,300,…] [--kills 10] [--every 6] [--peers]`: the capacity run (staggered)
//! against a fleet of N `kfml serve --fleet`, clients of a zenohd router (`KFML_ZENOHD`, else
//! where `.ci/run` installs it) with `config/fleet-zenohd.json5`, the publisher a client with
//! its AdvancedPublisher cache (200); every K of the list runs. `--peers`: the daemons, the
//! publisher and this process as peers connected to every daemon, no router. Then 3 daemons and 300 streams
//! with a SIGKILL every 6 s (`--every`; the killed daemon restarted at once): the takeover time of every
//! stream of every kill, from the kill to its first estimate by another daemon, and the
//! measurements left without an estimate.
//!
//! `KFML_E2E_DAEMON_ARGS` adds flags to every daemon started (to compare settings, e.g.
//! `KFML_E2E_DAEMON_ARGS="--search-defer-ms 20"`), `KFML_E2E_DAEMON_LOG` sets their `RUST_LOG`
//! (`warn` by default; `warn,kfml::service::receiver=info` logs every takeover).

/// The integration tests' helpers: the bench plays case a at other lengths as they do.
#[path = "../tests/it/common.rs"]
mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kfml_core::model::Model;
use kfml_core::sim::{simulate, Scenario};
use kfml_core::wire::MeasurementSample;
use kfml_io::zenoh_args::{free_local_port, ZenohArgs};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn kfml_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_kfml"))
}

/// `--cpu-latency-us`: the CPU wake-up latency request of the daemon and the echo peer.
static CPU_LATENCY_US: std::sync::OnceLock<Option<u32>> = std::sync::OnceLock::new();

fn cpu_latency_us() -> Option<u32> {
    CPU_LATENCY_US.get().copied().flatten()
}

/// The flag that passes [`CPU_LATENCY_US`] on to a child process (none when not set).
fn cpu_latency_args() -> Vec<String> {
    cpu_latency_us()
        .map(|us| vec!["--cpu-latency-us".to_string(), us.to_string()])
        .unwrap_or_default()
}

/// Starts `kfml serve` with the shipped config, `args` (the Zenoh endpoints and mode), the
/// stream limit, the CPU latency request and `KFML_E2E_DAEMON_ARGS`.
fn spawn_serve(args: &[&str], max_streams: usize) -> Child {
    Command::new(kfml_bin())
        .args(["serve", "-c"])
        .arg(repo("config/kfml.json"))
        .args(args)
        .arg("--no-multicast-scouting")
        .args(["--max-streams", &max_streams.to_string()])
        .args(cpu_latency_args())
        // Extra daemon flags to compare settings (`KFML_E2E_DAEMON_ARGS="--search-defer-ms 20"`).
        .args(
            std::env::var("KFML_E2E_DAEMON_ARGS")
                .unwrap_or_default()
                .split_whitespace(),
        )
        .env(
            "RUST_LOG",
            std::env::var("KFML_E2E_DAEMON_LOG").unwrap_or_else(|_| "warn".into()),
        )
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn kfml serve")
}

/// Starts `kfml serve` listening on its own port.
fn spawn_daemon(port: u16, max_streams: usize) -> Child {
    spawn_serve(&["-l", &format!("tcp/127.0.0.1:{port}")], max_streams)
}

/// CPU seconds (user + system) of a process so far, from /proc (USER_HZ = 100).
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the parenthesised command: state is field 3, utime 14, stime 15.
    let rest = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

/// A `/proc/<pid>/status` memory field (`VmHWM`, `VmRSS`) of a process, MB; NaN if unreadable.
fn status_mb(pid: u32, field: &str) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Peak resident set (VmHWM) of a process, MB.
fn peak_rss_mb(pid: u32) -> f64 {
    status_mb(pid, "VmHWM")
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    kfml_core::stats::quantile_sorted(sorted, q).unwrap_or(f64::NAN)
}

fn summary(name: &str, mut v: Vec<f64>) -> String {
    v.sort_by(f64::total_cmp);
    format!(
        "{name}: n {} p50 {:.3} ms, p90 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        v.len(),
        quantile(&v, 0.5),
        quantile(&v, 0.9),
        quantile(&v, 0.99),
        v.last().copied().unwrap_or(f64::NAN)
    )
}

/// The time of the first fault of a scenario file.
fn scenario_fault_time(path: &Path) -> f64 {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["faults"][0]["t"]
        .as_f64()
        .expect("the scenario has a fault")
}

/// Fields of an estimate this bench needs, parsed without the rest.
#[derive(serde::Deserialize)]
struct EstimateHead {
    stream: String,
    t: f64,
    seq: u64,
    fit: Option<FitHead>,
    #[serde(default)]
    fault: Option<FaultHead>,
}

/// The named parameters of an estimate's fault part.
#[derive(serde::Deserialize, Default)]
struct FaultHead {
    #[serde(default)]
    parameters: Vec<String>,
}

#[derive(serde::Deserialize)]
struct FitHead {
    micros: u64,
    #[serde(default)]
    skipped: bool,
}

/// A loopback peer connected to the daemon on `port`, listening on `listen` if given (peers do
/// not forward for each other: a publisher must reach this session directly to be observed).
async fn open(port: u16, listen: Option<u16>) -> zenoh::Session {
    let cfg = ZenohArgs::loopback(listen, Some(port)).to_config().unwrap();
    zenoh::open(cfg).await.expect("open zenoh session")
}

/// Waits until the daemon answers `get <prefix>/*/status` (no stream yet: no reply, but the
/// query completes once the session is connected).
async fn wait_connected(session: &zenoh::Session) {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let info = session.info();
        if info.peers_zid().await.count() > 0 {
            return;
        }
        assert!(Instant::now() < deadline, "daemon not reachable");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The `floor` peer: answers every `kfml/lat/measurement` on `kfml/lat/estimate` at once.
async fn echo(port: u16) {
    let _held = cpu_latency_us().map(|us| {
        kfml::service::wakeup::hold(Path::new(kfml::service::wakeup::CPU_DMA_LATENCY), us)
            .expect("the echo peer's CPU wake-up latency request")
    });
    let cfg = ZenohArgs::loopback(Some(port), None).to_config().unwrap();
    let session = zenoh::open(cfg).await.expect("open zenoh session");
    let publisher = session
        .declare_publisher("kfml/lat/estimate")
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    let seq = std::sync::atomic::AtomicU64::new(0);
    let _sub = session
        .declare_subscriber("kfml/lat/measurement")
        .callback(move |s| {
            use zenoh::Wait;
            let Ok(m) = serde_json::from_slice::<MeasurementSample>(&s.payload().to_bytes()) else {
                return;
            };
            let k = seq.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let json = serde_json::json!({"stream": "lat", "t": m.t, "seq": k, "fit": null});
            publisher.put(json.to_string()).wait().unwrap();
        })
        .await
        .unwrap();
    std::future::pending::<()>().await;
}

/// Starts the `floor` echo peer (this binary) listening on `port`.
fn spawn_echo(port: u16) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["echo", &port.to_string()])
        .args(cpu_latency_args())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn the echo peer")
}

async fn latency(seconds: f64, floor: bool) {
    let port = free_local_port().unwrap();
    let mut daemon = if floor {
        spawn_echo(port)
    } else {
        spawn_daemon(port, 16)
    };
    let session = open(port, None).await;
    wait_connected(&session).await;
    let model = Model::from_json(
        &std::fs::read_to_string(repo("config/models/robot-joint.json")).unwrap(),
        "robot-joint.json",
    )
    .unwrap();
    let scen_path = common::case_a_lasting(seconds);
    let scenario =
        Scenario::from_json(&std::fs::read_to_string(&scen_path).unwrap(), "case-a").unwrap();
    let data = simulate(&model, &scenario, 1).unwrap();
    let n = data.len();
    // seq → (receipt, fit.micros of a fit that ran).
    type Received = HashMap<u64, (Instant, Option<u64>)>;
    let got: Arc<Mutex<Received>> = Arc::default();
    let sink = got.clone();
    let _sub = session
        .declare_subscriber("kfml/lat/estimate")
        .callback(move |s| {
            let now = Instant::now();
            if let Ok(e) = serde_json::from_slice::<EstimateHead>(&s.payload().to_bytes()) {
                let micros = e.fit.as_ref().filter(|f| !f.skipped).map(|f| f.micros);
                sink.lock().unwrap().insert(e.seq, (now, micros));
            }
        })
        .await
        .unwrap();
    let publisher = session
        .declare_publisher("kfml/lat/measurement")
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    // Let the subscriptions propagate both ways before the first sample.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (m, r) = (model.m(), model.r());
    let mut put_at = Vec::with_capacity(n);
    let start = Instant::now();
    for k in 0..n {
        let due = start + Duration::from_secs_f64(data.t[k] - data.t[0]);
        tokio::time::sleep_until(due.into()).await;
        let sample = MeasurementSample {
            t: data.t[k],
            y: data.y[k * r..(k + 1) * r].to_vec(),
            u: Some(data.u[k * m..(k + 1) * m].to_vec()),
        };
        let payload = serde_json::to_vec(&sample).unwrap();
        put_at.push(Instant::now());
        publisher.put(payload).await.unwrap();
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    let got = got.lock().unwrap();
    let mut total = Vec::new();
    let mut added = Vec::new();
    let mut fit = Vec::new();
    for (k, put) in put_at.iter().enumerate() {
        if let Some((at, micros)) = got.get(&(k as u64)) {
            let ms = at.duration_since(*put).as_secs_f64() * 1e3;
            total.push(ms);
            let f = micros.unwrap_or(0) as f64 / 1e3;
            added.push(ms - f);
            if micros.is_some() {
                fit.push(f);
            }
        }
    }
    println!(
        "{}: 1 stream at 10 Hz, {n} measurements put, {} estimates received",
        if floor {
            "floor (echo peer, no daemon)"
        } else {
            "latency"
        },
        got.len()
    );
    println!("  {}", summary("put → estimate", total.clone()));
    println!("  {}", summary("added (minus fit.micros)", added.clone()));
    println!("  {}", summary("fit.micros", fit));
    let mut worst: Vec<(usize, f64)> = total.iter().copied().enumerate().collect();
    worst.sort_by(|a, b| b.1.total_cmp(&a.1));
    let worst: Vec<String> = worst
        .iter()
        .take(5)
        .map(|(k, ms)| format!("k {k}: {ms:.1} ms"))
        .collect();
    println!("  slowest: {}", worst.join(", "));
    // Steady state: without the stream's creation and its first (cold) fit, k < N = 30.
    let steady = |v: &[f64]| v.iter().skip(30).copied().collect::<Vec<f64>>();
    println!("  steady state (k ≥ 30):");
    println!("  {}", summary("put → estimate", steady(&total)));
    println!("  {}", summary("added (minus fit.micros)", steady(&added)));
    let _ = daemon.kill();
    let _ = daemon.wait();
}

/// Outcome of one capacity run.
struct Round {
    streams: usize,
    published: u64,
    accepted: u64,
    estimates: u64,
    skipped: u64,
    p50: f64,
    p99: f64,
    max: f64,
    daemon_cpu: f64,
    publisher_cpu: f64,
    rss_mb: f64,
    /// Alarm windows whose change-point search the daemon deferred (all streams).
    deferred_searches: u64,
    /// Seconds from the fault to the first estimate naming every changed parameter, over the
    /// sampled streams (sorted); streams that never named them are `missed`.
    naming_delays: Vec<f64>,
    missed: usize,
}

impl Round {
    fn held(&self) -> bool {
        self.published == self.accepted
            && self.accepted == self.estimates
            && self.skipped == 0
            && self.p99 <= 20.0
    }
}

/// The children of a round (daemons, router), killed when it ends, also by a panic: a daemon
/// left running holds the bench's output open, and a shell pipe on it would wait for good.
struct Children(Vec<Child>);

impl std::ops::Deref for Children {
    type Target = Vec<Child>;
    fn deref(&self) -> &Vec<Child> {
        &self.0
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Where a capacity run's daemons are.
#[derive(Clone, Copy, PartialEq)]
enum Setup {
    /// One daemon, a peer the publisher and this process connect to (the classic run).
    Single,
    /// `n` `kfml serve --fleet`, clients of a zenohd router, as are the publisher (with its
    /// AdvancedPublisher cache) and this process.
    Fleet(usize),
    /// `n` `kfml serve --fleet` as peers, each listening on its own port and connected to the
    /// others; the publisher (with its cache) and this process peers connected to every daemon:
    /// no router between the robots and the daemons.
    PeerFleet(usize),
}

/// The zenohd of the fleet runs: `KFML_ZENOHD`, else where `.ci/run` installs it.
fn zenohd_bin() -> PathBuf {
    std::env::var_os("KFML_ZENOHD")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/kfml/zenohd-linger1/bin/zenohd")
        })
}

/// A zenohd with the fleet's settings on 127.0.0.1:`port`, once it accepts connections.
async fn spawn_router(port: u16) -> Child {
    let bin = zenohd_bin();
    assert!(
        bin.exists(),
        "{} missing: run .ci/run, or set KFML_ZENOHD",
        bin.display()
    );
    // The storage manager plugin of the fleet config's storages (scripts/install-storage.sh).
    let plugins = std::env::var_os("KFML_STORAGE_PLUGINS").map_or_else(
        || {
            std::path::PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/kfml/storage/lib")
        },
        std::path::PathBuf::from,
    );
    let router = Command::new(bin)
        .arg("--plugin-search-dir")
        .arg(plugins)
        .arg("-c")
        .arg(repo("config/fleet-zenohd.json5"))
        .args([
            "-l",
            &format!("tcp/127.0.0.1:{port}"),
            "--no-multicast-scouting",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn zenohd");
    let deadline = Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "zenohd not listening");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    router
}

/// A `kfml serve --fleet`, a client of the router on `port`.
fn spawn_fleet_daemon(port: u16, max_streams: usize) -> Child {
    let zenoh = repo("config/fleet-zenoh.json5").display().to_string();
    let router = format!("tcp/127.0.0.1:{port}");
    spawn_serve(
        &["--fleet", "--zenoh-config", &zenoh, "-e", &router],
        max_streams,
    )
}

/// A client session of the router on `port`.
async fn open_client(port: u16) -> zenoh::Session {
    let mut args = ZenohArgs::loopback(None, Some(port));
    args.mode = Some(kfml_io::zenoh_args::Mode::Client);
    zenoh::open(args.to_config().unwrap())
        .await
        .expect("open zenoh session")
}

/// Waits until `n` daemons answer and each sees `n` members; their Zenoh ids.
async fn wait_fleet(session: &zenoh::Session, n: usize) -> Vec<String> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let st = kfml::fleet_cli::statuses(session, "kfml", Duration::from_secs(2))
            .await
            .unwrap_or_default();
        if st.len() == n
            && st
                .iter()
                .all(|s| s.fleet.as_ref().is_some_and(|f| f.members.len() == n))
        {
            return st.into_iter().map(|s| s.zid).collect();
        }
        assert!(Instant::now() < deadline, "the fleet did not settle at {n}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn capacity_round(k: usize, seconds: f64, scen: &Path, stagger: bool, setup: Setup) -> Round {
    let port = free_local_port().unwrap();
    let own = free_local_port().unwrap();
    let mut peer_ports: Vec<u16> = vec![];
    let (daemons, router, session) = match setup {
        Setup::Single => {
            let d = spawn_daemon(port, k + 16);
            let session = open(port, Some(own)).await;
            wait_connected(&session).await;
            (vec![d], None, session)
        }
        Setup::Fleet(n) => {
            let router = spawn_router(port).await;
            let ds: Vec<Child> = (0..n).map(|_| spawn_fleet_daemon(port, k + 16)).collect();
            let session = open_client(port).await;
            wait_fleet(&session, n).await;
            // Robots that start after the fleet, as in a deployment: a daemon younger than
            // this rebuilds every new stream from its publisher's cache, since it may be a
            // restart (`STARTUP_FETCH`).
            tokio::time::sleep(kfml::service::receiver::STARTUP_FETCH).await;
            (ds, Some(router), session)
        }
        Setup::PeerFleet(n) => {
            let ports: Vec<u16> = (0..n).map(|_| free_local_port().unwrap()).collect();
            let zenoh = repo("config/fleet-zenoh.json5").display().to_string();
            let ds: Vec<Child> = (0..n)
                .map(|i| {
                    let mut args = vec![
                        "--fleet".to_string(),
                        "--zenoh-config".into(),
                        zenoh.clone(),
                        "-m".into(),
                        "peer".into(),
                        "-l".into(),
                        format!("tcp/127.0.0.1:{}", ports[i]),
                    ];
                    for p in &ports[..i] {
                        args.extend(["-e".into(), format!("tcp/127.0.0.1:{p}")]);
                    }
                    let args: Vec<&str> = args.iter().map(String::as_str).collect();
                    spawn_serve(&args, k + 16)
                })
                .collect();
            // Listening too: the publisher connects here, so that the measurements reach this
            // process (peers do not forward them).
            let mut cfg = ZenohArgs::loopback(Some(own), None);
            cfg.connect = ports.iter().map(|p| format!("tcp/127.0.0.1:{p}")).collect();
            let session = zenoh::open(cfg.to_config().unwrap()).await.unwrap();
            wait_fleet(&session, n).await;
            tokio::time::sleep(kfml::service::receiver::STARTUP_FETCH).await;
            peer_ports = ports;
            (ds, None, session)
        }
    };
    type Seen = HashMap<(String, u64), Instant>;
    let meas: Arc<Mutex<Seen>> = Arc::default();
    let est: Arc<Mutex<Seen>> = Arc::default();
    let m2 = meas.clone();
    let _subm = session
        .declare_subscriber("kfml/robot-1$*/measurement")
        .callback(move |s| {
            let now = Instant::now();
            let stream = s
                .key_expr()
                .as_str()
                .split('/')
                .nth(1)
                .unwrap_or("")
                .to_string();
            if let Ok(v) = serde_json::from_slice::<MeasurementSample>(&s.payload().to_bytes()) {
                m2.lock().unwrap().insert((stream, v.t.to_bits()), now);
            }
        })
        .await
        .unwrap();
    let e2 = est.clone();
    // The first t at which each sampled stream's estimate named both of case a's changed
    // parameters (θ and σ change at the scenario's fault time).
    let named: Arc<Mutex<HashMap<String, f64>>> = Arc::default();
    let n2 = named.clone();
    let _sube = session
        .declare_subscriber("kfml/robot-1$*/estimate")
        .callback(move |s| {
            let now = Instant::now();
            if let Ok(e) = serde_json::from_slice::<EstimateHead>(&s.payload().to_bytes()) {
                let names = e.fault.as_ref().map(|f| &f.parameters);
                if names.is_some_and(|n| {
                    n.iter().any(|p| p == "theta") && n.iter().any(|p| p == "sigma")
                }) {
                    n2.lock().unwrap().entry(e.stream.clone()).or_insert(e.t);
                }
                e2.lock().unwrap().insert((e.stream, e.t.to_bits()), now);
            }
        })
        .await
        .unwrap();
    let sim = kfml_bin().with_file_name(format!("sim-publisher{}", std::env::consts::EXE_SUFFIX));
    assert!(
        sim.exists(),
        "{} missing: run `cargo build --release --workspace --bins` first",
        sim.display()
    );
    let cpu_all = |ds: &[Child]| ds.iter().map(|d| cpu_seconds(d.id())).sum::<f64>();
    // Killed at the end of the round, or by a panic before it.
    let daemons = Children(daemons);
    let router = Children(router.into_iter().collect());
    let cpu0 = cpu_all(&daemons);
    let router_cpu0 = router.first().map_or(0.0, |r| cpu_seconds(r.id()));
    let started = Instant::now();
    let fleet = matches!(setup, Setup::Fleet(_) | Setup::PeerFleet(_));
    // Plain publishers, as before the fleet's caches (`KFML_E2E_SIM_CACHE=200` measures the
    // AdvancedPublisher cache and miss detection too); a fleet needs the cache (200).
    let cache = std::env::var("KFML_E2E_SIM_CACHE")
        .unwrap_or_else(|_| if fleet { "200" } else { "0" }.into());
    let direct = format!("tcp/127.0.0.1:{own}");
    let mut publisher = Command::new(&sim)
        .arg("--scenario")
        .arg(scen)
        .args(["--streams", &k.to_string(), "--speed", "1", "--no-truth"])
        .args(stagger.then_some("--stagger"))
        .args(["--cache", &cache])
        .args(if peer_ports.is_empty() {
            vec!["-e".to_string(), format!("tcp/127.0.0.1:{port}")]
        } else {
            peer_ports
                .iter()
                .flat_map(|p| ["-e".to_string(), format!("tcp/127.0.0.1:{p}")])
                .collect()
        })
        .args(match setup {
            Setup::Fleet(_) => vec!["-m", "client"],
            Setup::PeerFleet(_) | Setup::Single => vec!["-e", &direct],
        })
        .arg("--no-multicast-scouting")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn sim-publisher");
    let pub_pid = publisher.id();
    // Sample the publisher's CPU just before it exits.
    let mut publisher_cpu = 0.0;
    loop {
        if let Some(_st) = publisher.try_wait().unwrap() {
            break;
        }
        publisher_cpu = cpu_seconds(pub_pid);
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Let the daemon drain, then read every stream's status.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let wall = started.elapsed().as_secs_f64();
    let daemon_cpu = (cpu_all(&daemons) - cpu0) / wall;
    if let Some(r) = router.first() {
        println!(
            "  K = {k}: zenohd CPU {:.0} %",
            100.0 * (cpu_seconds(r.id()) - router_cpu0) / wall
        );
    }
    let rss_mb = daemons.iter().map(|d| peak_rss_mb(d.id())).sum();
    let (mut accepted, mut estimates, mut skipped, mut deferred) = (0, 0, 0, 0);
    let replies = session
        .get("kfml/*/status")
        .timeout(Duration::from_secs(10))
        .await
        .unwrap();
    let mut streams_seen = 0;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(s) = reply.result() {
            let v: serde_json::Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
            let c = &v["counts"];
            accepted += c["accepted"].as_u64().unwrap_or(0);
            estimates += c["estimates"].as_u64().unwrap_or(0);
            skipped += c["skipped_fits"].as_u64().unwrap_or(0);
            deferred += c["deferred_searches"].as_u64().unwrap_or(0);
            streams_seen += 1;
        }
    }
    let samples_per_stream = (seconds * 10.0).round() as u64 + 1;
    let published = samples_per_stream * k as u64;
    assert_eq!(streams_seen, k, "status replies");
    let meas = meas.lock().unwrap();
    let est = est.lock().unwrap();
    // Steady state: from t = 3.5 s on, past every stream's creation and first (cold) fit at
    // t = 2.9 s (N = 30), which all land in the same period.
    let mut lat: Vec<f64> = meas
        .iter()
        .filter(|((_, t), _)| f64::from_bits(*t) >= 3.5)
        .filter_map(|(key, m)| {
            est.get(key)
                .map(|e| e.duration_since(*m).as_secs_f64() * 1e3)
        })
        .collect();
    // p99 by whole second of t: where in the scenario the slow estimates are.
    let mut by_second: std::collections::BTreeMap<i64, Vec<f64>> = Default::default();
    for ((stream, t), m) in meas.iter() {
        let tt = f64::from_bits(*t);
        if tt < 3.5 {
            continue;
        }
        if let Some(e) = est.get(&(stream.clone(), *t)) {
            by_second
                .entry(tt.floor() as i64)
                .or_default()
                .push(e.duration_since(*m).as_secs_f64() * 1e3);
        }
    }
    let line: Vec<String> = by_second
        .iter_mut()
        .map(|(sec, v)| {
            v.sort_by(f64::total_cmp);
            format!("{sec}s {:.1}", quantile(v, 0.99))
        })
        .collect();
    println!("  K = {k}: p99 ms by second of t: {}", line.join(", "));
    lat.sort_by(f64::total_cmp);
    if lat.is_empty() {
        eprintln!(
            "no latency sample: {} measurements and {} estimates seen on robot-1$*",
            meas.len(),
            est.len()
        );
    }
    drop(daemons);
    drop(router);
    let fault_t = scenario_fault_time(scen);
    let sampled: std::collections::BTreeSet<&String> = meas.keys().map(|(s, _)| s).collect();
    let named = named.lock().unwrap();
    let mut naming_delays: Vec<f64> = sampled
        .iter()
        .filter_map(|s| named.get(*s).map(|t| t - fault_t))
        .collect();
    naming_delays.sort_by(f64::total_cmp);
    let missed = sampled.len() - naming_delays.len();
    Round {
        streams: k,
        deferred_searches: deferred,
        naming_delays,
        missed,
        published,
        accepted,
        estimates,
        skipped,
        p50: quantile(&lat, 0.5),
        p99: quantile(&lat, 0.99),
        max: lat.last().copied().unwrap_or(f64::NAN),
        daemon_cpu,
        publisher_cpu: publisher_cpu / wall,
        rss_mb,
    }
}

async fn capacity(ks: &[usize], seconds: f64, stagger: bool, setup: Setup) {
    let scen = common::case_a_lasting(seconds);
    println!(
        "capacity{}: case a, {seconds} s per stream at 10 Hz{}; held = nothing lost or skipped and p99 ≤ 20 ms",
        match setup {
            Setup::Single => String::new(),
            Setup::Fleet(n) => format!(
                " of a fleet of {n} daemon{} (clients of zenohd; daemon CPU and RSS summed)",
                if n > 1 { "s" } else { "" }
            ),
            Setup::PeerFleet(n) => format!(
                " of a fleet of {n} daemon{} (peers, no router; daemon CPU and RSS summed)",
                if n > 1 { "s" } else { "" }
            ),
        },
        if stagger { ", streams staggered over the period" } else { ", all streams in phase" }
    );
    println!(
        "{:>7} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9} {:>8}  held",
        "streams",
        "published",
        "accepted",
        "estimates",
        "skipped",
        "p50 ms",
        "p99 ms",
        "max ms",
        "daemon",
        "publisher",
        "RSS MB"
    );
    let mut best = None;
    for &k in ks {
        let r = capacity_round(k, seconds, &scen, stagger, setup).await;
        println!(
            "{:>7} {:>9} {:>9} {:>9} {:>8} {:>8.2} {:>8.2} {:>8.2} {:>8.0}% {:>8.0}% {:>8.1}  {}",
            r.streams,
            r.published,
            r.accepted,
            r.estimates,
            r.skipped,
            r.p50,
            r.p99,
            r.max,
            r.daemon_cpu * 100.0,
            r.publisher_cpu * 100.0,
            r.rss_mb,
            if r.held() { "yes" } else { "no" }
        );
        let d = &r.naming_delays;
        println!(
            "  K = {k}: searches deferred {}; θ and σ named on the sampled streams {:.1} s median, {:.1} s max after the fault ({} of {} never)",
            r.deferred_searches,
            quantile(d, 0.5),
            d.last().copied().unwrap_or(f64::NAN),
            r.missed,
            d.len() + r.missed
        );
        if !r.held() {
            // A fleet's rounds all run: the comparison between fleet sizes is the table.
            if setup == Setup::Single {
                break;
            }
            continue;
        }
        best = Some(k);
    }
    match best {
        Some(k) => println!("largest K that held: {k}"),
        None => println!("no K of the list held"),
    }
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let seconds: Option<f64> = flag("--seconds").map(|s| s.parse().expect("--seconds S"));
    let ks: Vec<usize> = flag("--streams")
        .map(|s| {
            s.split(',')
                .map(|k| k.parse().expect("--streams K,K,..."))
                .collect()
        })
        .unwrap_or_else(|| vec![100, 200, 400, 600, 800, 1000, 1200, 1500, 2000]);
    let stagger = args.iter().any(|a| a == "--stagger");
    CPU_LATENCY_US
        .set(flag("--cpu-latency-us").map(|s| s.parse().expect("--cpu-latency-us US")))
        .expect("set once");
    // The benchmark's name: the first argument that is neither a flag nor a flag's value.
    let mut what = None;
    let mut i = 0;
    while i < args.len() {
        if [
            "--seconds",
            "--streams",
            "--cpu-latency-us",
            "--daemons",
            "--kills",
        ]
        .contains(&args[i].as_str())
        {
            i += 2;
            continue;
        }
        if !args[i].starts_with("--") && what.is_none() {
            what = Some(&args[i]);
        }
        i += 1;
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        match what.map(String::as_str) {
            Some("latency") => latency(seconds.unwrap_or(31.4), false).await,
            Some("floor") => latency(seconds.unwrap_or(31.4), true).await,
            Some("echo") => {
                let port = args
                    .iter()
                    .skip_while(|a| *a != "echo")
                    .find_map(|a| a.parse().ok())
                    .expect("echo PORT");
                echo(port).await
            }
            Some("capacity") => {
                capacity(&ks, seconds.unwrap_or(15.0), stagger, Setup::Single).await
            }
            Some("fleet") => {
                let daemons: Vec<usize> = flag("--daemons")
                    .map(|s| {
                        s.split(',')
                            .map(|n| n.parse().expect("--daemons N,N"))
                            .collect()
                    })
                    .unwrap_or_else(|| vec![1, 2, 3]);
                let ks: Vec<usize> = flag("--streams")
                    .map(|s| {
                        s.split(',')
                            .map(|k| k.parse().expect("--streams K,K"))
                            .collect()
                    })
                    .unwrap_or_else(|| vec![200, 300, 400, 500, 600]);
                let peers = args.iter().any(|a| a == "--peers");
                for n in daemons {
                    let setup = if peers {
                        Setup::PeerFleet(n)
                    } else {
                        Setup::Fleet(n)
                    };
                    capacity(&ks, seconds.unwrap_or(15.0), true, setup).await;
                }
                let kills = flag("--kills").map_or(10, |s| s.parse().expect("--kills N"));
                let every = flag("--every").map_or(6.0, |s| s.parse().expect("--every S"));
                if kills > 0 {
                    fleet_kills(kills, every).await;
                }
            }
            Some("dashboard") => {
                let k = flag("--streams").map_or(1000, |s| s.parse().expect("--streams K"));
                let outputs = match () {
                    _ if args.iter().any(|a| a == "--no-model") => None,
                    _ if args.iter().any(|a| a == "--all-outputs") => Some("all"),
                    _ => Some("viewed"),
                };
                dashboard(k, seconds.unwrap_or(90.0), outputs).await
            }
            None => {
                latency(seconds.unwrap_or(31.4), true).await;
                latency(seconds.unwrap_or(31.4), false).await;
                capacity(&ks, seconds.unwrap_or(15.0), stagger, Setup::Single).await;
            }
            Some(other) => {
                panic!("unknown benchmark {other}: latency, floor, capacity, fleet or dashboard")
            }
        }
    });
}

/// Wall clock, ms since the epoch (the dashboard's child process and this one share it).
fn wall_ms() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
        * 1e3
}

/// One step of the synthetic fleet: the payloads of every key, the estimate's split around its
/// stream id.
struct Step {
    input: String,
    measurement: String,
    estimate: (String, String),
    /// The estimate itself, for the digest.
    value: kfml_core::wire::Estimate,
}

/// Case a's estimates over `seconds` (one stream, seed 1) as payload templates.
fn synthetic_steps(seconds: f64) -> Vec<Step> {
    const MARK: &str = "STREAM-ID-MARK";
    let (sc, model) = kfml_io::files::load_scenario(&common::case_a_lasting(seconds)).unwrap();
    let data = simulate(&model, &sc, 1).unwrap();
    let cfg = kfml::config::ConfigFile::load(&repo("config/kfml.json"))
        .unwrap()
        .estimator
        .apply(kfml_core::estimator::EstimatorConfig::default());
    let (m, r) = (model.m(), model.r());
    let mut est = kfml_core::estimator::Estimator::new(MARK, model.clone(), cfg);
    (0..data.len())
        .map(|k| {
            let (t, u, y) = (
                data.t[k],
                &data.u[k * m..(k + 1) * m],
                &data.y[k * r..(k + 1) * r],
            );
            let e = est.step(t, u, y, true).unwrap();
            let json = serde_json::to_string(&e).unwrap();
            let (a, b) = json.split_once(MARK).unwrap();
            Step {
                input: serde_json::to_string(&kfml_core::wire::InputSample { t, u: u.to_vec() })
                    .unwrap(),
                measurement: serde_json::to_string(&MeasurementSample {
                    t,
                    y: y.to_vec(),
                    u: None,
                })
                .unwrap(),
                estimate: (a.to_string(), b.to_string()),
                value: e,
            }
        })
        .collect()
}

/// Reads a Server-Sent Events stream of the dashboard (HTTP/1.0: the body is the stream, no
/// chunking) and hands each `data:` payload to `take` with the wall time it arrived.
fn sse_reader(
    port: u16,
    path: &str,
    mut take: impl FnMut(serde_json::Value, f64) + Send + 'static,
) -> std::thread::JoinHandle<()> {
    use std::io::{BufRead, Write};
    let path = path.to_string();
    std::thread::spawn(move || {
        let mut tcp = std::net::TcpStream::connect(("127.0.0.1", port)).expect("connect");
        write!(tcp, "GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").unwrap();
        for line in std::io::BufReader::new(tcp).lines() {
            let Ok(line) = line else { return };
            if let Some(data) = line.strip_prefix("data: ") {
                let at = wall_ms();
                if let Ok(v) = serde_json::from_str(data) {
                    take(v, at);
                }
            }
        }
    })
}

async fn dashboard(k: usize, seconds: f64, outputs: Option<&str>) {
    let steps = Arc::new(synthetic_steps(seconds));
    let zport = free_local_port().unwrap();
    let http = free_local_port().unwrap();
    let model = repo("config/models/robot-joint.json");
    // `--client`: the dashboard a Zenoh client connecting to this process (which listens),
    // instead of a listening peer.
    let client = std::env::args().any(|a| a == "--client");
    // `--source estimates`: the dashboard subscribes to every estimate instead of the digest
    // this process puts as a daemon does.
    let digest = !std::env::args().any(|a| a == "estimates" || a == "--source=estimates");
    let endpoint = format!("tcp/127.0.0.1:{zport}");
    let zenoh_flags: Vec<&str> = if client {
        vec!["-m", "client", "-e", &endpoint]
    } else {
        vec!["-l", &endpoint]
    };
    let session = if client {
        let cfg = ZenohArgs::loopback(Some(zport), None).to_config().unwrap();
        Some(zenoh::open(cfg).await.expect("open zenoh session"))
    } else {
        None
    };
    let mut child = Command::new(kfml_bin())
        .args(["dashboard", "--http", &format!("127.0.0.1:{http}")])
        .args(outputs.map(|_| "--model"))
        .args(outputs.map(|_| &model))
        .args(outputs.map(|o| format!("--outputs={o}")))
        .args(&zenoh_flags)
        .arg("--no-multicast-scouting")
        .args((!digest).then_some("--source=estimates"))
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn kfml dashboard");
    let pid = child.id();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let session = match session {
        Some(s) => s,
        None => {
            let cfg = ZenohArgs::loopback(None, Some(zport)).to_config().unwrap();
            let s = zenoh::open(cfg).await.expect("open zenoh session");
            wait_connected(&s).await;
            s
        }
    };

    let ids: Vec<String> = (0..k).map(|i| format!("robot-{i}")).collect();
    let mut pubs = Vec::with_capacity(k);
    for id in &ids {
        let mut three = Vec::with_capacity(3);
        for what in ["input", "measurement", "estimate"] {
            three.push(
                session
                    .declare_publisher(format!("kfml/{id}/{what}"))
                    .encoding(Encoding::APPLICATION_JSON)
                    .congestion_control(CongestionControl::Block)
                    .await
                    .unwrap(),
            );
        }
        pubs.push(three);
    }
    let names = vec!["theta".to_string(), "sigma".to_string()];
    let outputs_names = vec!["encoder".to_string(), "tachometer".to_string()];
    let digest_key = "kfml/@digest/bench".to_string();
    let digests = digest.then(|| {
        let buffer = Arc::new(kfml::service::digest::DigestBuffer::new(
            "bench",
            names,
            outputs_names,
        ));
        kfml::service::digest::DigestPublisher::start(
            session.clone(),
            digest_key.clone(),
            buffer,
            Duration::from_millis(kfml::config::DEFAULT_DIGEST_MS),
        )
    });
    // The dashboard's subscription has reached this session.
    let watched = if digest {
        session.declare_publisher(digest_key).await.unwrap()
    } else {
        session
            .declare_publisher("kfml/robot-0/estimate")
            .await
            .unwrap()
    };
    let deadline = Instant::now() + Duration::from_secs(20);
    while !watched.matching_status().await.unwrap().matching() {
        assert!(Instant::now() < deadline, "the dashboard did not subscribe");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Wall time of each (stream, seq) estimate's put.
    let put_at: Arc<Mutex<Vec<Vec<f64>>>> =
        Arc::new(Mutex::new(vec![vec![f64::NAN; steps.len()]; k]));
    let index: Arc<HashMap<String, usize>> = Arc::new(
        ids.iter()
            .enumerate()
            .map(|(i, s)| (s.clone(), i))
            .collect(),
    );
    let warmup_ms = wall_ms() + 10_000.0;
    let fleet_lat = Arc::new(Mutex::new(Vec::new()));
    let stream_lat = Arc::new(Mutex::new(Vec::new()));
    let batches = Arc::new(Mutex::new((0usize, 0usize, 0usize)));
    {
        let (put_at, index, lat, batches) = (
            put_at.clone(),
            index.clone(),
            fleet_lat.clone(),
            batches.clone(),
        );
        sse_reader(http, "/api/fleet/events", move |v, at| {
            let rows = v["rows"].as_array().cloned().unwrap_or_default();
            let mut b = batches.lock().unwrap();
            b.0 += 1;
            b.1 += rows.len();
            b.2 = b.2.max(rows.len());
            let put = put_at.lock().unwrap();
            for r in rows {
                let (Some(i), Some(seq)) = (
                    r["id"].as_str().and_then(|id| index.get(id)),
                    r["seq"].as_u64(),
                ) else {
                    continue;
                };
                let p = put[*i][seq as usize];
                if at > warmup_ms && p.is_finite() {
                    lat.lock().unwrap().push(at - p);
                }
            }
        });
    }
    {
        let (put_at, lat) = (put_at.clone(), stream_lat.clone());
        sse_reader(http, "/api/stream/robot-1/events", move |v, at| {
            if v["full"].as_bool() != Some(false) {
                return;
            }
            let put = put_at.lock().unwrap();
            for t in v["points"]["t"].as_array().into_iter().flatten() {
                let seq = (t.as_f64().unwrap() * 10.0).round() as usize;
                let p = put.get(1).and_then(|s| s.get(seq)).copied();
                if let Some(p) = p.filter(|p| p.is_finite() && at > warmup_ms) {
                    lat.lock().unwrap().push(at - p);
                }
            }
        });
    }

    println!(
        "dashboard{}{}: {k} streams at 10 Hz for {seconds} s (input, measurement, estimate of {} B \
         per step and stream), staggered over the 100 ms period",
        if digest {
            " (from the digest)"
        } else {
            " --source estimates"
        },
        match outputs {
            Some("all") => " --model --outputs all",
            Some(_) if client => " --model (--outputs viewed) -m client",
            Some(_) => " --model (--outputs viewed)",
            None => " without --model",
        },
        steps[steps.len() - 1].estimate.0.len() + steps[steps.len() - 1].estimate.1.len() + 8
    );
    let start = Instant::now();
    let mut cpu_mark = None;
    let slots = 100usize; // 1 ms slots of the 100 ms period
    for (seq, step) in steps.iter().enumerate() {
        for slot in 0..slots {
            let due = start + Duration::from_micros((seq * 100_000 + slot * 1000) as u64);
            tokio::time::sleep_until(due.into()).await;
            for i in (slot..k).step_by(slots) {
                let [input, meas, est] = pubs[i].as_slice() else {
                    unreachable!()
                };
                input.put(step.input.clone()).await.unwrap();
                meas.put(step.measurement.clone()).await.unwrap();
                let payload = format!("{}{}{}", step.estimate.0, ids[i], step.estimate.1);
                put_at.lock().unwrap()[i][seq] = wall_ms();
                est.put(payload).await.unwrap();
                if let Some(d) = &digests {
                    d.buffer().push(&ids[i], &step.value);
                }
            }
        }
        if cpu_mark.is_none() && wall_ms() >= warmup_ms {
            cpu_mark = Some((Instant::now(), cpu_seconds(pid)));
        }
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (t0, c0) = cpu_mark.expect("the run is longer than the warm-up");
    let share = (cpu_seconds(pid) - c0) / t0.elapsed().as_secs_f64();
    let (rss, hwm) = (status_mb(pid, "VmRSS"), peak_rss_mb(pid));
    let behind = start.elapsed().as_secs_f64() - seconds;
    let b = *batches.lock().unwrap();
    println!(
        "dashboard CPU {:.1} % of a core (after the 10 s warm-up), RSS {rss:.1} MB, peak {hwm:.1} MB; \
         the publisher ended {behind:.2} s behind its schedule",
        100.0 * share
    );
    println!(
        "fleet push channel: {} batches, {:.0} rows per batch on average, at most {}",
        b.0,
        b.1 as f64 / b.0.max(1) as f64,
        b.2
    );
    println!(
        "{}",
        summary(
            "estimate put → fleet push channel",
            fleet_lat.lock().unwrap().clone()
        )
    );
    println!(
        "{}",
        summary(
            "estimate put → stream view push channel (robot-1)",
            stream_lat.lock().unwrap().clone()
        )
    );
    let _ = child.kill();
    let _ = child.wait();
    if let Some(d) = digests {
        d.stop();
    }
    drop(pubs);
    let _ = session.close().await;
}

/// The fields of an estimate the takeover measurement reads.
#[derive(serde::Deserialize)]
struct OwnedHead {
    stream: String,
    seq: u64,
    owner: Option<String>,
    fit: Option<FitHead>,
}

/// `kills` SIGKILLs, `every` seconds apart, in a fleet of 3 daemons carrying 300 streams (each
/// killed daemon restarted at once, the next kill once the fleet is 3 again): per kill, the time from the kill to the
/// first estimate of each of the dead daemon's streams by another daemon, whether that estimate
/// was fitted, and over the run every stream's `seq` checked for gaps.
async fn fleet_kills(kills: usize, every: f64) {
    const STREAMS: usize = 300;
    let seconds = 10.0 + every * kills as f64;
    let scen = common::case_a_lasting(seconds);
    let port = free_local_port().unwrap();
    let mut router = spawn_router(port).await;
    let mut daemons: Vec<Child> = (0..3)
        .map(|_| spawn_fleet_daemon(port, STREAMS + 16))
        .collect();
    let session = open_client(port).await;
    wait_fleet(&session, 3).await;
    // stream, seq, owner, fitted, arrival
    type Arrival = (String, u64, Option<String>, bool, Instant);
    let got: Arc<Mutex<Vec<Arrival>>> = Arc::default();
    let sink = got.clone();
    let _sub = session
        .declare_subscriber("kfml/*/estimate")
        .callback(move |s| {
            if let Ok(e) = serde_json::from_slice::<OwnedHead>(&s.payload().to_bytes()) {
                let fitted = e.fit.as_ref().is_some_and(|f| !f.skipped);
                sink.lock()
                    .unwrap()
                    .push((e.stream, e.seq, e.owner, fitted, Instant::now()));
            }
        })
        .await
        .unwrap();
    let sim = kfml_bin().with_file_name(format!("sim-publisher{}", std::env::consts::EXE_SUFFIX));
    let mut publisher = Command::new(&sim)
        .arg("--scenario")
        .arg(&scen)
        .args([
            "--streams",
            &STREAMS.to_string(),
            "--speed",
            "1",
            "--stagger",
        ])
        .args(["--no-truth", "--cache", "200", "--wait", "20"])
        .args(["-m", "client", "-e", &format!("tcp/127.0.0.1:{port}")])
        .arg("--no-multicast-scouting")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn sim-publisher");
    while got.lock().unwrap().len() < STREAMS {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let t0 = Instant::now();
    println!(
        "fleet takeovers: 3 daemons (clients of zenohd, 2 s lease), {STREAMS} streams at 10 Hz, \
         a SIGKILL every {every} s, {kills} kills"
    );
    // (the dead daemon's id, when it was killed)
    let mut killed: Vec<(String, Instant)> = vec![];
    for i in 0..kills {
        tokio::time::sleep_until((t0 + Duration::from_secs_f64(3.0 + every * i as f64)).into())
            .await;
        let before = wait_fleet(&session, 3).await;
        let victim = i % 3;
        let _ = daemons[victim].kill();
        let at = Instant::now();
        let _ = daemons[victim].wait();
        let after = wait_fleet(&session, 2).await;
        let dead = before
            .into_iter()
            .find(|z| !after.contains(z))
            .expect("one daemon gone");
        killed.push((dead, at));
        daemons[victim] = spawn_fleet_daemon(port, STREAMS + 16);
    }
    let _ = publisher.wait();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let all = got.lock().unwrap().clone();
    let mut by_stream: HashMap<&str, Vec<&Arrival>> = HashMap::new();
    for a in &all {
        by_stream.entry(a.0.as_str()).or_default().push(a);
    }
    let samples = (seconds * 10.0).round() as u64 + 1;
    let mut gaps = 0u64;
    for list in by_stream.values() {
        let seqs: std::collections::BTreeSet<u64> = list.iter().map(|a| a.1).collect();
        gaps += samples - seqs.len() as u64;
    }
    let (mut delays, mut fitted, mut per_kill) = (vec![], 0usize, vec![]);
    for (dead, at) in &killed {
        let mut mine = vec![];
        for list in by_stream.values() {
            let owned = list
                .iter()
                .rev()
                .find(|a| a.4 < *at)
                .is_some_and(|a| a.2.as_deref() == Some(dead.as_str()));
            if !owned {
                continue;
            }
            if let Some(first) = list
                .iter()
                .find(|a| a.4 >= *at && a.2.as_deref() != Some(dead.as_str()))
            {
                mine.push(first.4.duration_since(*at).as_secs_f64());
                fitted += first.3 as usize;
            }
        }
        mine.sort_by(f64::total_cmp);
        per_kill.push(format!(
            "{} streams {:.2}/{:.2} s",
            mine.len(),
            quantile(&mine, 0.5),
            mine.last().copied().unwrap_or(f64::NAN)
        ));
        delays.extend(mine);
    }
    delays.sort_by(f64::total_cmp);
    println!(
        "  per kill (streams taken over, median/max s): {}",
        per_kill.join("; ")
    );
    println!(
        "  takeover after SIGKILL over {} streams of {} kills: p50 {:.3} s, p90 {:.3} s, max {:.3} s; first estimate fitted in {} of {}",
        delays.len(),
        killed.len(),
        quantile(&delays, 0.5),
        quantile(&delays, 0.9),
        delays.last().copied().unwrap_or(f64::NAN),
        fitted,
        delays.len()
    );
    println!(
        "  measurements without an estimate: {gaps} of {} ({} streams with estimates)",
        samples * STREAMS as u64,
        by_stream.len()
    );
    for d in daemons.iter_mut() {
        let _ = d.kill();
        let _ = d.wait();
    }
    let _ = router.kill();
    let _ = router.wait();
}
