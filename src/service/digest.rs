//! The daemon's digest: every estimate it publishes, without the smoothed window, gathered
//! per stream and put on `<prefix>/@digest/<zid>` every `digest_ms` ([`Digest`]).
//!
//! A watcher of the whole fleet (`kfml dashboard`) would otherwise receive one 3.6 kB message
//! per estimate, 10 000 a second at 1000 streams: the cost of receiving them, not of reading
//! them, is what it spends its CPU on. The digest carries the same estimates in a few messages
//! a second. The fit workers only append a point under a lock; the JSON is written by the
//! flusher thread.

use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use indexmap::IndexMap;
use tracing::warn;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use kfml_core::wire::{Digest, DigestPoint, DigestStream, Estimate};

/// At most this many streams go in one message: a digest of a large fleet is cut into several
/// messages of a few hundred kB rather than one of many MB.
pub const STREAMS_PER_MESSAGE: usize = 250;

/// How soon after a change of a stream's fault decision the digest goes out, instead of at the
/// end of its period (the change is what a fleet view must show first).
pub const FAULT_FLUSH: Duration = Duration::from_millis(20);

/// The points gathered since the last flush.
#[derive(Debug, Default)]
struct Pending {
    streams: IndexMap<String, DigestStream>,
    /// A fault decision changed: flush within [`FAULT_FLUSH`].
    urgent: bool,
    stop: bool,
    alpha: Option<f64>,
}

/// Gathers the estimates of a daemon's streams for its digest (shared by its streams' sinks).
#[derive(Debug)]
pub struct DigestBuffer {
    daemon: String,
    parameters: Vec<String>,
    outputs: Vec<String>,
    pending: Mutex<Pending>,
    wake: Condvar,
}

