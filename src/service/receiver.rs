//! The receive path, run in Zenoh's receive callback: payload size, parse, check, pair, queue.
//! Everything here is quick; fits run on the pool's threads.

use std::cmp::Reverse;
use std::collections::hash_map::RandomState;
use std::collections::{BinaryHeap, HashMap, HashSet};
use std::hash::BuildHasher;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use tokio::sync::Notify;
use tracing::{debug, info, warn};
use zenoh::sample::Sample;

use crate::config::{validate_chunk, OnTimeReset, ServeConfig};
use kfml_core::baseline::BaselineChoice;
use kfml_core::estimator::Estimator;
use kfml_core::wire::BaselineStatus;
use kfml_core::wire::{Checkpoint, InputSample, MeasurementSample};

use super::baselines::BaselineStore;
use super::declared::Declarer;
use super::fleet::{
    fetch_baseline, fetch_checkpoint, recover, CheckpointStore, Membership, Recovered, Ring,
};
use super::intake::{parse_input, parse_measurement, Reason, Rejection};
use super::pairing::{Pairing, Ready};
use super::pool::FitPool;
use super::registry::Registry;
use super::stream::{lock, Job, StreamShared};
use super::Report;
use crate::ros2::msgs::{from_cdr, JointState};

/// Distinct refused stream ids remembered, as 64-bit hashes (≈ 2.4 MB at most); beyond,
/// `refused_streams` stops growing while `refused_samples` still counts.
pub const MAX_REFUSED_IDS: usize = 200_000;

/// How long a takeover of a stream whose owner vanished (no hand-over) waits, in case the owner
/// comes back: a link that drops and reconnects within it moves no stream.
const LEAVE_GRACE: Duration = Duration::from_millis(300);

/// The wait before taking a stream over again after a cut, unless the other daemon's final
/// checkpoint ends it: the others hand the stream back only once they see this daemon again.
const REJOIN_GRACE: Duration = Duration::from_millis(1500);

/// Samples beyond a span that a joining daemon keeps of each of its future streams before it
/// joins: the old owner's final checkpoint may come a sample or two after the last one kept.
pub const JOIN_MARGIN: usize = 5;

/// Where a joining daemon stands ([`Receiver::join_readiness`]).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub(super) struct JoinReadiness {
    /// The other live daemons.
    pub(super) others: usize,
    /// Streams this daemon will own once it joins, of those it has seen.
    pub(super) streams: usize,
    /// Of those, the ones of which it kept a span and the margin.
    pub(super) ready: usize,
}

/// Minimum interval between two rejection warnings of one stream.
const LOG_INTERVAL: Duration = Duration::from_secs(1);

/// Which subscriber a sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    Input,
    Measurement,
}

/// At most one message per interval, counting what it suppressed.
#[derive(Debug, Default)]
pub(super) struct RateLimit {
    pub(super) last: Option<Instant>,
    pub(super) suppressed: u64,
}

impl RateLimit {
    /// Whether to log now; `Some(n)` with the number of messages suppressed since the last.
    pub(super) fn allow(&mut self, now: Instant) -> Option<u64> {
        if self
            .last
            .is_some_and(|l| now.duration_since(l) < LOG_INTERVAL)
        {
            self.suppressed += 1;
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.suppressed))
    }
}

/// The receiver's view of a stream.
pub(super) struct RecvStream {
    pub(super) shared: Arc<StreamShared>,
    pub(super) pairing: Pairing,
    /// The deadline already in the heap for the pairing's oldest waiting measurement.
    pub(super) armed: Option<Instant>,
    pub(super) log: RateLimit,
    /// When the stream was created or last accepted a sample.
    pub(super) last_active: Instant,
    /// While a takeover fetches the stream's checkpoint and cached samples: the live samples
    /// that arrived meanwhile, fed after the cached ones.
    pub(super) recovering: Option<Vec<Parsed>>,
    /// The stream's ownership epoch here (fleet mode; set by its takeover).
    pub(super) epoch: u64,
}

/// Fetches stream `id`'s learnt baseline from the fleet into `wanted`'s store (the store and
/// the daemon's config, when the stream has a past and this daemon no copy); whether it did.
async fn take_baseline(
    session: &zenoh::Session,
    prefix: &str,
    id: &str,
    timeout: Duration,
    wanted: Option<(Arc<BaselineStore>, Arc<ServeConfig>)>,
) -> bool {
    let Some((baselines, config)) = wanted else {
        return false;
    };
    let (model, window) = (&config.model, config.estimator.window);
    match fetch_baseline(session, prefix, id, timeout, model, window).await {
        Some(b) => {
            baselines.keep(id, Arc::new(b));
            true
        }
        None => false,
    }
}

/// The receiver's part of fleet mode ([`super::fleet`]).
pub(super) struct FleetState {
    /// Who is alive, and so who owns what.
    pub(super) membership: Membership,
    pub(super) session: zenoh::Session,
    /// Where the takeover fetches run (the receive callback must not wait).
    pub(super) runtime: tokio::runtime::Handle,
    /// The latest checkpoint of every stream.
    pub(super) checkpoints: Arc<CheckpointStore>,
    pub(super) recover_timeout: Duration,
    pub(super) checkpoint_every: u64,
    /// Takeover fetches allowed at once.
    pub(super) fetches: Arc<tokio::sync::Semaphore>,
    /// The receiver itself, for the takeover task to hand its result back.
    pub(super) receiver: std::sync::Weak<std::sync::Mutex<Receiver>>,
    /// The session has no link to any router or peer: this daemon is cut off, its streams
    /// given up, and nothing is taken over until the link is back.
    pub(super) cut: bool,
    /// When the link came back after a cut: takeovers for a while after it ask the fleet for
    /// the checkpoints this daemon's replica missed meanwhile.
    pub(super) reconnected: Option<Instant>,
    /// When a cut was last counted.
    pub(super) last_cut: Option<Instant>,
}

