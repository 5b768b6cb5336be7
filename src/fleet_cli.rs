//! `kfml fleet status`: a Zenoh client that asks every daemon of a prefix for its status (one
//! reply per daemon: the get turns consolidation off) and prints the fleet as a table.

use std::time::Duration;

use anyhow::{bail, Context, Result};
use zenoh::query::ConsolidationMode;

use crate::service::stream::DaemonStatus;
use kfml_core::keys::{validate_prefix, Keys, DEFAULT_PREFIX};
use kfml_io::zenoh_args::ZenohArgs;

/// What `kfml fleet` does.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum FleetAction {
    /// Print every daemon on the prefix: its id, uptime, streams owned, samples dropped as
    /// others', takeovers, hand-overs, changes of the live set, cuts and superseded streams
    /// (`--json`: the replies).
    Status(FleetArgs),
}

/// The prefix and the Zenoh flags of `kfml fleet status`.
#[derive(Debug, Clone, clap::Args)]
pub struct FleetArgs {
    /// Key prefix of the daemons (default kfml).
    #[arg(long, default_value = DEFAULT_PREFIX)]
    pub prefix: String,
    /// How long to wait for the daemons' answers, seconds.
    #[arg(long, default_value_t = 2.0)]
    pub timeout: f64,
    /// Print each daemon's status JSON, one per line, instead of the table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub zenoh: ZenohArgs,
}

impl FleetArgs {
    /// Checks the flags (usage errors).
    pub fn check(&self) -> Result<()> {
        validate_prefix(&self.prefix).map_err(|r| anyhow::anyhow!("--prefix: {r}"))?;
        if !(self.timeout.is_finite() && self.timeout > 0.0) {
            bail!(
                "--timeout: {} must be a positive number of seconds",
                self.timeout
            );
        }
        Ok(())
    }
}

/// The status of every daemon that answered on `<prefix>/status`, sorted by id.
pub async fn statuses(
    session: &zenoh::Session,
    prefix: &str,
    timeout: Duration,
) -> Result<Vec<DaemonStatus>> {
    let key = Keys::new(prefix).status();
    let replies = session
        .get(&key)
        .with(kfml_io::replies())
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(anyhow::Error::from_boxed)
        .with_context(|| format!("get {key}"))?;
    let mut out = vec![];
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            match serde_json::from_slice::<DaemonStatus>(&sample.payload().to_bytes()) {
                Ok(s) => out.push(s),
                Err(e) => tracing::warn!("an unreadable status reply: {e}"),
            }
        }
    }
    out.sort_by(|a, b| a.zid.cmp(&b.zid));
    Ok(out)
}

/// The table `kfml fleet status` prints.
pub fn table(daemons: &[DaemonStatus]) -> String {
    let mut s = format!(
        "{:<34} {:>9} {:>8} {:>8} {:>10} {:>10} {:>10} {:>8} {:>5} {:>10}\n",
        "daemon",
        "uptime_s",
        "members",
        "streams",
        "not_owned",
        "takeovers",
        "handed",
        "changes",
        "cuts",
        "superseded"
    );
    for d in daemons {
        let f = d.fleet.as_ref();
        s += &format!(
            "{:<34} {:>9.1} {:>8} {:>8} {:>10} {:>10} {:>10} {:>8} {:>5} {:>10}\n",
            d.zid,
            d.uptime_s,
            // A daemon holding its token back is not a member yet.
            f.map_or("-".to_string(), |f| if f.joining {
                "joining".to_string()
            } else {
                f.members.len().to_string()
            }),
            d.daemon.streams,
            f.map_or(0, |f| f.not_owned_samples),
            f.map_or(0, |f| f.takeovers),
            f.map_or(0, |f| f.handed_over),
            f.map_or(0, |f| f.ownership_changes),
            f.map_or(0, |f| f.cuts),
            f.map_or(0, |f| f.superseded),
        );
    }
    let total: usize = daemons.iter().map(|d| d.daemon.streams).sum();
    s += &format!("{} daemons, {total} streams\n", daemons.len());
    s
}

/// Runs `kfml fleet status`: an error when no daemon answered.
pub async fn run(action: &FleetAction) -> Result<()> {
    let FleetAction::Status(args) = action;
    let config = args.zenoh.to_config().context("Zenoh settings")?;
    let session = zenoh::open(config)
        .await
        .map_err(anyhow::Error::from_boxed)
        .context("cannot open the Zenoh session")?;
    let daemons = statuses(
        &session,
        &args.prefix,
        Duration::from_secs_f64(args.timeout),
    )
    .await;
    let _ = session.close().await;
    let daemons = daemons?;
    if daemons.is_empty() {
        bail!(
            "{}: no daemon answered within {} s",
            Keys::new(args.prefix.as_str()).status(),
            args.timeout
        );
    }
    if args.json {
        for d in &daemons {
            println!("{}", serde_json::to_string(d)?);
        }
    } else {
        print!("{}", table(&daemons));
    }
    Ok(())
}
