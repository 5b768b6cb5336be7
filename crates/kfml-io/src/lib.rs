//! # kfml-io — the I/O shared by the `kfml` command and `sim-publisher`
//!
//! - [`files`]: loading model, scenario and data files, naming the file in every error;
//! - [`zenoh_args`]: the Zenoh flags every command takes (`-m`, `-e`, `-l`,
//!   `--no-multicast-scouting`, `--zenoh-config`, `--cfg`) turned into one `zenoh::Config`;
//! - [`logging`]: `--log-format text|json` and the `tracing` subscriber;
//! - [`simpub`]: publishing simulated streams (the core's simulator) over Zenoh, used by
//!   `sim-publisher` and `kfml demo`;
//! - [`shutdown_signal`]: SIGINT / SIGTERM as a future;
//! - [`since_epoch`]: the wall clock.
//!
//! It depends on the estimation core (`kfml-core`) and on Zenoh, never on the daemon.

pub mod files;
pub mod logging;
pub mod simpub;
pub mod zenoh_args;

use tracing::warn;

/// The wall clock: the time since the Unix epoch (zero for a clock set before it).
pub fn since_epoch() -> std::time::Duration {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
}

/// Resolves on SIGINT or SIGTERM (Ctrl-C only, off Unix).
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(e) => {
                warn!("cannot listen for SIGTERM: {e}");
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
