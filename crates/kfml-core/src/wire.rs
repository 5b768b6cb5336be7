//! The JSON payloads of the wire contract (SPEC §4), shared by `kfml serve` and `kfml fit`.
//!
//! Maps keyed by parameter name keep the model's parameter order. An estimate's maps are
//! [`ByName`]s (the model's names, shared, beside the values) and its smoothed window is
//! [`Rows`] (one flat buffer): written as the same JSON objects and arrays as maps and nested
//! vectors would be, without building either for every estimate.

use std::fmt;
use std::ops::{Index, IndexMut};
use std::sync::Arc;

use indexmap::IndexMap;
use serde::de::{self, MapAccess, Visitor};
use serde::ser::{SerializeMap, SerializeSeq};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::detect::FaultKind;

/// One estimate, published on `<prefix>/<stream>/estimate` for every accepted measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The stream id.
    pub stream: String,
    /// Sample time of the measurement, seconds (the stream's clock).
    pub t: f64,
    /// Index of the accepted measurement, from 0, contiguous.
    pub seq: u64,
    /// The current estimate p̂ (the initial guess while warming up), by parameter name.
    pub parameters: ByName<f64>,
    /// Standard errors of p̂ by parameter name, null where not available.
    pub std: ByName<Option<f64>>,
    /// The fault decision.
    pub fault: FaultSummary,
    /// Filtered state at t with p̂.
    pub state: StateEstimate,
    /// RTS-smoothed states over the window, null while warming up.
    pub smoothed: Option<Smoothed>,
    /// The window fit, null while warming up.
    pub fit: Option<FitInfo>,
    /// The window this estimate was made from.
    pub window: WindowInfo,
    /// The model's adequacy at p̂ on this window; absent while warming up, on a skipped fit and
    /// when the fit failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adequacy: Option<AdequacySummary>,
    /// True when the measurement was processed without a fresh input (the last one was held).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub input_held: bool,
    /// What the decision tests against: absent for the model file's nominal values, else
    /// `learning` (no fault is raised), `learnt` or `file` ([`BaselineStatus`]).
    #[serde(default, skip_serializing_if = "BaselineStatus::is_nominal")]
    pub baseline: BaselineStatus,
    /// The daemon that published it (its Zenoh id); absent outside a daemon (`kfml fit`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub owner: Option<String>,
    /// The stream's ownership epoch: one more at every takeover, so that of two estimates with
    /// the same `seq` (published during a hand-over) the higher epoch is the current owner's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epoch: Option<u64>,
}

/// A stream's checkpoint, put by its owner on `<prefix>/<stream>/checkpoint` every few
/// estimates and at a hand-over: where the next owner continues `seq`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// The stream id.
    pub stream: String,
    /// The owner that put it (Zenoh id).
    pub owner: String,
    /// The owner's epoch for the stream.
    pub epoch: u64,
    /// `seq` of the last estimate published before this checkpoint.
    pub seq: u64,
    /// Sample time of that estimate.
    pub t: f64,
    /// p̂ at that estimate, by parameter name.
    pub parameters: ByName<f64>,
    /// Whether the owner gave the stream away (a clean hand-over: nothing after `seq` was
    /// published by it).
    #[serde(default)]
    pub handed_over: bool,
}

/// What one daemon published in the last few tenths of a second, on `<prefix>/@digest/<daemon>`:
/// every estimate of every stream it owns, each without its smoothed window, its fit details and
/// its state variances. One message carries thousands of estimates, so a watcher of a whole
/// fleet (the dashboard) receives a few messages a second instead of one per estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Digest {
    /// The publishing daemon (its Zenoh id).
    pub daemon: String,
    /// The daemon's digest counter, from 0, one more per message.
    pub seq: u64,
    /// The model's parameter names: the order of every point's `p` and `std`.
    pub parameters: Vec<String>,
    /// The model's output names: the order of the whiteness p-values after NIS in `pv`.
    pub outputs: Vec<String>,
    /// The level of the adequacy tests, once an estimate carried them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    /// The streams that had estimates in the period, each once.
    pub streams: Vec<DigestStream>,
}

/// One stream's estimates in a [`Digest`], in `seq` order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DigestStream {
    /// The stream id.
    pub stream: String,
    /// The stream's ownership epoch (fleet mode only, as in the estimate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epoch: Option<u64>,
    /// The estimates.
    pub points: Vec<DigestPoint>,
}

