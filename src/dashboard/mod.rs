//! `kfml dashboard`: the fleet live in a browser. A Zenoh client of the daemon's keys
//! (the daemons' digests `<prefix>/@digest/*`, or with `--source estimates` every
//! `<prefix>/*/estimate`; `…/fault`, `…/baseline`; with `--model` also the viewed streams' or
//! every stream's `…/measurement`, and `…/input` where D is not zero, for the outputs) and an
//! HTTP server (axum) of one page, its script and style (embedded in the binary, no build step)
//! and a small JSON API.
//!
//! The Zenoh callbacks parse each payload and update the [`state::Fleet`] under one mutex
//! (nothing slow runs under it: the handlers copy what they send out and serialise it after).
//! The pages never see every estimate: each push channel (a Server-Sent Events stream per page)
//! wakes every `--push-ms` (and at once when a stream's fault state changes) and sends what
//! changed since its last message — the fleet view the changed rows (at most one per stream per
//! push, so 1000 streams at 10 Hz reach the page as four batches a second), the stream view the
//! new points of its stream.
//!
//! HTTP API (JSON, read only):
//! - `GET /api/fleet`: every stream's row;
//! - `GET /api/fleet/events`: SSE, `{"now", "stale_s", "full", "rows"}` — all rows first, then the
//!   changed ones;
//! - `GET /api/stream/{id}`: the stream's history, fault events and references;
//! - `GET /api/stream/{id}/events`: SSE, the history first (`"full": true`), then what is new.

pub mod state;

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use futures_util::Stream;
use serde::Serialize;
use tokio::sync::watch;

use kfml_core::keys::{validate_prefix, Keys, DEFAULT_PREFIX};
use kfml_core::model::Model;
use kfml_core::wire::{Digest, FaultEvent, InputSample, MeasurementSample};
use kfml_io::zenoh_args::ZenohArgs;

use state::{wall_ms, BaselineView, Cursor, Fleet, Row, StatusView};

const INDEX_HTML: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const STYLE_CSS: &str = include_str!("assets/style.css");

/// The flags of `kfml dashboard`.
#[derive(Debug, Clone, clap::Args)]
pub struct DashboardArgs {
    /// Key prefix of the daemon.
    #[arg(long, default_value = DEFAULT_PREFIX)]
    pub prefix: String,
    /// Address to serve HTTP on (port 0: any free port, printed at start).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    pub http: SocketAddr,
    /// The daemon's model file: the stream view then also plots the measured outputs against
    /// C x̂ + D u (from `…/measurement` and `…/input`).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Whose measurements (and inputs) the dashboard receives, with --model: `viewed` — a
    /// stream's from the moment its view is first opened until `--history-s` after it closed —
    /// or `all` (every stream's outputs in the history, twice the traffic of the estimates).
    #[arg(long, value_enum, default_value = "viewed")]
    pub outputs: Outputs,
    /// Where the estimates come from: `digest` — each daemon's digest on `<prefix>/@digest/*`
    /// (every estimate, a few messages a second per daemon) — or `estimates`, every
    /// `<prefix>/*/estimate` (for daemons run with `digest_ms: 0`; one message per estimate).
    #[arg(long, value_enum, default_value = "digest")]
    pub source: Source,
    /// Seconds of history kept per stream (the last 600 points at full rate, older ones one per
    /// second).
    #[arg(long, value_name = "S", default_value_t = 300.0)]
    pub history_s: f64,
    /// Interval between two pushes to a page, ms (the updates of a stream are coalesced).
    #[arg(long, value_name = "MS", default_value_t = 250)]
    pub push_ms: u64,
    /// A stream without an estimate for this long is shown stale, seconds.
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    pub stale_s: f64,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub zenoh: ZenohArgs,
}

/// Whose measurements the dashboard subscribes to (`--outputs`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Outputs {
    /// The streams whose view is open (or was, within the history span).
    Viewed,
    /// Every stream.
    All,
}

/// Where the dashboard takes the estimates from (`--source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Source {
    /// The daemons' digests, `<prefix>/@digest/*`.
    Digest,
    /// Every estimate, `<prefix>/*/estimate`.
    Estimates,
}

