//! Where a stream's estimates and fault events go: Zenoh in production, memory in tests.
//!
//! The fit workers push into a [`StreamSink`] from a blocking thread, one stream at a time, in
//! `seq` order; a sink may block (Zenoh's `CongestionControl::Block` does when the link is
//! full) but must not drop anything silently: an error is returned, counted and logged.

use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::wire::{Estimate, FaultEvent};

/// Opens the outputs of a stream (called once per stream, from a worker thread).
pub trait Sink: Send + Sync + 'static {
    /// The outputs of stream `stream`.
    fn open(&self, stream: &str) -> Result<Box<dyn StreamSink>>;
}

/// The outputs of one stream.
pub trait StreamSink: Send {
    /// Publishes one estimate.
    fn estimate(&mut self, estimate: &Estimate) -> Result<()>;
    /// Publishes a change of the fault decision.
    fn fault(&mut self, event: &FaultEvent) -> Result<()>;
}

/// Publishes on `<prefix>/<stream>/estimate` and `<prefix>/<stream>/fault`, JSON,
/// `CongestionControl::Block`.
#[derive(Clone)]
pub struct ZenohSink {
    session: zenoh::Session,
    prefix: String,
}

impl ZenohSink {
    /// A sink publishing through `session` under `prefix`.
    pub fn new(session: zenoh::Session, prefix: &str) -> ZenohSink {
        ZenohSink {
            session,
            prefix: prefix.to_string(),
        }
    }

    fn publisher(&self, key: String) -> Result<zenoh::pubsub::Publisher<'static>> {
        self.session
            .declare_publisher(key.clone())
            .encoding(Encoding::APPLICATION_JSON)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("cannot declare a publisher on {key}"))
    }
}

impl Sink for ZenohSink {
    fn open(&self, stream: &str) -> Result<Box<dyn StreamSink>> {
        Ok(Box::new(ZenohStreamSink {
            estimate: self.publisher(format!("{}/{stream}/estimate", self.prefix))?,
            fault: self.publisher(format!("{}/{stream}/fault", self.prefix))?,
        }))
    }
}

struct ZenohStreamSink {
    estimate: zenoh::pubsub::Publisher<'static>,
    fault: zenoh::pubsub::Publisher<'static>,
}

impl StreamSink for ZenohStreamSink {
    fn estimate(&mut self, estimate: &Estimate) -> Result<()> {
        // The same serialisation as `kfml fit` prints.
        let json = serde_json::to_string(estimate)?;
        self.estimate
            .put(json)
            .wait()
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("publishing on {}", self.estimate.key_expr()))
    }

    fn fault(&mut self, event: &FaultEvent) -> Result<()> {
        let json = serde_json::to_string(event)?;
        self.fault
            .put(json)
            .wait()
            .map_err(anyhow::Error::from_boxed)
            .with_context(|| format!("publishing on {}", self.fault.key_expr()))
    }
}

/// What a [`MemorySink`] recorded, in publication order.
#[derive(Debug, Clone, Default)]
pub struct Recorded {
    /// Every estimate.
    pub estimates: Vec<Estimate>,
    /// Every fault event.
    pub faults: Vec<FaultEvent>,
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

impl StreamSink for MemorySink {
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
}
