//! Access control: `kfml serve --zenoh-config FILE` with Zenoh user/password authentication
//! (`transport/auth/usrpwd`, a credentials file the test writes). A session without
//! credentials, or with a wrong password, cannot connect, publish or subscribe; one with
//! credentials works.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::common::*;
use kfml_io::zenoh_args::{Mode, ZenohArgs};

/// A fresh directory under the system's temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let dir = std::env::temp_dir().join(format!("kfml-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The daemon's Zenoh config: listen on `port`, accept the users of `dictionary`.
fn daemon_zenoh_config(port: u16, dictionary: &std::path::Path) -> String {
    format!(
        r#"{{
  mode: "peer",
  listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    auth: {{
      usrpwd: {{
        user: "kfml-daemon",
        password: "daemon-secret",
        dictionary_file: {dict},
      }},
    }},
  }},
}}
"#,
        dict = serde_json::to_string(&dictionary.display().to_string()).unwrap()
    )
}

/// A session of `mode` to 127.0.0.1:`port`, with `credentials` (user, password) if given.
async fn open(
    mode: Mode,
    port: u16,
    credentials: Option<(&str, &str)>,
) -> zenoh::Result<zenoh::Session> {
    let mut args = ZenohArgs::loopback(None, Some(port));
    args.mode = Some(mode);
    if let Some((user, password)) = credentials {
        let value = serde_json::json!({"user": user, "password": password});
        args.cfg = vec![format!("transport/auth/usrpwd:{value}")];
    }
    zenoh::open(args.to_config().unwrap()).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_sessions_with_credentials_get_in() {
    let dir = TempDir::new("auth");
    let dictionary = dir.0.join("credentials.txt");
    std::fs::write(&dictionary, "robot-1:pw-robot-1\nobserver:pw-observer\n").unwrap();
    let port = free_port();
    let zconf = dir.0.join("zenoh.json5");
    std::fs::write(&zconf, daemon_zenoh_config(port, &dictionary)).unwrap();
    let _daemon = DaemonProc::spawn_with(port, &["--zenoh-config", zconf.to_str().unwrap()]);

    // With credentials: it works (client mode fails at open otherwise, so this also waits
    // for the daemon to listen).
    let observer = loop {
        match open(Mode::Client, port, Some(("observer", "pw-observer"))).await {
            Ok(s) => break s,
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    };
    wait_ready(&observer, Duration::from_secs(10)).await;
    let (_osub, seen) = collect(&observer, "kfml/*/estimate").await;

    // Without credentials, or with a wrong password, a client cannot open a session at all.
    let refused = open(Mode::Client, port, None).await;
    assert!(refused.is_err(), "a client without credentials connected");
    let wrong = open(Mode::Client, port, Some(("robot-1", "guess"))).await;
    assert!(wrong.is_err(), "a client with a wrong password connected");
    let unknown = open(Mode::Client, port, Some(("mallory", "pw-robot-1"))).await;
    assert!(unknown.is_err(), "an unknown user connected");

    // A peer without credentials opens (peers retry in the background) but gets no link:
    // what it publishes never arrives, it receives nothing and no query is answered.
    let intruder = open(Mode::Peer, port, None).await.expect("a peer opens");
    let leaked: Arc<Mutex<Vec<String>>> = Arc::default();
    let sink = leaked.clone();
    // (Not kfml/**: that would also match its own puts, delivered within the session.)
    let mut _isubs = vec![];
    for key in ["kfml/*/estimate", "kfml/robot-1/**"] {
        let sink = sink.clone();
        let sub = intruder
            .declare_subscriber(key)
            .callback(move |s| sink.lock().unwrap().push(s.key_expr().to_string()))
            .await
            .unwrap();
        _isubs.push(sub);
    }
    for k in 0..20 {
        let p = measurement_with_u(0.1 * k as f64, &[0.01, 0.0], &[0.1]);
        intruder
            .put("kfml/intruder/measurement", p)
            .await
            .expect("a put without a link is not an error");
    }

    // An authenticated robot publishes 40 measurements; the observer sees their estimates.
    let robot = open(Mode::Client, port, Some(("robot-1", "pw-robot-1")))
        .await
        .expect("the robot's credentials are accepted");
    for k in 0..40 {
        let p = measurement_with_u(0.1 * k as f64, &[0.01, 0.0], &[0.1]);
        robot.put("kfml/robot-1/measurement", p).await.unwrap();
    }
    wait_count(&seen, 40, Duration::from_secs(10)).await;
    assert_contiguous(&seen.lock().unwrap(), 40);
    let st = status(&robot, "robot-1").await;
    assert_eq!(st.counts.accepted, 40);

    let intruder_status = get(&intruder, "kfml/*/status").await;
    assert!(get(&intruder, "kfml/status").await.is_empty());
    assert!(
        intruder_status.is_empty(),
        "the intruder got answers: {intruder_status:?}"
    );
    let d = daemon_status(&observer).await;
    assert_eq!(
        d.daemon.streams, 1,
        "only robot-1 reached the daemon: {d:?}"
    );
    assert_eq!(d.totals.accepted + d.daemon.refused_samples, 40);
    assert!(
        leaked.lock().unwrap().is_empty(),
        "the intruder received {:?}",
        leaked.lock().unwrap()
    );
    eprintln!(
        "usrpwd: 3 clients refused at open (no credentials, wrong password, unknown user); \
         an unauthenticated peer published 20, received 0, got 0 replies; the robot's 40 \
         measurements all estimated"
    );
    for s in [observer, robot, intruder] {
        s.close().await.unwrap();
    }
}