/// The dashboard's resolved settings.
#[derive(Debug)]
pub struct DashboardOptions {
    /// Key prefix.
    pub prefix: String,
    /// HTTP address.
    pub http: SocketAddr,
    /// The model (for C x̂ + D u).
    pub model: Option<Arc<Model>>,
    /// Whose measurements to receive.
    pub outputs: Outputs,
    /// Where the estimates come from.
    pub source: Source,
    /// History per stream, seconds.
    pub history_s: f64,
    /// Push interval.
    pub push: Duration,
    /// Staleness threshold, seconds.
    pub stale_s: f64,
    /// The Zenoh session's config.
    pub zenoh: zenoh::Config,
}

impl DashboardArgs {
    /// Checks the flags and loads the model (usage errors name the flag or file).
    pub fn options(&self) -> Result<DashboardOptions> {
        validate_prefix(&self.prefix).map_err(|r| anyhow::anyhow!("--prefix: {r}"))?;
        if !(self.history_s.is_finite() && self.history_s > 0.0) {
            bail!("--history-s: {} must be a positive number", self.history_s);
        }
        if !(self.stale_s.is_finite() && self.stale_s > 0.0) {
            bail!("--stale-s: {} must be a positive number", self.stale_s);
        }
        if self.push_ms == 0 {
            bail!("--push-ms: must be at least 1");
        }
        let model = match &self.model {
            Some(p) => Some(kfml_io::files::load_model(p)?),
            None => None,
        };
        Ok(DashboardOptions {
            prefix: self.prefix.clone(),
            http: self.http,
            model,
            outputs: self.outputs,
            source: self.source,
            history_s: self.history_s,
            push: Duration::from_millis(self.push_ms),
            stale_s: self.stale_s,
            zenoh: self.zenoh.to_config().context("Zenoh settings")?,
        })
    }
}

impl DashboardOptions {
    /// Settings for a dashboard of the daemon on `zenoh` (the demo's).
    pub fn new(zenoh: zenoh::Config, http: SocketAddr, model: Option<Arc<Model>>) -> Self {
        DashboardOptions {
            prefix: DEFAULT_PREFIX.into(),
            http,
            model,
            outputs: Outputs::All,
            source: Source::Digest,
            history_s: 300.0,
            push: Duration::from_millis(250),
            stale_s: 5.0,
            zenoh,
        }
    }
}

/// What the HTTP handlers share.
#[derive(Clone)]
struct App {
    fleet: Arc<Mutex<Fleet>>,
    /// Woken when a stream's fault state changes.
    fault_changed: Arc<tokio::sync::Notify>,
    viewed: Option<Arc<Viewed>>,
    push: Duration,
    stale_s: f64,
    stop: watch::Receiver<bool>,
}

/// A running dashboard: its Zenoh session, subscribers and HTTP server.
pub struct Dashboard {
    addr: SocketAddr,
    session: zenoh::Session,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    server: tokio::task::JoinHandle<std::io::Result<()>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    stop: watch::Sender<bool>,
}

fn subscribe<T: serde::de::DeserializeOwned + Send + 'static>(
    session: &zenoh::Session,
    key: String,
    fleet: &Arc<Mutex<Fleet>>,
    take: impl Fn(&mut Fleet, &str, T) + Send + Sync + 'static,
) -> impl Future<Output = Result<zenoh::pubsub::Subscriber<()>>> {
    let fleet = fleet.clone();
    let session = session.clone();
    async move {
        session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                // A payload that is not what the key promises is not the dashboard's to judge
                // (the daemon counts bad samples): it is skipped.
                if let Ok(v) = serde_json::from_slice::<T>(&bytes) {
                    let key = sample.key_expr().as_str();
                    take(&mut fleet.lock().expect("fleet lock"), key, v);
                }
            })
            .await
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("cannot subscribe to {key}"))
    }
}

