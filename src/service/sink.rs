//! Where a stream's estimates and fault events go: Zenoh in production, memory in tests.
//!
//! The fit worker threads push into a [`StreamSink`] (the core's [`OutputSink`]), one stream at
//! a time, in `seq` order; a sink may block (Zenoh's `CongestionControl::Block` does when the
//! link is full) but must not drop anything silently: an error is returned, counted and logged.

use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use kfml_core::baseline::Baseline;
use kfml_core::sink::OutputSink;
use kfml_core::wire::{Checkpoint, Estimate, FaultEvent};

use super::digest::DigestBuffer;
use super::ros2::DiagnosticsBoard;

/// Opens the outputs of a stream (called once per stream, from a worker thread).
pub trait Sink: Send + Sync + 'static {
    /// The outputs of stream `stream`.
    fn open(&self, stream: &str) -> Result<Box<dyn StreamSink>>;
}

/// The outputs of one stream: an [`OutputSink`] whose errors are [`anyhow::Error`]s, movable
/// to whichever worker thread runs the stream.
pub trait StreamSink: OutputSink<Error = anyhow::Error> + Send {}

impl<T: OutputSink<Error = anyhow::Error> + Send> StreamSink for T {}

/// Publishes on `<prefix>/<stream>/estimate`, `<prefix>/<stream>/fault`, when a baseline
/// is learnt `<prefix>/<stream>/baseline`, and in fleet mode `<prefix>/<stream>/checkpoint`; JSON,
/// `CongestionControl::Block`. With a [`DigestBuffer`], every estimate also goes into the
/// daemon's digest; with a [`DiagnosticsBoard`], onto the ROS 2 diagnostics.
///
/// Each key through a publisher declared on its first use (`estimate` at once, `checkpoint` in
/// fleet mode, `fault` and `baseline` when there is one), undeclared when the stream's sink
/// goes: a put on a key that no session declared anything for has its route computed anew in
/// every session and router it crosses, by matching it against every stream's entry in the
/// routing tables (which the robot-side publishers' declarations fill anyway); a declared
/// publisher makes each of them keep a resource for the key and reuse its route (see
/// [`super::declared`] for the receiving side).
#[derive(Clone)]
pub struct ZenohSink {
    session: zenoh::Session,
    prefix: String,
    /// Whether the output keys get declared publishers (else plain puts).
    declare: bool,
    digest: Option<Arc<DigestBuffer>>,
    diagnostics: Option<Arc<DiagnosticsBoard>>,
}

impl ZenohSink {
    /// A sink publishing through `session` under `prefix`.
    pub fn new(session: zenoh::Session, prefix: &str) -> ZenohSink {
        ZenohSink {
            session,
            prefix: prefix.to_string(),
            declare: true,
            digest: None,
            diagnostics: None,
        }
    }

    /// Plain `Session::put`s instead of declared publishers (`declare_keys` off).
    pub fn undeclared(mut self) -> ZenohSink {
        self.declare = false;
        self
    }

    /// Also keeps every stream's latest estimate on `board`, for `/diagnostics`.
    pub fn with_diagnostics(mut self, board: Arc<DiagnosticsBoard>) -> ZenohSink {
        self.diagnostics = Some(board);
        self
    }

    /// Also gathers every estimate into `digest`.
    pub fn with_digest(mut self, digest: Arc<DigestBuffer>) -> ZenohSink {
        self.digest = Some(digest);
        self
    }

    fn key(&self, stream: &str, suffix: &str) -> Result<KeyExpr<'static>> {
        let key = format!("{}/{stream}/{suffix}", self.prefix);
        KeyExpr::new(key.clone())
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("invalid key {key:?}"))
    }
}

impl Sink for ZenohSink {
    fn open(&self, stream: &str) -> Result<Box<dyn StreamSink>> {
        Ok(Box::new(ZenohStreamSink {
            session: self.session.clone(),
            estimate: Output::new(self.key(stream, "estimate")?, self.declare),
            fault: Output::new(self.key(stream, "fault")?, self.declare),
            baseline: Output::new(self.key(stream, "baseline")?, self.declare),
            checkpoint: Output::new(self.key(stream, "checkpoint")?, self.declare),
            estimate_len: 0,
            digest: self.digest.clone(),
            diagnostics: self.diagnostics.clone(),
        }))
    }
}

/// One output key of a stream and its publisher, declared on the first put (with `declare`).
struct Output {
    key: KeyExpr<'static>,
    declare: bool,
    publisher: Option<Publisher<'static>>,
}

impl Output {
    fn new(key: KeyExpr<'static>, declare: bool) -> Output {
        Output {
            key,
            declare,
            publisher: None,
        }
    }

    fn put(&mut self, session: &zenoh::Session, json: Vec<u8>) -> Result<()> {
        if !self.declare {
            return session
                .put(&self.key, json)
                .encoding(Encoding::APPLICATION_JSON)
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(anyhow::Error::from_boxed)
                .with_context(|| format!("publishing on {}", self.key));
        }
        if self.publisher.is_none() {
            let p = session
                .declare_publisher(self.key.clone())
                .encoding(Encoding::APPLICATION_JSON)
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(anyhow::Error::from_boxed)
                .with_context(|| format!("cannot declare a publisher on {}", self.key))?;
            self.publisher = Some(p);
        }
        let p = self.publisher.as_ref().expect("declared above");
        p.put(json)
            .wait()
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("publishing on {}", self.key))
    }
}

