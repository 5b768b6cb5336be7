//! File loading for the commands and the daemon (the shell side: the core never reads files).

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};

use kfml_core::baseline::Baseline;
use kfml_core::data::{parse_csv, DataSet};
use kfml_core::model::Model;
use kfml_core::sim::Scenario;

/// Reads a text file, naming it in the error.
pub fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
}

/// Loads and validates a model file.
pub fn load_model(path: &Path) -> Result<Arc<Model>> {
    let text = read_text(path)?;
    Ok(Arc::new(Model::from_json(
        &text,
        &path.display().to_string(),
    )?))
}

/// Loads a scenario file and the model it names (relative to the scenario's directory).
pub fn load_scenario(path: &Path) -> Result<(Scenario, Arc<Model>)> {
    let text = read_text(path)?;
    let scenario = Scenario::from_json(&text, &path.display().to_string())?;
    let model = load_model(&scenario.model_path(path))
        .with_context(|| format!("{}: loading its model", path.display()))?;
    scenario.validate(&model)?;
    Ok((scenario, model))
}

/// The model that `scenario` (loaded from `path`, with its estimator `model`) is simulated from:
/// its `truth_model`, loaded and checked against `model`, or `model` itself.
pub fn load_truth_model(
    path: &Path,
    scenario: &Scenario,
    model: &Arc<Model>,
) -> Result<Arc<Model>> {
    let Some(truth_path) = scenario.truth_model_path(path) else {
        return Ok(model.clone());
    };
    let truth = load_model(&truth_path)
        .with_context(|| format!("{}: loading its truth_model", path.display()))?;
    scenario.check_truth_model(model, &truth)?;
    Ok(truth)
}

/// Loads a data CSV for `model`.
pub fn load_data(path: &Path, model: &Model) -> Result<DataSet> {
    let text = read_text(path)?;
    Ok(parse_csv(&text, model, &path.display().to_string())?)
}

/// Loads a baseline file and checks it against `model` and the window length `window`.
pub fn load_baseline(path: &Path, model: &Model, window: usize) -> Result<Arc<Baseline>> {
    let text = read_text(path)?;
    let b: Baseline = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a baseline file", path.display()))?;
    b.check(model, window)
        .with_context(|| format!("{}", path.display()))?;
    Ok(Arc::new(b))
}

/// Writes a baseline file (pretty JSON), through a temporary file renamed over `path`, so a
/// reader never sees half a file.
pub fn write_baseline(path: &Path, b: &Baseline) -> Result<()> {
    let text = serde_json::to_string_pretty(b).context("serialising the baseline")?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text + "\n").with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}