impl Dashboard {
    /// Opens the Zenoh session, subscribes, binds the HTTP address and starts serving.
    pub async fn start(opts: DashboardOptions) -> Result<Dashboard> {
        let keys = Keys::new(opts.prefix.as_str());
        let fleet = Arc::new(Mutex::new(Fleet::new(opts.model.clone(), opts.history_s)));
        let listener = tokio::net::TcpListener::bind(opts.http)
            .await
            .with_context(|| format!("--http {}: cannot listen", opts.http))?;
        let addr = listener.local_addr()?;
        let session = zenoh::open(opts.zenoh)
            .await
            .map_err(anyhow::Error::from_boxed)
            .context("cannot open the Zenoh session")?;

        let fleet_e = fleet.clone();
        let fault_changed = Arc::new(tokio::sync::Notify::new());
        let notify = fault_changed.clone();
        let estimates = match opts.source {
            Source::Estimates => session
                .declare_subscriber(keys.all("estimate"))
                .callback(move |sample| {
                    if let Some(e) = state::parse_estimate(&sample.payload().to_bytes()) {
                        let changed = fleet_e.lock().expect("fleet lock").estimate(e, wall_ms());
                        if changed {
                            fault_changed.notify_waiters();
                        }
                    }
                })
                .await
                .map_err(anyhow::Error::from_boxed)
                .context("cannot subscribe to the estimates")?,
            Source::Digest => session
                .declare_subscriber(keys.digests())
                .callback(move |sample| {
                    // Parsed before the lock is taken: the page's handlers wait on it.
                    let d = serde_json::from_slice::<Digest>(&sample.payload().to_bytes());
                    if let Ok(d) = d {
                        let changed = fleet_e.lock().expect("fleet lock").digest(&d, wall_ms());
                        if changed {
                            fault_changed.notify_waiters();
                        }
                    }
                })
                .await
                .map_err(anyhow::Error::from_boxed)
                .context("cannot subscribe to the digests")?,
        };
        let needs_input = fleet.lock().expect("fleet lock").needs_input();
        let mut subscribers = vec![
            estimates,
            subscribe(
                &session,
                keys.all("fault"),
                &fleet,
                |f, _, e: FaultEvent| f.fault(e, wall_ms()),
            )
            .await?,
            subscribe(
                &session,
                keys.all("baseline"),
                &fleet,
                |f, _, b: BaselineView| f.baseline(b),
            )
            .await?,
        ];
        let all = opts.model.is_some() && opts.outputs == Outputs::All;
        if all {
            let k = keys.clone();
            subscribers.push(
                subscribe(
                    &session,
                    keys.all("measurement"),
                    &fleet,
                    move |f, key, m: MeasurementSample| {
                        if let Some(id) = k.stream_of(key, "measurement") {
                            f.measurement(id, m)
                        }
                    },
                )
                .await?,
            );
        }
        if all && needs_input {
            let k = keys.clone();
            subscribers.push(
                subscribe(
                    &session,
                    keys.all("input"),
                    &fleet,
                    move |f, key, i: InputSample| {
                        if let Some(id) = k.stream_of(key, "input") {
                            f.input(id, i)
                        }
                    },
                )
                .await?,
            );
        }

        let (stop, stop_rx) = watch::channel(false);
        let mut tasks = vec![];
        // A dashboard started after the daemon shows every stream at once: the last estimate of
        // each from its status, and the baselines already learnt.
        tasks.push(tokio::spawn(catch_up(
            session.clone(),
            keys.clone(),
            fleet.clone(),
        )));
        let rates = fleet.clone();
        let mut rate_stop = stop_rx.clone();
        tasks.push(tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tokio::select! {
                    _ = tick.tick() => rates.lock().expect("fleet lock").update_rates(),
                    _ = rate_stop.changed() => return,
                }
            }
        }));

        let viewed = (opts.model.is_some() && opts.outputs == Outputs::Viewed).then(|| {
            Arc::new(Viewed {
                session: session.clone(),
                keys: keys.clone(),
                fleet: fleet.clone(),
                needs_input,
                streams: Mutex::new(HashMap::new()),
                linger: Duration::from_secs_f64(opts.history_s),
            })
        });
        if let Some(v) = viewed.clone() {
            let mut sweep_stop = stop_rx.clone();
            tasks.push(tokio::spawn(async move {
                let mut tick = tokio::time::interval(Duration::from_secs(5));
                loop {
                    tokio::select! {
                        _ = tick.tick() => v.sweep(),
                        _ = sweep_stop.changed() => return,
                    }
                }
            }));
        }
        let app = App {
            fleet,
            fault_changed: notify,
            viewed,
            push: opts.push,
            stale_s: opts.stale_s,
            stop: stop_rx.clone(),
        };
        let router = Router::new()
            .route(
                "/",
                get(|| async { asset("text/html; charset=utf-8", INDEX_HTML) }),
            )
            .route(
                "/app.js",
                get(|| async { asset("text/javascript; charset=utf-8", APP_JS) }),
            )
            .route(
                "/style.css",
                get(|| async { asset("text/css; charset=utf-8", STYLE_CSS) }),
            )
            .route("/api/fleet", get(fleet_rows))
            .route("/api/fleet/events", get(fleet_events))
            .route("/api/stream/{id}", get(stream_history))
            .route("/api/stream/{id}/events", get(stream_events))
            .with_state(app);
        let mut server_stop = stop_rx;
        let server = tokio::spawn(async move {
            axum::serve(listener, router)
                .with_graceful_shutdown(async move {
                    let _ = server_stop.wait_for(|s| *s).await;
                })
                .await
        });
        Ok(Dashboard {
            addr,
            session,
            subscribers,
            server,
            tasks,
            stop,
        })
    }

    /// The address the HTTP server listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops serving (the push channels end), undeclares and closes the session.
    pub async fn stop(self) -> Result<()> {
        let _ = self.stop.send(true);
        match tokio::time::timeout(Duration::from_secs(2), self.server).await {
            Ok(Ok(r)) => r.context("the HTTP server failed")?,
            Ok(Err(e)) => bail!("the HTTP server task failed: {e}"),
            Err(_) => tracing::warn!("the HTTP server did not stop within 2 s"),
        }
        for t in self.tasks {
            t.abort();
        }
        drop(self.subscribers);
        self.session
            .close()
            .await
            .map_err(anyhow::Error::from_boxed)
            .context("closing the Zenoh session")?;
        Ok(())
    }
}

