//! A CPU wake-up latency request held while the daemon runs (Linux PM QoS,
//! `/dev/cpu_dma_latency`): the kernel keeps every CPU out of idle states whose exit takes
//! longer than the requested bound, for as long as the file stays open.
//!
//! Why: at 10 Hz the daemon and its clients are idle between samples, and on a VM an idle vCPU
//! halts; each of the ≈ 5 thread hand-offs between a measurement's `put` and its estimate's
//! receipt then pays a wake-up. Measured on this project's 2-vCPU VM (`cargo bench --bench
//! e2e -- latency`): the daemon's added latency p50 0.94 ms without, 0.51 ms with a 0 µs
//! request, Zenoh's two-hop floor 0.61 → 0.36 ms. The price is power: idle CPUs poll instead
//! of sleeping. Opening the device needs root (or a udev rule granting it); without it the
//! daemon logs a warning and runs without the request.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};

/// The PM QoS device of the CPU wake-up latency.
pub const CPU_DMA_LATENCY: &str = "/dev/cpu_dma_latency";

/// An open wake-up latency request; dropping it (closing the file) withdraws it.
#[derive(Debug)]
pub struct WakeupLatency {
    _file: File,
    /// The requested bound, µs.
    pub us: u32,
}

/// Requests wake-ups within `us` microseconds through the PM QoS file `path` (normally
/// [`CPU_DMA_LATENCY`]): writes the bound as a native-endian 32-bit integer and keeps the file
/// open.
pub fn hold(path: &Path, us: u32) -> Result<WakeupLatency> {
    let value = i32::try_from(us)
        .with_context(|| format!("cpu_latency_us {us} is out of range (at most {})", i32::MAX))?;
    let mut file = OpenOptions::new()
        .write(true)
        .open(path)
        .with_context(|| format!("cannot open {} (root needed)", path.display()))?;
    file.write_all(&value.to_ne_bytes())
        .with_context(|| format!("cannot write the request to {}", path.display()))?;
    Ok(WakeupLatency { _file: file, us })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_request_is_written_as_a_native_32_bit_integer() {
        let path = std::env::temp_dir().join(format!("kfml-pmqos-{}", std::process::id()));
        std::fs::write(&path, b"").unwrap();
        let held = hold(&path, 50).unwrap();
        assert_eq!(held.us, 50);
        assert_eq!(std::fs::read(&path).unwrap(), 50i32.to_ne_bytes());
        drop(held);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_missing_device_is_an_error_that_names_it() {
        let err = hold(Path::new("/nonexistent/cpu_dma_latency"), 0).unwrap_err();
        assert!(
            format!("{err:#}").contains("/nonexistent/cpu_dma_latency"),
            "{err:#}"
        );
        let err = hold(Path::new("/nonexistent"), u32::MAX).unwrap_err();
        assert!(format!("{err:#}").contains("out of range"), "{err:#}");
    }
}
