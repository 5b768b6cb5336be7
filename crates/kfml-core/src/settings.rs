//! The estimator's settings as they are written: the `estimator` section of a config file
//! (serde) and the estimator flags of `kfml fit`, `serve`, `eval` and `demo` (clap, with this
//! crate's `clap` feature), with the one validation of their values.
//!
//! Every field is optional: an unset one keeps the value of the layer below — the built-in
//! [`EstimatorConfig::default`], a scenario's suggestions, a config file — so that the shell can
//! lay the flags over a file over the defaults ([`EstimatorSettings::apply`]). A field's name is
//! its config-file key and, in kebab case, its flag (`alpha_name`, `--alpha-name`); its doc
//! comment is the flag's help. Facts that follow from the settings (the threshold rule's history
//! is the window N) are derived by the estimator ([`EstimatorConfig::detector`]), never set.

use crate::baseline::BaselineChoice;
use crate::detect::Method;
use crate::discretize::Hold;
use crate::estimator::{EstimatorConfig, PriorMode};
use crate::fit::Information;

/// The config-file section the estimator settings are written under (`estimator.alpha`).
pub const SECTION: &str = "estimator";

/// Estimator settings, each optional (unset: keep the layer below).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
#[serde(deny_unknown_fields)]
pub struct EstimatorSettings {
    /// Window length N (measurements per fit).
    #[cfg_attr(feature = "clap", arg(long, short = 'N'))]
    pub window: Option<usize>,
    /// Window prior: `running` (the paper) or `refilter` (consistent with the candidate p).
    #[cfg_attr(feature = "clap", arg(long))]
    pub prior: Option<PriorMode>,
    /// Lead-in L of the refilter prior (default N).
    #[cfg_attr(feature = "clap", arg(long))]
    pub lead_in: Option<usize>,
    /// Covariance inflation where the refilter lead-in starts.
    #[cfg_attr(feature = "clap", arg(long))]
    pub inflate: Option<f64>,
    /// Fault decision: `threshold` (the paper), `wald` or `lrt`.
    #[cfg_attr(feature = "clap", arg(long))]
    pub detect: Option<Method>,
    /// Relative band of the threshold rule.
    #[cfg_attr(feature = "clap", arg(long))]
    pub threshold: Option<f64>,
    /// Per-window false-alarm rate of the wald and lrt tests.
    #[cfg_attr(feature = "clap", arg(long))]
    pub alpha: Option<f64>,
    /// Second-stage rate at which the lrt method names parameters once the joint test fired.
    #[cfg_attr(feature = "clap", arg(long))]
    pub alpha_name: Option<f64>,
    /// Level of each model-adequacy test at p̂ (NIS, whiteness per output); a window that
    /// fails one is a `mismatch`.
    #[cfg_attr(feature = "clap", arg(long))]
    pub alpha_model: Option<f64>,
    /// Windows a test must fire (or be quiet) to raise (or clear) a fault.
    #[cfg_attr(feature = "clap", arg(long))]
    pub persistence: Option<usize>,
    /// Maximum BFGS iterations per window.
    #[cfg_attr(feature = "clap", arg(long))]
    pub max_iters: Option<u64>,
    /// Information matrix behind the standard errors: `fisher` (expected, no extra filter
    /// pass) or `observed` (the NLL's Hessian by differences, one pass per parameter).
    #[cfg_attr(feature = "clap", arg(long))]
    pub information: Option<Information>,
    /// BFGS gradient tolerance in the unconstrained coordinates (config file only: no flag).
    #[cfg_attr(feature = "clap", arg(skip))]
    pub tol_grad: Option<f64>,
    /// Whether the estimates carry the RTS-smoothed window; the flag `--no-smooth` sets false.
    #[cfg_attr(
        feature = "clap",
        arg(
            long = "no-smooth",
            num_args = 0,
            default_missing_value = "false",
            help = "Leave the RTS-smoothed window out of the estimates"
        )
    )]
    pub smooth: Option<bool>,
    /// Input hold between samples: `zoh` (the paper) or `foh` (linear).
    #[cfg_attr(feature = "clap", arg(long))]
    pub hold: Option<Hold>,
    /// A time gap longer than this many median sampling intervals resets the window (0 = never).
    #[cfg_attr(feature = "clap", arg(long))]
    pub max_gap: Option<f64>,
    /// What the decision tests p̂ against: `nominal` (the model file), `learn` (learn each
    /// stream's healthy baseline from its first --baseline-s seconds) or a baseline FILE.
    #[cfg_attr(feature = "clap", arg(long, value_name = "nominal|learn|FILE"))]
    pub baseline: Option<BaselineChoice>,
    /// How long a stream learns its baseline, seconds (with `--baseline learn`).
    #[cfg_attr(feature = "clap", arg(long, value_name = "S"))]
    pub baseline_s: Option<f64>,
}