/// Runs the dashboard until `shutdown` completes.
pub async fn run(opts: DashboardOptions, shutdown: impl Future<Output = ()>) -> Result<()> {
    let prefix = opts.prefix.clone();
    let dashboard = Dashboard::start(opts).await?;
    println!(
        "kfml dashboard: http://{}/ (streams under {prefix}/*)",
        dashboard.addr()
    );
    tracing::info!(addr = %dashboard.addr(), "dashboard serving");
    shutdown.await;
    dashboard.stop().await
}

/// Asks the daemon for every stream's status and baseline, once.
async fn catch_up(session: zenoh::Session, keys: Keys, fleet: Arc<Mutex<Fleet>>) {
    for what in ["status", "baseline"] {
        let key = keys.all(what);
        let Ok(replies) = session
            .get(&key)
            .with(kfml_io::replies())
            .timeout(Duration::from_secs(3))
            .await
        else {
            continue;
        };
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else {
                continue;
            };
            let bytes = sample.payload().to_bytes();
            let mut f = fleet.lock().expect("fleet lock");
            if what == "status" {
                if let Ok(StatusView {
                    last_estimate: Some(e),
                }) = serde_json::from_slice(&bytes)
                {
                    f.estimate(e, wall_ms());
                }
            } else if let Ok(b) = serde_json::from_slice::<BaselineView>(&bytes) {
                f.baseline(b);
            }
        }
    }
}

/// The per-stream subscriptions to the measurements (and inputs) of the viewed streams.
struct Viewed {
    session: zenoh::Session,
    keys: Keys,
    fleet: Arc<Mutex<Fleet>>,
    needs_input: bool,
    streams: Mutex<HashMap<String, ViewedStream>>,
    /// How long a stream's subscriptions outlive its last view.
    linger: Duration,
}

/// A viewed stream's subscriptions and its open views.
struct ViewedStream {
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    views: usize,
    idle_since: Option<Instant>,
}

/// An open view of a stream: counted while it lives.
struct ViewGuard {
    viewed: Arc<Viewed>,
    id: String,
}

impl Drop for ViewGuard {
    fn drop(&mut self) {
        let mut m = self.viewed.streams.lock().expect("viewed lock");
        if let Some(v) = m.get_mut(&self.id) {
            v.views -= 1;
            if v.views == 0 {
                v.idle_since = Some(Instant::now());
            }
        }
    }
}

impl Viewed {
    /// Counts a view of `id`, subscribing to its measurements on its first; None for an id that
    /// is no key chunk.
    async fn open(self: &Arc<Self>, id: &str) -> Option<ViewGuard> {
        kfml_core::keys::validate_chunk(id).ok()?;
        let known = {
            let mut m = self.streams.lock().expect("viewed lock");
            m.get_mut(id).map(|v| {
                v.views += 1;
                v.idle_since = None;
            })
        };
        if known.is_none() {
            let mut subs = vec![];
            let owned = id.to_string();
            let sub = subscribe(
                &self.session,
                self.keys.measurement(id),
                &self.fleet,
                move |f, _, m: MeasurementSample| f.measurement(&owned, m),
            )
            .await;
            subs.extend(sub.map_err(|e| tracing::warn!("{e:#}")).ok());
            if self.needs_input {
                let owned = id.to_string();
                let sub = subscribe(
                    &self.session,
                    self.keys.input(id),
                    &self.fleet,
                    move |f, _, i: InputSample| f.input(&owned, i),
                )
                .await;
                subs.extend(sub.map_err(|e| tracing::warn!("{e:#}")).ok());
            }
            let mut m = self.streams.lock().expect("viewed lock");
            // Another view may have subscribed meanwhile: then these subscriptions go.
            let v = m.entry(id.to_string()).or_insert(ViewedStream {
                _subscribers: subs,
                views: 0,
                idle_since: None,
            });
            v.views += 1;
            v.idle_since = None;
        }
        Some(ViewGuard {
            viewed: self.clone(),
            id: id.to_string(),
        })
    }