/// How long after a reconnection a takeover asks for the latest checkpoint instead of trusting
/// the replica.
const FRESH_AFTER_CUT: Duration = Duration::from_secs(30);

/// For this long after the daemon started, a stream without a checkpoint anywhere is still
/// rebuilt from its publisher's cache (the daemon may be a restart, and the cache holds what was
/// published meanwhile); later such a stream is new and starts at once.
pub const STARTUP_FETCH: Duration = Duration::from_secs(10);

/// The receive path: everything here is quick; fits run elsewhere.
pub(super) struct Receiver {
    pub(super) config: Arc<ServeConfig>,
    pub(super) registry: Arc<Registry>,
    /// The fit workers.
    pub(super) pool: Arc<FitPool>,
    pub(super) streams: HashMap<String, RecvStream>,
    /// Hashes of the refused stream ids (at most [`MAX_REFUSED_IDS`]).
    pub(super) refused_ids: HashSet<u64>,
    pub(super) id_hasher: RandomState,
    pub(super) deadlines: BinaryHeap<Reverse<(Instant, String)>>,
    /// Wakes [`keep_time`] when a deadline is armed.
    pub(super) timer: Arc<Notify>,
    pub(super) bad_key_log: RateLimit,
    pub(super) refused_log: RateLimit,
    pub(super) ready: Vec<Ready>,
    /// Set at shutdown: samples are ignored.
    pub(super) closed: bool,
    /// The streams' baselines.
    pub(super) baselines: Arc<BaselineStore>,
    /// Fleet mode: membership, ownership and takeover (None: every stream is this daemon's).
    pub(super) fleet: Option<FleetState>,
    /// Fleet mode: the recent samples of the streams other daemons own (at most
    /// `max_streams` streams).
    pub(super) others: HashMap<String, Ring>,
    /// Declares the received keys of every stream kept here (owned or another's: input,
    /// measurement, heartbeats, checkpoint), so that Zenoh routes them from a cached route
    /// (None: `declare_keys` off).
    pub(super) declarer: Option<Declarer>,
}

/// A sample as it arrived: a JSON payload, or a ROS 2 message's part for one stream.
pub(super) enum Incoming<'a> {
    /// `<prefix>/<stream>/input` or `…/measurement`, unparsed.
    Zenoh(&'a Sample),
    /// One joint of a JointState, already decoded and checked.
    Ros(Result<MeasurementSample, Rejection>),
}

impl Incoming<'_> {
    /// The payload kept for a takeover's replay (a ROS sample as its JSON), None when too
    /// large or rejected.
    fn replay_payload(&self, max_payload: usize) -> Option<Vec<u8>> {
        match self {
            Incoming::Zenoh(s) => {
                let p = s.payload();
                (p.len() <= max_payload).then(|| p.to_bytes().into_owned())
            }
            Incoming::Ros(Ok(m)) => serde_json::to_vec(m).ok(),
            Incoming::Ros(Err(_)) => None,
        }
    }
}

/// A parsed sample.
pub(super) enum Parsed {
    Input(InputSample),
    Measurement(MeasurementSample),
}

impl Parsed {
    pub(super) fn is_measurement(&self) -> bool {
        matches!(self, Parsed::Measurement(_))
    }

    pub(super) fn t(&self) -> f64 {
        match self {
            Parsed::Input(i) => i.t,
            Parsed::Measurement(m) => m.t,
        }
    }
}

/// The stream id in `key` (`<prefix>/<stream>/<suffix>`), or why it is not valid (`bad_key`).
pub fn stream_id<'k>(prefix: &str, key: &'k str) -> Result<&'k str, String> {
    let rest = key
        .strip_prefix(prefix)
        .and_then(|r| r.strip_prefix('/'))
        .ok_or_else(|| format!("key {key:?} is not under the prefix"))?;
    let (id, _suffix) = rest
        .rsplit_once('/')
        .ok_or_else(|| format!("key {key:?} has no stream chunk"))?;
    validate_chunk(id).map_err(|r| format!("key {key:?}: {r}"))?;
    Ok(id)
}

