//! Where a stream's outputs go: the [`OutputSink`] trait (the daemon's Zenoh publisher and test
//! recorder implement it) and [`JsonLines`], the JSON-lines writer of `kfml fit`.
//!
//! The core opens nothing: a [`JsonLines`] writes to whatever [`Write`] it is handed.

use std::io::{self, Write};

use crate::baseline::Baseline;
use crate::monitor::Output;
use crate::wire::{Estimate, FaultEvent};

/// The outputs of one stream, taken in `seq` order. A sink may block but must not drop an
/// output silently: a failed write is an error.
pub trait OutputSink {
    /// Why a write failed.
    type Error;

    /// Takes one estimate.
    fn estimate(&mut self, estimate: &Estimate) -> Result<(), Self::Error>;

    /// Takes one change of the fault decision.
    fn fault(&mut self, event: &FaultEvent) -> Result<(), Self::Error>;

    /// Takes a stream's baseline when it is learnt (nothing by default).
    fn baseline(&mut self, baseline: &Baseline) -> Result<(), Self::Error> {
        let _ = baseline;
        Ok(())
    }

    /// Takes a stream's checkpoint (a daemon in a fleet puts one every few estimates; nothing
    /// by default).
    fn checkpoint(&mut self, checkpoint: &crate::wire::Checkpoint) -> Result<(), Self::Error> {
        let _ = checkpoint;
        Ok(())
    }

    /// Takes what one measurement gave: its estimate, then its fault event and its learnt
    /// baseline if there are.
    fn output(&mut self, output: &Output) -> Result<(), Self::Error> {
        self.estimate(&output.estimate)?;
        if let Some(event) = &output.fault {
            self.fault(event)?;
        }
        match &output.baseline {
            Some(b) => self.baseline(b),
            None => Ok(()),
        }
    }
}

/// JSON lines: each estimate as one JSON object and a newline on `estimates`, each fault event
/// likewise on `faults` (e.g. [`io::sink()`] to drop them). The objects are the wire payloads.
#[derive(Debug)]
pub struct JsonLines<E, F> {
    estimates: E,
    faults: F,
}

impl<E: Write, F: Write> JsonLines<E, F> {
    /// Writes estimates to `estimates` and fault events to `faults`.
    pub fn new(estimates: E, faults: F) -> Self {
        JsonLines { estimates, faults }
    }

    /// The two writers back, unflushed.
    pub fn into_inner(self) -> (E, F) {
        (self.estimates, self.faults)
    }
}

/// Writes `value` as one JSON line.
fn line<T: serde::Serialize>(out: &mut impl Write, value: &T) -> io::Result<()> {
    serde_json::to_writer(&mut *out, value)?;
    out.write_all(b"\n")
}

impl<E: Write, F: Write> OutputSink for JsonLines<E, F> {
    type Error = io::Error;

    fn estimate(&mut self, estimate: &Estimate) -> io::Result<()> {
        line(&mut self.estimates, estimate)
    }

    fn fault(&mut self, event: &FaultEvent) -> io::Result<()> {
        line(&mut self.faults, event)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::estimator::{Estimator, EstimatorConfig};
    use crate::monitor::Monitor;
    use crate::testdata::{case_data, robot};

    #[test]
    fn json_lines_are_the_payloads_one_per_line() {
        let data = case_data("a");
        let est = Estimator::new("robot", Arc::new(robot()), EstimatorConfig::default());
        let mut monitor = Monitor::new(est);
        let mut out = JsonLines::new(Vec::new(), Vec::new());
        let mut outs = vec![];
        for k in 0..data.len() {
            let o = monitor.step_data(&data, k).unwrap();
            out.output(&o).unwrap();
            outs.push(o);
        }
        let (estimates, faults) = out.into_inner();
        let estimates = String::from_utf8(estimates).unwrap();
        let faults = String::from_utf8(faults).unwrap();
        assert!(estimates.ends_with('\n') && faults.ends_with('\n'));
        let lines: Vec<&str> = estimates.lines().collect();
        assert_eq!(lines.len(), data.len());
        for (l, o) in lines.iter().zip(&outs) {
            assert_eq!(*l, serde_json::to_string(&o.estimate).unwrap());
        }
        let events: Vec<String> = outs
            .iter()
            .filter_map(|o| o.fault.as_ref())
            .map(|f| serde_json::to_string(f).unwrap())
            .collect();
        assert!(!events.is_empty());
        assert_eq!(faults.lines().collect::<Vec<_>>(), events);
    }

    #[test]
    fn a_failed_write_is_an_error() {
        struct Full;
        impl Write for Full {
            fn write(&mut self, _: &[u8]) -> io::Result<usize> {
                Err(io::Error::new(io::ErrorKind::StorageFull, "full"))
            }
            fn flush(&mut self) -> io::Result<()> {
                Ok(())
            }
        }
        let data = case_data("a");
        let est = Estimator::new("robot", Arc::new(robot()), EstimatorConfig::default());
        let o = Monitor::new(est).step_data(&data, 0).unwrap();
        let err = JsonLines::new(Full, io::sink()).output(&o).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::StorageFull);
    }
}
