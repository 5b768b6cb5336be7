//! The daemon's configuration: the `kfml serve -c kfml.json` file, merged with the command line.
//!
//! Precedence: built-in defaults < the config file < command-line flags. The file is JSON, read
//! with `deny_unknown_fields`, so a misspelt key is an error that names the file and the key.
//! Paths in the file (`model`, `zenoh_config`) are relative to the file's directory.
//!
//! Keys (all optional; defaults in parentheses):
//! - `model` — the model file every stream uses (no default: `--model` is then required);
//! - `prefix` — the key prefix of every topic (default `kfml`);
//! - `max_streams` — streams the daemon keeps state for; samples of further streams are refused
//!   and counted (default 1024);
//! - `input_wait_ms` — how long a measurement waits (wall clock, from its arrival) for the
//!   input it needs before the last input is held (default 100);
//! - `input_pairing` — which input a measurement at t_k waits for: `current` (one with
//!   timestamp ≥ t_k, exact for the estimator's zero-order hold) or `previous` (≥ t_{k−1}, the
//!   literal rule of SPEC §4) (default `current`);
//! - `max_payload_bytes` — larger samples are rejected before parsing (default 65536);
//! - `max_queue` — accepted measurements waiting per stream beyond which new ones are refused
//!   as `queue_full` (default 100000);
//! - `workers` — fit workers, 0 = one per core (default 0);
//! - `catch_up_ms` — when a stream's fits fall behind, a queued measurement that has waited
//!   less than this is still fitted; older ones are stepped without a fit when newer ones wait
//!   (the newest window wins) (default 200: bursts are absorbed, latency under overload stays bounded by it);
//! - `search_defer_ms` — a measurement that has waited this long when its alarm window comes
//!   up defers the change-point search to a later alarm window (default 20);
//! - `digest_ms` — every this many ms the daemon puts its digest on `<prefix>/@digest/<zid>`:
//!   every estimate of the period without its smoothed window, in one message per 250 streams
//!   (and 20 ms after a change of a fault decision); 0 = no digest (default 100; see
//!   [`crate::service::digest`]);
//! - `drain_timeout_ms` — at shutdown, how long queued and in-flight fits may take to finish
//!   and publish; what is left then is dropped and counted (default 1000, so that `kfml serve`
//!   exits within 2 s of SIGTERM);
//! - `idle_timeout_ms` — a stream with no accepted sample and no work for this long is evicted
//!   (its state freed; it starts afresh if it comes back); 0 = never (default 600000);
//! - `on_time_reset` — what a sample whose `t` is more than `time_reset_s` before the stream's
//!   last one means: `reject` (SPEC §4: a time-order error, counted) or `restart` (the
//!   publisher restarted its clock: the stream's window and filter start over, `seq` goes on)
//!   (default `reject`);
//! - `time_reset_s` — the backward jump of `t`, seconds, beyond which `on_time_reset` applies;
//!   smaller steps back are always time-order errors (default 1.0);
//! - `cpu_latency_us` — hold a Linux PM QoS request that keeps the CPUs' wake-up from idle
//!   within this many µs while the daemon runs (`/dev/cpu_dma_latency`, root needed; see
//!   [`crate::service::wakeup`]): at low sample rates it halves the added latency on a VM, at
//!   the price of idle CPUs polling (default null: no request);
//! - `zenoh_config` — a Zenoh config file (JSON5) used when `--zenoh-config` is not given;
//! - `baseline_dir` — a folder where each stream's learnt baseline is written (`<stream>.json`)
//!   and from which the baselines are reloaded at start (default null: not stored);
//! - `fleet` — share the streams with every other `kfml serve` on the prefix ([`FleetFile`]:
//!   `enabled`, default false, the daemon owning every stream; `checkpoint_every`,
//!   `recover_timeout_ms`, `join_wait_ms`);
//! - `estimator` — the estimator settings, [`EstimatorSettings`]: the keys are its fields and
//!   are also the estimator flags (`alpha_name`, `--alpha-name`); unset keys keep
//!   [`EstimatorConfig::default`] (the README's configuration table lists the defaults, and
//!   `tests/ux.rs` checks it against both).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use crate::cli::{estimator_config, EstimatorSettings, SettingsOrigin};
use kfml_core::estimator::EstimatorConfig;
use kfml_core::model::Model;
use kfml_io::files::{load_model, read_text};
use kfml_io::zenoh_args::ZenohArgs;

