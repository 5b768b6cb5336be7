//! `kfml dashboard` in a real browser: the daemon, `sim-publisher --streams 20` and the dashboard
//! as child processes, headless chromium driven by playwright-core (`dashboard_browser.js`), and
//! this test's own Zenoh session receiving the same estimates and fault events to compare with
//! what the page shows.
//!
//! Needs node, chromium (`/usr/bin/chromium`, or `KFML_CHROMIUM`) and playwright-core
//! (`KFML_PLAYWRIGHT`: its package directory, else node's own resolution); `.ci/run` installs
//! them. Without them the test is skipped with a loud message, unless `CI` is set: then it fails.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use crate::common::*;
use kfml_core::wire::FaultEvent;
use serde_json::Value;

const STREAMS: usize = 20;
const VIEWED: &str = "robot-1";

fn wall_ms() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
        * 1e3
}

/// The browser's pieces: chromium's path and playwright-core's (None: node resolves it), or
/// why the test cannot run.
fn browser_tools() -> Result<(PathBuf, Option<String>), String> {
    let chromium = std::env::var_os("KFML_CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/bin/chromium"));
    if !chromium.exists() {
        return Err(format!(
            "no chromium at {} (apt-get install chromium, or set KFML_CHROMIUM)",
            chromium.display()
        ));
    }
    let playwright = std::env::var("KFML_PLAYWRIGHT").ok();
    let probe = Command::new("node")
        .arg("-e")
        .arg("require(process.argv[1] || 'playwright-core')")
        .arg(playwright.clone().unwrap_or_default())
        .output();
    match probe {
        Err(e) => Err(format!("cannot run node: {e}")),
        Ok(o) if !o.status.success() => Err(format!(
            "node cannot load playwright-core (npm install playwright-core, and set \
             KFML_PLAYWRIGHT to its directory): {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .find(|l| l.contains("Error"))
                .unwrap_or("")
        )),
        Ok(_) => Ok((chromium, playwright)),
    }
}

/// A child killed on drop.
struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The stdout lines of `child`, on a channel.
fn lines(child: &mut Child) -> mpsc::Receiver<String> {
    let out = child.stdout.take().expect("stdout piped");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                return;
            }
        }
    });
    rx
}

