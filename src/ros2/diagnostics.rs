//! An estimate as a `diagnostic_msgs/msg/DiagnosticStatus`, for rqt_robot_monitor,
//! diagnostic_aggregator and Foxglove.
//!
//! Level: OK with no active fault, WARN for a model mismatch (the model does not explain the
//! data, no parameter is named), ERROR for a parameter fault, STALE when the stream has had no
//! estimate for a while. Every number is written as Rust writes an `f64` (the shortest text that
//! reads back as the same number), so a value parsed from a key/value pair equals the estimate's
//! JSON number exactly.

use kfml_core::baseline::Baseline;
use kfml_core::detect::FaultKind;
use kfml_core::model::Model;
use kfml_core::wire::{BaselineStatus, Estimate};

use super::msgs::{DiagnosticStatus, KeyValue, Level};

/// The status name of stream `stream`: `kfml/<stream>`.
pub fn status_name(stream: &str) -> String {
    format!("kfml/{stream}")
}

fn kv(key: impl Into<String>, value: impl Into<String>) -> KeyValue {
    KeyValue {
        key: key.into(),
        value: value.into(),
    }
}

fn num(v: f64) -> String {
    format!("{v}")
}

/// What a status needs of an estimate, kept per stream between publications: refreshed in
/// place from every estimate (no allocation once its vectors have their size), turned into text
/// only when published.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Snapshot {
    /// The stream id.
    pub stream: String,
    /// The estimate's `seq`.
    pub seq: u64,
    /// Its sample time.
    pub t: f64,
    /// p̂, in the model's order.
    pub p: Vec<f64>,
    /// Their standard errors.
    pub std: Vec<Option<f64>>,
    /// A fault is active.
    pub active: bool,
    /// Its kind.
    pub kind: Option<FaultKind>,
    /// The parameters named.
    pub parameters: Vec<String>,
    /// When it was raised.
    pub since: Option<f64>,
    /// The change point.
    pub onset: Option<f64>,
    /// The change point's interval.
    pub onset_interval: Option<[f64; 2]>,
    /// The adequacy tests: adequate, alpha, NIS p-value.
    pub adequacy: Option<(bool, f64, f64)>,
    /// The whiteness p-values, per output (with `adequacy`).
    pub whiteness: Vec<f64>,
    /// No window fit yet.
    pub warming_up: bool,
    /// What the decision tests against.
    pub baseline: BaselineStatus,
    /// The input was held.
    pub input_held: bool,
}

impl Snapshot {
    /// Takes `e`'s values.
    pub fn update(&mut self, e: &Estimate) {
        if self.stream != e.stream {
            self.stream.clone_from(&e.stream);
        }
        self.seq = e.seq;
        self.t = e.t;
        self.p.clear();
        self.p.extend(e.parameters.values().copied());
        self.std.clear();
        self.std.extend(e.std.values().copied());
        let f = &e.fault;
        self.active = f.active;
        self.kind = f.kind;
        if self.parameters != f.parameters {
            self.parameters.clone_from(&f.parameters);
        }
        self.since = f.since;
        self.onset = f.onset;
        self.onset_interval = f.onset_interval;
        self.whiteness.clear();
        self.adequacy = e.adequacy.as_ref().map(|a| {
            self.whiteness
                .extend(a.whiteness.values().map(|w| w.p_value));
            (a.adequate, a.alpha, a.nis.p_value)
        });
        self.warming_up = e.fit.is_none();
        self.baseline = e.baseline;
        self.input_held = e.input_held;
    }

    /// The snapshot of `e`.
    pub fn of(e: &Estimate) -> Snapshot {
        let mut s = Snapshot::default();
        s.update(e);
        s
    }

    /// The level of the decision.
    pub fn level(&self) -> Level {
        match (self.active, self.kind) {
            (false, _) => Level::Ok,
            (true, Some(FaultKind::Mismatch)) => Level::Warn,
            (true, _) => Level::Error,
        }
    }
}