/// A setting whose value the estimator cannot run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{SECTION}.{field}: {reason}")]
pub struct InvalidSetting {
    /// The field of [`EstimatorSettings`] (`alpha`): the key within the section and the flag's id.
    pub field: &'static str,
    /// What is wrong with the value (it quotes the value).
    pub reason: String,
}

impl InvalidSetting {
    /// The setting's key in a config file (`estimator.alpha`).
    pub fn key(&self) -> String {
        format!("{SECTION}.{}", self.field)
    }
}

impl EstimatorSettings {
    /// Checks every value that is set; the first bad one is named by its field.
    pub fn validate(&self) -> Result<(), InvalidSetting> {
        match self.problems().into_iter().next() {
            Some(bad) => Err(bad),
            None => Ok(()),
        }
    }

    /// Every value that is set and bad, in field order (empty when the settings are valid).
    pub fn problems(&self) -> Vec<InvalidSetting> {
        let mut bad = vec![];
        let mut fail =
            |field: &'static str, reason: String| bad.push(InvalidSetting { field, reason });
        let rate = |v: f64| v > 0.0 && v < 0.5;
        // A one-measurement window is not identifiable: on case a its fits run off to the
        // parameters' bounds (θ̂ ≈ 0 or 10), so N = 1 is refused rather than served.
        if let Some(n) = self.window.filter(|&n| n < 2) {
            fail(
                "window",
                format!("{n} is too short (at least 2 measurements)"),
            );
        }
        if let Some(v) = self.inflate.filter(|v| !(v.is_finite() && *v >= 1.0)) {
            fail("inflate", format!("{v} must be a number ≥ 1"));
        }
        if let Some(v) = self.threshold.filter(|v| !(v.is_finite() && *v > 0.0)) {
            fail("threshold", format!("{v} must be a positive number"));
        }
        if let Some(v) = self.alpha.filter(|&v| !rate(v)) {
            fail("alpha", format!("{v} must be in (0, 0.5)"));
        }
        if let Some(v) = self.alpha_name.filter(|&v| !rate(v)) {
            fail("alpha_name", format!("{v} must be in (0, 0.5)"));
        }
        if let Some(v) = self.alpha_model.filter(|&v| !rate(v)) {
            fail("alpha_model", format!("{v} must be in (0, 0.5)"));
        }
        if self.persistence == Some(0) {
            fail("persistence", "must be at least 1".into());
        }
        if self.max_iters == Some(0) {
            fail("max_iters", "must be at least 1".into());
        }
        if let Some(v) = self.tol_grad.filter(|v| !(v.is_finite() && *v > 0.0)) {
            fail("tol_grad", format!("{v} must be a positive number"));
        }
        if let Some(v) = self.max_gap.filter(|v| !(v.is_finite() && *v >= 0.0)) {
            fail(
                "max_gap",
                format!("{v} must be a number ≥ 0 (0 = never reset)"),
            );
        }
        if let Some(v) = self.baseline_s.filter(|v| !(v.is_finite() && *v > 0.0)) {
            fail(
                "baseline_s",
                format!("{v} must be a positive number of seconds"),
            );
        }
        bad
    }