impl DigestBuffer {
    /// A buffer for daemon `daemon` (its Zenoh id), whose model has these parameter and output
    /// names.
    pub fn new(daemon: &str, parameters: Vec<String>, outputs: Vec<String>) -> DigestBuffer {
        DigestBuffer {
            daemon: daemon.to_string(),
            parameters,
            outputs,
            pending: Mutex::new(Pending::default()),
            wake: Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Pending> {
        self.pending.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Adds an estimate of `stream`.
    pub fn push(&self, stream: &str, estimate: &Estimate) {
        let point = DigestPoint::of(estimate);
        let mut p = self.lock();
        if let Some(a) = &estimate.adequacy {
            p.alpha = Some(a.alpha);
        }
        let s = match p.streams.get_mut(stream) {
            Some(s) => s,
            None => p
                .streams
                .entry(stream.to_string())
                .or_insert_with(|| DigestStream {
                    stream: stream.to_string(),
                    epoch: None,
                    points: Vec::with_capacity(4),
                }),
        };
        s.epoch = estimate.epoch;
        s.points.push(point);
    }

    /// A stream's fault decision changed: the digest goes out within [`FAULT_FLUSH`].
    pub fn fault_changed(&self) {
        let mut p = self.lock();
        if !p.urgent {
            p.urgent = true;
            self.wake.notify_one();
        }
    }

    /// Takes what was gathered, as messages of at most [`STREAMS_PER_MESSAGE`] streams each,
    /// numbered from `seq` (none when nothing was).
    pub fn take(&self, seq: &mut u64) -> Vec<Digest> {
        let (streams, alpha) = {
            let mut p = self.lock();
            p.urgent = false;
            (std::mem::take(&mut p.streams), p.alpha)
        };
        let mut out = Vec::with_capacity(streams.len().div_ceil(STREAMS_PER_MESSAGE));
        let mut streams = streams.into_values();
        loop {
            let chunk: Vec<DigestStream> = streams.by_ref().take(STREAMS_PER_MESSAGE).collect();
            if chunk.is_empty() {
                return out;
            }
            out.push(Digest {
                daemon: self.daemon.clone(),
                seq: *seq,
                parameters: self.parameters.clone(),
                outputs: self.outputs.clone(),
                alpha,
                streams: chunk,
            });
            *seq += 1;
        }
    }

    /// Waits until the period from `since` is over, or a fault change makes it
    /// [`FAULT_FLUSH`]; false once [`DigestBuffer::stop`] was called.
    fn wait(&self, since: Instant, period: Duration) -> bool {
        let mut p = self.lock();
        let mut fault_at = None;
        loop {
            if p.stop {
                return false;
            }
            if p.urgent && fault_at.is_none() {
                fault_at = Some(Instant::now() + FAULT_FLUSH);
            }
            let due = fault_at.map_or(since + period, |f| f.min(since + period));
            let now = Instant::now();
            if now >= due {
                return true;
            }
            p = self
                .wake
                .wait_timeout(p, due - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    fn stop(&self) {
        self.lock().stop = true;
        self.wake.notify_one();
    }
}

/// The thread that puts a [`DigestBuffer`]'s digests on `<prefix>/@digest/<zid>`.
pub struct DigestPublisher {
    buffer: Arc<DigestBuffer>,
    thread: Option<JoinHandle<()>>,
}

impl DigestPublisher {
    /// Starts putting `buffer`'s digests on `key` through `session`, every `period`.
    pub fn start(
        session: zenoh::Session,
        key: String,
        buffer: Arc<DigestBuffer>,
        period: Duration,
    ) -> DigestPublisher {
        let b = buffer.clone();
        let thread = std::thread::Builder::new()
            .name("kfml-digest".into())
            .spawn(move || {
                // A declared publisher: its route is kept by every session and router on the
                // way (see the stream sink's).
                let publisher = session
                    .declare_publisher(key.clone())
                    .encoding(Encoding::APPLICATION_JSON)
                    .congestion_control(CongestionControl::Block)
                    .wait();
                let publisher = match publisher {
                    Ok(p) => p,
                    Err(e) => {
                        warn!("cannot declare the digest's publisher on {key}: {e}");
                        return;
                    }
                };
                let mut seq = 0;
                let mut since = Instant::now();
                loop {
                    let go_on = b.wait(since, period);
                    since = Instant::now();
                    for d in b.take(&mut seq) {
                        publish(&publisher, &d);
                    }
                    if !go_on {
                        return;
                    }
                }
            })
            .expect("spawn the digest thread");
        DigestPublisher {
            buffer,
            thread: Some(thread),
        }
    }

    /// The buffer the streams' sinks push into.
    pub fn buffer(&self) -> &Arc<DigestBuffer> {
        &self.buffer
    }

    /// Puts what is left and stops the thread (blocks until it has; dropping does the same).
    pub fn stop(self) {
        drop(self);
    }
}

impl Drop for DigestPublisher {
    fn drop(&mut self) {
        self.buffer.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn publish(publisher: &zenoh::pubsub::Publisher<'_>, digest: &Digest) {
    let json = match serde_json::to_vec(digest) {
        Ok(j) => j,
        Err(e) => {
            warn!("writing the digest: {e}");
            return;
        }
    };
    if let Err(e) = publisher.put(json).wait() {
        warn!("publishing the digest on {}: {e}", publisher.key_expr());
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use kfml_core::estimator::{Estimator, EstimatorConfig};
    use kfml_core::model::Model;

    /// The first `n` estimates of case a's data (seed 1), window 10.
    pub(crate) fn estimates(n: usize) -> Vec<Estimate> {
        let root = env!("CARGO_MANIFEST_DIR");
        let text = std::fs::read_to_string(format!("{root}/config/models/robot-joint.json"));
        let model = Arc::new(Model::from_json(&text.unwrap(), "robot-joint.json").unwrap());
        let csv = std::fs::read_to_string(format!("{root}/tests/data/case_a_seed1.data.csv"));
        let data = kfml_core::data::parse_csv(&csv.unwrap(), &model, "case a").unwrap();
        let cfg = EstimatorConfig {
            window: 10,
            ..EstimatorConfig::default()
        };
        let mut est = Estimator::new("robot-1", model.clone(), cfg);
        let (m, r) = (model.m(), model.r());
        (0..n)
            .map(|k| {
                est.step(
                    data.t[k],
                    &data.u[k * m..(k + 1) * m],
                    &data.y[k * r..(k + 1) * r],
                    true,
                )
                .unwrap()
            })
            .collect()
    }

    #[test]
    fn a_digest_holds_every_estimate_once_in_seq_order() {
        let es = estimates(40);
        let b = DigestBuffer::new("z1", vec!["theta".into(), "sigma".into()], vec![]);
        for e in &es {
            b.push("robot-1", e);
            b.push("robot-2", e);
        }
        let mut seq = 7;
        let d = b.take(&mut seq);
        assert_eq!((d.len(), seq), (1, 8));
        let d = &d[0];
        assert_eq!(d.seq, 7);
        assert_eq!(d.streams.len(), 2);
        let s = &d.streams[1];
        assert_eq!(s.stream, "robot-2");
        assert_eq!(s.points.len(), 40);
        for (p, e) in s.points.iter().zip(&es) {
            assert_eq!((p.t, p.seq), (e.t, e.seq));
            assert_eq!(p.p, e.parameters.as_slice());
            assert_eq!(p.std, e.std.as_slice());
            assert_eq!(p.x, e.state.x);
            assert_eq!(p.adequate, e.adequacy.as_ref().map(|a| a.adequate));
        }
        // The last points have adequacy tests: NIS then whiteness per output.
        let (p, e) = (&s.points[39], &es[39]);
        let a = e.adequacy.as_ref().expect("fitted by the 40th sample");
        let pv = p.pv.as_ref().unwrap();
        assert_eq!(pv.len(), 1 + a.whiteness.len());
        assert_eq!(pv[0], a.nis.p_value);
        // Round trip through JSON.
        let back: Digest = serde_json::from_slice(&serde_json::to_vec(d).unwrap()).unwrap();
        assert_eq!(&back, d);
        // Taken: the next digest is empty.
        assert!(b.take(&mut seq).is_empty());
        assert_eq!(seq, 8);
    }

    #[test]
    fn a_large_fleet_is_cut_into_messages() {
        let es = estimates(1);
        let b = DigestBuffer::new("z1", vec!["theta".into(), "sigma".into()], vec![]);
        for i in 0..(2 * STREAMS_PER_MESSAGE + 1) {
            b.push(&format!("robot-{i}"), &es[0]);
        }
        let mut seq = 0;
        let d = b.take(&mut seq);
        let sizes: Vec<usize> = d.iter().map(|d| d.streams.len()).collect();
        assert_eq!(sizes, [STREAMS_PER_MESSAGE, STREAMS_PER_MESSAGE, 1]);
        assert_eq!(d.iter().map(|d| d.seq).collect::<Vec<_>>(), [0, 1, 2]);
    }

    #[test]
    fn a_fault_change_shortens_the_wait() {
        let b = Arc::new(DigestBuffer::new("z1", vec![], vec![]));
        let since = Instant::now();
        let b2 = b.clone();
        let t = std::thread::spawn(move || b2.wait(since, Duration::from_secs(30)));
        std::thread::sleep(Duration::from_millis(50));
        b.fault_changed();
        assert!(t.join().unwrap(), "woken for the fault, not stopped");
        let waited = since.elapsed();
        assert!(waited < Duration::from_secs(5), "waited {waited:?}");
        b.stop();
        assert!(!b.wait(Instant::now(), Duration::from_secs(30)));
    }
}