pub use kfml_core::keys::{validate_chunk, validate_prefix, DEFAULT_PREFIX, MAX_STREAM_ID_BYTES};
/// Default `max_streams`.
pub const DEFAULT_MAX_STREAMS: usize = 1024;
/// Default `input_wait_ms`.
pub const DEFAULT_INPUT_WAIT_MS: u64 = 100;
/// Default `max_payload_bytes` (64 KiB).
pub const DEFAULT_MAX_PAYLOAD_BYTES: usize = 64 * 1024;
/// Default `max_queue`.
pub const DEFAULT_MAX_QUEUE: usize = 100_000;
/// Default `catch_up_ms`.
pub const DEFAULT_CATCH_UP_MS: u64 = 200;
/// Default `search_defer_ms`: a tenth of the default `catch_up_ms`.
pub const DEFAULT_SEARCH_DEFER_MS: u64 = 20;
/// Default `digest_ms`.
pub const DEFAULT_DIGEST_MS: u64 = 100;
/// Default `drain_timeout_ms`.
pub const DEFAULT_DRAIN_TIMEOUT_MS: u64 = 1000;
/// Default `idle_timeout_ms` (10 minutes).
pub const DEFAULT_IDLE_TIMEOUT_MS: u64 = 600_000;
/// Default `fleet.checkpoint_every`: estimates between two checkpoints of a stream.
pub const DEFAULT_CHECKPOINT_EVERY: u64 = 10;
/// Default `fleet.recover_timeout_ms`: how long a takeover waits for the checkpoint and the
/// publisher's cache.
pub const DEFAULT_RECOVER_TIMEOUT_MS: u64 = 2000;
/// Default `fleet.join_wait_ms`: the longest a daemon that finds a fleet running holds its
/// token back while the samples it keeps of its future streams grow to a span.
pub const DEFAULT_JOIN_WAIT_MS: u64 = 30_000;
/// Default `time_reset_s`.
pub const DEFAULT_TIME_RESET_S: f64 = 1.0;

/// What a sample whose `t` jumps back by more than `time_reset_s` means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OnTimeReset {
    /// A time-order error like any other (SPEC §4): rejected and counted.
    #[default]
    Reject,
    /// A new time sequence (the publisher restarted): the stream's filter and window start
    /// over, `seq` continues, and the reset is counted (`time_resets`).
    Restart,
}

/// Whether the daemon declares each stream's keys to Zenoh (see the README's "Routing from
/// declared keys").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DeclareKeys {
    /// Declared when the daemon is a Zenoh client (behind a router) or in fleet mode: there the
    /// routes of undeclared keys are computed for every sample; a peer reached by plain
    /// publishers has its samples' routes cached already and keeps the memory.
    #[default]
    Auto,
    /// Always declared (e.g. a peer daemon fed by AdvancedPublishers).
    Always,
    /// Never declared.
    Never,
}

fn parse_declare_keys(s: &str) -> Result<DeclareKeys, String> {
    match s {
        "auto" => Ok(DeclareKeys::Auto),
        "always" => Ok(DeclareKeys::Always),
        "never" => Ok(DeclareKeys::Never),
        _ => Err(format!(
            "unknown declare_keys {s:?} (expected auto, always or never)"
        )),
    }
}

/// Which input a measurement at t_k waits for before it is processed (SPEC §4 pairing rule).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InputPairing {
    /// An input with timestamp ≥ t_k: the input in force at t_k is then known for sure, which
    /// is what `Estimator::step(t_k, u_k, …)` stores for the next interval (and D u_k needs).
    #[default]
    Current,
    /// An input with timestamp ≥ t_{k−1} (SPEC §4 literally): one sample less latency when a
    /// controller publishes u_k after y_k, but u_k may then be stale by one sample.
    Previous,
}

