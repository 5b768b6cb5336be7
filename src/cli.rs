//! Command-line pieces shared by the commands: the estimator's config from its layers of
//! settings (built-in defaults, a scenario's suggestions, a config file, the flags), validated,
//! with a bad value named by where it was written; the logging flags.
//!
//! The settings type, its flags and its validation are [`EstimatorSettings`] of the core (its
//! clap derive is the `clap` feature of kfml-core); this module only adds where a layer came from.

use std::path::Path;

use anyhow::{bail, Result};

use kfml_core::baseline::BaselineChoice;
use kfml_core::estimator::EstimatorConfig;
use kfml_core::model::Model;
use kfml_core::settings::{InvalidSetting, SECTION};
use kfml_core::sim::Scenario;

pub use kfml_core::settings::EstimatorSettings;
pub use kfml_io::logging::{init_logging, LogFormat};

/// Where a layer of estimator settings was written, to name a bad value in an error.
#[derive(Debug, Clone, Copy)]
pub enum SettingsOrigin<'a> {
    /// The command line: the flag (`--alpha`).
    Flags,
    /// A config file's `estimator` section: `FILE: field estimator.alpha`.
    ConfigFile(&'a Path),
    /// A scenario's suggestions, top-level keys of the scenario: `ORIGIN: field window`.
    Scenario(&'a str),
}

impl SettingsOrigin<'_> {
    /// Where `bad` was written, as a user would look for it.
    fn name(&self, bad: &InvalidSetting) -> String {
        match self {
            SettingsOrigin::Flags => flag(bad.field),
            SettingsOrigin::ConfigFile(p) => format!("{}: field {}", p.display(), bad.key()),
            SettingsOrigin::Scenario(origin) => format!("{origin}: field {}", bad.field),
        }
    }
}

/// The flag that sets the settings field `field`, as clap derives it (`alpha_name` →
/// `--alpha-name`, `smooth` → `--no-smooth`); the config-file key for a field with no flag.
pub fn flag(field: &str) -> String {
    use clap::Args;
    let cmd = EstimatorSettings::augment_args(clap::Command::new("kfml"));
    let long = cmd
        .get_arguments()
        .find(|a| a.get_id() == field)
        .and_then(|a| a.get_long())
        .map(str::to_string);
    long.map_or_else(|| format!("{SECTION}.{field}"), |l| format!("--{l}"))
}

/// The estimator's config: `layers` (lowest precedence first) over the built-in defaults. The
/// result is validated, and a bad value is named by the layer that set it last: the flag, or the
/// file and key (a file's bad value that a flag overrides is not used, so it is no error).
pub fn estimator_config(
    layers: &[(SettingsOrigin, &EstimatorSettings)],
) -> Result<EstimatorConfig> {
    let cfg = layers
        .iter()
        .fold(EstimatorConfig::default(), |cfg, (_, s)| s.apply(cfg));
    if let Err(bad) = EstimatorSettings::from(&cfg).validate() {
        // The bad value is that of the highest layer setting the field: the highest layer
        // whose own values have a problem with that field.
        let origin = layers
            .iter()
            .rev()
            .find(|(_, s)| s.problems().iter().any(|p| p.field == bad.field))
            .map_or_else(
                || format!("{} (built in)", bad.key()),
                |(o, _)| o.name(&bad),
            );
        bail!("{origin}: {}", bad.reason);
    }
    Ok(cfg)
}

/// Loads the baseline file of `--baseline FILE` (or the config file's `estimator.baseline`) into
/// `cfg`, checked against `model` and the window; nothing to do for `nominal` and `learn`. The
/// error names the file (a usage error).
pub fn load_baseline(cfg: &mut EstimatorConfig, model: &Model) -> Result<()> {
    if let BaselineChoice::File(path) = &cfg.baseline {
        if cfg.reference.is_none() {
            let b = kfml_io::files::load_baseline(Path::new(path), model, cfg.window)
                .map_err(|e| e.context("--baseline (estimator.baseline)"))?;
            cfg.reference = Some(b);
        }
    }
    Ok(())
}

