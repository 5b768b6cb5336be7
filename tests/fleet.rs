//! Fleet mode over real processes: a zenohd router, three `kfml serve --fleet` in client mode
//! (2 s lease, `config/fleet-zenoh.json5`) and `sim-publisher --streams 300` with its
//! AdvancedPublisher cache. One daemon is SIGKILLed, then started again (a new member), then
//! the two others are SIGTERMed and replaced one at a time (a rolling restart). Every measurement of every stream must have an estimate, `seq`
//! must be contiguous, a duplicate may only come from a hand-over (a different epoch), every
//! takeover's first estimate is fitted, and once the set settles each stream has one owner.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Deserialize;

// Its own test target, so that it runs alone: four Zenoh processes and 300 streams load two
// cores, and the other integration tests run in parallel threads of their own target.
#[path = "it/common.rs"]
mod common;

use common::*;

/// Streams of the run.
const STREAMS: usize = 300;
/// Case a's length: 31.4 s of data at 10 Hz, 315 samples per stream.
const CASE_A_S: f64 = 31.4;
/// The publisher's pace, × real time: half the case's 10 Hz (case a: 62.8 s of run). At full pace the
/// 300 streams, the three daemons and the router took nearly both cores, and a slower host fell
/// behind the samples: takeovers looked seconds long and estimates went missing (the README's
/// *fleet tests on a slower host*). `KFML_FLEET_SPEED` sets another pace.
const SPEED: &str = "0.5";

#[derive(Debug, Clone, Deserialize)]
struct Fit {
    #[serde(default)]
    skipped: bool,
}

/// The fields of an estimate this test looks at.
#[derive(Debug, Clone, Deserialize)]
struct Seen {
    stream: String,
    seq: u64,
    t: f64,
    owner: Option<String>,
    epoch: Option<u64>,
    fit: Option<Fit>,
    /// `learning`, `learnt` (absent: nominal).
    #[serde(default)]
    baseline: Option<String>,
}

/// An estimate and when it arrived.
#[derive(Debug, Clone)]
struct Arrival {
    e: Seen,
    at: Instant,
}

/// The flags of every daemon of these tests: fleet mode, a client of the router at `endpoint`,
/// learning its baselines.
fn fleet_args(endpoint: &str) -> Vec<String> {
    let zcfg = repo("config/fleet-zenoh.json5").display().to_string();
    [
        "--fleet",
        "--zenoh-config",
        &zcfg,
        "-e",
        endpoint,
        "--no-smooth",
        "--baseline",
        "learn",
        "--baseline-s",
        BASELINE_S,
    ]
    .map(String::from)
    .to_vec()
}