/// The config file, as written (`kfml serve -c FILE`).
#[derive(Debug, Clone, Default, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigFile {
    /// Model file, relative to the config file's directory.
    pub model: Option<PathBuf>,
    /// Key prefix.
    pub prefix: Option<String>,
    /// Streams with state; the rest are refused.
    pub max_streams: Option<usize>,
    /// Wait for a measurement's input, ms.
    pub input_wait_ms: Option<u64>,
    /// Which input a measurement waits for.
    pub input_pairing: Option<InputPairing>,
    /// Largest accepted payload, bytes.
    pub max_payload_bytes: Option<usize>,
    /// Largest per-stream queue of accepted measurements.
    pub max_queue: Option<usize>,
    /// Fit workers (0 = one per core).
    pub workers: Option<usize>,
    /// How long a queued measurement may wait and still be fitted, ms.
    pub catch_up_ms: Option<u64>,
    /// How long a queued measurement may wait and still run its change-point search, ms.
    pub search_defer_ms: Option<u64>,
    /// `digest_ms`.
    pub digest_ms: Option<u64>,
    /// Time allowed at shutdown for in-flight fits, ms.
    pub drain_timeout_ms: Option<u64>,
    /// Idle time after which a stream is evicted, ms (0 = never).
    pub idle_timeout_ms: Option<u64>,
    /// What a large backward jump of `t` means.
    pub on_time_reset: Option<OnTimeReset>,
    /// Backward jump of `t` (s) beyond which `on_time_reset` applies.
    pub time_reset_s: Option<f64>,
    /// Whether each stream's keys are declared to Zenoh.
    pub declare_keys: Option<DeclareKeys>,
    /// CPU wake-up latency request, µs (none by default).
    pub cpu_latency_us: Option<u32>,
    /// Zenoh config file, relative to the config file's directory.
    pub zenoh_config: Option<PathBuf>,
    /// Folder of the streams' baselines, relative to the config file's directory.
    pub baseline_dir: Option<PathBuf>,
    /// Fleet mode (streams shared with the other daemons on the prefix).
    #[serde(default)]
    pub fleet: FleetFile,
    /// Estimator settings.
    #[serde(default)]
    pub estimator: EstimatorSettings,
    /// ROS 2: JointState topics in, `/diagnostics` out ([`crate::ros2`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ros2: Option<crate::ros2::config::Ros2File>,
}

/// The config file's `fleet` section.
#[derive(Debug, Clone, Default, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct FleetFile {
    /// Share the streams with the other daemons on the prefix (default false; `--fleet`).
    pub enabled: Option<bool>,
    /// Estimates of a stream between two of its checkpoints.
    pub checkpoint_every: Option<u64>,
    /// How long a takeover waits for the checkpoint and the publisher's cache, ms.
    pub recover_timeout_ms: Option<u64>,
    /// The longest a daemon joining a running fleet holds its token back, ms (0: at once).
    pub join_wait_ms: Option<u64>,
}

/// Fleet mode, resolved: membership by liveliness tokens, ownership by rendezvous hashing,
/// checkpoints and recovery from the publishers' caches (see [`crate::service::fleet`]).
#[derive(Debug, Clone, PartialEq)]
pub struct FleetConfig {
    /// Estimates of a stream between two of its checkpoints.
    pub checkpoint_every: u64,
    /// How long a takeover waits for the checkpoint and the publisher's cache.
    pub recover_timeout: Duration,
    /// The longest a daemon joining a running fleet holds its token back.
    pub join_wait: Duration,
}

impl Default for FleetConfig {
    fn default() -> Self {
        FleetConfig {
            checkpoint_every: DEFAULT_CHECKPOINT_EVERY,
            recover_timeout: Duration::from_millis(DEFAULT_RECOVER_TIMEOUT_MS),
            join_wait: Duration::from_millis(DEFAULT_JOIN_WAIT_MS),
        }
    }
}

impl ConfigFile {
    /// Parses config text; `origin` names it in errors.
    pub fn from_json(text: &str, origin: &str) -> Result<ConfigFile> {
        serde_json::from_str(text).with_context(|| format!("{origin}: invalid config"))
    }

    /// Reads a config file; relative paths in it are resolved against its directory.
    pub fn load(path: &Path) -> Result<ConfigFile> {
        let mut file = ConfigFile::from_json(&read_text(path)?, &path.display().to_string())?;
        let dir = path.parent().unwrap_or(Path::new(""));
        file.model = file.model.map(|p| dir.join(p));
        file.zenoh_config = file.zenoh_config.map(|p| dir.join(p));
        file.baseline_dir = file.baseline_dir.map(|p| dir.join(p));
        if let Some(kfml_core::baseline::BaselineChoice::File(p)) = &mut file.estimator.baseline {
            *p = dir.join(&*p).display().to_string();
        }
        Ok(file)
    }
}