/// The status of a stream from its last estimate's snapshot `s`. `reference` is the baseline the
/// decision tests against, when it has one (its values are given beside the nominal ones).
///
/// Key/values, in order: `seq`, `t`; per parameter `<p>` (p̂), `<p>.std` (empty when not
/// available), `<p>.nominal` and, with a baseline, `<p>.baseline`; `fault.kind` (`none`,
/// `parameter` or `mismatch`), `fault.parameters` (comma-separated), with a fault
/// `fault.since`, and when the change-point search gave it `onset`, `onset.earliest`,
/// `onset.latest`; with the adequacy tests `adequate`, `adequacy.alpha`, `nis.p_value` and
/// `whiteness.<output>.p_value`; `baseline` (nominal, learning, learnt or file); `input_held`.
pub fn status(
    s: &Snapshot,
    model: &Model,
    reference: Option<&Baseline>,
    hardware_id: &str,
) -> DiagnosticStatus {
    let level = s.level();
    let message = match level {
        Level::Error if s.parameters.is_empty() => {
            "parameter fault: no parameter named yet".to_string()
        }
        Level::Error => format!("parameter fault: {}", s.parameters.join(", ")),
        Level::Warn => "model mismatch: the model does not explain the data".to_string(),
        _ if s.warming_up => "warming up".to_string(),
        _ if s.baseline == BaselineStatus::Learning => {
            "learning the baseline (no fault is raised)".to_string()
        }
        _ => "no fault".to_string(),
    };
    let mut values = Vec::with_capacity(12 + 4 * model.parameters.len());
    values.push(kv("seq", s.seq.to_string()));
    values.push(kv("t", num(s.t)));
    for (i, par) in model.parameters.iter().enumerate() {
        let name = &par.name;
        values.push(kv(
            name.as_str(),
            s.p.get(i).map(|v| num(*v)).unwrap_or_default(),
        ));
        let std = s.std.get(i).copied().flatten();
        values.push(kv(format!("{name}.std"), std.map(num).unwrap_or_default()));
        values.push(kv(format!("{name}.nominal"), num(par.nominal)));
        if let Some(b) = reference.and_then(|b| b.parameters.get(name.as_str())) {
            values.push(kv(format!("{name}.baseline"), num(b.reference)));
        }
    }
    let kind = match level {
        Level::Warn => "mismatch",
        Level::Error => "parameter",
        _ => "none",
    };
    values.push(kv("fault.kind", kind));
    values.push(kv("fault.parameters", s.parameters.join(",")));
    if let Some(since) = s.since {
        values.push(kv("fault.since", num(since)));
    }
    if let Some(onset) = s.onset {
        values.push(kv("onset", num(onset)));
    }
    if let Some([lo, hi]) = s.onset_interval {
        values.push(kv("onset.earliest", num(lo)));
        values.push(kv("onset.latest", num(hi)));
    }
    if let Some((adequate, alpha, nis)) = s.adequacy {
        values.push(kv("adequate", adequate.to_string()));
        values.push(kv("adequacy.alpha", num(alpha)));
        values.push(kv("nis.p_value", num(nis)));
        for (output, p) in model.outputs.iter().zip(&s.whiteness) {
            values.push(kv(format!("whiteness.{output}.p_value"), num(*p)));
        }
    }
    values.push(kv("baseline", s.baseline.name()));
    values.push(kv("input_held", s.input_held.to_string()));
    DiagnosticStatus {
        level: level as u8,
        name: status_name(&s.stream),
        message,
        hardware_id: hardware_id.to_string(),
        values,
    }
}

