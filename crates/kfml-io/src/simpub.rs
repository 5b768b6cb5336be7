//! Publishing simulated streams over Zenoh (SPEC §4): what `sim-publisher` and `kfml demo` share.
//!
//! At each sample k, for every stream: the input `{"t", "u"}` on `<prefix>/<stream>/input`, then
//! the measurement `{"t", "y"}` on `…/measurement`, then the truth `{"t", "x", "parameters"}` on
//! `…/truth`, all JSON with `CongestionControl::Block` (never dropped by the sender).
//!
//! Pacing: sample k goes out at (t_k − t_0)/speed after the first one (`speed` × real time), or
//! as fast as possible with speed 0. With `in_flight = K` the publisher also never runs more
//! than K measurements ahead of the daemon's estimates (it subscribes to `…/estimate` and waits
//! for an estimate at t_{k−K} before publishing sample k): "as fast as the daemon keeps up"
//! (SPEC §5), and with K = 1 every window gets its fit.
//!
//! Before the first sample it waits until a subscriber matches its input and measurement
//! publishers, so nothing is lost while the daemon's subscriptions propagate.

use kfml_core::keys::Keys;
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indexmap::IndexMap;
use tokio::sync::Notify;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh_ext::{AdvancedPublisher, AdvancedPublisherBuilderExt, CacheConfig, MissDetectionConfig};

use kfml_core::data::DataSet;
use kfml_core::discretize::dt_key;
use kfml_core::model::Model;
use kfml_core::sim::{simulate, Scenario};
use kfml_core::wire::{InputSample, MeasurementSample, Truth};

/// One simulated stream: its id and its data (with truth).
#[derive(Debug, Clone)]
pub struct SimStream {
    /// Stream id (one key chunk).
    pub name: String,
    /// The simulated samples.
    pub data: DataSet,
    /// The seed it was simulated with.
    pub seed: u64,
}

/// Simulates `count` streams of `scenario`: one named `base` with `seed` if `count` is 1,
/// else `base-0 … base-{count−1}` with seeds `seed + i`.
pub fn simulate_streams(
    model: &Model,
    scenario: &Scenario,
    base: &str,
    seed: u64,
    count: usize,
) -> Result<Vec<SimStream>> {
    if count == 0 {
        bail!("--streams must be at least 1");
    }
    (0..count)
        .map(|i| {
            let name = if count == 1 {
                base.to_string()
            } else {
                format!("{base}-{i}")
            };
            let seed = seed.wrapping_add(i as u64);
            let data = simulate(model, scenario, seed)
                .with_context(|| format!("simulating stream {name} (seed {seed})"))?;
            Ok(SimStream { name, data, seed })
        })
        .collect()
}

/// Default [`PublishOptions::cache`]: 20 s at 10 Hz, more than a window, its lead-in and a
/// takeover.
pub const DEFAULT_CACHE: usize = 200;

/// How often a cached publisher's heartbeat lets subscribers detect a missed last sample.
const HEARTBEAT: Duration = Duration::from_millis(500);

/// How to publish.
#[derive(Debug, Clone)]
pub struct PublishOptions {
    /// Key prefix.
    pub prefix: String,
    /// Multiple of real time; 0 = as fast as possible.
    pub speed: f64,
    /// At most this many measurements ahead of the daemon's estimates (None: no limit).
    pub in_flight: Option<usize>,
    /// How long to wait for a subscriber before the first sample (zero: do not wait).
    pub match_timeout: Duration,
    /// With `in_flight`: how long to wait for an estimate before giving up.
    pub estimate_timeout: Duration,
    /// Whether to publish the truth.
    pub truth: bool,
    /// Samples kept per input and measurement key in the zenoh-ext AdvancedPublisher cache,
    /// with sample-miss detection (0: neither). A daemon that takes a stream over, or restarts,
    /// rebuilds the stream's window from it.
    pub cache: usize,
    /// Spread the streams evenly over one sample period (stream i of K at i/K of it) instead
    /// of publishing them all at once: a fleet's robots are not in phase. Paced runs only.
    pub stagger: bool,
}

impl Default for PublishOptions {
    fn default() -> Self {
        PublishOptions {
            prefix: kfml_core::keys::DEFAULT_PREFIX.to_string(),
            speed: 1.0,
            in_flight: None,
            match_timeout: Duration::from_secs(10),
            estimate_timeout: Duration::from_secs(10),
            truth: true,
            cache: DEFAULT_CACHE,
            stagger: false,
        }
    }
}

/// What was published.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PublishReport {
    /// Samples published per stream (the same for all).
    pub samples: usize,
    /// Whether the run was stopped before the end.
    pub interrupted: bool,
    /// Wall time from the first sample to the last.
    pub elapsed: Duration,
}

