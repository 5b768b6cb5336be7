//! `kfml calibrate` (learn a baseline offline from a data CSV) and `kfml baseline` (ask a
//! running daemon for a stream's baseline, or to relearn it).

use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};

use kfml_core::baseline::{Baseline, BaselineChoice};
use kfml_core::data::DataSet;
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::keys::{validate_chunk, validate_prefix, Keys, DEFAULT_PREFIX};
use kfml_core::model::Model;
use kfml_io::zenoh_args::ZenohArgs;

/// Learns the baseline of `data` with the estimator of `cfg` (its `baseline` must be unset or
/// `learn`): from its first `baseline_s` seconds when `baseline_s` was given, else from the
/// whole file. The same estimator as `kfml fit` and the daemon.
pub fn calibrate(
    model: Arc<Model>,
    mut cfg: EstimatorConfig,
    whole_file: bool,
    data: &DataSet,
) -> Result<Arc<Baseline>> {
    if !matches!(
        cfg.baseline,
        BaselineChoice::Learn | BaselineChoice::Nominal
    ) {
        bail!("--baseline: kfml calibrate learns one (give learn or leave it out)");
    }
    cfg.baseline = BaselineChoice::Learn;
    cfg.reference = None;
    if whole_file {
        let (first, last) = (data.t.first().copied(), data.t.last().copied());
        cfg.baseline_s = match (first, last) {
            (Some(a), Some(b)) => (b - a).max(0.0) + 1e-9,
            _ => bail!("no samples to learn from"),
        };
    }
    let mut est = Estimator::new("calibrate", model, cfg);
    for k in 0..data.len() {
        est.step_data(data, k, true)
            .with_context(|| format!("sample {k} (t = {})", data.t[k]))?;
        if let Some(b) = est.take_learnt() {
            return Ok(b);
        }
    }
    est.finish_learning()
        .context("the data are too short to learn a baseline")
}

/// A one-line summary of a baseline, for the terminal.
pub fn summary(b: &Baseline) -> String {
    let params: Vec<String> = b
        .parameters
        .iter()
        .map(|(n, p)| format!("{n} {:.6} (spread {:.3e})", p.reference, p.spread))
        .collect();
    format!(
        "baseline of {} from t = {:.3} to {:.3} s: {} windows ({:.1} effective); {}",
        b.model,
        b.learning.t_start,
        b.learning.t_end,
        b.windows,
        b.effective_windows,
        params.join(", ")
    )
}

/// `kfml baseline …`: a Zenoh client of the daemon's baselines.
#[derive(Debug, Clone, clap::Args)]
pub struct BaselineArgs {
    #[command(subcommand)]
    #[allow(missing_docs)]
    pub action: BaselineAction,
}

/// What to ask the daemon.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum BaselineAction {
    /// Make stream S learn its baseline anew (after a repair): a get on
    /// <prefix>/<S>/baseline/relearn; prints the daemon's answer.
    Relearn(ClientArgs),
    /// Print stream S's baseline: a get on <prefix>/<S>/baseline.
    Show(ClientArgs),
}

/// The stream, the prefix and the Zenoh flags of a `kfml baseline` command.
#[derive(Debug, Clone, clap::Args)]
pub struct ClientArgs {
    /// The stream id.
    #[arg(long)]
    pub stream: String,
    /// Key prefix of the daemon (default kfml).
    #[arg(long, default_value = DEFAULT_PREFIX)]
    pub prefix: String,
    /// How long to wait for the daemon's answer, seconds.
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub zenoh: ZenohArgs,
}

impl BaselineArgs {
    /// Checks the flags (usage errors) and returns the key to query.
    pub fn key(&self) -> Result<(String, &ClientArgs)> {
        let (args, key) = match &self.action {
            BaselineAction::Relearn(a) => (a, Keys::new(a.prefix.as_str()).relearn(&a.stream)),
            BaselineAction::Show(a) => (a, Keys::new(a.prefix.as_str()).baseline(&a.stream)),
        };
        validate_prefix(&args.prefix).map_err(|r| anyhow::anyhow!("--prefix: {r}"))?;
        validate_chunk(&args.stream).map_err(|r| anyhow::anyhow!("--stream: {r}"))?;
        if !(args.timeout.is_finite() && args.timeout > 0.0) {
            bail!(
                "--timeout: {} must be a positive number of seconds",
                args.timeout
            );
        }
        Ok((key, args))
    }
}

/// Sends the query of `kfml baseline …` and prints every answer (one JSON object per line);
/// an error when no daemon answered.
pub async fn query(key: String, args: &ClientArgs) -> Result<()> {
    let config = args.zenoh.to_config().context("Zenoh settings")?;
    let session = zenoh::open(config)
        .await
        .map_err(anyhow::Error::from_boxed)
        .context("cannot open the Zenoh session")?;
    let replies = session
        .get(&key)
        .with(kfml_io::replies())
        .timeout(Duration::from_secs_f64(args.timeout))
        .await
        .map_err(anyhow::Error::from_boxed)
        .with_context(|| format!("get {key}"))?;
    let mut answered = 0;
    let mut failure = None;
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => {
                answered += 1;
                println!("{}", sample.payload().try_to_string().unwrap_or_default());
            }
            Err(e) => {
                failure = Some(e.payload().try_to_string().unwrap_or_default().to_string());
            }
        }
    }
    let _ = session.close().await;
    if answered == 0 {
        match failure {
            Some(why) => bail!("{key}: {why}"),
            None => bail!("{key}: no daemon answered within {} s", args.timeout),
        }
    }
    Ok(())
}