    /// These settings laid over `base`: set fields win, unset ones keep `base`.
    pub fn apply(&self, mut base: EstimatorConfig) -> EstimatorConfig {
        fn set<T: Clone>(to: &mut T, from: &Option<T>) {
            if let Some(v) = from {
                *to = v.clone();
            }
        }
        set(&mut base.window, &self.window);
        set(&mut base.prior, &self.prior);
        if self.lead_in.is_some() {
            base.lead_in = self.lead_in;
        }
        set(&mut base.inflate, &self.inflate);
        set(&mut base.detect.method, &self.detect);
        set(&mut base.detect.threshold, &self.threshold);
        set(&mut base.detect.alpha, &self.alpha);
        set(&mut base.detect.alpha_name, &self.alpha_name);
        set(&mut base.detect.alpha_model, &self.alpha_model);
        set(&mut base.detect.persistence, &self.persistence);
        set(&mut base.fit.max_iters, &self.max_iters);
        set(&mut base.fit.information, &self.information);
        set(&mut base.fit.tol_grad, &self.tol_grad);
        set(&mut base.smooth, &self.smooth);
        set(&mut base.hold, &self.hold);
        set(&mut base.max_gap, &self.max_gap);
        if let Some(b) = &self.baseline {
            if *b != base.baseline {
                // A baseline loaded for another choice does not belong to this one.
                base.reference = None;
            }
            base.baseline = b.clone();
        }
        set(&mut base.baseline_s, &self.baseline_s);
        base
    }
}