/// Everything `kfml serve` takes (clap `#[command(flatten)]`).
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// The daemon's config file (JSON); flags override it.
    #[arg(short = 'c', long = "config", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The model file (overrides the config's `model`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Key prefix of every topic (default kfml).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Most streams with state; samples of further streams are refused and counted.
    #[arg(long)]
    pub max_streams: Option<usize>,
    /// Wall-clock wait (ms) of a measurement for its input, then the last input is held.
    #[arg(long)]
    pub input_wait_ms: Option<u64>,
    /// Which input a measurement at t_k waits for: current (≥ t_k) or previous (≥ t_{k−1}).
    #[arg(long, value_parser = parse_pairing)]
    pub input_pairing: Option<InputPairing>,
    /// Largest accepted sample payload, bytes.
    #[arg(long)]
    pub max_payload_bytes: Option<usize>,
    /// Fit workers (0 = one per core).
    #[arg(long)]
    pub workers: Option<usize>,
    /// A queued measurement that has waited less than this (ms) is still fitted when the fits
    /// fall behind; older ones are not (the newest window wins).
    #[arg(long)]
    pub catch_up_ms: Option<u64>,
    /// A measurement that has waited this long (ms) when its alarm window comes up defers the
    /// change-point search to a later alarm window (a fleet faulting at once sheds searches
    /// before latency).
    #[arg(long)]
    pub search_defer_ms: Option<u64>,
    /// Every this many ms, put the digest of the period's estimates on `<prefix>/@digest/<zid>`
    /// (0 = none).
    #[arg(long)]
    pub digest_ms: Option<u64>,
    /// At shutdown, how long (ms) queued and in-flight fits may take; the rest is dropped.
    #[arg(long)]
    pub drain_timeout_ms: Option<u64>,
    /// Evict a stream after this long (ms) without an accepted sample (0 = never).
    #[arg(long)]
    pub idle_timeout_ms: Option<u64>,
    /// A backward jump of t beyond --time-reset-s: reject (time_order) or restart the stream.
    #[arg(long, value_parser = parse_time_reset)]
    pub on_time_reset: Option<OnTimeReset>,
    /// Backward jump of t (seconds) beyond which --on-time-reset applies.
    #[arg(long)]
    pub time_reset_s: Option<f64>,
    /// Declare each stream's keys to Zenoh: auto (as a client or in fleet mode), always, never.
    #[arg(long, value_parser = parse_declare_keys)]
    pub declare_keys: Option<DeclareKeys>,
    /// Keep the CPUs' wake-up from idle within this many µs while serving (Linux PM QoS,
    /// /dev/cpu_dma_latency, root needed): lower latency at low rates, idle CPUs poll.
    #[arg(long, value_name = "US")]
    pub cpu_latency_us: Option<u32>,
    /// Write each stream's learnt baseline into this folder (`<stream>.json`) and reload them
    /// at start, so that a restart does not relearn.
    #[arg(long, value_name = "DIR")]
    pub baseline_dir: Option<PathBuf>,
    /// Fleet mode: share the streams with every other `kfml serve --fleet` on the prefix
    /// (liveliness membership, rendezvous ownership, takeover from checkpoints and the
    /// publishers' caches).
    #[arg(long)]
    pub fleet: bool,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub estimator: EstimatorSettings,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub zenoh: ZenohArgs,
}

fn parse_pairing(s: &str) -> Result<InputPairing, String> {
    match s {
        "current" => Ok(InputPairing::Current),
        "previous" => Ok(InputPairing::Previous),
        _ => Err(format!(
            "unknown input pairing {s:?} (expected current or previous)"
        )),
    }
}

fn parse_time_reset(s: &str) -> Result<OnTimeReset, String> {
    match s {
        "reject" => Ok(OnTimeReset::Reject),
        "restart" => Ok(OnTimeReset::Restart),
        _ => Err(format!(
            "unknown time-reset policy {s:?} (expected reject or restart)"
        )),
    }
}