struct StreamPublishers {
    input: Option<Publisher<'static>>,
    measurement: Publisher<'static>,
    truth: Option<Publisher<'static>>,
}

/// The publishers of the samples: zenoh-ext AdvancedPublishers, with a cache of `cache`
/// samples and sample-miss detection when `cache` > 0.
type Publisher<'a> = AdvancedPublisher<'a>;

async fn declare(
    session: &zenoh::Session,
    key: String,
    cache: usize,
) -> Result<Publisher<'static>> {
    let b = session
        .declare_publisher(key.clone())
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block);
    let b = if cache > 0 {
        b.cache(CacheConfig::default().max_samples(cache))
            .sample_miss_detection(MissDetectionConfig::default().heartbeat(HEARTBEAT))
    } else {
        b.advanced()
    };
    b.await
        .map_err(anyhow::Error::from_boxed)
        .with_context(|| format!("cannot declare a publisher on {key}"))
}

async fn put(p: &Publisher<'static>, json: String) -> Result<()> {
    p.put(json)
        .await
        .map_err(anyhow::Error::from_boxed)
        .with_context(|| format!("publishing on {}", p.key_expr()))
}

/// Waits until every publisher has a matching subscriber.
async fn wait_for_subscribers(pubs: &[&Publisher<'static>], timeout: Duration) -> Result<()> {
    let start = Instant::now();
    for p in pubs {
        loop {
            let matching = p
                .matching_status()
                .await
                .map_err(anyhow::Error::from_boxed)?
                .matching();
            if matching {
                break;
            }
            if start.elapsed() >= timeout {
                bail!(
                    "no subscriber on {} after {:.1} s: is `kfml serve` running with the same \
                     --prefix, and reachable (check -e/-l and the mode)?",
                    p.key_expr(),
                    timeout.as_secs_f64()
                );
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
    Ok(())
}

/// The latest estimate time seen per stream (for `in_flight`).
struct Progress {
    latest: Mutex<Vec<Option<f64>>>,
    changed: Notify,
}

#[derive(serde::Deserialize)]
struct EstimateTime {
    t: f64,
}

/// Publishes `streams` (all simulated from one model) through `session`; `progress(k, total)`
/// after each sample; stops early when `shutdown` resolves.
pub async fn publish(
    session: &zenoh::Session,
    model: &Model,
    streams: &[SimStream],
    opts: &PublishOptions,
    progress: &mut (dyn FnMut(usize, usize) + Send),
    shutdown: impl Future<Output = ()>,
) -> Result<PublishReport> {
    if !(opts.speed.is_finite() && opts.speed >= 0.0) {
        bail!("--speed {}: must be a number ≥ 0", opts.speed);
    }
    if opts.in_flight == Some(0) {
        bail!("--in-flight must be at least 1");
    }
    let (m, r, n, k) = (model.m(), model.r(), model.n(), model.n_params());
    let names: Vec<String> = model
        .parameter_names()
        .iter()
        .map(|s| s.to_string())
        .collect();
    let total = streams.iter().map(|s| s.data.len()).min().unwrap_or(0);
    let prefix = &opts.prefix;

    let mut pubs = Vec::with_capacity(streams.len());
    for s in streams {
        let key = |what: &str| Keys::new(prefix).stream(&s.name, what);
        pubs.push(StreamPublishers {
            input: if m > 0 {
                Some(declare(session, key("input"), opts.cache).await?)
            } else {
                None
            },
            measurement: declare(session, key("measurement"), opts.cache).await?,
            truth: if opts.truth && s.data.x.is_some() && s.data.p.is_some() {
                Some(declare(session, key("truth"), 0).await?)
            } else {
                None
            },
        });
    }

    let progress_state = Arc::new(Progress {
        latest: Mutex::new(vec![None; streams.len()]),
        changed: Notify::new(),
    });
    let mut _estimate_subs = Vec::new();
    if opts.in_flight.is_some() {
        for (i, s) in streams.iter().enumerate() {
            let key = Keys::new(prefix).estimate(&s.name);
            let state = progress_state.clone();
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let Ok(e) =
                        serde_json::from_slice::<EstimateTime>(&sample.payload().to_bytes())
                    else {
                        return;
                    };
                    let mut latest = state.latest.lock().unwrap_or_else(|p| p.into_inner());
                    if latest[i].is_none_or(|l| e.t > l) {
                        latest[i] = Some(e.t);
                    }
                    drop(latest);
                    state.changed.notify_waiters();
                })
                .await
                .map_err(anyhow::Error::from_boxed)
                .with_context(|| format!("cannot subscribe to {key}"))?;
            _estimate_subs.push(sub);
        }
    }

    if !opts.match_timeout.is_zero() {
        let all: Vec<&Publisher<'static>> = pubs
            .iter()
            .flat_map(|p| p.input.iter().chain(std::iter::once(&p.measurement)))
            .collect();
        wait_for_subscribers(&all, opts.match_timeout).await?;
    }

    tokio::pin!(shutdown);
    let start = tokio::time::Instant::now();
    let t0 = streams
        .iter()
        .filter_map(|s| s.data.t.first().copied())
        .fold(f64::INFINITY, f64::min);
    let mut report = PublishReport::default();
    // With `stagger`: stream i's samples go out i/K of a sample period after the tick.
    let period = streams
        .first()
        .filter(|s| s.data.t.len() > 1)
        .map(|s| (s.data.t[1] - s.data.t[0]) / opts.speed)
        .filter(|p| p.is_finite() && *p > 0.0 && opts.in_flight.is_none() && opts.stagger);
    for j in 0..total {
        // Pacing: the earliest t_j over the streams.
        if opts.speed > 0.0 {
            let tj = streams
                .iter()
                .map(|s| s.data.t[j])
                .fold(f64::INFINITY, f64::min);
            let at = start + Duration::from_secs_f64(((tj - t0) / opts.speed).max(0.0));
            tokio::select! {
                _ = &mut shutdown => { report.interrupted = true; break; }
                _ = tokio::time::sleep_until(at) => {}
            }
        }
        if let Some(window) = opts.in_flight {
            if j >= window {
                let need: Vec<f64> = streams.iter().map(|s| s.data.t[j - window]).collect();
                let ids: Vec<&str> = streams.iter().map(|s| s.name.as_str()).collect();
                let waited =
                    wait_for_estimates(&progress_state, &ids, &need, opts.estimate_timeout);
                tokio::select! {
                    _ = &mut shutdown => { report.interrupted = true; break; }
                    res = waited => res.with_context(|| {
                        format!(
                            "waiting for the daemon's estimates on {prefix}/<stream>/estimate \
                             (--in-flight {window})"
                        )
                    })?,
                }
            }
        } else {
            // Let a shutdown through between samples even at full speed.
            let interrupted = tokio::select! {
                biased;
                _ = &mut shutdown => true,
                _ = std::future::ready(()) => false,
            };
            if interrupted {
                report.interrupted = true;
                break;
            }
        }
        let tick = tokio::time::Instant::now();
        for (i, (s, p)) in streams.iter().zip(&pubs).enumerate() {
            if let Some(period) = period {
                let offset = period * i as f64 / streams.len() as f64;
                tokio::time::sleep_until(tick + Duration::from_secs_f64(offset)).await;
            }
            let d = &s.data;
            let t = d.t[j];
            if let Some(ip) = &p.input {
                let u = d.u[j * m..(j + 1) * m].to_vec();
                put(ip, serde_json::to_string(&InputSample { t, u })?).await?;
            }
            let y = d.y[j * r..(j + 1) * r].to_vec();
            let meas = MeasurementSample { t, y, u: None };
            put(&p.measurement, serde_json::to_string(&meas)?).await?;
            if let (Some(tp), Some(x), Some(pv)) = (&p.truth, &d.x, &d.p) {
                let truth = Truth {
                    t,
                    x: x[j * n..(j + 1) * n].to_vec(),
                    parameters: names
                        .iter()
                        .cloned()
                        .zip(pv[j * k..(j + 1) * k].iter().copied())
                        .collect::<IndexMap<_, _>>(),
                };
                put(tp, serde_json::to_string(&truth)?).await?;
            }
        }
        report.samples = j + 1;
        progress(j + 1, total);
    }
    report.elapsed = start.elapsed();
    Ok(report)
}

/// Waits until every stream i has an estimate at or after `need[i]`.
async fn wait_for_estimates(
    state: &Progress,
    ids: &[&str],
    need: &[f64],
    timeout: Duration,
) -> Result<()> {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let notified = state.changed.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        let missing = {
            let latest = state.latest.lock().unwrap_or_else(|p| p.into_inner());
            latest
                .iter()
                .zip(need)
                .position(|(l, &t)| l.is_none_or(|l| dt_key(t - l) > 0))
        };
        let Some(i) = missing else {
            return Ok(());
        };
        if tokio::time::timeout_at(deadline, notified).await.is_err() {
            bail!(
                "no estimate for t = {} of stream {} within {:.1} s (is the daemon running, \
                 and did it accept the samples? query <prefix>/{}/status)",
                need[i],
                ids[i],
                timeout.as_secs_f64(),
                ids[i]
            );
        }
    }
}