/// One estimate in a [`Digest`]: the estimate's fields a fleet view needs, as arrays in the
/// digest's name order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DigestPoint {
    /// Sample time.
    pub t: f64,
    /// The estimate's `seq`.
    pub seq: u64,
    /// p̂, in the digest's `parameters` order.
    pub p: Vec<f64>,
    /// Standard errors, same order, null where not available.
    pub std: Vec<Option<f64>>,
    /// The filtered state mean x̂.
    pub x: Vec<f64>,
    /// The estimate's `fault` while one is active; absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fault: Option<FaultSummary>,
    /// The estimate's `adequacy.adequate`; absent where the estimate has no adequacy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adequate: Option<bool>,
    /// The adequacy p-values: NIS, then whiteness per output in the digest's `outputs` order;
    /// absent with `adequate`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pv: Option<Vec<f64>>,
    /// As in the estimate: absent for nominal.
    #[serde(default, skip_serializing_if = "BaselineStatus::is_nominal")]
    pub baseline: BaselineStatus,
    /// As in the estimate: true when the last input was held.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub input_held: bool,
}

impl DigestPoint {
    /// The point of `estimate` (its p̂ and std in the estimate's own name order, which is the
    /// model's).
    pub fn of(estimate: &Estimate) -> DigestPoint {
        let fault = &estimate.fault;
        DigestPoint {
            t: estimate.t,
            seq: estimate.seq,
            p: estimate.parameters.as_slice().to_vec(),
            std: estimate.std.as_slice().to_vec(),
            x: estimate.state.x.clone(),
            fault: fault.active.then(|| fault.clone()),
            adequate: estimate.adequacy.as_ref().map(|a| a.adequate),
            pv: estimate.adequacy.as_ref().map(|a| {
                std::iter::once(a.nis.p_value)
                    .chain(a.whiteness.values().map(|w| w.p_value))
                    .collect()
            }),
            baseline: estimate.baseline,
            input_held: estimate.input_held,
        }
    }
}

/// Where the decision's reference stands (an estimate's `baseline`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BaselineStatus {
    /// The model file's nominal values (the field is left out of the estimate).
    #[default]
    Nominal,
    /// Learning this stream's baseline: no fault is raised.
    Learning,
    /// Tested against the baseline learnt on this stream (also after a restart reloaded it).
    Learnt,
    /// Tested against a baseline given as a file (`--baseline FILE`).
    File,
}

impl BaselineStatus {
    /// Whether this is [`BaselineStatus::Nominal`] (then the estimate leaves the field out).
    pub fn is_nominal(&self) -> bool {
        *self == BaselineStatus::Nominal
    }

    /// Its name as the estimate writes it (`nominal` for the absent field).
    pub fn name(self) -> &'static str {
        match self {
            BaselineStatus::Nominal => "nominal",
            BaselineStatus::Learning => "learning",
            BaselineStatus::Learnt => "learnt",
            BaselineStatus::File => "file",
        }
    }
}

/// The fault part of an estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultSummary {
    /// Whether a fault is active.
    pub active: bool,
    /// Sample time at which it became active, while it is.
    pub since: Option<f64>,
    /// Names of the parameters that deviate (none for a mismatch).
    pub parameters: Vec<String>,
    /// The active fault's kind, `parameter` or `mismatch`; absent while none is active.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<FaultKind>,
    /// When the change happened (sample time after which it took effect), from the change-point
    /// search of the `lrt` decision, while a fault is active.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onset: Option<f64>,
    /// The onset's profile-likelihood interval, [earliest, latest], with `onset`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onset_interval: Option<[f64; 2]>,
}

/// The model-adequacy tests of a window at p̂ ([`crate::adequacy`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdequacySummary {
    /// No test rejects at `alpha`.
    pub adequate: bool,
    /// The level of each test.
    pub alpha: f64,
    /// The normalised innovation squared against χ²_dof (two-sided).
    pub nis: NisSummary,
    /// The Ljung–Box whiteness test of each output's standardised innovation, by output name.
    pub whiteness: ByName<WhitenessSummary>,
}

/// The NIS test of a window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NisSummary {
    /// Σ‖ε‖² over the window.
    pub statistic: f64,
    /// Degrees of freedom N·r.
    pub dof: usize,
    /// Two-sided p-value.
    pub p_value: f64,
}

/// The Ljung–Box test of one output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WhitenessSummary {
    /// Q = N(N+2) Σ ρ̂ₕ² / (N − h).
    pub statistic: f64,
    /// The lags H (its χ² degrees of freedom).
    pub lags: usize,
    /// Upper-tail p-value.
    pub p_value: f64,
}

/// A filtered state estimate: mean and marginal variances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateEstimate {
    /// Mean, n.
    pub x: Vec<f64>,
    /// Diagonal of the covariance, n.
    pub var: Vec<f64>,
}