/// `last` marked STALE: the stream has had no estimate for `age_s` seconds.
pub fn stale(last: &DiagnosticStatus, age_s: f64) -> DiagnosticStatus {
    DiagnosticStatus {
        level: Level::Stale as u8,
        message: format!("no estimate for {age_s:.1} s (last: {})", last.message),
        ..last.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kfml_core::estimator::{Estimator, EstimatorConfig};
    use std::sync::Arc;

    fn model() -> Arc<Model> {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/models/robot-joint.json"
        );
        kfml_io::files::load_model(std::path::Path::new(path)).unwrap()
    }

    /// The estimates of the case-a run (θ 1 → 1.5 and σ 1 → 10 at t = 10 s).
    fn estimates() -> Vec<Estimate> {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/case_a_seed1.data.csv"
        );
        let text = std::fs::read_to_string(path).unwrap();
        let data = kfml_core::data::parse_csv(&text, &model(), path).unwrap();
        let mut est = Estimator::new("robot-1", model(), EstimatorConfig::default());
        (0..data.len())
            .map(|k| est.step_data(&data, k, true).unwrap())
            .collect()
    }

    fn value<'a>(s: &'a DiagnosticStatus, key: &str) -> Option<&'a str> {
        s.values
            .iter()
            .find(|kv| kv.key == key)
            .map(|kv| kv.value.as_str())
    }

    #[test]
    fn a_parameter_fault_is_an_error_naming_the_parameters_with_the_estimates_numbers() {
        let m = model();
        let est = estimates();
        let e = est.iter().find(|e| e.fault.active).expect("case a faults");
        let s = status(&Snapshot::of(e), &m, None, "arm-1");
        assert_eq!(s.level, Level::Error as u8);
        assert_eq!(s.name, "kfml/robot-1");
        assert_eq!(s.hardware_id, "arm-1");
        assert!(s.message.starts_with("parameter fault: "), "{}", s.message);
        for p in &e.fault.parameters {
            assert!(s.message.contains(p.as_str()));
        }
        assert_eq!(value(&s, "seq"), Some(e.seq.to_string().as_str()));
        let theta: f64 = value(&s, "theta").unwrap().parse().unwrap();
        assert_eq!(theta, *e.parameters.get("theta").unwrap());
        let std: f64 = value(&s, "theta.std").unwrap().parse().unwrap();
        assert_eq!(Some(std), *e.std.get("theta").unwrap());
        assert_eq!(value(&s, "theta.nominal"), Some("1"));
        assert_eq!(value(&s, "fault.kind"), Some("parameter"));
        let a = e.adequacy.as_ref().unwrap();
        let nis: f64 = value(&s, "nis.p_value").unwrap().parse().unwrap();
        assert_eq!(nis, a.nis.p_value);
        let w: f64 = value(&s, "whiteness.tacho.p_value")
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(w, a.whiteness.get("tacho").unwrap().p_value);
        if let Some(onset) = e.fault.onset {
            let got: f64 = value(&s, "onset").unwrap().parse().unwrap();
            assert_eq!(got, onset);
        }
    }

    #[test]
    fn before_the_change_the_status_is_ok_and_warming_up_says_so() {
        let m = model();
        let est = estimates();
        let first = status(&Snapshot::of(&est[0]), &m, None, "");
        assert_eq!(first.level, Level::Ok as u8);
        assert_eq!(first.message, "warming up");
        assert_eq!(value(&first, "theta.std"), Some(""));
        let healthy = est
            .iter()
            .find(|e| e.fit.is_some() && e.t < 10.0 && !e.fault.active)
            .unwrap();
        let s = status(&Snapshot::of(healthy), &m, None, "");
        assert_eq!(s.level, Level::Ok as u8);
        assert_eq!(s.message, "no fault");
        assert_eq!(value(&s, "fault.kind"), Some("none"));
        assert_eq!(value(&s, "fault.since"), None);
        let old = stale(&s, 4.25);
        assert_eq!(old.level, Level::Stale as u8);
        assert_eq!(old.message, "no estimate for 4.2 s (last: no fault)");
        assert_eq!(old.values, s.values);
    }

    #[test]
    fn a_snapshot_refreshed_in_place_equals_a_fresh_one_at_every_estimate() {
        let mut s = Snapshot::default();
        let mut faults = 0;
        for e in estimates() {
            s.update(&e);
            assert_eq!(s, Snapshot::of(&e), "seq {}", e.seq);
            faults += usize::from(s.active);
        }
        assert!(faults > 100, "the run's fault is seen: {faults}");
    }

    #[test]
    fn a_mismatch_is_a_warning_naming_no_parameter() {
        let m = model();
        let mut e = estimates().pop().unwrap();
        e.fault.active = true;
        e.fault.kind = Some(FaultKind::Mismatch);
        e.fault.parameters.clear();
        let s = status(&Snapshot::of(&e), &m, None, "");
        assert_eq!(s.level, Level::Warn as u8);
        assert!(s.message.starts_with("model mismatch"));
        assert_eq!(value(&s, "fault.parameters"), Some(""));
    }
}