/// The estimator's config of a scenario run (`kfml demo`, `kfml eval`): the scenario's
/// suggestions (window, input hold), then the flags over them, with a baseline file loaded for
/// `model`.
pub fn scenario_estimator_config(
    scenario: &Scenario,
    model: &Model,
    flags: &EstimatorSettings,
) -> Result<EstimatorConfig> {
    let suggested = EstimatorSettings {
        window: scenario.window,
        hold: scenario.hold,
        ..EstimatorSettings::default()
    };
    let mut cfg = estimator_config(&[
        (SettingsOrigin::Scenario(&scenario.origin), &suggested),
        (SettingsOrigin::Flags, flags),
    ])?;
    load_baseline(&mut cfg, model)?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cmd {
        #[command(flatten)]
        estimator: EstimatorSettings,
    }

    fn parse(flags: &[&str]) -> EstimatorSettings {
        let argv = std::iter::once("kfml").chain(flags.iter().copied());
        Cmd::try_parse_from(argv).unwrap().estimator
    }

    #[test]
    fn the_flags_are_the_fields_in_kebab_case() {
        let s = parse(&[
            "-N",
            "12",
            "--prior",
            "running",
            "--lead-in",
            "4",
            "--inflate",
            "3",
            "--detect",
            "wald",
            "--threshold",
            "0.2",
            "--alpha",
            "0.01",
            "--alpha-name",
            "0.02",
            "--persistence",
            "2",
            "--max-iters",
            "50",
            "--no-smooth",
            "--hold",
            "foh",
            "--max-gap",
            "0",
        ]);
        let c = s.apply(EstimatorConfig::default());
        assert_eq!((c.window, c.lead_in, c.inflate), (12, Some(4), 3.0));
        assert_eq!(c.prior, kfml_core::estimator::PriorMode::Running);
        assert_eq!(c.detect.method, kfml_core::detect::Method::Wald);
        assert_eq!((c.detect.threshold, c.detect.alpha), (0.2, 0.01));
        assert_eq!((c.detect.alpha_name, c.detect.persistence), (0.02, 2));
        assert_eq!((c.fit.max_iters, c.smooth, c.max_gap), (50, false, 0.0));
        assert_eq!(c.hold, kfml_core::discretize::Hold::Foh);
        // No flag given: nothing set, so the layer below is kept.
        assert_eq!(parse(&[]), EstimatorSettings::default());
        assert_eq!(parse(&["--window", "7"]).window, Some(7));
        // tol_grad is a config-file key only; --no-smooth takes no value.
        let cmd = || Cmd::try_parse_from(["kfml", "--tol-grad", "1e-3"]);
        assert!(cmd().is_err());
        assert!(Cmd::try_parse_from(["kfml", "--no-smooth", "true"]).is_err());
        assert!(Cmd::try_parse_from(["kfml", "--no-smooth=true"]).is_err());
    }

    #[test]
    fn flags_are_named_as_clap_spells_them() {
        assert_eq!(flag("alpha"), "--alpha");
        assert_eq!(flag("alpha_name"), "--alpha-name");
        assert_eq!(flag("max_gap"), "--max-gap");
        assert_eq!(flag("smooth"), "--no-smooth");
        assert_eq!(flag("tol_grad"), "estimator.tol_grad");
    }

    #[test]
    fn a_bad_value_is_named_by_the_layer_that_set_it() {
        let file = EstimatorSettings {
            alpha: Some(2.0),
            ..Default::default()
        };
        let flags = parse(&["--persistence", "0"]);
        let msg = |layers: &[(SettingsOrigin, &EstimatorSettings)]| {
            format!("{:#}", estimator_config(layers).unwrap_err())
        };
        let f = SettingsOrigin::ConfigFile(Path::new("x/kfml.json"));
        assert_eq!(
            msg(&[(f, &file)]),
            "x/kfml.json: field estimator.alpha: 2 must be in (0, 0.5)"
        );
        assert_eq!(
            msg(&[
                (f, &EstimatorSettings::default()),
                (SettingsOrigin::Flags, &flags)
            ]),
            "--persistence: must be at least 1"
        );
        let scenario = EstimatorSettings {
            window: Some(1),
            ..Default::default()
        };
        assert_eq!(
            msg(&[(SettingsOrigin::Scenario("s.json"), &scenario)]),
            "s.json: field window: 1 is too short (at least 2 measurements)"
        );
        // A good flag over a file: the flag wins, the file's other values stay.
        let file = EstimatorSettings {
            window: Some(20),
            alpha: Some(0.01),
            ..Default::default()
        };
        let c = estimator_config(&[(f, &file), (SettingsOrigin::Flags, &parse(&["-N", "10"]))])
            .unwrap();
        assert_eq!((c.window, c.detect.alpha), (10, 0.01));
        // A bad file value that a flag overrides is not used: no error; a bad flag over a good
        // file value is the flag's error.
        let bad_file = EstimatorSettings {
            alpha: Some(2.0),
            ..Default::default()
        };
        let c = estimator_config(&[
            (f, &bad_file),
            (SettingsOrigin::Flags, &parse(&["--alpha", "0.01"])),
        ])
        .unwrap();
        assert_eq!(c.detect.alpha, 0.01);
        assert_eq!(
            msg(&[
                (f, &file),
                (SettingsOrigin::Flags, &parse(&["--alpha", "0.5"]))
            ]),
            "--alpha: 0.5 must be in (0, 0.5)"
        );
    }
}