/// Smoothed states over the window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Smoothed {
    /// Sample times of the window, N.
    pub t: Vec<f64>,
    /// Smoothed means, N × n (N arrays of n numbers).
    pub x: Rows,
}

/// How the window fit went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitInfo {
    /// NLL at p̂ (null if the fit failed).
    pub nll: Option<f64>,
    /// BFGS iterations.
    pub iterations: u64,
    /// NLL evaluations.
    pub evaluations: u64,
    /// Whether the optimiser converged; false also for a skipped or failed fit.
    pub converged: bool,
    /// Wall time of the fit, microseconds.
    pub micros: u64,
    /// Why the fit failed or did not converge (the last good estimate was kept).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// True when the fit was skipped because newer samples were waiting.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub skipped: bool,
}

/// The window of an estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowInfo {
    /// Number of measurements in the window.
    pub len: usize,
    /// Sample time of the window's first measurement.
    pub t_start: f64,
}

/// A fault event, published on `<prefix>/<stream>/fault` when the decision changes (made by
/// [`crate::monitor::Monitor`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultEvent {
    /// The stream id.
    pub stream: String,
    /// Sample time of the change.
    pub t: f64,
    /// Whether a fault is now active.
    pub active: bool,
    /// The deviating parameters (empty when the fault cleared or is a mismatch).
    pub parameters: IndexMap<String, ParameterDeviation>,
    /// The active fault's kind, `parameter` or `mismatch`; absent when the fault cleared.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<FaultKind>,
    /// The fault's onset at the time of the event (see [`FaultSummary::onset`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onset: Option<f64>,
}

/// One parameter's deviation in a fault event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParameterDeviation {
    /// p̂.
    pub estimate: f64,
    /// The nominal value.
    pub nominal: f64,
    /// (p̂ − nominal) / |nominal|, or against the reference when there is one.
    pub deviation: f64,
    /// The learnt baseline's reference value, when the decision tests against one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<f64>,
}

/// An input sample, received on `<prefix>/<stream>/input`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSample {
    /// Time from which the input holds.
    pub t: f64,
    /// Input vector, m.
    pub u: Vec<f64>,
}

/// A measurement, received on `<prefix>/<stream>/measurement`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeasurementSample {
    /// Sample time.
    pub t: f64,
    /// Output vector, r.
    pub y: Vec<f64>,
    /// Optionally, the input at t (then also taken as an input sample).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u: Option<Vec<f64>>,
}

/// The simulator's truth, published on `<prefix>/<stream>/truth`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// Sample time.
    pub t: f64,
    /// True state, n.
    pub x: Vec<f64>,
    /// True parameters.
    pub parameters: IndexMap<String, f64>,
}

/// Values in the order of a list of names, written as a JSON object from name to value (the
/// names' order kept). The names are shared ([`Arc`]): an estimator hands the same list of its
/// model's names to every estimate, which then holds only its values.
#[derive(Clone, PartialEq)]
pub struct ByName<T> {
    names: Arc<[String]>,
    values: Vec<T>,
}

impl<T> ByName<T> {
    /// `values[i]` named `names[i]`.
    ///
    /// # Panics
    /// When there are not as many values as names.
    pub fn new(names: Arc<[String]>, values: Vec<T>) -> Self {
        assert_eq!(
            names.len(),
            values.len(),
            "{} values for the {} names {names:?}",
            values.len(),
            names.len()
        );
        ByName { names, values }
    }

    /// The values, in the names' order.
    pub fn as_slice(&self) -> &[T] {
        &self.values
    }

    /// The number of names.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// Whether there are no names.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// The value named `name`.
    pub fn get<Q: AsRef<str> + ?Sized>(&self, name: &Q) -> Option<&T> {
        let i = self.position(name.as_ref())?;
        Some(&self.values[i])
    }

    /// Index of `name` in the names.
    fn position(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// The names, in order.
    pub fn keys(&self) -> std::slice::Iter<'_, String> {
        self.names.iter()
    }

    /// The values, in the names' order.
    pub fn values(&self) -> std::slice::Iter<'_, T> {
        self.values.iter()
    }

    /// (name, value) pairs, in order.
    pub fn iter(&self) -> std::iter::Zip<std::slice::Iter<'_, String>, std::slice::Iter<'_, T>> {
        self.names.iter().zip(self.values.iter())
    }
}