/// The daemon's resolved settings (what [`crate::service::run`] takes).
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// The model of every stream.
    pub model: Arc<Model>,
    /// Every stream's estimator settings.
    pub estimator: EstimatorConfig,
    /// Key prefix (one or more key chunks, no wildcards).
    pub prefix: String,
    /// Streams with state.
    pub max_streams: usize,
    /// Wait of a measurement for its input.
    pub input_wait: Duration,
    /// Which input a measurement waits for.
    pub input_pairing: InputPairing,
    /// Largest accepted payload, bytes.
    pub max_payload_bytes: usize,
    /// Largest per-stream queue of accepted measurements.
    pub max_queue: usize,
    /// Fit workers (≥ 1).
    pub workers: usize,
    /// How long a queued measurement may wait and still be fitted.
    pub catch_up: Duration,
    /// How long a queued measurement may wait and still run its change-point search.
    pub search_defer: Duration,
    /// The digest's period (None: no digest).
    pub digest: Option<Duration>,
    /// Time allowed at shutdown for in-flight fits.
    pub drain_timeout: Duration,
    /// Idle time after which a stream is evicted (None = never).
    pub idle_timeout: Option<Duration>,
    /// What a large backward jump of `t` means.
    pub on_time_reset: OnTimeReset,
    /// Backward jump of `t` (s) beyond which `on_time_reset` applies.
    pub time_reset_s: f64,
    /// Whether each stream's keys are declared to Zenoh.
    pub declare_keys: DeclareKeys,
    /// CPU wake-up latency request held while serving, µs (None: no request).
    pub cpu_latency_us: Option<u32>,
    /// Folder of the streams' baselines (None: not stored).
    pub baseline_dir: Option<PathBuf>,
    /// Fleet mode (None: the daemon owns every stream).
    pub fleet: Option<FleetConfig>,
    /// ROS 2 topics in and out (None: none).
    pub ros2: Option<crate::ros2::config::Ros2Config>,
    /// The Zenoh session's config.
    pub zenoh: zenoh::Config,
}

/// Number of cores (at least 1).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

impl ServeConfig {
    /// Whether this daemon declares each stream's keys: `declare_keys`, with `auto` resolved
    /// by the Zenoh mode (client) and fleet mode.
    pub fn declares_keys(&self) -> bool {
        match self.declare_keys {
            DeclareKeys::Always => true,
            DeclareKeys::Never => false,
            DeclareKeys::Auto => {
                self.fleet.is_some()
                    || self
                        .zenoh
                        .get_json("mode")
                        .is_ok_and(|m| m.trim_matches('"') == "client")
            }
        }
    }

    /// Defaults for `model`, with the given Zenoh config.
    pub fn new(model: Arc<Model>, zenoh: zenoh::Config) -> ServeConfig {
        ServeConfig {
            model,
            estimator: EstimatorConfig::default(),
            prefix: DEFAULT_PREFIX.to_string(),
            max_streams: DEFAULT_MAX_STREAMS,
            input_wait: Duration::from_millis(DEFAULT_INPUT_WAIT_MS),
            input_pairing: InputPairing::default(),
            max_payload_bytes: DEFAULT_MAX_PAYLOAD_BYTES,
            max_queue: DEFAULT_MAX_QUEUE,
            workers: cores(),
            catch_up: Duration::from_millis(DEFAULT_CATCH_UP_MS),
            search_defer: Duration::from_millis(DEFAULT_SEARCH_DEFER_MS),
            digest: Some(Duration::from_millis(DEFAULT_DIGEST_MS)),
            drain_timeout: Duration::from_millis(DEFAULT_DRAIN_TIMEOUT_MS),
            idle_timeout: Some(Duration::from_millis(DEFAULT_IDLE_TIMEOUT_MS)),
            on_time_reset: OnTimeReset::default(),
            declare_keys: DeclareKeys::default(),
            time_reset_s: DEFAULT_TIME_RESET_S,
            cpu_latency_us: None,
            baseline_dir: None,
            fleet: None,
            ros2: None,
            zenoh,
        }
    }