/// The next JSON line of the browser script with `"event": want` (panics on `failed` or after
/// `limit`).
fn expect_event(rx: &mpsc::Receiver<String>, want: &str, limit: Duration) -> Value {
    let start = Instant::now();
    loop {
        let left = limit.saturating_sub(start.elapsed());
        let line = rx
            .recv_timeout(left)
            .unwrap_or_else(|_| panic!("no {want:?} from the browser script within {limit:?}"));
        let Ok(v) = serde_json::from_str::<Value>(&line) else {
            eprintln!("browser script: {line}");
            continue;
        };
        match v["event"].as_str() {
            Some(e) if e == want => return v,
            Some("failed") => panic!("the browser script failed: {}", v["error"]),
            _ => {}
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fleet_and_stream_views_in_chromium() {
    let (chromium, playwright) = match browser_tools() {
        Ok(t) => t,
        Err(why) if std::env::var_os("CI").is_some() => {
            panic!("CI is set and the dashboard's browser test cannot run: {why}")
        }
        Err(why) => {
            eprintln!(
                "\n######## SKIPPED dashboard::fleet_and_stream_views_in_chromium: {why} ########\n"
            );
            return;
        }
    };
    sim_publisher_bin();
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dashboard-screenshots");
    std::fs::create_dir_all(&shots).unwrap();

    let daemon = DaemonProc::spawn(&[]);
    let session = connect(daemon.port).await;
    let (_est_sub, estimates) = collect(&session, &format!("kfml/{VIEWED}/estimate")).await;
    // The first raised fault of each stream, with the wall time it arrived here.
    let raised: Arc<Mutex<HashMap<String, (f64, FaultEvent)>>> = Default::default();
    let sink = raised.clone();
    let _fault_sub = session
        .declare_subscriber("kfml/*/fault")
        .callback(move |s| {
            let e: FaultEvent = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
            if e.active {
                let mut m = sink.lock().unwrap();
                m.entry(e.stream.clone()).or_insert((wall_ms(), e));
            }
        })
        .await
        .unwrap();
    wait_ready(&session, Duration::from_secs(10)).await;

    // The dashboard listens for the publisher too: peers do not forward each other's samples,
    // and it plots the measurements beside the daemon's estimates.
    let (dash_zenoh, http) = (free_port(), free_port());
    let mut dashboard = Kill(
        Command::new(kfml_bin())
            .args(["dashboard", "--http", &format!("127.0.0.1:{http}")])
            .arg("--model")
            .arg(repo("config/models/robot-joint.json"))
            .args(["-m", "peer", "--no-multicast-scouting"])
            .args(["-l", &format!("tcp/127.0.0.1:{dash_zenoh}")])
            .args(["-e", &format!("tcp/127.0.0.1:{}", daemon.port)])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn kfml dashboard"),
    );
    let dash_out = lines(&mut dashboard.0);
    let first = dash_out
        .recv_timeout(Duration::from_secs(20))
        .expect("the dashboard's first line");
    assert_eq!(
        first,
        format!("kfml dashboard: http://127.0.0.1:{http}/ (streams under kfml/*)")
    );

    let mut browser = Command::new("node");
    browser
        .arg(repo("tests/it/dashboard_browser.js"))
        .env("KFML_DASHBOARD_URL", format!("http://127.0.0.1:{http}/"))
        .env("KFML_STREAMS", STREAMS.to_string())
        .env("KFML_STREAM", VIEWED)
        .env("KFML_SCREENSHOTS", &shots)
        .env("KFML_CHROMIUM", &chromium)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    if let Some(p) = &playwright {
        browser.env("KFML_PLAYWRIGHT", p);
    }
    let mut browser = Kill(browser.spawn().expect("spawn node"));
    let page = lines(&mut browser.0);
    expect_event(&page, "ready", Duration::from_secs(60));

    // Case a at twice real time: every robot's fault comes at t = 10 s, 5 s into the run.
    let mut sim = Kill(
        Command::new(sim_publisher_bin())
            .arg("--scenario")
            .arg(repo("config/scenarios/case-a.json"))
            .args(["--streams", &STREAMS.to_string(), "--speed", "2"])
            .args(["--wait", "10", "-m", "peer", "--no-multicast-scouting"])
            .args(["-e", &format!("tcp/127.0.0.1:{}", daemon.port)])
            .args(["-e", &format!("tcp/127.0.0.1:{dash_zenoh}")])
            .stdout(Stdio::null())
            .spawn()
            .expect("spawn sim-publisher"),
    );
    let rows = expect_event(&page, "rows", Duration::from_secs(30));
    assert_eq!(rows["n"], STREAMS, "{rows}");
    let done =
        tokio::task::spawn_blocking(move || expect_event(&page, "done", Duration::from_secs(120)))
            .await
            .unwrap();
    let status = browser.0.wait().expect("node exits");
    assert!(status.success(), "the browser script exited with {status}");

    // Every stream has its row, and no error reached the page's console.
    let mut ids: Vec<String> = serde_json::from_value(done["rows"].clone()).unwrap();
    ids.sort();
    let mut want: Vec<String> = (0..STREAMS).map(|k| format!("robot-{k}")).collect();
    want.sort();
    assert_eq!(ids, want);
    assert_eq!(done["errors"], serde_json::json!([]), "console errors");

    // Each row showed its fault within 1 s of the fault event's arrival here.
    let seen: HashMap<String, f64> = serde_json::from_value(done["faultSeen"].clone()).unwrap();
    let raised = raised.lock().unwrap().clone();
    let mut lags = vec![];
    for id in &want {
        let (at, event) = raised
            .get(id)
            .unwrap_or_else(|| panic!("no fault event of {id} received"));
        let shown = seen
            .get(id)
            .unwrap_or_else(|| panic!("the row of {id} never showed a fault"));
        let lag = shown - at;
        assert!(
            lag <= 1000.0,
            "{id}: fault event at t = {} received at {at}, row shows it {lag:.0} ms later",
            event.t
        );
        lags.push(lag);
    }
    lags.sort_by(f64::total_cmp);
    eprintln!(
        "fault event → row: median {:.0} ms, max {:.0} ms over {} streams",
        lags[lags.len() / 2],
        lags[lags.len() - 1],
        lags.len()
    );

    // The filter keeps the rows whose id contains what was typed.
    let filtered: Vec<String> = serde_json::from_value(done["filtered"].clone()).unwrap();
    assert_eq!(filtered.len(), 11, "{filtered:?}");
    assert!(filtered.iter().all(|id| id.starts_with(VIEWED)));

    // The stream view plots exactly the estimates received over Zenoh in its window.
    let plot = &done["plot"];
    assert_eq!(plot["stream"], VIEWED);
    let t: Vec<f64> = serde_json::from_value(plot["t"].clone()).unwrap();
    assert!(t.len() >= 100, "only {} points plotted", t.len());
    let est = estimates.lock().unwrap().clone();
    let by_t: HashMap<u64, &kfml_core::wire::Estimate> =
        est.iter().map(|e| (e.t.to_bits(), e)).collect();
    let in_window = est
        .iter()
        .filter(|e| e.t >= t[0] && e.t <= t[t.len() - 1])
        .count();
    assert_eq!(in_window, t.len(), "estimates in the plotted span");
    for name in ["theta", "sigma"] {
        let p: Vec<f64> = serde_json::from_value(plot["parameters"][name].clone()).unwrap();
        let s: Vec<Option<f64>> = serde_json::from_value(plot["std"][name].clone()).unwrap();
        assert_eq!((p.len(), s.len()), (t.len(), t.len()));
        for i in 0..t.len() {
            let e = by_t
                .get(&t[i].to_bits())
                .unwrap_or_else(|| panic!("plotted t = {} is no estimate's", t[i]));
            let want = e.parameters[name];
            // Stored as f32: 2⁻²⁴ relative.
            assert!(
                (p[i] - want).abs() <= 1e-6 * want.abs(),
                "{name} at t = {}: plotted {} vs estimate {want}",
                t[i],
                p[i]
            );
            match (s[i], e.std[name]) {
                (Some(a), Some(b)) => assert!((a - b).abs() <= 1e-6 * b.abs(), "std {a} vs {b}"),
                (None, None) => {}
                (a, b) => panic!("{name} std at t = {}: plotted {a:?} vs {b:?}", t[i]),
            }
        }
    }
    assert_eq!(done["canvases"], 5, "two parameters, two outputs, adequacy");
    assert!(
        !done["events"].as_array().unwrap().is_empty(),
        "fault events listed"
    );
    for f in ["fleet-healthy.png", "fleet.png", "stream.png"] {
        assert!(shots.join(f).exists(), "screenshot {f}");
    }
    eprintln!("screenshots in {}", shots.display());
    let _ = sim.0.wait();
    drop(dashboard);
    drop(daemon);
}

/// Bad flags are usage errors (exit code 2) that name the flag or the file, before any Zenoh
/// session or listener starts.
#[test]
fn bad_flags_are_usage_errors_naming_the_flag() {
    for (args, want) in [
        (["--prefix", "kfml/*"], "--prefix"),
        (["--history-s", "0"], "--history-s"),
        (["--stale-s", "nan"], "--stale-s"),
        (["--push-ms", "0"], "--push-ms"),
        (["--model", "no/such/model.json"], "no/such/model.json"),
    ] {
        let out = Command::new(kfml_bin())
            .arg("dashboard")
            .args(args)
            .output()
            .expect("run kfml dashboard");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
    }
}