    /// Undeclares the subscriptions of streams not viewed for `linger`.
    fn sweep(&self) {
        let mut m = self.streams.lock().expect("viewed lock");
        m.retain(|_, v| v.idle_since.is_none_or(|t| t.elapsed() < self.linger));
    }
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

fn json<T: Serialize>(v: &T) -> Response {
    match serde_json::to_string(v) {
        Ok(text) => ([(header::CONTENT_TYPE, "application/json")], text).into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}

/// The wait after a fault change before its push: the changes of that moment share a batch.
const FAULT_PUSH_GAP: Duration = Duration::from_millis(20);

/// A batch of fleet rows, as pushed to the fleet view.
#[derive(Serialize)]
struct FleetBatch {
    now: f64,
    stale_s: f64,
    full: bool,
    rows: Vec<Row>,
}

async fn fleet_rows(State(app): State<App>) -> Response {
    let (rows, _) = app.fleet.lock().expect("fleet lock").rows_since(0);
    json(&FleetBatch {
        now: wall_ms(),
        stale_s: app.stale_s,
        full: true,
        rows,
    })
}

async fn stream_history(State(app): State<App>, Path(id): Path<String>) -> Response {
    let update = app
        .fleet
        .lock()
        .expect("fleet lock")
        .stream_update(&id, &mut Cursor::default());
    match update {
        Some(u) => json(&u),
        None => (StatusCode::NOT_FOUND, format!("unknown stream {id:?}")).into_response(),
    }
}

/// An SSE stream of what `next` returns, polled every `app.push`; ends when the dashboard
/// stops. `next` returns None when there is nothing new.
fn push_stream<C: Send + 'static>(
    app: App,
    cursor: C,
    next: impl Fn(&App, &mut C) -> Option<String> + Send + 'static,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let mut tick = tokio::time::interval(app.push);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let stream = futures_util::stream::unfold(
        (app, cursor, tick, next),
        |(mut app, mut cursor, mut tick, next)| async move {
            loop {
                if *app.stop.borrow() {
                    return None;
                }
                tokio::select! {
                    _ = tick.tick() => {}
                    // A fault shows at once, not at the next tick; at most one such push per
                    // FAULT_PUSH_GAP, so a fleet faulting at once still gets batches.
                    _ = app.fault_changed.notified() => {
                        tokio::time::sleep(FAULT_PUSH_GAP).await;
                    }
                    _ = app.stop.changed() => return None,
                }
                if let Some(data) = next(&app, &mut cursor) {
                    let event = Event::default().data(data);
                    return Some((Ok(event), (app, cursor, tick, next)));
                }
            }
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::default())
}

async fn fleet_events(State(app): State<App>) -> impl IntoResponse {
    push_stream(app, None::<u64>, |app, since| {
        let (rows, version) = app
            .fleet
            .lock()
            .expect("fleet lock")
            .rows_since(since.unwrap_or(0));
        let full = since.is_none();
        if !full && rows.is_empty() {
            return None;
        }
        *since = Some(version);
        serde_json::to_string(&FleetBatch {
            now: wall_ms(),
            stale_s: app.stale_s,
            full,
            rows,
        })
        .ok()
    })
}

async fn stream_events(State(app): State<App>, Path(id): Path<String>) -> impl IntoResponse {
    // The view's stream's measurements are received while the page is open (the guard, in the
    // push channel's state, lets go when the page does).
    let guard = match &app.viewed {
        Some(v) => v.open(&id).await,
        None => None,
    };
    push_stream(app, (Cursor::default(), guard), move |app, (cursor, _)| {
        let update = app
            .fleet
            .lock()
            .expect("fleet lock")
            .stream_update(&id, cursor);
        update.and_then(|u| serde_json::to_string(&u).ok())
    })
}