    /// The config of `kfml serve`: defaults < the `-c` file < the flags. Every error names
    /// the file and field, or the flag, that is wrong.
    pub fn from_args(args: &ServeArgs) -> Result<ServeConfig> {
        let file = match &args.config {
            Some(p) => ConfigFile::load(p)?,
            None => ConfigFile::default(),
        };
        // Where a setting came from, for error messages: the flag, else the file's field.
        let origin = |field: &str, flag_set: bool, flag: &str| -> String {
            match (&args.config, flag_set) {
                (_, true) => flag.to_string(),
                (Some(p), false) => format!("{}: field {field}", p.display()),
                (None, false) => field.to_string(),
            }
        };
        let mut layers = vec![];
        if let Some(p) = &args.config {
            layers.push((SettingsOrigin::ConfigFile(p), &file.estimator));
        }
        layers.push((SettingsOrigin::Flags, &args.estimator));
        let mut estimator = estimator_config(&layers)?;
        let model_path = match (&args.model, &file.model) {
            (Some(p), _) => p.clone(),
            (None, Some(p)) => p.clone(),
            (None, None) => bail!("no model: give --model FILE, or -c CONFIG with a \"model\""),
        };
        let model = load_model(&model_path)
            .with_context(|| origin("model", args.model.is_some(), "--model"))?;
        crate::cli::load_baseline(&mut estimator, &model)?;
        let zenoh = args
            .zenoh
            .to_config_with(file.zenoh_config.as_deref())
            .context("Zenoh settings")?;
        let mut c = ServeConfig::new(model, zenoh);
        c.estimator = estimator;
        if let Some(v) = args.prefix.clone().or(file.prefix.clone()) {
            c.prefix = v;
        }
        if let Some(v) = args.max_streams.or(file.max_streams) {
            c.max_streams = v;
        }
        if let Some(v) = args.input_wait_ms.or(file.input_wait_ms) {
            c.input_wait = Duration::from_millis(v);
        }
        if let Some(v) = args.input_pairing.or(file.input_pairing) {
            c.input_pairing = v;
        }
        if let Some(v) = args.max_payload_bytes.or(file.max_payload_bytes) {
            c.max_payload_bytes = v;
        }
        if let Some(v) = file.max_queue {
            c.max_queue = v;
        }
        if let Some(v) = args.workers.or(file.workers) {
            c.workers = if v == 0 { cores() } else { v };
        }
        if let Some(v) = args.catch_up_ms.or(file.catch_up_ms) {
            c.catch_up = Duration::from_millis(v);
        }
        if let Some(v) = args.search_defer_ms.or(file.search_defer_ms) {
            c.search_defer = Duration::from_millis(v);
        }
        if let Some(v) = args.digest_ms.or(file.digest_ms) {
            c.digest = (v > 0).then(|| Duration::from_millis(v));
        }
        if let Some(v) = args.drain_timeout_ms.or(file.drain_timeout_ms) {
            c.drain_timeout = Duration::from_millis(v);
        }
        if let Some(v) = args.idle_timeout_ms.or(file.idle_timeout_ms) {
            c.idle_timeout = (v > 0).then(|| Duration::from_millis(v));
        }
        if let Some(v) = args.on_time_reset.or(file.on_time_reset) {
            c.on_time_reset = v;
        }
        if let Some(v) = args.time_reset_s.or(file.time_reset_s) {
            c.time_reset_s = v;
        }
        if let Some(v) = args.declare_keys.or(file.declare_keys) {
            c.declare_keys = v;
        }
        if let Some(v) = args.cpu_latency_us.or(file.cpu_latency_us) {
            c.cpu_latency_us = Some(v);
        }
        c.baseline_dir = args.baseline_dir.clone().or(file.baseline_dir.clone());
        if args.fleet || file.fleet.enabled == Some(true) {
            let f = &file.fleet;
            let mut fleet = FleetConfig::default();
            if let Some(v) = f.checkpoint_every {
                fleet.checkpoint_every = v;
            }
            if let Some(v) = f.recover_timeout_ms {
                fleet.recover_timeout = Duration::from_millis(v);
            }
            if let Some(v) = f.join_wait_ms {
                fleet.join_wait = Duration::from_millis(v);
            }
            c.fleet = Some(fleet);
        }
        if let Some(r) = &file.ros2 {
            let at = args
                .config
                .as_ref()
                .map_or("config".to_string(), |p| p.display().to_string());
            c.ros2 = Some(r.resolve(&c.model, &at)?);
        }
        c.validate(|field| {
            let flag_set = match field {
                "prefix" => args.prefix.is_some(),
                "max_streams" => args.max_streams.is_some(),
                "max_payload_bytes" => args.max_payload_bytes.is_some(),
                "time_reset_s" => args.time_reset_s.is_some(),
                _ => false,
            };
            origin(field, flag_set, &format!("--{}", field.replace('_', "-")))
        })?;
        Ok(c)
    }

