//! The Zenoh command-line flags shared by `kfml serve` and `sim-publisher` (SPEC §5), turned
//! into a [`zenoh::Config`] in one place.
//!
//! The flags follow the Zenoh examples' `CommonArgs`: `-m/--mode`, `-e/--connect`,
//! `-l/--listen`, `--no-multicast-scouting`, `--zenoh-config FILE` and `--cfg KEY:VALUE`.
//! Two defaults differ from Zenoh's when no Zenoh config file is given, both learnt the hard way
//! on loopback:
//! - a peer that only connects (`-e` without `-l`) listens nowhere (`listen/endpoints: []`);
//!   Zenoh's default would also listen on `tcp/[::]:0`, i.e. on every interface;
//! - the connect retry starts at 100 ms and backs off to 1 s (Zenoh: 1 s to 4 s), so a peer
//!   started a moment before its listener loses a fraction of a second, not several.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

/// The Zenoh session mode (`-m`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// A peer: talks to other peers directly, may listen.
    Peer,
    /// A client: connects to exactly one peer or router.
    Client,
}

impl Mode {
    /// The mode's name in a Zenoh config.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
        }
    }
}

/// Initial connect retry period set when no Zenoh config file is given, ms.
pub const CONNECT_RETRY_INIT_MS: u64 = 100;
/// Longest connect retry period set when no Zenoh config file is given, ms.
pub const CONNECT_RETRY_MAX_MS: u64 = 1000;

/// Zenoh session flags (clap `#[command(flatten)]`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// Zenoh session mode.
    #[arg(short = 'm', long, value_enum)]
    pub mode: Option<Mode>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(short = 'e', long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(short = 'l', long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Disable multicast scouting (peers then only meet through -e/-l endpoints).
    #[arg(long)]
    pub no_multicast_scouting: bool,
    /// A Zenoh configuration file (JSON5); the other Zenoh flags override it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// A Zenoh configuration entry KEY:VALUE with a JSON5 value, e.g.
    /// `--cfg 'transport/link/tx/lease:5000'` (repeatable, applied last).
    #[arg(long = "cfg", value_name = "KEY:VALUE")]
    pub cfg: Vec<String>,
}

/// JSON text of a list of strings (valid JSON5).
fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).expect("strings serialise")
}

/// Inserts a JSON5 value, naming what asked for it in the error.
fn insert(config: &mut zenoh::Config, key: &str, value: &str, what: &str) -> Result<()> {
    config
        .insert_json5(key, value)
        .map_err(anyhow::Error::from_boxed)
        .with_context(|| format!("{what}: cannot set Zenoh {key} to {value}"))
}

impl ZenohArgs {
    /// The Zenoh config of these flags. `fallback_file` is a Zenoh config file to use when
    /// `--zenoh-config` is not given (e.g. named by kfml's own config file).
    pub fn to_config_with(&self, fallback_file: Option<&std::path::Path>) -> Result<zenoh::Config> {
        let file = self.zenoh_config.as_deref().or(fallback_file);
        let mut config = match file {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(anyhow::Error::from_boxed)
                .with_context(|| format!("Zenoh config file {}", path.display()))?,
            None => zenoh::Config::default(),
        };
        if let Some(mode) = self.mode {
            insert(
                &mut config,
                "mode",
                &format!("\"{}\"", mode.as_str()),
                "--mode",
            )?;
        }
        if !self.connect.is_empty() {
            insert(
                &mut config,
                "connect/endpoints",
                &json_list(&self.connect),
                "--connect",
            )?;
        }
        if !self.listen.is_empty() {
            insert(
                &mut config,
                "listen/endpoints",
                &json_list(&self.listen),
                "--listen",
            )?;
        }
        if file.is_none() {
            let peer = self.mode.is_none_or(|m| m == Mode::Peer);
            if peer && !self.connect.is_empty() && self.listen.is_empty() {
                // Zenoh's peer default also listens on tcp/[::]:0 (every interface).
                insert(&mut config, "listen/endpoints", "[]", "--connect")?;
            }
            // `connect/retry` is unset by default: set it whole (its sub-keys alone are
            // "unknown keys" to insert_json5).
            let retry = format!(
                "{{period_init_ms: {CONNECT_RETRY_INIT_MS}, period_max_ms: {CONNECT_RETRY_MAX_MS}, \
                 period_increase_factor: 2}}"
            );
            insert(&mut config, "connect/retry", &retry, "default")?;
        }
        if self.no_multicast_scouting {
            insert(
                &mut config,
                "scouting/multicast/enabled",
                "false",
                "--no-multicast-scouting",
            )?;
        }
        for entry in &self.cfg {
            let Some((key, value)) = entry.split_once(':') else {
                bail!("--cfg {entry:?}: expected KEY:VALUE (VALUE in JSON5)");
            };
            insert(&mut config, key, value, &format!("--cfg {entry:?}"))?;
        }
        Ok(config)
    }