struct ZenohStreamSink {
    session: zenoh::Session,
    estimate: Output,
    fault: Output,
    baseline: Output,
    checkpoint: Output,
    /// Length of the last estimate's JSON: the next one is written into a buffer of about that
    /// size at once (≈ 3.5 kB with the smoothed window; grown by doubling it was copied 6 times).
    estimate_len: usize,
    digest: Option<Arc<DigestBuffer>>,
    diagnostics: Option<Arc<DiagnosticsBoard>>,
}

impl Drop for ZenohStreamSink {
    /// Undeclares the stream's publishers: on a Tokio runtime (an eviction; a Zenoh callback,
    /// where an undeclaration would wait for the routing tables its caller holds) by a task,
    /// else at once.
    fn drop(&mut self) {
        let publishers: Vec<Publisher<'static>> = [
            &mut self.estimate,
            &mut self.fault,
            &mut self.baseline,
            &mut self.checkpoint,
        ]
        .into_iter()
        .filter_map(|o| o.publisher.take())
        .collect();
        if publishers.is_empty() {
            return;
        }
        match tokio::runtime::Handle::try_current() {
            Ok(rt) => {
                rt.spawn(async move {
                    for p in publishers {
                        let _ = p.undeclare().await;
                    }
                });
            }
            Err(_) => {
                for p in publishers {
                    let _ = p.undeclare().wait();
                }
            }
        }
    }
}

impl OutputSink for ZenohStreamSink {
    type Error = anyhow::Error;

    fn estimate(&mut self, estimate: &Estimate) -> Result<()> {
        // The same serialisation as `kfml fit` prints.
        let mut json = Vec::with_capacity(self.estimate_len + self.estimate_len / 8 + 64);
        serde_json::to_writer(&mut json, estimate)?;
        self.estimate_len = json.len();
        self.estimate.put(&self.session, json)?;
        if let Some(d) = &self.digest {
            d.push(&estimate.stream, estimate);
        }
        if let Some(d) = &self.diagnostics {
            d.update(estimate);
        }
        Ok(())
    }

    fn fault(&mut self, event: &FaultEvent) -> Result<()> {
        let json = serde_json::to_vec(event)?;
        self.fault.put(&self.session, json)?;
        if let Some(d) = &self.digest {
            d.fault_changed();
        }
        if let Some(d) = &self.diagnostics {
            d.fault_changed(&event.stream);
        }
        Ok(())
    }

    fn baseline(&mut self, baseline: &Baseline) -> Result<()> {
        let json = serde_json::to_vec(baseline)?;
        self.baseline.put(&self.session, json)
    }

    fn checkpoint(&mut self, checkpoint: &Checkpoint) -> Result<()> {
        let json = serde_json::to_vec(checkpoint)?;
        self.checkpoint.put(&self.session, json)
    }
}

/// What a [`MemorySink`] recorded, in publication order.
#[derive(Debug, Clone, Default)]
pub struct Recorded {
    /// Every estimate.
    pub estimates: Vec<Estimate>,
    /// Every fault event.
    pub faults: Vec<FaultEvent>,
    /// Every learnt baseline.
    pub baselines: Vec<Baseline>,
    /// Every checkpoint (fleet mode).
    pub checkpoints: Vec<Checkpoint>,
}

/// A sink that records everything in memory (tests, embedding).
#[derive(Debug, Clone, Default)]
pub struct MemorySink {
    /// The recording, shared by every stream.
    pub recorded: Arc<Mutex<Recorded>>,
}

impl Sink for MemorySink {
    fn open(&self, _stream: &str) -> Result<Box<dyn StreamSink>> {
        Ok(Box::new(self.clone()))
    }
}

impl OutputSink for MemorySink {
    type Error = anyhow::Error;

    fn estimate(&mut self, estimate: &Estimate) -> Result<()> {
        let mut r = self.recorded.lock().unwrap_or_else(|p| p.into_inner());
        r.estimates.push(estimate.clone());
        Ok(())
    }

    fn fault(&mut self, event: &FaultEvent) -> Result<()> {
        let mut r = self.recorded.lock().unwrap_or_else(|p| p.into_inner());
        r.faults.push(event.clone());
        Ok(())
    }

    fn baseline(&mut self, baseline: &Baseline) -> Result<()> {
        let mut r = self.recorded.lock().unwrap_or_else(|p| p.into_inner());
        r.baselines.push(baseline.clone());
        Ok(())
    }

    fn checkpoint(&mut self, checkpoint: &Checkpoint) -> Result<()> {
        let mut r = self.recorded.lock().unwrap_or_else(|p| p.into_inner());
        r.checkpoints.push(checkpoint.clone());
        Ok(())
    }
}