    /// Checks the daemon's own settings (the estimator's are checked by [`estimator_config`]);
    /// `origin(field)` says where a field's value came from.
    pub fn validate(&self, origin: impl Fn(&str) -> String) -> Result<()> {
        let fail =
            |field: &str, reason: String| -> Result<()> { bail!("{}: {reason}", origin(field)) };
        if let Err(reason) = validate_prefix(&self.prefix) {
            fail("prefix", reason)?;
        }
        if self.max_streams == 0 {
            fail("max_streams", "must be at least 1".into())?;
        }
        if self.max_payload_bytes < 64 {
            fail(
                "max_payload_bytes",
                format!("{} is too small (at least 64)", self.max_payload_bytes),
            )?;
        }
        if self.max_queue == 0 {
            fail("max_queue", "must be at least 1".into())?;
        }
        if self.fleet.as_ref().is_some_and(|f| f.checkpoint_every == 0) {
            fail("fleet.checkpoint_every", "must be at least 1".into())?;
        }
        if !(self.time_reset_s.is_finite() && self.time_reset_s > 0.0) {
            fail(
                "time_reset_s",
                format!("{} must be a positive number of seconds", self.time_reset_s),
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repo(p: &str) -> String {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join(p)
            .display()
            .to_string()
    }

    #[derive(clap::Parser)]
    struct Cmd {
        #[command(flatten)]
        serve: ServeArgs,
    }

    fn args(flags: &[&str]) -> ServeArgs {
        use clap::Parser;
        let argv = std::iter::once("serve").chain(flags.iter().copied());
        Cmd::try_parse_from(argv).unwrap().serve
    }

    /// `declare_keys: auto` declares as a Zenoh client and in fleet mode, not as a peer;
    /// `always` and `never` override it.
    #[test]
    fn declare_keys_auto_follows_the_zenoh_mode_and_the_fleet() {
        let cfg = repo("config/kfml.json");
        let declares = |flags: &[&str]| {
            let mut all = vec!["-c", cfg.as_str()];
            all.extend_from_slice(flags);
            ServeConfig::from_args(&args(&all)).unwrap().declares_keys()
        };
        assert!(!declares(&[]));
        assert!(declares(&["-m", "client", "-e", "tcp/127.0.0.1:7447"]));
        assert!(declares(&["--fleet"]));
        assert!(declares(&["--declare-keys", "always"]));
        assert!(!declares(&[
            "-m",
            "client",
            "-e",
            "tcp/127.0.0.1:7447",
            "--declare-keys",
            "never"
        ]));
        let bad = <Cmd as clap::Parser>::try_parse_from(["serve", "--declare-keys", "sometimes"]);
        assert!(bad.is_err());
    }

    #[test]
    fn shipped_ros2_config_maps_joint1_to_arm_1() {
        let c = ServeConfig::from_args(&args(&["-c", &repo("config/kfml-ros2.json")])).unwrap();
        let r = c.ros2.expect("a ros2 section");
        assert_eq!(r.keys, crate::ros2::keys::KeyFormat::Ros2dds);
        let t = &r.joint_states[0];
        assert_eq!(t.key, "joint_states");
        assert_eq!(t.joints, [("joint1".to_string(), "arm-1".to_string())]);
        assert_eq!(t.outputs[1].scale, 260.6);
        assert_eq!(r.diagnostics.unwrap().key, "diagnostics");
    }

    #[test]
    fn shipped_config_loads_with_its_model() {
        let c = ServeConfig::from_args(&args(&["-c", &repo("config/kfml.json")])).unwrap();
        assert_eq!(c.model.name, "robot-joint");
        assert_eq!(c.estimator.window, 30);
        assert_eq!(c.prefix, "kfml");
        assert_eq!(c.max_streams, 1024);
        assert_eq!(c.max_payload_bytes, 65536);
        assert!(c.workers >= 1);
        assert_eq!(c.idle_timeout, Some(Duration::from_secs(600)));
        assert_eq!(c.on_time_reset, OnTimeReset::Reject);
        assert_eq!(c.drain_timeout, Duration::from_millis(1000));
    }

    #[test]
    fn unknown_key_names_file_and_field() {
        let e = ConfigFile::from_json(r#"{"estimator": {"windw": 3}}"#, "x/kfml.json").unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("x/kfml.json") && msg.contains("windw"),
            "{msg}"
        );
    }

    #[test]
    fn flags_override_file_and_bad_values_are_named() {
        let cfg = repo("config/kfml.json");
        let c = ServeConfig::from_args(&args(&[
            "-c",
            &cfg,
            "--window",
            "10",
            "--prefix",
            "fleet/kfml",
        ]))
        .unwrap();
        assert_eq!(c.estimator.window, 10);
        assert_eq!(c.prefix, "fleet/kfml");
        let e = ServeConfig::from_args(&args(&["-c", &cfg, "--alpha", "2"])).unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("--alpha"), "{msg}");
        let e = ServeConfig::from_args(&args(&["-c", &cfg, "--prefix", "kfml/*"])).unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("--prefix"), "{msg}");
        let e = ServeConfig::from_args(&args(&["-c", &cfg, "--time-reset-s", "0"])).unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("--time-reset-s"), "{msg}");
        let c = ServeConfig::from_args(&args(&[
            "-c",
            &cfg,
            "--idle-timeout-ms",
            "0",
            "--on-time-reset",
            "restart",
        ]))
        .unwrap();
        assert_eq!(c.idle_timeout, None);
        assert_eq!(c.on_time_reset, OnTimeReset::Restart);
    }