impl<'a, T> IntoIterator for &'a ByName<T> {
    type Item = (&'a String, &'a T);
    type IntoIter = std::iter::Zip<std::slice::Iter<'a, String>, std::slice::Iter<'a, T>>;

    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

impl<T> FromIterator<(String, T)> for ByName<T> {
    fn from_iter<I: IntoIterator<Item = (String, T)>>(pairs: I) -> Self {
        let (names, values): (Vec<String>, Vec<T>) = pairs.into_iter().unzip();
        ByName {
            names: names.into(),
            values,
        }
    }
}

impl<T, Q: AsRef<str> + ?Sized> Index<&Q> for ByName<T> {
    type Output = T;

    fn index(&self, name: &Q) -> &T {
        let name = name.as_ref();
        self.get(name)
            .unwrap_or_else(|| panic!("no {name:?} among {:?}", self.names))
    }
}

impl<T, Q: AsRef<str> + ?Sized> IndexMut<&Q> for ByName<T> {
    fn index_mut(&mut self, name: &Q) -> &mut T {
        let name = name.as_ref();
        match self.position(name) {
            Some(i) => &mut self.values[i],
            None => panic!("no {name:?} among {:?}", self.names),
        }
    }
}

impl<T: fmt::Debug> fmt::Debug for ByName<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_map().entries(self.iter()).finish()
    }
}

impl<T: Serialize> Serialize for ByName<T> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.len()))?;
        for (name, value) in self {
            map.serialize_entry(name, value)?;
        }
        map.end()
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for ByName<T> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct ByNameVisitor<T>(std::marker::PhantomData<T>);

        impl<'de, T: Deserialize<'de>> Visitor<'de> for ByNameVisitor<T> {
            type Value = ByName<T>;

            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("an object from name to value")
            }

            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<ByName<T>, A::Error> {
                let size = map.size_hint().unwrap_or(0);
                let (mut names, mut values) = (Vec::with_capacity(size), Vec::with_capacity(size));
                while let Some((name, value)) = map.next_entry::<String, T>()? {
                    if names.contains(&name) {
                        return Err(de::Error::custom(format_args!("duplicate name {name:?}")));
                    }
                    names.push(name);
                    values.push(value);
                }
                Ok(ByName {
                    names: names.into(),
                    values,
                })
            }
        }

        deserializer.deserialize_map(ByNameVisitor(std::marker::PhantomData))
    }
}

/// Rows of equal length in one flat buffer (row after row), written as a JSON array of arrays.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Rows {
    width: usize,
    data: Vec<f64>,
}

impl Rows {
    /// The rows of `width` numbers each that `data` holds one after the other.
    ///
    /// # Panics
    /// When `width` is 0 while there are numbers, or `data` does not hold whole rows.
    pub fn new(width: usize, data: Vec<f64>) -> Self {
        assert!(
            (width > 0 || data.is_empty()) && data.len() % width.max(1) == 0,
            "{} numbers are not rows of {width}",
            data.len()
        );
        Rows { width, data }
    }

    /// The numbers of each row.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The number of rows.
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.width).unwrap_or(0)
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Row `i`.
    pub fn get(&self, i: usize) -> Option<&[f64]> {
        (i < self.len()).then(|| &self.data[i * self.width..(i + 1) * self.width])
    }

    /// The first row.
    pub fn first(&self) -> Option<&[f64]> {
        self.get(0)
    }

    /// The last row.
    pub fn last(&self) -> Option<&[f64]> {
        self.len().checked_sub(1).and_then(|i| self.get(i))
    }

    /// The rows, in order.
    pub fn iter(&self) -> std::slice::ChunksExact<'_, f64> {
        self.data.chunks_exact(self.width.max(1))
    }
}

impl Index<usize> for Rows {
    type Output = [f64];

    fn index(&self, i: usize) -> &[f64] {
        self.get(i)
            .unwrap_or_else(|| panic!("row {i} of {} rows", self.len()))
    }
}

impl<'a> IntoIterator for &'a Rows {
    type Item = &'a [f64];
    type IntoIter = std::slice::ChunksExact<'a, f64>;

    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

impl TryFrom<Vec<Vec<f64>>> for Rows {
    type Error = String;

    /// Rows from nested vectors; an error names the first row whose length differs.
    fn try_from(rows: Vec<Vec<f64>>) -> Result<Self, String> {
        let width = rows.first().map_or(0, Vec::len);
        if let Some(i) = rows.iter().position(|r| r.len() != width) {
            return Err(format!(
                "row {i} has {} numbers, row 0 has {width}",
                rows[i].len()
            ));
        }
        if width == 0 && !rows.is_empty() {
            return Err(format!("{} rows of no numbers", rows.len()));
        }
        Ok(Rows {
            width,
            data: rows.concat(),
        })
    }
}

impl Serialize for Rows {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut seq = serializer.serialize_seq(Some(self.len()))?;
        for row in self {
            seq.serialize_element(&Row(row))?;
        }
        seq.end()
    }
}