impl From<&EstimatorConfig> for EstimatorSettings {
    /// Every setting of `cfg` (the lead-in stays unset when it follows the window).
    fn from(cfg: &EstimatorConfig) -> Self {
        EstimatorSettings {
            window: Some(cfg.window),
            prior: Some(cfg.prior),
            lead_in: cfg.lead_in,
            inflate: Some(cfg.inflate),
            detect: Some(cfg.detect.method),
            threshold: Some(cfg.detect.threshold),
            alpha: Some(cfg.detect.alpha),
            alpha_name: Some(cfg.detect.alpha_name),
            alpha_model: Some(cfg.detect.alpha_model),
            persistence: Some(cfg.detect.persistence),
            max_iters: Some(cfg.fit.max_iters),
            information: Some(cfg.fit.information),
            tol_grad: Some(cfg.fit.tol_grad),
            smooth: Some(cfg.smooth),
            hold: Some(cfg.hold),
            max_gap: Some(cfg.max_gap),
            baseline: Some(cfg.baseline.clone()),
            baseline_s: Some(cfg.baseline_s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_round_trip() {
        let d = EstimatorConfig::default();
        let s = EstimatorSettings::from(&d);
        assert_eq!(s.validate(), Ok(()));
        let other = EstimatorConfig {
            window: 7,
            inflate: 2.0,
            smooth: false,
            ..EstimatorConfig::default()
        };
        assert_eq!(s.apply(other), d);
        assert_eq!(EstimatorSettings::default().apply(d.clone()), d);
    }

    #[test]
    fn set_fields_win_and_unset_keep_the_base() {
        let s = EstimatorSettings {
            window: Some(10),
            alpha: Some(0.01),
            smooth: Some(false),
            ..Default::default()
        };
        let c = s.apply(EstimatorConfig {
            hold: Hold::Foh,
            ..Default::default()
        });
        assert_eq!((c.window, c.detect.alpha, c.smooth), (10, 0.01, false));
        assert_eq!(c.hold, Hold::Foh);
        assert_eq!(c.detect.persistence, 1);
    }

    #[test]
    fn every_bad_value_is_named_by_its_key() {
        let cases: [(EstimatorSettings, &str); 17] = [
            (
                EstimatorSettings {
                    baseline_s: Some(0.0),
                    ..Default::default()
                },
                "baseline_s",
            ),
            (
                EstimatorSettings {
                    baseline_s: Some(f64::NAN),
                    ..Default::default()
                },
                "baseline_s",
            ),
            (
                EstimatorSettings {
                    window: Some(0),
                    ..Default::default()
                },
                "window",
            ),
            (
                EstimatorSettings {
                    window: Some(1),
                    ..Default::default()
                },
                "window",
            ),
            (
                EstimatorSettings {
                    inflate: Some(0.5),
                    ..Default::default()
                },
                "inflate",
            ),
            (
                EstimatorSettings {
                    threshold: Some(0.0),
                    ..Default::default()
                },
                "threshold",
            ),
            (
                EstimatorSettings {
                    alpha: Some(-1.0),
                    ..Default::default()
                },
                "alpha",
            ),
            (
                EstimatorSettings {
                    alpha: Some(f64::NAN),
                    ..Default::default()
                },
                "alpha",
            ),
            (
                EstimatorSettings {
                    alpha_name: Some(0.5),
                    ..Default::default()
                },
                "alpha_name",
            ),
            (
                EstimatorSettings {
                    alpha_model: Some(0.0),
                    ..Default::default()
                },
                "alpha_model",
            ),
            (
                EstimatorSettings {
                    alpha_model: Some(0.5),
                    ..Default::default()
                },
                "alpha_model",
            ),
            (
                EstimatorSettings {
                    persistence: Some(0),
                    ..Default::default()
                },
                "persistence",
            ),
            (
                EstimatorSettings {
                    max_iters: Some(0),
                    ..Default::default()
                },
                "max_iters",
            ),
            (
                EstimatorSettings {
                    tol_grad: Some(0.0),
                    ..Default::default()
                },
                "tol_grad",
            ),
            (
                EstimatorSettings {
                    max_gap: Some(-1.0),
                    ..Default::default()
                },
                "max_gap",
            ),
            (
                EstimatorSettings {
                    max_gap: Some(f64::INFINITY),
                    ..Default::default()
                },
                "max_gap",
            ),
            (
                EstimatorSettings {
                    window: Some(2),
                    persistence: Some(0),
                    ..Default::default()
                },
                "persistence",
            ),
        ];
        for (s, field) in cases {
            let e = s.validate().unwrap_err();
            assert_eq!(e.field, field, "{s:?}");
            assert_eq!(e.key(), format!("estimator.{field}"));
            assert!(
                e.to_string().starts_with(&format!("estimator.{field}: ")),
                "{e}"
            );
        }
        let e = EstimatorSettings {
            alpha: Some(-1.0),
            ..Default::default()
        }
        .validate();
        assert_eq!(
            e.unwrap_err().to_string(),
            "estimator.alpha: -1 must be in (0, 0.5)"
        );
        let two = EstimatorSettings {
            alpha: Some(2.0),
            persistence: Some(0),
            ..Default::default()
        };
        let fields: Vec<_> = two.problems().iter().map(|b| b.field).collect();
        assert_eq!(fields, ["alpha", "persistence"]);
        let ok = EstimatorSettings {
            window: Some(2),
            max_gap: Some(0.0),
            ..Default::default()
        };
        assert_eq!(ok.validate(), Ok(()));
    }

    #[test]
    fn file_keys_are_the_field_names_and_unknown_ones_are_refused() {
        let s: EstimatorSettings =
            serde_json::from_str(r#"{"window": 10, "prior": "running", "alpha_name": 0.05}"#)
                .unwrap();
        assert_eq!(s.window, Some(10));
        assert_eq!(s.prior, Some(PriorMode::Running));
        assert_eq!(s.alpha_name, Some(0.05));
        let e = serde_json::from_str::<EstimatorSettings>(r#"{"windw": 3}"#).unwrap_err();
        assert!(e.to_string().contains("windw"), "{e}");
        let all = serde_json::to_value(EstimatorSettings::default()).unwrap();
        assert_eq!(all.as_object().unwrap().len(), 18);
        let s: EstimatorSettings =
            serde_json::from_str(r#"{"baseline": "learn", "baseline_s": 8}"#).unwrap();
        assert_eq!(s.baseline, Some(BaselineChoice::Learn));
        assert_eq!(s.baseline_s, Some(8.0));
        let s: EstimatorSettings = serde_json::from_str(r#"{"baseline": "b.json"}"#).unwrap();
        assert_eq!(s.baseline, Some(BaselineChoice::File("b.json".into())));
    }
}