    #[test]
    fn max_gap_from_the_file_and_the_flag() {
        let cfg = repo("config/kfml.json");
        let c = ServeConfig::from_args(&args(&["-c", &cfg])).unwrap();
        assert_eq!(c.estimator.max_gap, 50.0);
        let c = ServeConfig::from_args(&args(&["-c", &cfg, "--max-gap", "0"])).unwrap();
        assert_eq!(c.estimator.max_gap, 0.0);
        let e = ServeConfig::from_args(&args(&["-c", &cfg, "--max-gap=-1"])).unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("--max-gap") && msg.contains("≥ 0"), "{msg}");
    }

    #[test]
    fn search_defer_from_the_default_and_the_flag() {
        let cfg = repo("config/kfml.json");
        let c = ServeConfig::from_args(&args(&["-c", &cfg])).unwrap();
        assert_eq!(c.search_defer, Duration::from_millis(20));
        let c = ServeConfig::from_args(&args(&["-c", &cfg, "--search-defer-ms", "5"])).unwrap();
        assert_eq!(c.search_defer, Duration::from_millis(5));
        let file = ConfigFile::from_json(r#"{"search_defer_ms": 7}"#, "kfml.json").unwrap();
        assert_eq!(file.search_defer_ms, Some(7));
    }

    #[test]
    fn digest_from_the_default_the_file_and_the_flag() {
        let cfg = repo("config/kfml.json");
        let c = ServeConfig::from_args(&args(&["-c", &cfg])).unwrap();
        assert_eq!(c.digest, Some(Duration::from_millis(100)));
        let c = ServeConfig::from_args(&args(&["-c", &cfg, "--digest-ms", "0"])).unwrap();
        assert_eq!(c.digest, None);
        let file = ConfigFile::from_json(r#"{"digest_ms": 250}"#, "kfml.json").unwrap();
        assert_eq!(file.digest_ms, Some(250));
    }

    #[test]
    fn cpu_latency_from_the_file_and_the_flag() {
        let cfg = repo("config/kfml.json");
        let c = ServeConfig::from_args(&args(&["-c", &cfg])).unwrap();
        assert_eq!(c.cpu_latency_us, None);
        let c = ServeConfig::from_args(&args(&["-c", &cfg, "--cpu-latency-us", "0"])).unwrap();
        assert_eq!(c.cpu_latency_us, Some(0));
        let file = ConfigFile::from_json(r#"{"cpu_latency_us": 20}"#, "kfml.json").unwrap();
        assert_eq!(file.cpu_latency_us, Some(20));
        let e = ConfigFile::from_json(r#"{"cpu_latency_us": -1}"#, "x/kfml.json").unwrap_err();
        assert!(format!("{e:#}").contains("x/kfml.json"), "{e:#}");
    }

    #[test]
    fn no_model_is_a_usage_error() {
        let msg = format!("{:#}", ServeConfig::from_args(&args(&[])).unwrap_err());
        assert!(msg.contains("--model"), "{msg}");
    }

    #[test]
    fn chunks() {
        assert!(validate_chunk("robot-1").is_ok());
        assert!(validate_chunk("robot 1.ü").is_ok());
        for bad in ["", "a*", "a$b", "@r", "a#", "a?b", &"x".repeat(256)] {
            assert!(validate_chunk(bad).is_err(), "{bad}");
        }
    }
}