/// One row of [`Rows`], written as an array.
struct Row<'a>(&'a [f64]);

impl Serialize for Row<'_> {
    #[inline]
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut seq = serializer.serialize_seq(Some(self.0.len()))?;
        for x in self.0 {
            seq.serialize_element(x)?;
        }
        seq.end()
    }
}

impl<'de> Deserialize<'de> for Rows {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let rows = Vec::<Vec<f64>>::deserialize(deserializer)?;
        Rows::try_from(rows).map_err(de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names() -> Arc<[String]> {
        vec!["theta".to_string(), "sigma".to_string()].into()
    }

    #[test]
    fn by_name_is_written_as_the_map_of_its_names_in_order() {
        let p = ByName::new(names(), vec![1.5066679850492968, 9.55509899385395]);
        let map: IndexMap<String, f64> = p.iter().map(|(n, v)| (n.clone(), *v)).collect();
        let text = serde_json::to_string(&p).unwrap();
        assert_eq!(text, serde_json::to_string(&map).unwrap());
        assert_eq!(
            text,
            r#"{"theta":1.5066679850492968,"sigma":9.55509899385395}"#
        );
        let back: ByName<f64> = serde_json::from_str(&text).unwrap();
        assert_eq!(back, p);
        let std = ByName::new(names(), vec![Some(0.25), None]);
        let text = serde_json::to_string(&std).unwrap();
        assert_eq!(text, r#"{"theta":0.25,"sigma":null}"#);
        assert_eq!(
            serde_json::from_str::<ByName<Option<f64>>>(&text).unwrap(),
            std
        );
    }

    #[test]
    fn by_name_reads_by_name_and_keeps_the_order_it_was_given() {
        let mut p: ByName<f64> = serde_json::from_str(r#"{"sigma":3.0,"theta":1.0}"#).unwrap();
        assert_eq!(p.keys().collect::<Vec<_>>(), ["sigma", "theta"]);
        assert_eq!(p.as_slice(), [3.0, 1.0]);
        assert_eq!(
            (p["theta"], p.get("sigma"), p.get("k")),
            (1.0, Some(&3.0), None)
        );
        p["theta"] = 0.25;
        assert_eq!(p.values().copied().collect::<Vec<_>>(), [3.0, 0.25]);
        assert_eq!(format!("{p:?}"), r#"{"sigma": 3.0, "theta": 0.25}"#);
        let err = serde_json::from_str::<ByName<f64>>(r#"{"a":1,"a":2}"#).unwrap_err();
        assert!(err.to_string().contains(r#"duplicate name "a""#), "{err}");
    }

    #[test]
    #[should_panic(expected = "1 values for the 2 names")]
    fn by_name_needs_a_value_for_each_name() {
        ByName::new(names(), vec![1.0]);
    }

    #[test]
    fn rows_are_written_as_nested_arrays() {
        let nested = vec![vec![1.0, -2.5, 1e-7], vec![17.1, 0.0, 3.0]];
        let rows = Rows::new(3, nested.concat());
        let text = serde_json::to_string(&rows).unwrap();
        assert_eq!(text, serde_json::to_string(&nested).unwrap());
        assert_eq!(text, "[[1.0,-2.5,1e-7],[17.1,0.0,3.0]]");
        assert_eq!(serde_json::from_str::<Rows>(&text).unwrap(), rows);
        assert_eq!((rows.len(), rows.width()), (2, 3));
        assert_eq!(
            (rows.first(), rows.last()),
            (Some(&nested[0][..]), Some(&nested[1][..]))
        );
        assert_eq!(&rows[1], &nested[1][..]);
        assert_eq!(
            rows.iter().collect::<Vec<_>>(),
            [&nested[0][..], &nested[1][..]]
        );
        let empty = Rows::default();
        assert_eq!(serde_json::to_string(&empty).unwrap(), "[]");
        assert_eq!(serde_json::from_str::<Rows>("[]").unwrap(), empty);
        assert_eq!((empty.len(), empty.first()), (0, None));
    }

    #[test]
    fn ragged_rows_are_rejected_naming_the_row() {
        let err = serde_json::from_str::<Rows>("[[1,2],[3,4],[5]]").unwrap_err();
        assert!(
            err.to_string().contains("row 2 has 1 numbers, row 0 has 2"),
            "{err}"
        );
        let err = serde_json::from_str::<Rows>("[[],[]]").unwrap_err();
        assert!(err.to_string().contains("2 rows of no numbers"), "{err}");
    }
}