    /// The Zenoh config of these flags.
    pub fn to_config(&self) -> Result<zenoh::Config> {
        self.to_config_with(None)
    }

    /// Flags for a loopback peer: listens on `listen` (if any), connects to `connect`, no
    /// multicast scouting (what the demo and the tests use).
    pub fn loopback(listen: Option<u16>, connect: Option<u16>) -> ZenohArgs {
        ZenohArgs {
            mode: Some(Mode::Peer),
            connect: connect
                .map(|p| vec![format!("tcp/127.0.0.1:{p}")])
                .unwrap_or_default(),
            listen: listen
                .map(|p| vec![format!("tcp/127.0.0.1:{p}")])
                .unwrap_or_default(),
            no_multicast_scouting: true,
            ..ZenohArgs::default()
        }
    }
}

/// A free TCP port on 127.0.0.1 (bound to port 0, read, released).
pub fn free_local_port() -> Result<u16> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").context("cannot bind 127.0.0.1:0")?;
    Ok(listener.local_addr()?.port())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn get(c: &zenoh::Config, key: &str) -> String {
        c.get_json(key).unwrap()
    }

    #[test]
    fn connecting_peer_listens_nowhere_and_retries_fast() {
        let c = ZenohArgs::loopback(None, Some(7447)).to_config().unwrap();
        assert_eq!(get(&c, "mode"), "\"peer\"");
        assert_eq!(get(&c, "connect/endpoints"), "[\"tcp/127.0.0.1:7447\"]");
        assert_eq!(get(&c, "listen/endpoints"), "[]");
        assert_eq!(get(&c, "scouting/multicast/enabled"), "false");
        assert!(
            get(&c, "connect/retry").contains("\"period_init_ms\":100"),
            "{}",
            get(&c, "connect/retry")
        );
    }

    #[test]
    fn listener_keeps_its_endpoint() {
        let c = ZenohArgs::loopback(Some(7000), None).to_config().unwrap();
        assert_eq!(get(&c, "listen/endpoints"), "[\"tcp/127.0.0.1:7000\"]");
    }

    #[test]
    fn cfg_entries_apply_and_bad_ones_are_named() {
        let mut a = ZenohArgs {
            cfg: vec!["scouting/gossip/enabled:false".into()],
            ..ZenohArgs::default()
        };
        let c = a.to_config().unwrap();
        assert_eq!(get(&c, "scouting/gossip/enabled"), "false");
        a.cfg = vec!["no-colon".into()];
        let e = format!("{:#}", a.to_config().unwrap_err());
        assert!(e.contains("--cfg \"no-colon\""), "{e}");
        a.cfg = vec!["mode:\"bogus\"".into()];
        assert!(a.to_config().is_err());
    }

    #[test]
    fn missing_zenoh_config_file_is_named() {
        let a = ZenohArgs {
            zenoh_config: Some("no/such/zenoh.json5".into()),
            ..ZenohArgs::default()
        };
        let e = format!("{:#}", a.to_config().unwrap_err());
        assert!(e.contains("no/such/zenoh.json5"), "{e}");
    }
}