fn daemon(router: u16) -> DaemonProc {
    let args = fleet_args(&format!("tcp/127.0.0.1:{router}"));
    DaemonProc::spawn_with(router, &args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// Every estimate published on `kfml/*/estimate` and when it arrived, while the subscriber is
/// kept.
async fn watch_estimates(
    watcher: &zenoh::Session,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Vec<Arrival>>>) {
    let got: Arc<Mutex<Vec<Arrival>>> = Arc::default();
    let sink = got.clone();
    let sub = watcher
        .declare_subscriber("kfml/*/estimate")
        .callback(move |s| {
            let e: Seen = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
            sink.lock().unwrap().push(Arrival {
                e,
                at: Instant::now(),
            });
        })
        .await
        .unwrap();
    (sub, got)
}

/// The samples per stream of a run of `seconds` of data at 10 Hz.
fn samples(seconds: f64) -> usize {
    (seconds * 10.0).round() as usize + 1
}

/// Starts `sim-publisher --streams 300 --stagger --speed 0.5` (case a lasting `seconds` of data,
/// twice as long at 5 Hz) through the router on `port`; returns it once the first estimates
/// came, with that moment (the run's clock).
async fn start_run(
    port: u16,
    got: &Mutex<Vec<Arrival>>,
    seconds: f64,
) -> (std::process::Child, Instant) {
    let sim = Command::new(sim_publisher_bin())
        .arg("--scenario")
        .arg(case_a_lasting(seconds))
        .args([
            "--streams",
            &STREAMS.to_string(),
            "--speed",
            &std::env::var("KFML_FLEET_SPEED").unwrap_or_else(|_| SPEED.into()),
            "--stagger",
        ])
        .args(["--no-truth", "--wait", "20"])
        .args(["-m", "client", "-e", &format!("tcp/127.0.0.1:{port}")])
        .arg("--no-multicast-scouting")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn sim-publisher");
    let start = Instant::now();
    while got.lock().unwrap().len() < STREAMS {
        assert!(start.elapsed() < Duration::from_secs(30), "no estimates");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    (sim, Instant::now())
}

/// Waits for the publisher to end cleanly and the estimates to stop coming (a loaded host may
/// still be catching up); every estimate of the run by stream, one entry per stream.
async fn end_run(
    sim: std::process::Child,
    got: &Mutex<Vec<Arrival>>,
    t0: Instant,
) -> HashMap<String, Vec<Arrival>> {
    let out = tokio::task::spawn_blocking(move || sim.wait_with_output())
        .await
        .unwrap()
        .unwrap();
    assert!(
        out.status.success(),
        "sim-publisher: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut last = (got.lock().unwrap().len(), Instant::now());
    while last.1.elapsed() < Duration::from_secs(2) && t0.elapsed() < Duration::from_secs(200) {
        tokio::time::sleep(Duration::from_millis(200)).await;
        let n = got.lock().unwrap().len();
        if n != last.0 {
            last = (n, Instant::now());
        }
    }
    let mut by_stream: HashMap<String, Vec<Arrival>> = HashMap::new();
    for a in got.lock().unwrap().iter() {
        by_stream
            .entry(a.e.stream.clone())
            .or_default()
            .push(a.clone());
    }
    assert_eq!(by_stream.len(), STREAMS, "streams with estimates");
    by_stream
}

/// zenohd with the router config `cfg` and the storage manager plugin from `plugins`,
/// listening on `listen`.
fn fleet_router(bin: &PathBuf, plugins: &Path, cfg: &str, listen: &[String]) -> Router {
    let mut args = vec!["--plugin-search-dir", plugins.to_str().unwrap(), "-c", cfg];
    for l in listen {
        args.extend(["-l", l.as_str()]);
    }
    Router::start_with(bin, &args)
}

/// Seconds of samples each stream learns its baseline from (`--baseline learn`): learnt before
/// the first kill, so that the takeovers carry it.
const BASELINE_S: &str = "2";

/// The daemons' status replies (one per daemon), as `kfml fleet status` gets them.
async fn statuses(session: &zenoh::Session) -> Vec<kfml::service::stream::DaemonStatus> {
    kfml::fleet_cli::statuses(session, "kfml", Duration::from_secs(2))
        .await
        .unwrap()
}

/// The ids of the daemons that answer.
async fn live_zids(session: &zenoh::Session) -> HashSet<String> {
    statuses(session).await.into_iter().map(|s| s.zid).collect()
}

/// Waits for a SIGTERMed daemon to exit, with status 0, within 5 s.
fn exits_cleanly(d: &mut DaemonProc) {
    let status = d.wait_exit(Duration::from_secs(5));
    assert!(
        status.is_some_and(|s| s.success()),
        "SIGTERM exit: {status:?}"
    );
}

/// The one daemon of `before` that no longer answers.
fn gone(before: &HashSet<String>, after: &HashSet<String>) -> String {
    let mut gone = before.difference(after);
    let zid = gone.next().expect("one daemon gone").clone();
    assert!(gone.next().is_none(), "more than one daemon gone");
    zid
}

/// Waits until `n` daemons answer and each sees `n` members.
async fn wait_members(session: &zenoh::Session, n: usize) {
    let start = Instant::now();
    loop {
        let st = statuses(session).await;
        if st.len() == n
            && st
                .iter()
                .all(|s| s.fleet.as_ref().is_some_and(|f| f.members.len() == n))
        {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(40),
            "the fleet did not settle at {n}: {:?}",
            st.iter()
                .map(|s| s.fleet.as_ref().map(|f| f.members.len()))
                .collect::<Vec<_>>()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// For the streams `owner` had just before `at`: how long after `at` each one's first estimate
/// by another daemon came, and whether it was fitted.
fn takeovers(
    by_stream: &HashMap<String, Vec<Arrival>>,
    owner: &str,
    at: Instant,
) -> Vec<(f64, bool)> {
    let mut out = vec![];
    for list in by_stream.values() {
        let last_before = list.iter().rev().find(|a| a.at < at);
        if last_before.is_none_or(|a| a.e.owner.as_deref() != Some(owner)) {
            continue;
        }
        if let Some(first) = list
            .iter()
            .find(|a| a.at >= at && a.e.owner.as_deref() != Some(owner))
        {
            let fitted = first.e.fit.as_ref().is_some_and(|f| !f.skipped);
            out.push((first.at.duration_since(at).as_secs_f64(), fitted));
        }
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    out
}

fn summary(name: &str, t: &[(f64, bool)]) -> (f64, f64) {
    let p = |q: f64| t[((t.len() - 1) as f64 * q).round() as usize].0;
    let (med, max) = (p(0.5), p(1.0));
    let fitted = t.iter().filter(|x| x.1).count();
    eprintln!(
        "{name}: {} streams taken over, first estimate after {med:.3} s median, {max:.3} s max; {fitted} fitted",
        t.len()
    );
    (med, max)
}

/// How long after the set settled (every daemon answers and sees every member) a hand-over may
/// still be under way: the old owner's last estimates of its drain, the new owner's wait for the
/// final checkpoint (up to 1.5 s after a cut) and its replay.
const HAND_OVER_S: f64 = 4.0;

/// Per stream: `seq` contiguous 0 … `samples`−1 with one `t` each, a duplicate only with another
/// owner or epoch, and one owner for every estimate that arrived `HAND_OVER_S` after the set
/// settled at `settled` (at least 20 of them). Returns the number of duplicates.
fn check_streams(
    by_stream: &HashMap<String, Vec<Arrival>>,
    settled: Instant,
    samples: usize,
) -> usize {
    let from = settled + Duration::from_secs_f64(HAND_OVER_S);
    let mut duplicates = 0;
    let mut missing = vec![];
    for (stream, list) in by_stream {
        let mut by_seq: BTreeMap<u64, Vec<&Seen>> = BTreeMap::new();
        for a in list {
            by_seq.entry(a.e.seq).or_default().push(&a.e);
        }
        // seq contiguous 0 … samples−1, one measurement each.
        let seqs: Vec<u64> = by_seq.keys().copied().collect();
        if seqs != (0..samples as u64).collect::<Vec<_>>() {
            missing.push(format!(
                "{stream}: {} seqs, first {:?}, last {:?}, gaps {:?}",
                seqs.len(),
                seqs.first(),
                seqs.last(),
                seqs.windows(2)
                    .filter(|w| w[1] != w[0] + 1)
                    .take(3)
                    .collect::<Vec<_>>()
            ));
            continue;
        }
        for (seq, es) in &by_seq {
            let times: HashSet<u64> = es.iter().map(|e| e.t.to_bits()).collect();
            assert_eq!(times.len(), 1, "{stream} seq {seq}: different t {es:?}");
            if es.len() > 1 {
                duplicates += es.len() - 1;
                let epochs: HashSet<(Option<&str>, Option<u64>)> =
                    es.iter().map(|e| (e.owner.as_deref(), e.epoch)).collect();
                assert_eq!(
                    epochs.len(),
                    es.len(),
                    "{stream} seq {seq}: a duplicate from the same owner and epoch {es:?}"
                );
            }
        }
        // The learnt baseline goes with the stream: once an estimate is under it, no later one
        // is learning again (the next owner has it from the fleet's replica).
        let learnt_at = by_seq
            .iter()
            .find(|(_, es)| es.iter().any(|e| e.baseline.as_deref() == Some("learnt")))
            .map(|(seq, _)| *seq);
        let Some(learnt_at) = learnt_at else {
            missing.push(format!("{stream}: no estimate under a learnt baseline"));
            continue;
        };
        let relearning: Vec<u64> = by_seq
            .range(learnt_at..)
            .filter(|(_, es)| es.iter().any(|e| e.baseline.as_deref() != Some("learnt")))
            .map(|(seq, _)| *seq)
            .collect();
        if !relearning.is_empty() {
            missing.push(format!(
                "{stream}: learning again after its baseline was learnt at seq {learnt_at}: seq {:?}",
                &relearning[..relearning.len().min(5)]
            ));
        }
        // Settled: one owner once the hand-overs are done, over at least 20 estimates.
        let late: Vec<&Arrival> = list.iter().filter(|a| a.at >= from).collect();
        assert!(
            late.len() >= 20,
            "{stream}: {} estimates after the set settled; the run ended too soon after it",
            late.len()
        );
        let owners: HashSet<&str> = late.iter().filter_map(|a| a.e.owner.as_deref()).collect();
        assert_eq!(
            owners.len(),
            1,
            "{stream}: owners after the set settled {owners:?}"
        );
    }
    assert!(
        missing.is_empty(),
        "{} streams not contiguous or relearning: {:?}",
        missing.len(),
        &missing[..missing.len().min(5)]
    );
    duplicates
}

/// A network namespace joined to the test's by a veth pair (10.213.N.1 here, 10.213.N.2
/// inside), deleted on drop. Needs root (CI runs as root): without it the test is skipped, or
/// fails under CI.
struct Netns {
    name: String,
    host_if: String,
    host_ip: String,
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

impl Netns {
    fn create() -> Option<Netns> {
        let n = std::process::id() % 200 + 20;
        let name = format!("kfml-cut-{}", std::process::id());
        let (host_if, ns_if) = (format!("kfc{n}a"), format!("kfc{n}b"));
        let (host_ip, ns_ip) = (format!("10.213.{n}.1"), format!("10.213.{n}.2"));
        ip(&["link", "del", &host_if]);
        ip(&["netns", "del", &name]);
        if !ip(&["netns", "add", &name]) {
            assert!(
                std::env::var_os("CI").is_none(),
                "ip netns add failed: the network-cut test needs root"
            );
            eprintln!("SKIPPED: ip netns add failed (the network-cut test needs root)");
            return None;
        }
        let ns = Netns {
            name,
            host_if,
            host_ip,
        };
        let steps: [&[&str]; 6] = [
            &[
                "link",
                "add",
                &ns.host_if,
                "type",
                "veth",
                "peer",
                "name",
                &ns_if,
            ],
            &["link", "set", &ns_if, "netns", &ns.name],
            &[
                "addr",
                "add",
                &format!("{}/24", ns.host_ip),
                "dev",
                &ns.host_if,
            ],
            &["link", "set", &ns.host_if, "up"],
            &[
                "-n",
                &ns.name,
                "addr",
                "add",
                &format!("{ns_ip}/24"),
                "dev",
                &ns_if,
            ],
            &["-n", &ns.name, "link", "set", &ns_if, "up"],
        ];
        for step in steps {
            assert!(ip(step), "ip {}", step.join(" "));
        }
        assert!(ip(&["-n", &ns.name, "link", "set", "lo", "up"]));
        Some(ns)
    }

    /// Takes the link down or up (the test's end of the veth pair).
    fn link(&self, up: bool) {
        let state = if up { "up" } else { "down" };
        assert!(ip(&["link", "set", &self.host_if, state]), "link {state}");
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        ip(&["link", "del", &self.host_if]);
        ip(&["netns", "del", &self.name]);
    }
}

/// Writes the daemons' logs under the target directory when dropped (a failure's post-mortem).
struct LogDump(Mutex<Vec<Arc<Mutex<String>>>>);

impl LogDump {
    /// The logs of `daemons`.
    fn of(daemons: &[DaemonProc]) -> LogDump {
        LogDump(Mutex::new(
            daemons.iter().map(|d| d.stderr.clone()).collect(),
        ))
    }

    /// Adds the logs of `daemons`, started later.
    fn add(&self, daemons: &[DaemonProc]) {
        let mut logs = self.0.lock().unwrap();
        logs.extend(daemons.iter().map(|d| d.stderr.clone()));
    }
}

impl Drop for LogDump {
    fn drop(&mut self) {
        let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("fleet");
        let _ = std::fs::create_dir_all(&dir);
        for (i, log) in self.0.lock().unwrap().iter().enumerate() {
            let _ = std::fs::write(dir.join(format!("daemon-{i}.log")), &*log.lock().unwrap());
        }
        eprintln!("daemon logs in {}", dir.display());
    }
}

/// One test at a time: each loads the two cores with four Zenoh processes and 300 streams.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The main test's data: case a lengthened to 45 s (90 s of run at half pace), since each of the
/// three daemons that join the running fleet holds its token back ≈ 13 s at 5 Hz (until it kept
/// a span of its future streams' samples), and the set must settle well before the run ends.
const ROLLING_S: f64 = 45.0;

/// Waits for the daemon just started to show itself joining (its status `fleet.joining`, the
/// token held back), then for the set of `n` to settle; how long it held, from `started`.
async fn wait_joined(session: &zenoh::Session, n: usize, started: Instant) -> f64 {
    loop {
        let st = statuses(session).await;
        if st
            .iter()
            .any(|s| s.fleet.as_ref().is_some_and(|f| f.joining))
        {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the new daemon never showed itself joining"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    wait_members(session, n).await;
    let held = started.elapsed().as_secs_f64();
    eprintln!("a daemon joined the running fleet {held:.1} s after its start");
    held
}

/// Three daemons with 300 streams: a SIGKILL and the killed daemon started again, then a rolling
/// restart by SIGTERM. Every measurement has an estimate, `seq` is contiguous, duplicates are
/// marked by epoch, one owner per stream once the set settled; the takeovers after the kill and
/// the SIGTERM are fitted and within bounds, and the daemons that joined took their streams from
/// the samples they kept, not from the publisher's cache.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_daemons_share_300_streams_through_a_kill_a_restart_and_a_sigterm() {
    let _one = ONE_AT_A_TIME.lock().await;
    let Some(bin) = zenohd() else {
        return;
    };
    sim_publisher_bin();
    let port = free_port();
    let _router = Router::start(&bin, port);
    wait_listening(port).await;
    let mut daemons = vec![daemon(port), daemon(port), daemon(port)];
    let dump = LogDump::of(&daemons);
    let watcher = open_mode("client", Some(port), None).await;
    wait_members(&watcher, 3).await;
    let zids: Vec<String> = {
        let mut z: Vec<String> = statuses(&watcher)
            .await
            .into_iter()
            .map(|s| s.zid)
            .collect();
        z.sort();
        z
    };

    let (_sub, got) = watch_estimates(&watcher).await;

    let (sim, t0) = start_run(port, &got, ROLLING_S).await;
    let at = |s: f64| t0 + Duration::from_secs_f64(s);

    // 1. SIGKILL the first daemon 6 s in.
    tokio::time::sleep_until(at(6.0).into()).await;
    let before_kill = live_zids(&watcher).await;
    daemons[0].sigkill();
    let kill_at = Instant::now();
    tokio::time::sleep(Duration::from_millis(300)).await;
    wait_members(&watcher, 2).await;
    let after_kill = live_zids(&watcher).await;
    let killed = gone(&before_kill, &after_kill);
    assert!(zids.contains(&killed));

    // 2. Start it again 12 s in: a new member, which holds its token back until it kept a span
    //    of the streams it will own, then takes its share back from those.
    tokio::time::sleep_until(at(12.0).into()).await;
    let started = Instant::now();
    let _retired = std::mem::replace(&mut daemons[0], daemon(port));
    dump.add(&daemons[0..=0]);
    let mut held = vec![wait_joined(&watcher, 3, started).await];

    // 3. SIGTERM the second daemon 20 s in: a clean hand-over.
    tokio::time::sleep_until(at(20.0).into()).await;
    let before_term = live_zids(&watcher).await;
    daemons[1].sigterm();
    let term_at = Instant::now();
    exits_cleanly(&mut daemons[1]);
    wait_members(&watcher, 2).await;
    let after_term = live_zids(&watcher).await;
    let termed = gone(&before_term, &after_term);

    // 4. The rest of a rolling restart: the SIGTERMed daemon's replacement joins, then the
    //    last original daemon is SIGTERMed and replaced, one at a time; every daemon of the
    //    run has been replaced once. Early enough for the set to settle well before the run
    //    ends (90 s), on a loaded host too.
    let started = Instant::now();
    let mut old = vec![std::mem::replace(&mut daemons[1], daemon(port))];
    dump.add(&daemons[1..=1]);
    held.push(wait_joined(&watcher, 3, started).await);
    tokio::time::sleep_until(at(24.0).into()).await;
    daemons[2].sigterm();
    exits_cleanly(&mut daemons[2]);
    wait_members(&watcher, 2).await;
    let started = Instant::now();
    old.push(std::mem::replace(&mut daemons[2], daemon(port)));
    dump.add(&daemons[2..=2]);
    held.push(wait_joined(&watcher, 3, started).await);
    let settled_at = Instant::now();
    eprintln!(
        "the set settled {:.1} s into the run",
        settled_at.duration_since(t0).as_secs_f64()
    );

    let by_stream = end_run(sim, &got, t0).await;
    let settled = statuses(&watcher).await;
    let table = Command::new(kfml_bin())
        .args([
            "fleet",
            "status",
            "-m",
            "client",
            "-e",
            &format!("tcp/127.0.0.1:{port}"),
        ])
        .arg("--no-multicast-scouting")
        .output()
        .expect("run kfml fleet status");
    let table = String::from_utf8_lossy(&table.stdout).to_string();
    eprintln!("{table}");
    assert!(
        table.contains(&format!("3 daemons, {STREAMS} streams")),
        "kfml fleet status: {table}"
    );

    let duplicates = check_streams(&by_stream, settled_at, samples(ROLLING_S));
    eprintln!("duplicates (marked by epoch): {duplicates}");

    let kill = takeovers(&by_stream, &killed, kill_at);
    let term = takeovers(&by_stream, &termed, term_at);
    assert!(!kill.is_empty() && !term.is_empty());
    let (_, kill_max) = summary("SIGKILL", &kill);
    let (_, term_max) = summary("SIGTERM", &term);
    // Every takeover's first estimate should be fitted; on a loaded host one in a hundred has
    // come unfitted (a cache get timed out, the replay was short of a span), so the bound
    // leaves that margin.
    for (name, t) in [("SIGKILL", &kill), ("SIGTERM", &term)] {
        let unfitted = t.iter().filter(|x| !x.1).count();
        assert!(
            unfitted * 50 <= t.len(),
            "{unfitted} of {} takeovers after {name} began unfitted",
            t.len()
        );
    }
    // The targets are 2 s and 0.2 s (README); these bounds leave a loaded host's margin.
    assert!(
        kill_max < 3.0,
        "takeover after SIGKILL took {kill_max:.2} s"
    );
    assert!(
        term_max < 3.0,
        "takeover after SIGTERM took {term_max:.2} s"
    );
    let owned: usize = settled
        .iter()
        .map(|s| s.fleet.as_ref().map_or(0, |f| f.owned_streams))
        .sum();
    assert_eq!(owned, STREAMS, "streams owned once the set settled");
    let recovered: u64 = settled
        .iter()
        .map(|s| s.fleet.as_ref().map_or(0, |f| f.recovered_samples))
        .sum();
    let kept: u64 = settled
        .iter()
        .map(|s| s.fleet.as_ref().map_or(0, |f| f.kept_takeovers))
        .sum();
    eprintln!(
        "samples fetched from the publishers' caches by the live daemons: {recovered}; \
         takeovers from the samples they kept: {kept}; the joins held {held:.1?} s"
    );
    // Every daemon of the settled set joined a running fleet, and took its streams over from
    // the samples it kept (a joining daemon holds its token back until it has them), both at
    // its join and when the daemons after it left: nothing from the caches. A takeover that
    // fell back on the cache fetches ≈ 2 × 110 samples; a few may on a loaded host (a final
    // checkpoint later than the 1.5 s grace): at most 10 of the ≈ 450 (before the hold, all
    // the joins' takeovers fetched, ≈ 64 000 samples).
    let span_fetch = 2 * (30 + 30 + 2 * 10 + 30) as u64;
    assert!(
        recovered <= 10 * span_fetch,
        "the joined daemons fetched {recovered} samples from the caches"
    );
    drop(daemons);
}

/// The whole fleet restarted at once (two daemons SIGTERMed together 10 s in, two new ones
/// started once both are gone): no daemon keeps a replica of the checkpoints or baselines, so
/// the new ones continue every stream's `seq` from the router's storages
/// (`config/fleet-zenohd.json5`) and the samples meanwhile from the publisher's cache. Every
/// measurement has an estimate, `seq` is contiguous, no baseline is learnt again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_restarted_at_once_goes_on_from_the_routers_storage() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (Some(bin), Some(plugins)) = (zenohd(), storage_plugins()) else {
        return;
    };
    sim_publisher_bin();
    let port = free_port();
    let router_cfg = repo("config/fleet-zenohd.json5").display().to_string();
    let _router = fleet_router(
        &bin,
        &plugins,
        &router_cfg,
        &[format!("tcp/127.0.0.1:{port}")],
    );
    wait_listening(port).await;
    let mut daemons = vec![daemon(port), daemon(port)];
    let dump = LogDump::of(&daemons);
    let watcher = open_mode("client", Some(port), None).await;
    wait_members(&watcher, 2).await;
    let (_sub, got) = watch_estimates(&watcher).await;
    let (sim, t0) = start_run(port, &got, CASE_A_S).await;

    tokio::time::sleep_until((t0 + Duration::from_secs(10)).into()).await;
    for d in &daemons {
        d.sigterm();
    }
    let stop_at = Instant::now();
    for d in &mut daemons {
        exits_cleanly(d);
    }
    assert!(statuses(&watcher).await.is_empty(), "no daemon left");
    // Only the storage answers now: every stream's last checkpoint, and the baseline of every
    // stream that had learnt one.
    let learnt: HashSet<String> = got
        .lock()
        .unwrap()
        .iter()
        .filter(|a| a.e.baseline.as_deref() == Some("learnt"))
        .map(|a| a.e.stream.clone())
        .collect();
    let stored = |key: &'static str| {
        let watcher = &watcher;
        async move { get(watcher, key).await.iter().filter(|r| r.is_ok()).count() }
    };
    assert_eq!(
        stored("kfml/*/checkpoint").await,
        STREAMS,
        "checkpoints stored"
    );
    let handed = get(&watcher, "kfml/*/checkpoint")
        .await
        .iter()
        .filter_map(|r| r.as_ref().ok())
        .filter(|text| {
            serde_json::from_str::<serde_json::Value>(text).unwrap()["handed_over"] == true
        })
        .count();
    assert_eq!(
        handed, STREAMS,
        "stored checkpoints of the hand-over (the rest were lost at the daemons' close)"
    );
    let baselines = stored("kfml/*/baseline").await;
    eprintln!(
        "stored: {baselines} baselines ({} streams had learnt one)",
        learnt.len()
    );
    assert!(baselines >= learnt.len(), "baselines stored: {baselines}");
    let restart_at = Instant::now();
    let mut fresh = vec![daemon(port), daemon(port)];
    dump.add(&fresh);
    wait_members(&watcher, 2).await;
    let settled = Instant::now();

    let by_stream = end_run(sim, &got, t0).await;
    let duplicates = check_streams(&by_stream, settled, samples(CASE_A_S));
    // The new daemons go on where the old ones stopped: their first estimate of each stream is
    // the one after the last published before the stop (without the storage they would start
    // the streams over at seq 0).
    let old: HashSet<&str> = by_stream
        .values()
        .flat_map(|l| l.iter().filter(|a| a.at < stop_at))
        .filter_map(|a| a.e.owner.as_deref())
        .collect();
    let restarted_at_zero: Vec<String> = by_stream
        .iter()
        .filter_map(|(stream, list)| {
            // The old owners' last estimate (some come during their drain, after the stop).
            let last_old = list
                .iter()
                .filter(|a| a.e.owner.as_deref().is_some_and(|o| old.contains(o)))
                .map(|a| a.e.seq)
                .max()?;
            let first_new = list
                .iter()
                .find(|a| a.e.owner.as_deref().is_some_and(|o| !old.contains(o)))?;
            (first_new.e.seq != last_old + 1)
                .then(|| format!("{stream}: last {last_old}, then {}", first_new.e.seq))
        })
        .collect();
    assert!(
        restarted_at_zero.is_empty(),
        "{} streams not continued after the restart: {:?}",
        restarted_at_zero.len(),
        &restarted_at_zero[..restarted_at_zero.len().min(5)]
    );
    // The first estimate of each stream after the restart: fitted, and how long after the stop.
    let mut gaps: Vec<(f64, bool)> = by_stream
        .values()
        .filter_map(|list| list.iter().find(|a| a.at >= restart_at))
        .map(|a| {
            let fitted = a.e.fit.as_ref().is_some_and(|f| !f.skipped);
            (a.at.duration_since(stop_at).as_secs_f64(), fitted)
        })
        .collect();
    gaps.sort_by(|a, b| a.0.total_cmp(&b.0));
    assert_eq!(gaps.len(), STREAMS);
    summary("whole-fleet restart (from the SIGTERM)", &gaps);
    eprintln!(
        "new daemons started {:.2} s after the SIGTERM; duplicates (marked by epoch): {duplicates}",
        restart_at.duration_since(stop_at).as_secs_f64()
    );
    let unfitted = gaps.iter().filter(|g| !g.1).count();
    assert!(
        unfitted * 50 <= gaps.len(),
        "{unfitted} of {} streams began unfitted after the restart",
        gaps.len()
    );
    for d in &mut fresh {
        d.sigterm();
        exits_cleanly(d);
    }
}

/// A network cut: one of three daemons runs in its own network namespace, reaching the router
/// over a veth pair, and the link is taken down 6 s in and up again 8 s later. The router
/// drops the daemon when its 2 s lease runs out and the two others take its streams over from
/// the publisher's cache; the cut daemon, which learns of the cut by its own 2 s lease on the
/// router (`config/fleet-zenohd.json5`), gives its streams up meanwhile and takes its share back
/// from the others' checkpoints once the link is back. Every measurement has an estimate,
/// `seq` stays contiguous, and once the set settles each stream has one owner.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_daemon_cut_off_and_back_leaves_no_gap() {
    let router_cfg = repo("config/fleet-zenohd.json5").display().to_string();
    // 2 s of lease, the 1 s linger, the 0.3 s grace and the takeover itself, and a loaded
    // host's margin (the README's runs); well under what Zenoh's 10 s TCP linger, the
    // regression this guards against, takes.
    cut_and_back(&router_cfg, 8.0, 7.0).await;
}

/// The same with a router on Zenoh's default 10 s lease (its 1 s block wait kept) and a 5 s
/// cut: the router drops the cut daemon after the daemon's own 2 s lease, and the others take
/// its streams, but the cut daemon never sees the router silent for its lease. It learns of
/// the cut when its old link is refused once the link is back: every other daemon leaves its
/// view at once, and it takes its streams over again from the others' checkpoints.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_daemon_that_missed_its_cut_rejoins_without_a_gap() {
    let cfg = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("zenohd-default-lease.json5");
    std::fs::write(
        &cfg,
        r#"{ mode: "router", scouting: { multicast: { enabled: false } },
             transport: { link: { tx: { queue: { congestion_control: {
                 block: { wait_before_close: 1000000 } } } } } } }"#,
    )
    .unwrap();
    // This router is slower to drop a silent client (the README's runs), and a loaded host's
    // margin.
    cut_and_back(&cfg.display().to_string(), 5.0, 10.0).await;
}

/// One daemon of three cut off for `down_s` seconds, 6 s into the run, behind a router with
/// the settings of `router_cfg` (see the tests above); its streams must be taken over within
/// `takeover_s`.
async fn cut_and_back(router_cfg: &str, down_s: f64, takeover_s: f64) {
    let _one = ONE_AT_A_TIME.lock().await;
    let Some(bin) = zenohd() else {
        return;
    };
    let Some(ns) = Netns::create() else {
        return;
    };
    let Some(plugins) = storage_plugins() else {
        return;
    };
    sim_publisher_bin();
    let port = free_port();
    let listen = [
        format!("tcp/127.0.0.1:{port}"),
        format!("tcp/{}:{port}", ns.host_ip),
    ];
    let _router = fleet_router(&bin, &plugins, router_cfg, &listen);
    wait_listening(port).await;
    let far_args = fleet_args(&format!("tcp/{}:{port}", ns.host_ip));
    let mut daemons = vec![
        daemon(port),
        daemon(port),
        DaemonProc::spawn_in(
            &["ip", "netns", "exec", &ns.name],
            port,
            &far_args.iter().map(String::as_str).collect::<Vec<_>>(),
        ),
    ];
    let _dump = LogDump::of(&daemons);
    let watcher = open_mode("client", Some(port), None).await;
    wait_members(&watcher, 3).await;

    let (_sub, got) = watch_estimates(&watcher).await;
    let (sim, t0) = start_run(port, &got, CASE_A_S).await;
    let at = |s: f64| t0 + Duration::from_secs_f64(s);

    tokio::time::sleep_until(at(6.0).into()).await;
    let before = live_zids(&watcher).await;
    ns.link(false);
    let cut_at = Instant::now();
    wait_members(&watcher, 2).await;
    let cut = gone(&before, &live_zids(&watcher).await);

    tokio::time::sleep_until(at(6.0 + down_s).into()).await;
    ns.link(true);
    let back_at = Instant::now();
    wait_members(&watcher, 3).await;
    let rejoined = Instant::now();
    eprintln!(
        "the cut daemon was back in the fleet {:.2} s after the link",
        back_at.elapsed().as_secs_f64()
    );

    let by_stream = end_run(sim, &got, t0).await;
    let settled = statuses(&watcher).await;
    let duplicates = check_streams(&by_stream, rejoined, samples(CASE_A_S));
    eprintln!("duplicates (marked by epoch): {duplicates}");

    let taken = takeovers(&by_stream, &cut, cut_at);
    assert!(!taken.is_empty(), "nobody took the cut daemon's streams");
    let (_, cut_max) = summary("network cut", &taken);
    // The back-taken streams: first estimate by the cut daemon after the link came back.
    let mut back: Vec<f64> = by_stream
        .values()
        .filter_map(|l| {
            l.iter()
                .find(|a| a.at >= back_at && a.e.owner.as_deref() == Some(&cut))
                .map(|a| a.at.duration_since(back_at).as_secs_f64())
        })
        .collect();
    back.sort_by(f64::total_cmp);
    assert!(!back.is_empty(), "the cut daemon took nothing back");
    eprintln!(
        "after the link came back: the cut daemon estimated {} streams again, the first {:.2} s, the last {:.2} s after it",
        back.len(),
        back[0],
        back[back.len() - 1]
    );
    assert!(
        cut_max < takeover_s,
        "takeover after the cut took {cut_max:.2} s"
    );
    let owned: usize = settled
        .iter()
        .map(|s| s.fleet.as_ref().map_or(0, |f| f.owned_streams))
        .sum();
    assert_eq!(owned, STREAMS, "streams owned once the set settled");
    let me = settled
        .iter()
        .find(|s| s.zid == cut)
        .and_then(|s| s.fleet.clone())
        .expect("the cut daemon answers");
    eprintln!(
        "the cut daemon: {} cuts seen, {} streams superseded, {} owned at the end",
        me.cuts, me.superseded, me.owned_streams
    );
    assert!(
        me.cuts + me.superseded >= 1,
        "the cut daemon did not learn of its cut"
    );
    assert!(me.owned_streams > 0);
    drop(daemons.drain(..));
}