impl Receiver {
    /// The stream id in `key`, see [`stream_id`].
    pub(super) fn stream_id<'k>(&self, key: &'k str) -> Result<&'k str, String> {
        stream_id(&self.registry.prefix, key)
    }

    pub(super) fn handle(&mut self, kind: Kind, sample: &Sample, now: Instant) {
        if self.closed {
            return;
        }
        let key = sample.key_expr().as_str();
        let id = match self.stream_id(key) {
            Ok(id) => id,
            Err(reason) => {
                self.registry.bad_key.fetch_add(1, Ordering::Relaxed);
                if let Some(n) = self.bad_key_log.allow(now) {
                    warn!(suppressed = n, "rejected sample (bad_key): {reason}");
                }
                return;
            }
        };
        self.handle_in(id, kind, Incoming::Zenoh(sample), key, now);
        if let Some(d) = &mut self.declarer {
            let (streams, others) = (&self.streams, &self.others);
            d.ensure(id, kind, sample, || {
                streams.contains_key(id) || others.contains_key(id)
            });
        }
    }

    /// A JointState on the `topic`-th `ros2.joint_states` topic: one measurement (with its
    /// input) for each mapped joint, each accepted or rejected as a JSON sample would be.
    pub(super) fn handle_joint_state(&mut self, topic: usize, sample: &Sample, now: Instant) {
        if self.closed {
            return;
        }
        let config = self.config.clone();
        let Some(t) = config.ros2.as_ref().and_then(|r| r.joint_states.get(topic)) else {
            return;
        };
        let payload = sample.payload();
        let msg = if payload.len() > config.max_payload_bytes {
            Err(Rejection::new(
                Reason::TooLarge,
                format!(
                    "{} bytes (at most {})",
                    payload.len(),
                    config.max_payload_bytes
                ),
            ))
        } else {
            from_cdr::<JointState>(&payload.to_bytes()).map_err(|e| {
                Rejection::new(
                    Reason::NotCdr,
                    format!("{}: not a sensor_msgs/msg/JointState: {e}", t.topic),
                )
            })
        };
        match msg {
            Ok(m) => {
                let received = || kfml_io::since_epoch().as_secs_f64();
                for (stream, r) in crate::ros2::joints::samples(t, &m, received) {
                    self.handle_in(stream, Kind::Measurement, Incoming::Ros(r), &t.key, now);
                }
            }
            Err(rej) => {
                for (_, stream) in &t.joints {
                    let r = Err(rej.clone());
                    self.handle_in(stream, Kind::Measurement, Incoming::Ros(r), &t.key, now);
                }
            }
        }
    }

    /// A sample of stream `id` (from `key`): kept unparsed for another daemon's stream, else
    /// parsed, checked, paired and queued, or counted as rejected.
    fn handle_in(&mut self, id: &str, kind: Kind, sample: Incoming<'_>, key: &str, now: Instant) {
        if let Some(f) = &self.fleet {
            if !f.membership.owns(id) {
                // Another daemon's stream: dropped unparsed (its owner estimates it). Its last
                // payloads are kept, so that a takeover can start at once when its owner leaves.
                self.registry
                    .fleet
                    .not_owned
                    .fetch_add(1, Ordering::Relaxed);
                let cap = self.replay_len();
                let Some(payload) = sample.replay_payload(self.config.max_payload_bytes) else {
                    return;
                };
                if !self.others.contains_key(id) {
                    if self.others.len() >= self.config.max_streams {
                        return;
                    }
                    // The id is copied once per stream, not per sample.
                    self.others.insert(id.to_string(), Ring::default());
                }
                let ring = self.others.get_mut(id).expect("just made");
                ring.push(kind == Kind::Measurement, payload, cap);
                return;
            }
        }
        if !self.streams.contains_key(id) {
            if !self.create(id, now) {
                return;
            }
            if self.fleet.is_some() {
                self.start_recovery(id);
            }
        }
        if self.streams[id].recovering.is_some() {
            match self.parse_incoming(kind, sample) {
                Ok(p) => self
                    .streams
                    .get_mut(id)
                    .and_then(|s| s.recovering.as_mut())
                    .expect("recovering")
                    .push(p),
                Err(rej) => self.streams[id].shared.reject(rej.reason),
            }
            return;
        }
        let result = self.parse_incoming(kind, sample).and_then(|p| {
            if self.jumps_back(id, &p) {
                self.restart(id, p.t(), now);
            }
            self.accept(id, p, now)
        });
        if let Err(rej) = result {
            let s = self.streams.get_mut(id).expect("stream exists");
            s.shared.reject(rej.reason);
            if let Some(n) = s.log.allow(now) {
                warn!(stream = id, key, suppressed = n, "rejected sample ({rej})");
            }
            return;
        }
        self.release(id, now, false);
    }

    fn parse_incoming(&self, kind: Kind, sample: Incoming<'_>) -> Result<Parsed, Rejection> {
        match sample {
            Incoming::Zenoh(s) => self.parse(kind, s),
            Incoming::Ros(r) => r.map(Parsed::Measurement),
        }
    }

    /// Starts the takeover of stream `id` (new here, and ours): fetches its checkpoint and
    /// cached samples in the background; its live samples wait in `recovering` meanwhile.
    pub(super) fn start_recovery(&mut self, id: &str) {
        let Some(f) = &self.fleet else {
            return;
        };
        if let Some(s) = self.streams.get_mut(id) {
            s.recovering = Some(Vec::new());
        }
        // The samples this daemon kept while another owned the stream spare the publisher's
        // cache when they reach back past the checkpoint by a whole span of the first fit:
        // nothing after it is missing, and the first estimate is fitted. Which checkpoint that
        // is shows after the grace below (a hand-over's final one may still be on its way).
        let span = self.config.estimator.span_len();
        let ring = self.others.remove(id).map(|r| {
            let times: Vec<f64> = r
                .measurements
                .iter()
                .filter_map(|p| self.parse_payload(Kind::Measurement, p).ok())
                .map(|p| p.t())
                .collect();
            (r, times)
        });
        // The stream's last owner still a member: a hand-over under way (it saw this daemon
        // join), whose final checkpoint is worth a longer wait than a vanished owner's.
        let handing_over = f
            .checkpoints
            .get(id)
            .is_some_and(|c| !c.handed_over && f.membership.members.contains(&c.owner));
        let (session, store, timeout) =
            (f.session.clone(), f.checkpoints.clone(), f.recover_timeout);
        let (receiver, prefix, id) = (
            f.receiver.clone(),
            self.registry.prefix.clone(),
            id.to_string(),
        );
        let permits = f.fetches.clone();
        // A learnt baseline this daemon has no copy of (it joined after it was learnt) comes
        // from the fleet with the checkpoint.
        let baseline_wanted = (self.config.estimator.baseline != BaselineChoice::Nominal
            && self.baselines.get(&id).is_none())
        .then(|| (self.baselines.clone(), self.config.clone()));
        f.runtime.spawn(async move {
            let finish = |rec: Recovered| {
                if let Some(rx) = receiver.upgrade() {
                    lock(&rx).finish_recovery(&id, rec, Instant::now());
                }
            };
            // Nothing is taken over while this daemon is cut off: it waits for the link, then
            // asks again whether the stream is still its own.
            let mut waited = false;
            while !super::fleet::connected(&session).await {
                tokio::time::sleep(Duration::from_millis(100)).await;
                waited = true;
            }
            // Just after a cut (`rejoining`), the checkpoints come from the fleet rather than
            // this daemon's replica, which missed those put meanwhile; a daemon just started
            // (`young`) may be a restart.
            let (rejoining, young) = {
                let Some(rx) = receiver.upgrade() else { return };
                let mut r = lock(&rx);
                if waited && !r.still_ours(&id) {
                    return;
                }
                let rejoining = r
                    .fleet
                    .as_ref()
                    .and_then(|f| f.reconnected)
                    .is_some_and(|t| t.elapsed() < FRESH_AFTER_CUT);
                (rejoining, r.registry.started.elapsed() < STARTUP_FETCH)
            };
            let started = Instant::now();
            // A stream whose owner vanished without handing it over: wait out a short
            // disconnection (a missed lease under load, a flapping link), and take it only if
            // it is still ours then. A clean hand-over's final checkpoint may come just after
            // the token went (Zenoh sends declarations ahead of data): it ends the wait at once.
            // Just after a cut, the others hand the stream back only once they see this daemon
            // again, and after this daemon joined, the owner, still a member, hands it over once
            // it sees the new token: a longer wait, which their final checkpoint ends.
            let grace = if rejoining || handing_over {
                REJOIN_GRACE
            } else {
                LEAVE_GRACE
            };
            if store.get(&id).is_some_and(|c| !c.handed_over) {
                while started.elapsed() < grace && store.get(&id).is_some_and(|c| !c.handed_over) {
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                let Some(rx) = receiver.upgrade() else { return };
                if !lock(&rx).still_ours(&id) {
                    return;
                }
            }
            let checkpoint = store.get(&id);
            let reaches_back = |times: &[f64]| {
                checkpoint
                    .as_ref()
                    .is_some_and(|c| times.iter().take_while(|t| **t <= c.t).count() >= span)
            };
            if let Some((ring, _)) = ring.filter(|(_, times)| reaches_back(times)) {
                let wanted = baseline_wanted.filter(|_| checkpoint.is_some());
                finish(Recovered {
                    checkpoint,
                    inputs: ring.inputs.into(),
                    measurements: ring.measurements.into(),
                    complete: true,
                    fetch: Duration::ZERO,
                    queued: started.elapsed(),
                    baseline: take_baseline(&session, &prefix, &id, timeout, wanted).await,
                    from_cache: false,
                });
                return;
            }
            let checkpoint =
                fetch_checkpoint(&session, &prefix, &id, &store, timeout, rejoining).await;
            let wanted = baseline_wanted.filter(|_| checkpoint.is_some());
            let baseline = take_baseline(&session, &prefix, &id, timeout, wanted).await;
            // A stream no daemon has a checkpoint of is new: nobody estimated it lately, and
            // its publisher's cache holds nothing to catch up on — unless this daemon has just
            // started (a restart: the cache has what was published while it was down).
            if checkpoint.is_none() && !young {
                finish(Recovered {
                    complete: true,
                    queued: started.elapsed(),
                    ..Recovered::default()
                });
                return;
            }
            // A few fetches at a time: a burst of takeovers (a daemon gone, 1/k of the fleet)
            // would otherwise time out on the router's reply throughput.
            let _permit = permits.acquire().await;
            let queued = started.elapsed();
            let mut rec = recover(&session, &prefix, &id, checkpoint.clone(), timeout).await;
            // A stream with a checkpoint has cached samples: none means the get found no route
            // (this daemon's link is down for the moment); retry until the timeout.
            while rec.checkpoint.is_some()
                && rec.measurements.is_empty()
                && started.elapsed() < timeout
            {
                tokio::time::sleep(Duration::from_millis(100)).await;
                rec = recover(&session, &prefix, &id, checkpoint.clone(), timeout).await;
                rec.complete &= started.elapsed() < timeout;
            }
            if rec.checkpoint.is_some() && rec.measurements.is_empty() {
                rec.complete = false;
            }
            rec.baseline = baseline;
            rec.fetch = started.elapsed() - queued;
            rec.queued = queued;
            finish(rec);
        });
    }

    /// Samples of each kind kept of a stream another daemon owns: the span of the first fit,
    /// plus what comes between two checkpoints and during a takeover.
    pub(super) fn replay_len(&self) -> usize {
        let est = &self.config.estimator;
        let every = self
            .fleet
            .as_ref()
            .map_or(0, |f| f.checkpoint_every as usize);
        est.span_len() + 2 * every + 30
    }

    /// Whether stream `id` is still this daemon's (after a takeover's grace); if not, the
    /// state made for it is dropped (nothing was published for it).
    pub(super) fn still_ours(&mut self, id: &str) -> bool {
        if self
            .fleet
            .as_ref()
            .is_some_and(|f| !f.cut && f.membership.owns(id))
        {
            return true;
        }
        if self.streams.get(id).is_some_and(|s| s.recovering.is_some()) {
            self.streams.remove(id);
            self.registry
                .streams
                .write()
                .unwrap_or_else(|p| p.into_inner())
                .remove(id);
            self.others.entry(id.to_string()).or_default();
        }
        false
    }

    /// Ends the takeover of stream `id`: the worker is told the checkpoint (the next `seq`,
    /// the epoch, and up to which `t` samples are replayed unpublished), then the cached
    /// samples and the live ones that waited are fed in time order, each once.
    pub(super) fn finish_recovery(&mut self, id: &str, rec: Recovered, now: Instant) {
        if self.closed {
            return;
        }
        let Some(waiting) = self.streams.get_mut(id).and_then(|s| s.recovering.take()) else {
            return;
        };
        let mut samples: Vec<Parsed> = Vec::new();
        for (kind, list) in [
            (Kind::Input, &rec.inputs),
            (Kind::Measurement, &rec.measurements),
        ] {
            samples.extend(list.iter().filter_map(|p| self.parse_payload(kind, p).ok()));
        }
        let cached = samples.len() as u64;
        samples.extend(waiting);
        // Inputs first at equal times, so that a measurement finds its input at once.
        samples.sort_by(|a, b| {
            a.t()
                .total_cmp(&b.t())
                .then(a.is_measurement().cmp(&b.is_measurement()))
        });
        let (next_seq, epoch, silent_until) = match &rec.checkpoint {
            Some(c) => (Some(c.seq + 1), c.epoch + 1, c.t),
            None => (None, 0, f64::NEG_INFINITY),
        };
        let fresh = rec.baseline.then(|| Box::new(self.new_estimator(id)));
        {
            let s = self.streams.get_mut(id).expect("recovering");
            s.epoch = epoch;
            if let Some(est) = fresh {
                // Made before the baseline came: made anew with it (nothing was stepped yet).
                lock(&s.shared.work).jobs.push_back(Job::Reset(est));
            }
            lock(&s.shared.work).jobs.push_back(Job::Resume {
                next_seq,
                epoch,
                silent_until,
            });
        }
        self.registry
            .fleet
            .takeovers
            .fetch_add(1, Ordering::Relaxed);
        if rec.from_cache {
            self.registry
                .fleet
                .recovered_samples
                .fetch_add(cached, Ordering::Relaxed);
        } else if cached > 0 {
            self.registry
                .fleet
                .kept_takeovers
                .fetch_add(1, Ordering::Relaxed);
        }
        let (mut last_in, mut last_meas) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        for p in samples {
            let last = match &p {
                Parsed::Input(_) => &mut last_in,
                Parsed::Measurement(_) => &mut last_meas,
            };
            if p.t() <= *last {
                continue; // the same sample from the cache and live
            }
            *last = p.t();
            if let Err(rej) = self.accept(id, p, now) {
                self.streams[id].shared.reject(rej.reason);
            }
        }
        if rec.complete {
            let fetch_ms = rec.fetch.as_secs_f64() * 1e3;
            let queued_ms = rec.queued.as_secs_f64() * 1e3;
            info!(
                stream = id,
                cached, epoch, next_seq, queued_ms, fetch_ms, "took the stream over"
            );
        } else {
            self.registry
                .fleet
                .recover_timeouts
                .fetch_add(1, Ordering::Relaxed);
            warn!(
                stream = id,
                cached,
                epoch,
                next_seq,
                "took the stream over without the whole cache (a get timed out): samples \
                 between the checkpoint and the first one here may be missing"
            );
        }
        self.release(id, now, false);
    }

    /// After the live set changed: every stream this daemon no longer owns is handed over
    /// (its queued work finishes, then its owner's last checkpoint is put) and forgotten.
    pub(super) fn membership_changed(&mut self, now: Instant) {
        let Some(f) = self.fleet.as_mut() else {
            return;
        };
        // Every other member gone at once: this daemon's session lost its link, whether or not
        // the link watch saw it (a new link can be up within the poll). The others may have
        // estimated its streams meanwhile, so they are given up and taken over again, from the
        // fleet's latest checkpoints, once the grace shows who owns what.
        if !f.cut && f.membership.collapsed(now) {
            f.reconnected = Some(now);
            let n = self.give_up_all(now);
            self.count_cut(now);
            warn!(
                streams = n,
                "every other daemon vanished at once: taken for a lost link; the streams are \
                 given up and taken over again from the fleet's latest checkpoints"
            );
        }
        let Some(f) = &self.fleet else {
            return;
        };
        let lost: Vec<String> = self
            .streams
            .keys()
            .filter(|id| !f.membership.owns(id))
            .cloned()
            .collect();
        let (members, changes, cut) = (f.membership.members.clone(), f.membership.changes, f.cut);
        let joining = !f.membership.joined;
        for id in &lost {
            self.give_up(id, now, true);
        }
        self.registry
            .fleet
            .handed_over
            .fetch_add(lost.len() as u64, Ordering::Relaxed);
        // The streams gained: taken over now rather than at their next sample (after a cut,
        // once the link is back).
        if !cut {
            self.take_gained(now);
        }
        let n = members.len();
        *lock(&self.registry.fleet.members) = members;
        self.registry
            .fleet
            .joining
            .store(joining, Ordering::Relaxed);
        self.registry
            .fleet
            .changes
            .store(changes, Ordering::Relaxed);
        info!(
            members = n,
            handed_over = lost.len(),
            streams = self.streams.len(),
            "the fleet changed"
        );
    }

    /// Stream `id` is no longer this daemon's: its queued work finishes, then (with
    /// `checkpoint`, a hand-over) its last checkpoint is put; its state is dropped and its
    /// samples are kept as another daemon's.
    fn give_up(&mut self, id: &str, now: Instant, checkpoint: bool) {
        self.release(id, now, true);
        let Some(s) = self.streams.remove(id) else {
            return;
        };
        self.registry
            .streams
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .remove(id);
        // Its baseline stays in memory: the fleet's replica of every stream's baseline, for
        // whoever owns the stream next (the daemon may well own it again).
        let start = {
            let mut w = lock(&s.shared.work);
            w.jobs.push_back(Job::HandOver {
                registry: self.registry.clone(),
                checkpoint,
            });
            !std::mem::replace(&mut w.busy, true)
        };
        if start {
            self.pool.submit(s.shared.clone());
        }
        self.others.entry(id.to_string()).or_default();
    }

    /// Gives every stream up without a checkpoint (this daemon lost its link); how many.
    fn give_up_all(&mut self, now: Instant) -> usize {
        let ids: Vec<String> = self.streams.keys().cloned().collect();
        for id in &ids {
            self.give_up(id, now, false);
        }
        ids.len()
    }

    /// Takes over every stream of `others` this daemon now owns.
    fn take_gained(&mut self, now: Instant) {
        let gained: Vec<String> = self
            .others
            .keys()
            .filter(|id| self.fleet.as_ref().is_some_and(|f| f.membership.owns(id)))
            .cloned()
            .collect();
        for id in &gained {
            if !self.streams.contains_key(id) && self.create(id, now) {
                self.start_recovery(id);
            }
        }
    }

    /// Before this daemon joins: of the streams it will own in the present set (those whose
    /// samples it has seen), how many it has kept a span and [`JOIN_MARGIN`] of, and of how many.
    pub(super) fn join_readiness(&self) -> JoinReadiness {
        let Some(f) = &self.fleet else {
            return JoinReadiness::default();
        };
        let need = self.config.estimator.span_len() + JOIN_MARGIN;
        let mut r = JoinReadiness {
            others: f.membership.others(),
            ..JoinReadiness::default()
        };
        for (id, ring) in &self.others {
            if f.membership.will_own(id) {
                r.streams += 1;
                r.ready += (ring.measurements.len() >= need) as usize;
            }
        }
        r
    }

    /// This daemon enters the fleet (its token was just declared): the streams it owns in the
    /// set are taken over, from the samples it kept where they reach back far enough.
    pub(super) fn join(&mut self, now: Instant) {
        if self.fleet.as_mut().is_some_and(|f| f.membership.join()) {
            self.membership_changed(now);
        }
    }

    /// A checkpoint arrived. One by another daemon, with a higher epoch, of a stream this
    /// daemon estimates means that the fleet took the stream over while this daemon was out
    /// of its sight (a cut link it did not see): it gives the stream up and takes it over
    /// again from that checkpoint, rather than go on with a `seq` the other has used.
    pub(super) fn checkpoint_seen(&mut self, c: &Checkpoint, now: Instant) {
        let Some(f) = &self.fleet else {
            return;
        };
        if c.owner == self.registry.zid || f.cut {
            return;
        }
        let stale = self
            .streams
            .get(&c.stream)
            .is_some_and(|s| s.recovering.is_none() && c.epoch > s.epoch);
        if !stale {
            return;
        }
        warn!(
            stream = c.stream,
            owner = c.owner,
            epoch = c.epoch,
            "another daemon estimated this stream meanwhile: taking it over again"
        );
        self.give_up(&c.stream, now, false);
        self.registry
            .fleet
            .superseded
            .fetch_add(1, Ordering::Relaxed);
        if self
            .fleet
            .as_ref()
            .is_some_and(|f| f.membership.owns(&c.stream))
        {
            self.others.remove(&c.stream);
            if self.create(&c.stream, now) {
                self.start_recovery(&c.stream);
            }
        }
    }

    /// Counts a cut, once however many of its signs (the link watch, the view's collapse) came.
    fn count_cut(&mut self, now: Instant) {
        let Some(f) = self.fleet.as_mut() else {
            return;
        };
        if f.last_cut.is_none_or(|t| now - t > Duration::from_secs(5)) {
            self.registry.fleet.cuts.fetch_add(1, Ordering::Relaxed);
        }
        f.last_cut = Some(now);
    }

    /// The session lost its last link: this daemon is cut off. Its streams are given up
    /// without a checkpoint (the fleet takes them over from the last one it has, and the
    /// samples since from the publishers' caches), and nothing is taken over until the link is
    /// back ([`Receiver::reconnected`]).
    pub(super) fn disconnected(&mut self, now: Instant) {
        let Some(f) = self.fleet.as_mut() else {
            return;
        };
        f.cut = true;
        let n = self.give_up_all(now);
        self.count_cut(now);
        warn!(
            streams = n,
            "cut off: no link to any router or peer; the streams are given up until it is back"
        );
    }

    /// The link is back after a cut: the streams this daemon owns in the live set are taken
    /// over as from a departed owner, from the latest checkpoint the fleet has (the others
    /// may have estimated them meanwhile).
    pub(super) fn reconnected(&mut self, now: Instant) {
        let Some(f) = self.fleet.as_mut() else {
            return;
        };
        f.cut = false;
        f.reconnected = Some(now);
        info!(
            members = f.membership.members.len(),
            "the link is back: taking the streams this daemon owns over again"
        );
        self.take_gained(now);
    }

    /// Checks the payload's size and parses it.
    pub(super) fn parse(&self, kind: Kind, sample: &Sample) -> Result<Parsed, Rejection> {
        let max_payload = self.config.max_payload_bytes;
        let payload = sample.payload();
        if payload.len() > max_payload {
            return Err(Rejection::new(
                Reason::TooLarge,
                format!("{} bytes (at most {max_payload})", payload.len()),
            ));
        }
        self.parse_payload(kind, &payload.to_bytes())
    }

    /// Parses a payload whose size was checked.
    pub(super) fn parse_payload(&self, kind: Kind, bytes: &[u8]) -> Result<Parsed, Rejection> {
        match kind {
            Kind::Input => parse_input(bytes).map(Parsed::Input),
            Kind::Measurement => parse_measurement(bytes).map(Parsed::Measurement),
        }
    }

    /// Whether `p` starts a new time sequence of stream `id` (`on_time_reset: restart` and
    /// its `t` more than `time_reset_s` before the last one of its kind).
    pub(super) fn jumps_back(&self, id: &str, p: &Parsed) -> bool {
        if self.config.on_time_reset != OnTimeReset::Restart {
            return false;
        }
        let s = &self.streams[id];
        let last = match p {
            Parsed::Input(_) => s.pairing.last_input_t(),
            Parsed::Measurement(_) => s.pairing.last_measurement_t(),
        };
        last.is_some_and(|last| p.t() < last - self.config.time_reset_s)
    }

    /// Starts stream `id` over at time `t`: what waits for an input is released with the last
    /// input held, then the pairing and (after the queued work) the estimator are new.
    pub(super) fn restart(&mut self, id: &str, t: f64, now: Instant) {
        self.release(id, now, true);
        let fresh = self.new_estimator(id);
        let pairing = self.new_pairing();
        let s = self.streams.get_mut(id).expect("stream exists");
        let last_t = s.pairing.last_measurement_t();
        s.pairing = pairing;
        s.armed = None;
        {
            let mut w = lock(&s.shared.work);
            if w.busy || !w.jobs.is_empty() {
                w.jobs.push_back(Job::Reset(Box::new(fresh)));
            } else {
                // No worker owns the stream (only this thread starts one): reset it here.
                drop(w);
                lock(&s.shared.engine).monitor.restart(fresh);
            }
        }
        let mut st = lock(&s.shared.stats);
        st.time_resets += 1;
        st.last_t = None;
        warn!(
            stream = id,
            t,
            last_t,
            "t went back by more than {} s: a new time sequence, the stream starts over",
            self.config.time_reset_s
        );
    }

    /// Records an accepted sample in stream `id`'s pairing, or says why not.
    pub(super) fn accept(&mut self, id: &str, p: Parsed, now: Instant) -> Result<(), Rejection> {
        let max_queue = self.config.max_queue;
        let s = self.streams.get_mut(id).expect("stream exists");
        match p {
            Parsed::Input(i) => {
                s.pairing.accept_input(i)?;
                lock(&s.shared.stats).inputs += 1;
            }
            Parsed::Measurement(m) => {
                let queued = s.pairing.pending() + lock(&s.shared.work).jobs.len();
                if queued >= max_queue {
                    return Err(Rejection::new(
                        Reason::QueueFull,
                        format!("{queued} measurements already waiting"),
                    ));
                }
                let t = m.t;
                s.pairing.accept_measurement(m, now)?;
                let mut st = lock(&s.shared.stats);
                st.accepted += 1;
                st.last_t = Some(t);
            }
        }
        s.last_active = now;
        Ok(())
    }

    /// A fresh estimator for stream `id`: with the stream's own baseline when it has one
    /// (learnt earlier, or reloaded from `baseline_dir`), unless the decision is against nominal.
    pub(super) fn new_estimator(&self, id: &str) -> Estimator {
        let cfg = &self.config.estimator;
        let mut est = Estimator::new(id, self.config.model.clone(), cfg.clone());
        if cfg.baseline != BaselineChoice::Nominal {
            let own = self
                .baselines
                .get(id)
                .or_else(|| self.baselines.reload(id, &self.config.model, cfg.window));
            if let Some(b) = own {
                est.use_baseline(b, BaselineStatus::Learnt);
            }
        }
        est
    }

    /// The ids of the streams with state.
    pub(super) fn stream_ids(&self) -> impl Iterator<Item = String> + '_ {
        self.streams.keys().cloned()
    }

    /// Makes stream `id` learn its baseline anew from its next measurement (after the work
    /// already queued); whether the stream exists.
    pub(super) fn relearn(&mut self, id: &str) -> bool {
        let Some(s) = self.streams.get(id) else {
            return false;
        };
        let mut w = lock(&s.shared.work);
        if w.busy || !w.jobs.is_empty() {
            w.jobs.push_back(Job::Relearn);
        } else {
            // No worker owns the stream (only the receiver starts one, and we hold it).
            drop(w);
            s.shared.relearn(&mut lock(&s.shared.engine));
        }
        true
    }

    pub(super) fn new_pairing(&self) -> Pairing {
        let model = &self.config.model;
        Pairing::new(
            model.m(),
            model.r(),
            self.config.input_pairing,
            self.config.input_wait,
        )
    }

    /// Creates a stream's state, unless the limit is reached (then counts the refusal).
    pub(super) fn create(&mut self, id: &str, now: Instant) -> bool {
        if self.streams.len() >= self.config.max_streams {
            self.registry
                .refused_samples
                .fetch_add(1, Ordering::Relaxed);
            let hash = self.id_hasher.hash_one(id);
            if self.refused_ids.len() < MAX_REFUSED_IDS && self.refused_ids.insert(hash) {
                self.registry
                    .refused_streams
                    .fetch_add(1, Ordering::Relaxed);
                if let Some(n) = self.refused_log.allow(now) {
                    warn!(
                        stream = id,
                        max_streams = self.config.max_streams,
                        suppressed = n,
                        "stream refused: the daemon is at its stream limit"
                    );
                }
            }
            return false;
        }
        let shared = Arc::new(StreamShared::new(
            id,
            self.new_estimator(id),
            self.config.catch_up,
            self.config.search_defer,
            self.baselines.clone(),
        ));
        if let Some(f) = &self.fleet {
            let mut e = lock(&shared.engine);
            e.owner = Some(f.membership.me.clone());
            e.checkpoint_every = f.checkpoint_every;
        }
        let pairing = self.new_pairing();
        self.registry
            .streams
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.to_string(), shared.clone());
        self.streams.insert(
            id.to_string(),
            RecvStream {
                shared,
                pairing,
                armed: None,
                log: RateLimit::default(),
                last_active: now,
                recovering: None,
                epoch: 0,
            },
        );
        debug!(stream = id, "new stream");
        true
    }

    /// Moves the stream's releasable measurements to its work queue and queues the stream
    /// for the fit workers unless it is already queued or running.
    pub(super) fn release(&mut self, id: &str, now: Instant, flush: bool) {
        let Some(s) = self.streams.get_mut(id) else {
            return;
        };
        self.ready.clear();
        s.pairing.release(now, flush, &mut self.ready);
        if let Some(d) = s.pairing.deadline() {
            if s.armed != Some(d) {
                s.armed = Some(d);
                if self
                    .deadlines
                    .peek()
                    .is_none_or(|Reverse((next, _))| d < *next)
                {
                    self.timer.notify_one();
                }
                self.deadlines.push(Reverse((d, id.to_string())));
            }
        } else {
            s.armed = None;
        }
        if self.ready.is_empty() {
            return;
        }
        let start = {
            let mut w = lock(&s.shared.work);
            let now = Instant::now();
            w.jobs
                .extend(self.ready.drain(..).map(|r| Job::Sample(r, now)));
            !std::mem::replace(&mut w.busy, true)
        };
        if start {
            self.pool.submit(s.shared.clone());
        }
    }

    /// Releases the measurements whose input wait is over.
    pub(super) fn expire(&mut self, now: Instant) {
        while let Some(Reverse((next, _))) = self.deadlines.peek() {
            if *next > now {
                break;
            }
            let Reverse((d, id)) = self.deadlines.pop().expect("peeked");
            if self.streams.get(&id).is_some_and(|s| s.armed == Some(d)) {
                debug!(stream = %id, "input wait over; holding the last input");
                self.release(&id, now, false);
            }
        }
    }

    /// Releases every waiting measurement (shutdown), holding the last input.
    pub(super) fn flush(&mut self) {
        let ids: Vec<String> = self.streams.keys().cloned().collect();
        let now = Instant::now();
        for id in ids {
            self.release(&id, now, true);
        }
        self.deadlines.clear();
    }

    /// Evicts the streams idle for `idle_timeout` (no accepted sample, nothing waiting or
    /// queued); their counts go into the daemon's totals.
    pub(super) fn evict(&mut self, now: Instant) {
        let Some(idle) = self.config.idle_timeout else {
            return;
        };
        let stale: Vec<String> = self
            .streams
            .iter()
            .filter(|(_, s)| {
                now.duration_since(s.last_active) >= idle && s.pairing.pending() == 0 && {
                    let w = lock(&s.shared.work);
                    w.jobs.is_empty() && !w.busy
                }
            })
            .map(|(id, _)| id.clone())
            .collect();
        if stale.is_empty() {
            return;
        }
        let mut registry = self
            .registry
            .streams
            .write()
            .unwrap_or_else(|p| p.into_inner());
        let mut retired = lock(&self.registry.retired);
        for id in &stale {
            if let Some(s) = self.streams.remove(id) {
                retired.add(&s.shared.counts());
                self.baselines.evict(id);
                debug!(stream = %id, "stream evicted (idle)");
            }
            registry.remove(id);
        }
        if let Some(d) = &mut self.declarer {
            let (streams, others) = (&self.streams, &self.others);
            d.retain(|id| streams.contains_key(id) || others.contains_key(id));
        }
        self.registry
            .evicted_streams
            .fetch_add(stale.len() as u64, Ordering::Relaxed);
        info!(
            evicted = stale.len(),
            streams = registry.len(),
            "evicted streams idle for {idle:?}"
        );
    }

    pub(super) fn report(&self) -> Report {
        let (streams, t) = self.registry.totals();
        Report {
            streams,
            accepted: t.accepted,
            estimates: t.estimates,
            rejected: t.rejected
                + self.registry.refused_samples.load(Ordering::Relaxed)
                + self.registry.bad_key.load(Ordering::Relaxed),
            fits: t.fits,
            skipped_fits: t.skipped_fits,
            dropped: t.dropped,
        }
    }
}
