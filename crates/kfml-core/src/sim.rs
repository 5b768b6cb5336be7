//! Simulator of the model class (SPEC §2): scenarios as data, and seeded sample paths.
//!
//! A scenario file (JSON) names the model file, the run's duration and sampling period, one
//! input signal per model input and a parameter schedule (the faults). [`simulate`] integrates
//! the continuous system on a regular fine grid (≤ 1 ms by default) with the exact
//! discretisation of every fine step, Gaussian process noise through a square root of Qd, the
//! input evaluated at the start of each fine step and held over it, and samples
//! y_k = C x(t_k) + D u(t_k) + v_k every `dt`. The parameters change only at fault times, so the
//! fine step's Φ, Γ and √Qd are computed once per parameter regime.
//!
//! The random numbers come from [`Xoshiro256PlusPlus`], a generator with a portable,
//! documented output stream: the same seed gives the same data bit for bit on every platform.
//!
//! This module parses text and computes; reading files is the caller's business.

use std::fmt;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use rand::rngs::Xoshiro256PlusPlus;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::Deserialize;
use serde_json::Value;

use crate::data::DataSet;
use crate::discretize::{discretize, Discrete};
use crate::model::{Model, SystemMatrices};

/// The longest fine integration step, seconds, used when a scenario does not give `substeps`.
pub const MAX_FINE_STEP: f64 = 1e-3;

/// Tolerance of time comparisons in signals, seconds: a step at t_i is in force from
/// t_i − `TIME_TOLERANCE` on, so that grid times a few ulps early still see it.
pub const TIME_TOLERANCE: f64 = 1e-9;

/// Largest admissible sampling-jitter std, as a fraction of `dt`.
pub const MAX_JITTER_FRACTION: f64 = 0.2;

/// Jitter draws are clipped to ± this fraction of `dt`, so sample times stay strictly increasing.
pub const JITTER_CLIP_FRACTION: f64 = 0.4;

/// Why a scenario was rejected or could not be simulated: every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The text is not valid JSON.
    #[error("{origin}: {source}")]
    Json {
        /// The file (or other source) the text came from.
        origin: String,
        /// The parser's message, with line and column.
        source: serde_json::Error,
    },
    /// A field is missing, of the wrong type, out of range, or does not fit the model.
    #[error("{origin}: field {field}: {reason}")]
    Field {
        /// The file.
        origin: String,
        /// The field's path, e.g. `input.i_c.sine.frequency` or `faults[0].parameters.theta`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The simulated state became non-finite (an unstable or ill-defined model at some regime).
    #[error("{origin}: the simulated state is not finite at t = {t} s (parameters {parameters})")]
    NonFinite {
        /// The file.
        origin: String,
        /// The sample time.
        t: f64,
        /// The parameter point in force, as `name=value` pairs.
        parameters: String,
    },
}

/// A scalar input signal u(t).
#[derive(Debug, Clone, PartialEq)]
pub enum Signal {
    /// A constant value.
    Constant(f64),
    /// Piecewise constant: value v_i from t_i on (before the first t_i, the first value); the
    /// (t_i, v_i) pairs have strictly increasing t_i.
    Steps(Vec<(f64, f64)>),
    /// offset + amplitude · sin(frequency · t + phase), frequency in rad/s, phase in rad.
    Sine {
        /// Amplitude.
        amplitude: f64,
        /// Angular frequency, rad/s.
        frequency: f64,
        /// Phase, rad.
        phase: f64,
        /// Constant added.
        offset: f64,
    },
    /// A pseudo-random binary sequence, see [`Prbs`].
    Prbs(Prbs),
    /// The sum of several signals.
    Sum(Vec<Signal>),
}

/// A pseudo-random binary sequence: offset ± amplitude, switching at multiples of `period`.
///
/// The bits are a maximal-length sequence of the primitive polynomial x³¹ + x³ + 1 (period
/// 2³¹ − 1 switching intervals); `seed` picks the starting state. Bit j is computed directly
/// (x^j · s₀ mod P), so the signal is a pure function of t.
#[derive(Debug, Clone, PartialEq)]
pub struct Prbs {
    /// Half the peak-to-peak swing.
    pub amplitude: f64,
    /// Switching interval, seconds (> 0).
    pub period: f64,
    /// Selects the LFSR's starting state.
    pub seed: u64,
    /// Constant added.
    pub offset: f64,
}

const LFSR_DEGREE: u32 = 31;
const LFSR_POLY: u64 = (1 << 31) | (1 << 3) | 1;

/// Product of two polynomials over GF(2) modulo the LFSR polynomial (degree < 31 each).
fn gf2_mulmod(mut a: u64, mut b: u64) -> u64 {
    let mut r = 0;
    while b != 0 {
        if b & 1 == 1 {
            r ^= a;
        }
        b >>= 1;
        a <<= 1;
        if (a >> LFSR_DEGREE) & 1 == 1 {
            a ^= LFSR_POLY;
        }
    }
    r
}

/// x^j modulo the LFSR polynomial.
fn gf2_xpow(mut j: u64) -> u64 {
    let (mut result, mut base) = (1u64, 2u64);
    while j != 0 {
        if j & 1 == 1 {
            result = gf2_mulmod(result, base);
        }
        base = gf2_mulmod(base, base);
        j >>= 1;
    }
    result
}

/// SplitMix64's output function: spreads a seed over all bits.
fn splitmix64(seed: u64) -> u64 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Prbs {
    /// The LFSR's (non-zero) starting state for this seed.
    fn initial_state(&self) -> u64 {
        match splitmix64(self.seed) & ((1 << LFSR_DEGREE) - 1) {
            0 => 1,
            s => s,
        }
    }

    /// Bit `j` of the sequence (the top coefficient of x^j · s₀ mod P).
    pub fn bit(&self, j: u64) -> bool {
        let s = gf2_mulmod(gf2_xpow(j), self.initial_state());
        (s >> (LFSR_DEGREE - 1)) & 1 == 1
    }

    /// The signal's value at time `t` (t < 0 is treated as the first interval).
    pub fn value(&self, t: f64) -> f64 {
        let j = ((t + TIME_TOLERANCE) / self.period).floor().max(0.0) as u64;
        if self.bit(j) {
            self.offset + self.amplitude
        } else {
            self.offset - self.amplitude
        }
    }
}

impl Signal {
    /// The signal's value at time `t`, seconds.
    pub fn value(&self, t: f64) -> f64 {
        match self {
            Signal::Constant(v) => *v,
            Signal::Steps(steps) => {
                let i = steps.partition_point(|&(ti, _)| ti <= t + TIME_TOLERANCE);
                steps[i.saturating_sub(1)].1
            }
            Signal::Sine {
                amplitude,
                frequency,
                phase,
                offset,
            } => offset + amplitude * (frequency * t + phase).sin(),
            Signal::Prbs(p) => p.value(t),
            Signal::Sum(parts) => parts.iter().map(|s| s.value(t)).sum(),
        }
    }
}

/// The scenario's input signals, as written in the file.
#[derive(Debug, Clone, PartialEq)]
pub enum Inputs {
    /// An object keyed by input name (file order).
    ByName(Vec<(String, Signal)>),
    /// A list, one signal per model input in the model's order.
    ByPosition(Vec<Signal>),
}

/// One entry of the parameter schedule: from time `t` on, these parameters take these values.
#[derive(Debug, Clone, PartialEq)]
pub struct Fault {
    /// Onset time, seconds (≥ 0).
    pub t: f64,
    /// (parameter name, value) pairs, file order; parameters not named keep their value.
    pub parameters: Vec<(String, f64)>,
}

/// A simulation scenario (SPEC §2), parsed from a scenario file.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The file the scenario came from (prefixes every error).
    pub origin: String,
    /// Free-text name.
    pub name: Option<String>,
    /// Free-text description.
    pub description: Option<String>,
    /// The model file, relative to the scenario file's directory (see [`Scenario::model_path`]).
    pub model: String,
    /// The model file the data are simulated from when it is not `model` (a model mismatch:
    /// same inputs, outputs and parameters, other constants or states), relative like `model`.
    pub truth_model: Option<String>,
    /// Length of the run, seconds; samples are taken at k·dt for k·dt ≤ duration.
    pub duration: f64,
    /// Sampling period, seconds.
    pub dt: f64,
    /// Fine integration steps per sampling period.
    pub substeps: usize,
    /// Suggested estimator window N.
    pub window: Option<usize>,
    /// Suggested input hold of the estimator (how the scenario's input moves between samples:
    /// `zoh` for steps at sample times, `foh` for smooth signals).
    pub hold: Option<crate::discretize::Hold>,
    /// One signal per model input.
    pub input: Inputs,
    /// The parameter schedule, in file order.
    pub faults: Vec<Fault>,
    /// Standard deviation of the sampling-time jitter, seconds (0: regular sampling).
    pub jitter: f64,
}

// The scenario file as written, decoded by serde: its types and field names are checked there
// (errors carry the field's path through `serde_path_to_error`); presence, ranges and order are
// checked by `Scenario::from_json` afterwards, with the same paths. Optional fields use
// `present`, so that an explicit `null` is refused as the wrong type rather than taken as absent.

/// An optional field: `None` when absent, never from `null`.
fn present<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    T::deserialize(d).map(Some)
}

/// A `T` read from a JSON object only: serde's derive for a struct also takes a list of its
/// fields' values in order, which a scenario file must not use.
struct Object<T>(T);

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Object<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        T::deserialize(MapOnly(d)).map(Object)
    }
}

/// A deserializer that offers its input as a map whatever is asked for (so anything else is
/// refused as the wrong type).
struct MapOnly<D>(D);

impl<'de, D: Deserializer<'de>> Deserializer<'de> for MapOnly<D> {
    type Error = D::Error;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, D::Error> {
        self.0.deserialize_map(visitor)
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
        option unit unit_struct newtype_struct seq tuple tuple_struct map struct enum identifier
        ignored_any
    }
}

/// A JSON number (always finite: JSON has no NaN or infinity, and the parser refuses overflow).
#[derive(Debug, Clone, Copy)]
struct Number(f64);

impl<'de> Deserialize<'de> for Number {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = Number;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a number")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Number, E> {
                Ok(Number(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Number, E> {
                Ok(Number(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Number, E> {
                Ok(Number(v as f64))
            }
        }
        d.deserialize_f64(V)
    }
}

/// A JSON integer of at least `MIN`.
#[derive(Debug, Clone, Copy)]
struct Integer<const MIN: u64>(u64);

impl<'de, const MIN: u64> Deserialize<'de> for Integer<MIN> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<const MIN: u64>;
        impl<const MIN: u64> Visitor<'_> for V<MIN> {
            type Value = Integer<MIN>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(match MIN {
                    0 => "a non-negative integer",
                    1 => "a positive integer",
                    _ => "a larger integer",
                })
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Integer<MIN>, E> {
                if v >= MIN {
                    Ok(Integer(v))
                } else {
                    Err(E::invalid_value(de::Unexpected::Unsigned(v), &self))
                }
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Integer<MIN>, E> {
                match u64::try_from(v) {
                    Ok(v) => self.visit_u64(v),
                    Err(_) => Err(E::invalid_value(de::Unexpected::Signed(v), &self)),
                }
            }
        }
        d.deserialize_u64(V::<MIN>)
    }
}

/// The top level of a scenario file.
#[derive(Deserialize)]
#[serde(deny_unknown_fields, expecting = "a scenario object")]
struct ScenarioFile {
    #[serde(default, deserialize_with = "present")]
    name: Option<String>,
    #[serde(default, deserialize_with = "present")]
    description: Option<String>,
    #[serde(default, deserialize_with = "present")]
    model: Option<String>,
    #[serde(default, deserialize_with = "present")]
    truth_model: Option<String>,
    #[serde(default, deserialize_with = "present")]
    duration: Option<Number>,
    #[serde(default, deserialize_with = "present")]
    dt: Option<Number>,
    #[serde(default, deserialize_with = "present")]
    substeps: Option<Integer<1>>,
    #[serde(default, deserialize_with = "present")]
    window: Option<Integer<1>>,
    #[serde(default, deserialize_with = "present")]
    hold: Option<String>,
    #[serde(default, deserialize_with = "present")]
    input: Option<InputsFile>,
    #[serde(default, deserialize_with = "present")]
    faults: Option<Vec<Object<FaultFile>>>,
    #[serde(default, deserialize_with = "present")]
    jitter: Option<Number>,
}

/// `input`: signals keyed by input name (file order) or listed by position.
enum InputsFile {
    ByName(Vec<(String, SignalFile)>),
    ByPosition(Vec<SignalFile>),
}

impl<'de> Deserialize<'de> for InputsFile {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = InputsFile;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("an object keyed by input name or a list of signals")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<InputsFile, A::Error> {
                let mut list = vec![];
                while let Some(s) = seq.next_element()? {
                    list.push(s);
                }
                Ok(InputsFile::ByPosition(list))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<InputsFile, A::Error> {
                let mut named = vec![];
                while let Some(entry) = map.next_entry()? {
                    named.push(entry);
                }
                Ok(InputsFile::ByName(named))
            }
        }
        d.deserialize_any(V)
    }
}

/// A signal: a number, or an object with exactly one key naming its kind.
enum SignalFile {
    Constant(f64),
    Steps(Vec<StepFile>),
    Sine(SineFile),
    Prbs(PrbsFile),
    Sum(Vec<SignalFile>),
}

/// Why a signal object is not one.
const ONE_KIND: &str = "a signal object has exactly one key: steps, sine, prbs or sum";

impl<'de> Deserialize<'de> for SignalFile {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = SignalFile;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a signal (a number, or an object with one of steps, sine, prbs, sum)")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<SignalFile, E> {
                Ok(SignalFile::Constant(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<SignalFile, E> {
                Ok(SignalFile::Constant(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<SignalFile, E> {
                Ok(SignalFile::Constant(v as f64))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<SignalFile, A::Error> {
                let Some(kind) = map.next_key::<String>()? else {
                    return Err(de::Error::custom(ONE_KIND));
                };
                let signal = match kind.as_str() {
                    "steps" => SignalFile::Steps(map.next_value()?),
                    "sine" => SignalFile::Sine(map.next_value::<Object<_>>()?.0),
                    "prbs" => SignalFile::Prbs(map.next_value::<Object<_>>()?.0),
                    "sum" => SignalFile::Sum(map.next_value()?),
                    other => {
                        return Err(de::Error::custom(format!(
                            "unknown signal kind {other:?} (expected a number, steps, sine, \
                             prbs or sum)"
                        )))
                    }
                };
                match map.next_key::<de::IgnoredAny>()? {
                    Some(_) => Err(de::Error::custom(ONE_KIND)),
                    None => Ok(signal),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// One `[t, value]` pair of a steps signal.
struct StepFile(f64, f64);

impl<'de> Deserialize<'de> for StepFile {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = StepFile;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a [t, value] pair")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<StepFile, A::Error> {
                let Some(Number(t)) = seq.next_element()? else {
                    return Err(de::Error::invalid_length(0, &self));
                };
                let Some(Number(value)) = seq.next_element()? else {
                    return Err(de::Error::invalid_length(1, &self));
                };
                let mut len = 2;
                while seq.next_element::<de::IgnoredAny>()?.is_some() {
                    len += 1;
                }
                if len > 2 {
                    return Err(de::Error::invalid_length(len, &self));
                }
                Ok(StepFile(t, value))
            }
        }
        d.deserialize_seq(V)
    }
}

/// The body of a sine signal.
#[derive(Deserialize)]
#[serde(deny_unknown_fields, expecting = "a sine object")]
struct SineFile {
    #[serde(default, deserialize_with = "present")]
    amplitude: Option<Number>,
    #[serde(default, deserialize_with = "present")]
    frequency: Option<Number>,
    #[serde(default, deserialize_with = "present")]
    phase: Option<Number>,
    #[serde(default, deserialize_with = "present")]
    offset: Option<Number>,
}

/// The body of a PRBS signal.
#[derive(Deserialize)]
#[serde(deny_unknown_fields, expecting = "a prbs object")]
struct PrbsFile {
    #[serde(default, deserialize_with = "present")]
    amplitude: Option<Number>,
    #[serde(default, deserialize_with = "present")]
    period: Option<Number>,
    #[serde(default, deserialize_with = "present")]
    seed: Option<Integer<0>>,
    #[serde(default, deserialize_with = "present")]
    offset: Option<Number>,
}

/// One entry of `faults`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields, expecting = "a fault object")]
struct FaultFile {
    #[serde(default, deserialize_with = "present")]
    t: Option<Number>,
    #[serde(default, deserialize_with = "present")]
    parameters: Option<IndexMap<String, Number>>,
    /// Free text, not used (any JSON value).
    #[serde(default, rename = "description")]
    _description: de::IgnoredAny,
}

/// A required field: its value, or the error that it is missing (`what` says what it is).
fn required<T>(v: Option<T>, origin: &str, field: &str, what: &str) -> Result<T, SimError> {
    v.ok_or_else(|| field_error(origin, field, format!("missing ({what})")))
}

/// A required number.
fn required_number(
    v: Option<Number>,
    origin: &str,
    field: &str,
    what: &str,
) -> Result<f64, SimError> {
    required(v, origin, field, what).map(|Number(x)| x)
}

fn field_error(origin: &str, field: &str, reason: impl Into<String>) -> SimError {
    SimError::Field {
        origin: origin.to_string(),
        field: field.to_string(),
        reason: reason.into(),
    }
}

/// Checks a signal as read (steps non-empty and increasing, required fields, positive
/// period, sums non-empty) and makes it a [`Signal`]; `field` is its path.
fn signal(s: SignalFile, origin: &str, field: &str) -> Result<Signal, SimError> {
    let err = |f: &str, reason: String| field_error(origin, f, reason);
    match s {
        SignalFile::Constant(v) => Ok(Signal::Constant(v)),
        SignalFile::Steps(list) => {
            let f = join(field, "steps");
            if list.is_empty() {
                return Err(err(&f, "needs at least one [t, value] pair".into()));
            }
            let mut steps: Vec<(f64, f64)> = Vec::with_capacity(list.len());
            for (i, StepFile(t, value)) in list.into_iter().enumerate() {
                if let Some(&(prev, _)) = steps.last() {
                    if t <= prev {
                        return Err(err(
                            &format!("{f}[{i}]"),
                            format!("time {t} is not after the previous step's {prev}"),
                        ));
                    }
                }
                steps.push((t, value));
            }
            Ok(Signal::Steps(steps))
        }
        SignalFile::Sine(m) => {
            let f = join(field, "sine");
            let need = |v, key, what| required_number(v, origin, &join(&f, key), what);
            Ok(Signal::Sine {
                amplitude: need(m.amplitude, "amplitude", "the sine's amplitude")?,
                frequency: need(
                    m.frequency,
                    "frequency",
                    "the sine's angular frequency, rad/s",
                )?,
                phase: m.phase.map_or(0.0, |Number(x)| x),
                offset: m.offset.map_or(0.0, |Number(x)| x),
            })
        }
        SignalFile::Prbs(m) => {
            let f = join(field, "prbs");
            let need = |v, key, what| required_number(v, origin, &join(&f, key), what);
            let period = need(m.period, "period", "the switching interval, s")?;
            if period <= 0.0 {
                return Err(err(
                    &join(&f, "period"),
                    format!("{period} is not positive"),
                ));
            }
            Ok(Signal::Prbs(Prbs {
                amplitude: need(m.amplitude, "amplitude", "the PRBS's amplitude")?,
                period,
                seed: m.seed.map_or(1, |Integer(s)| s),
                offset: m.offset.map_or(0.0, |Number(x)| x),
            }))
        }
        SignalFile::Sum(list) => {
            let f = join(field, "sum");
            if list.is_empty() {
                return Err(err(&f, "needs at least one signal".into()));
            }
            let parts = list
                .into_iter()
                .enumerate()
                .map(|(i, s)| signal(s, origin, &format!("{f}[{i}]")))
                .collect::<Result<_, _>>()?;
            Ok(Signal::Sum(parts))
        }
    }
}

/// `prefix.key`, or `key` at the top level.
fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

/// A parameter regime: from fine step `start` on, the parameters are `p`.
struct Regime {
    start: usize,
    p: Vec<f64>,
    /// The fault that started it (index into `faults`), for error messages.
    fault: Option<usize>,
}

impl Scenario {
    /// Parses a scenario from JSON text; `origin` (usually the file name) prefixes every error,
    /// and a field's error names its path, e.g. `faults[0].t`.
    pub fn from_json(text: &str, origin: &str) -> Result<Scenario, SimError> {
        let root: Value = serde_json::from_str(text).map_err(|source| SimError::Json {
            origin: origin.to_string(),
            source,
        })?;
        // Decoded from the parsed value, not the text: a syntax error keeps its line and
        // column (above), and a field error is its path and what is wrong with it.
        let file: Object<ScenarioFile> = serde_path_to_error::deserialize(root).map_err(|e| {
            let field = match e.path().to_string() {
                root if root == "." => "(top level)".to_string(),
                path => path,
            };
            field_error(origin, &field, e.into_inner().to_string())
        })?;
        let file = file.0;
        let err = |field: &str, reason: String| field_error(origin, field, reason);
        let need = |v, key, what| required_number(v, origin, key, what);

        let model = required(
            file.model,
            origin,
            "model",
            "the model file, relative to this file",
        )?;
        let duration = need(file.duration, "duration", "the run's length in seconds")?;
        if duration <= 0.0 {
            return Err(err("duration", format!("{duration} is not positive")));
        }
        let dt = need(file.dt, "dt", "the sampling period in seconds, e.g. 0.1")?;
        if dt <= 0.0 {
            return Err(err("dt", format!("{dt} is not positive")));
        }
        if dt > duration {
            return Err(err(
                "dt",
                format!("the sampling period {dt} exceeds the duration {duration}"),
            ));
        }
        let count = |v: Integer<1>, field: &str| {
            usize::try_from(v.0).map_err(|_| err(field, format!("{} is too large", v.0)))
        };
        let substeps = match file.substeps {
            Some(v) => count(v, "substeps")?,
            None => ((dt / MAX_FINE_STEP - 1e-6).ceil() as usize).max(1),
        };
        let window = file.window.map(|v| count(v, "window")).transpose()?;
        let hold = file
            .hold
            .map(|h| {
                h.parse::<crate::discretize::Hold>()
                    .map_err(|e| err("hold", e))
            })
            .transpose()?;
        let jitter = file.jitter.map_or(0.0, |Number(x)| x);
        if jitter < 0.0 || jitter > MAX_JITTER_FRACTION * dt {
            return Err(err(
                "jitter",
                format!(
                    "{jitter} s is outside [0, {MAX_JITTER_FRACTION}·dt] = [0, {}] s \
                     (draws are clipped at ±{JITTER_CLIP_FRACTION}·dt to keep samples ordered)",
                    MAX_JITTER_FRACTION * dt
                ),
            ));
        }

        let input = match file.input {
            None => Inputs::ByName(vec![]),
            Some(InputsFile::ByPosition(list)) => Inputs::ByPosition(
                list.into_iter()
                    .enumerate()
                    .map(|(i, s)| signal(s, origin, &format!("input[{i}]")))
                    .collect::<Result<_, _>>()?,
            ),
            Some(InputsFile::ByName(named)) => Inputs::ByName(
                named
                    .into_iter()
                    .map(|(k, s)| {
                        let s = signal(s, origin, &join("input", &k))?;
                        Ok((k, s))
                    })
                    .collect::<Result<_, SimError>>()?,
            ),
        };

        let mut faults = vec![];
        for (i, Object(f)) in file.faults.unwrap_or_default().into_iter().enumerate() {
            let fi = format!("faults[{i}]");
            let t = required_number(f.t, origin, &join(&fi, "t"), "the fault's onset time, s")?;
            if t < 0.0 {
                return Err(err(&join(&fi, "t"), format!("{t} is negative")));
            }
            let fp = join(&fi, "parameters");
            let params = required(
                f.parameters,
                origin,
                &fp,
                "the parameters' values from t on",
            )?;
            if params.is_empty() {
                return Err(err(&fp, "names no parameter".into()));
            }
            let parameters = params.into_iter().map(|(k, Number(v))| (k, v)).collect();
            faults.push(Fault { t, parameters });
        }

        Ok(Scenario {
            origin: origin.to_string(),
            name: file.name,
            description: file.description,
            model,
            truth_model: file.truth_model,
            duration,
            dt,
            substeps,
            window,
            hold,
            input,
            faults,
            jitter,
        })
    }

    /// The model file's path: [`Scenario::model`] resolved against the scenario file's directory.
    pub fn model_path(&self, scenario_file: &Path) -> PathBuf {
        let model = Path::new(&self.model);
        match scenario_file.parent() {
            Some(dir) if model.is_relative() => dir.join(model),
            _ => model.to_path_buf(),
        }
    }

    /// The truth model file's path ([`Scenario::truth_model`] resolved like
    /// [`Scenario::model_path`]); `None` when the data come from `model` itself.
    pub fn truth_model_path(&self, scenario_file: &Path) -> Option<PathBuf> {
        let truth = Path::new(self.truth_model.as_ref()?);
        Some(match scenario_file.parent() {
            Some(dir) if truth.is_relative() => dir.join(truth),
            _ => truth.to_path_buf(),
        })
    }

    /// Checks that `truth` can stand for `model` in this scenario: the same inputs, outputs and
    /// parameters in the same order (its states and constants may differ), and the scenario
    /// fits it ([`Scenario::validate`]).
    pub fn check_truth_model(&self, model: &Model, truth: &Model) -> Result<(), SimError> {
        let same = |what: &str, a: &[String], b: &[String]| {
            if a == b {
                Ok(())
            } else {
                Err(field_error(
                    &self.origin,
                    "truth_model",
                    format!(
                        "the truth model {:?} has the {what} {}, the model {:?} has {}",
                        truth.name,
                        list_or_none(b),
                        model.name,
                        list_or_none(a)
                    ),
                ))
            }
        };
        same("inputs", &model.inputs, &truth.inputs)?;
        same("outputs", &model.outputs, &truth.outputs)?;
        let names = |m: &Model| -> Vec<String> {
            m.parameter_names().iter().map(|n| n.to_string()).collect()
        };
        same("parameters", &names(model), &names(truth))?;
        self.validate(truth)
    }

    /// The fine integration step, seconds.
    pub fn fine_dt(&self) -> f64 {
        self.dt / self.substeps as f64
    }

    /// The number of samples, k = 0 ..= ⌊duration / dt⌋.
    pub fn sample_count(&self) -> usize {
        (self.duration / self.dt + 1e-6).floor() as usize + 1
    }

    /// The nominal time of sample `k`, `k · dt` (without jitter).
    pub fn sample_time(&self, k: usize) -> f64 {
        k as f64 * self.dt
    }

    fn err(&self, field: &str, reason: impl Into<String>) -> SimError {
        SimError::Field {
            origin: self.origin.clone(),
            field: field.to_string(),
            reason: reason.into(),
        }
    }

    /// The input signals in the model's input order.
    pub fn input_signals<'s>(&'s self, model: &Model) -> Result<Vec<&'s Signal>, SimError> {
        match &self.input {
            Inputs::ByPosition(list) => {
                if list.len() != model.m() {
                    return Err(self.err(
                        "input",
                        format!(
                            "{} signal(s) given, the model {:?} has {} input(s) ({})",
                            list.len(),
                            model.name,
                            model.m(),
                            model.inputs.join(", ")
                        ),
                    ));
                }
                Ok(list.iter().collect())
            }
            Inputs::ByName(named) => {
                if let Some((name, _)) = named.iter().find(|(n, _)| !model.inputs.contains(n)) {
                    return Err(self.err(
                        &join("input", name),
                        format!(
                            "the model {:?} has no input {name:?} (its inputs: {}); give one \
                             signal per input, keyed by the input's name",
                            model.name,
                            list_or_none(&model.inputs)
                        ),
                    ));
                }
                model
                    .inputs
                    .iter()
                    .map(|want| {
                        named
                            .iter()
                            .find(|(n, _)| n == want)
                            .map(|(_, s)| s)
                            .ok_or_else(|| {
                                self.err(
                                    &join("input", want),
                                    format!("missing: the model {:?} needs a signal for its input {want:?}", model.name),
                                )
                            })
                    })
                    .collect()
            }
        }
    }

    /// Checks the scenario against `model`: one signal per input, faults name its parameters,
    /// and the model's matrices are finite at every scheduled parameter point.
    pub fn validate(&self, model: &Model) -> Result<(), SimError> {
        self.input_signals(model)?;
        let regimes = self.regimes(model)?;
        for r in &regimes {
            self.system(model, r)?;
        }
        Ok(())
    }

    /// The parameter schedule on the fine grid: nominal from step 0, then each fault from
    /// step round(t / fine_dt) on (faults at the same step apply in file order).
    fn regimes(&self, model: &Model) -> Result<Vec<Regime>, SimError> {
        let names = model.parameter_names();
        let h = self.fine_dt();
        let mut order: Vec<(usize, usize)> = self
            .faults
            .iter()
            .enumerate()
            .map(|(i, f)| ((f.t / h).round() as usize, i))
            .collect();
        order.sort_unstable(); // by step, then file order (the pairs are distinct)
        let mut regimes = vec![Regime {
            start: 0,
            p: model.nominal(),
            fault: None,
        }];
        for (start, i) in order {
            let mut p = regimes.last().expect("non-empty").p.clone();
            for (name, value) in &self.faults[i].parameters {
                let j = names.iter().position(|n| n == name).ok_or_else(|| {
                    self.err(
                        &format!("faults[{i}].parameters.{name}"),
                        format!(
                            "the model {:?} has no parameter {name:?} (its parameters: {})",
                            model.name,
                            names.join(", ")
                        ),
                    )
                })?;
                p[j] = *value;
            }
            let last = regimes.last_mut().expect("non-empty");
            if last.start == start {
                last.p = p;
                last.fault = Some(i);
            } else {
                regimes.push(Regime {
                    start,
                    p,
                    fault: Some(i),
                });
            }
        }
        Ok(regimes)
    }

    /// The model's matrices at a regime, checked finite.
    fn system(&self, model: &Model, regime: &Regime) -> Result<SystemMatrices, SimError> {
        let sys = model.matrices(&regime.p);
        let bad = sys
            .named()
            .into_iter()
            .find(|(_, m)| m.iter().any(|v| !v.is_finite()));
        match bad {
            None => Ok(sys),
            Some((matrix, _)) => {
                let field = match regime.fault {
                    Some(i) => format!("faults[{i}].parameters"),
                    None => "model".to_string(),
                };
                Err(self.err(
                    &field,
                    format!(
                        "the model's matrix {matrix} is not finite at {}",
                        describe_point(model, &regime.p)
                    ),
                ))
            }
        }
    }

    /// Sample times: k·dt, plus clipped Gaussian jitter for k ≥ 1 when `jitter` > 0.
    fn sample_times(&self, rng: &mut Xoshiro256PlusPlus) -> Vec<f64> {
        let clip = JITTER_CLIP_FRACTION * self.dt;
        (0..self.sample_count())
            .map(|k| {
                let t = self.sample_time(k);
                if k == 0 || self.jitter == 0.0 {
                    t
                } else {
                    let e: f64 = StandardNormal.sample(rng);
                    t + (self.jitter * e).clamp(-clip, clip)
                }
            })
            .collect()
    }
}

fn list_or_none(names: &[String]) -> String {
    if names.is_empty() {
        "none".into()
    } else {
        names.join(", ")
    }
}

fn describe_point(model: &Model, p: &[f64]) -> String {
    model
        .parameter_names()
        .iter()
        .zip(p)
        .map(|(n, v)| format!("{n}={v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// A symmetric square root L (L Lᵀ = M) of a positive semi-definite matrix, from its
/// eigen-decomposition with negative eigenvalues (round-off) clipped to zero.
fn psd_sqrt(m: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = SymmetricEigen::new((m + m.transpose()) * 0.5);
    let mut l = eig.eigenvectors;
    for (j, &lambda) in eig.eigenvalues.iter().enumerate() {
        l.column_mut(j).scale_mut(lambda.max(0.0).sqrt());
    }
    l
}

/// Everything the fine loop needs for one parameter regime.
struct Stage {
    start: usize,
    p: Vec<f64>,
    sys: SystemMatrices,
    /// Φ, Γ over one fine step (Qd is kept only as its square root).
    step: Discrete,
    /// √Qd of one fine step.
    lq: DMatrix<f64>,
    /// √R.
    lr: DMatrix<f64>,
}

/// Preallocated work vectors of the fine loop.
struct Work {
    x: DVector<f64>,
    next: DVector<f64>,
    z: DVector<f64>,
    u: DVector<f64>,
}

impl Work {
    /// x ← Φ x + Γ u + L z with z ~ N(0, I): one exact step of the discretised SDE.
    fn advance(
        &mut self,
        phi: &DMatrix<f64>,
        gamma: &DMatrix<f64>,
        l: &DMatrix<f64>,
        rng: &mut Xoshiro256PlusPlus,
    ) {
        for z in self.z.iter_mut() {
            *z = StandardNormal.sample(rng);
        }
        self.next.gemv(1.0, phi, &self.x, 0.0);
        if gamma.ncols() > 0 {
            self.next.gemv(1.0, gamma, &self.u, 1.0);
        }
        self.next.gemv(1.0, l, &self.z, 1.0);
        std::mem::swap(&mut self.x, &mut self.next);
    }

    /// Advances over a partial fine step of length `tau`, discretised exactly for it.
    fn advance_partial(&mut self, sys: &SystemMatrices, tau: f64, rng: &mut Xoshiro256PlusPlus) {
        if tau > 0.0 {
            let d = discretize(sys, tau);
            self.advance(&d.phi, &d.gamma, &psd_sqrt(&d.qd), rng);
        }
    }
}

/// Simulates `scenario` for `model` with random seed `seed` (SPEC §2).
///
/// Returns t, u (the input at t_k), y, and the truth: x (states at t_k) and p (the parameters in
/// force at t_k). x(0) = the model's x0 exactly; sample 0 is at t = 0. The same seed gives the
/// same data bit for bit.
pub fn simulate(model: &Model, scenario: &Scenario, seed: u64) -> Result<DataSet, SimError> {
    let signals = scenario.input_signals(model)?;
    let (n, m, r, np) = (model.n(), model.m(), model.r(), model.n_params());
    let h = scenario.fine_dt();

    // Discretise each regime's fine step once; identical parameter points share the work.
    let mut stages: Vec<Stage> = vec![];
    for regime in scenario.regimes(model)? {
        let sys = scenario.system(model, &regime)?;
        let (step, lq, lr) = match stages.iter().find(|s| s.p == regime.p) {
            Some(s) => (s.step.clone(), s.lq.clone(), s.lr.clone()),
            None => {
                let d = discretize(&sys, h);
                let lq = psd_sqrt(&d.qd);
                (d, lq, psd_sqrt(&sys.r))
            }
        };
        stages.push(Stage {
            start: regime.start,
            p: regime.p,
            sys,
            step,
            lq,
            lr,
        });
    }

    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let times = scenario.sample_times(&mut rng);
    let count = times.len();
    // Each sample's fine step and its offset into it (0 on the grid).
    let located: Vec<(usize, f64)> = times
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            if scenario.jitter == 0.0 {
                (k * scenario.substeps, 0.0)
            } else {
                let i = (t / h).floor().max(0.0) as usize;
                (i, (t - i as f64 * h).clamp(0.0, h))
            }
        })
        .collect();
    let last_step = located.last().map_or(0, |&(i, _)| i);

    let mut data = DataSet {
        t: Vec::with_capacity(count),
        u: Vec::with_capacity(count * m),
        y: Vec::with_capacity(count * r),
        x: Some(Vec::with_capacity(count * n)),
        p: Some(Vec::with_capacity(count * np)),
    };
    let mut w = Work {
        x: model.x0.clone(),
        next: DVector::zeros(n),
        z: DVector::zeros(n),
        u: DVector::zeros(m),
    };
    let mut uk = DVector::zeros(m);
    let mut y = DVector::zeros(r);
    let mut v = DVector::zeros(r);
    let mut k = 0;
    let mut s = 0;
    for i in 0..=last_step {
        while s + 1 < stages.len() && stages[s + 1].start <= i {
            s += 1;
        }
        let st = &stages[s];
        let t_i = i as f64 * h;
        for (uj, sig) in w.u.iter_mut().zip(&signals) {
            *uj = sig.value(t_i);
        }
        // Samples inside this fine step: split it at each of them.
        let mut elapsed = 0.0;
        while k < count && located[k].0 == i {
            let tau = located[k].1;
            if tau > elapsed {
                w.advance_partial(&st.sys, tau - elapsed, &mut rng);
                elapsed = tau;
            }
            let t = times[k];
            if w.x.iter().any(|x| !x.is_finite()) {
                return Err(SimError::NonFinite {
                    origin: scenario.origin.clone(),
                    t,
                    parameters: describe_point(model, &st.p),
                });
            }
            for (uj, sig) in uk.iter_mut().zip(&signals) {
                *uj = sig.value(t);
            }
            for vj in v.iter_mut() {
                *vj = StandardNormal.sample(&mut rng);
            }
            y.gemv(1.0, &st.sys.c, &w.x, 0.0);
            if m > 0 {
                y.gemv(1.0, &st.sys.d, &uk, 1.0);
            }
            y.gemv(1.0, &st.lr, &v, 1.0);
            data.t.push(t);
            data.u.extend(uk.iter());
            data.y.extend(y.iter());
            data.x.as_mut().expect("allocated").extend(w.x.iter());
            data.p.as_mut().expect("allocated").extend(&st.p);
            k += 1;
        }
        if i == last_step {
            break;
        }
        if elapsed == 0.0 {
            w.advance(&st.step.phi, &st.step.gamma, &st.lq, &mut rng);
        } else {
            w.advance_partial(&st.sys, h - elapsed, &mut rng);
        }
    }
    debug_assert_eq!(k, count);
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testdata::robot;

    const CASE_A: &str = include_str!("../../../config/scenarios/case-a.json");
    const CASE_B: &str = include_str!("../../../config/scenarios/case-b.json");
    const SIGMA_FAULT: &str = include_str!("../../../config/scenarios/sigma-fault.json");
    const THETA_FAULT: &str = include_str!("../../../config/scenarios/theta-fault.json");

    /// A scalar model dx = (−λx + b u) dt + g dW, y = x + v, v ~ N(0, rv).
    fn scalar_model(lambda: f64, b: f64, g: f64, rv: f64) -> Model {
        let text = format!(
            r#"{{"name": "scalar", "states": ["x"], "inputs": ["u"], "outputs": ["y"],
                "parameters": {{"lambda": {{"nominal": {lambda}, "initial": {lambda}, "positive": true}}}},
                "A": [["-lambda"]], "B": [[{b}]], "G": [[{g}]], "C": [[1]], "D": [[0]],
                "R": [[{rv:e}]], "x0": [0], "P0": [[1]]}}"#
        );
        Model::from_json(&text, "scalar.json").unwrap()
    }

    fn scenario(text: &str) -> Scenario {
        Scenario::from_json(text, "test.json").unwrap()
    }

    fn field_error(text: &str) -> (String, String) {
        match Scenario::from_json(text, "bad.json") {
            Err(SimError::Field { origin, field, .. }) => (origin, field),
            other => panic!("expected a field error, got {other:?}"),
        }
    }

    #[test]
    fn a_truth_model_must_share_inputs_outputs_and_parameters() {
        let text = CASE_A.replace(
            r#""model": "../models/robot-joint.json","#,
            r#""model": "../models/robot-joint.json", "truth_model": "truth/stiff.json","#,
        );
        let sc = Scenario::from_json(&text, "dir/case.json").unwrap();
        assert_eq!(
            sc.truth_model_path(Path::new("dir/case.json")),
            Some(PathBuf::from("dir/truth/stiff.json"))
        );
        assert_eq!(scenario(CASE_A).truth_model_path(Path::new("x.json")), None);
        let model = robot();
        // Other constants (and states) are what a truth model is for.
        let mut stiff = robot();
        stiff.name = "stiff".into();
        assert!(sc.check_truth_model(&model, &stiff).is_ok());
        let mut other = robot();
        other.outputs[1] = "speed".into();
        match sc.check_truth_model(&model, &other) {
            Err(SimError::Field { field, reason, .. }) => {
                assert_eq!(field, "truth_model");
                assert!(reason.contains("outputs encoder, speed"), "{reason}");
            }
            e => panic!("{e:?}"),
        }
        let mut renamed = robot();
        renamed.parameters[0].name = "gain".into();
        assert!(matches!(
            sc.check_truth_model(&model, &renamed),
            Err(SimError::Field { field, .. }) if field == "truth_model"
        ));
    }

    #[test]
    fn steps_signal() {
        let s = Signal::Steps(vec![(0.0, 0.1), (5.0, -0.5), (20.0, 0.2)]);
        assert_eq!(s.value(-1.0), 0.1);
        assert_eq!(s.value(0.0), 0.1);
        assert_eq!(s.value(4.999), 0.1);
        assert_eq!(s.value(5.0), -0.5);
        assert_eq!(s.value(50.0 * 0.1), -0.5);
        assert_eq!(s.value(5000.0 * 0.001), -0.5);
        assert_eq!(s.value(19.99), -0.5);
        assert_eq!(s.value(20.0), 0.2);
        assert_eq!(s.value(1e6), 0.2);
        // Before the first step time: the first value.
        let late = Signal::Steps(vec![(2.0, 3.0), (4.0, 1.0)]);
        assert_eq!(late.value(0.0), 3.0);
        assert_eq!(late.value(3.0), 3.0);
        assert_eq!(late.value(4.0), 1.0);
    }

    #[test]
    fn sine_signal() {
        let s = Signal::Sine {
            amplitude: 0.5,
            frequency: 0.8,
            phase: 0.3,
            offset: 0.1,
        };
        for t in [0.0, 0.1, 1.7, 31.4] {
            assert_eq!(s.value(t), 0.1 + 0.5 * (0.8 * t + 0.3).sin());
        }
        let parsed = scenario(CASE_B).input;
        let Inputs::ByName(named) = parsed else {
            panic!("case b's input is keyed by name")
        };
        assert_eq!(
            named[0].1,
            Signal::Sine {
                amplitude: 0.5,
                frequency: 0.8,
                phase: 0.0,
                offset: 0.0
            }
        );
    }

    #[test]
    fn prbs_signal_is_binary_deterministic_and_balanced() {
        let p = Prbs {
            amplitude: 0.3,
            period: 0.5,
            seed: 7,
            offset: 0.1,
        };
        let s = Signal::Prbs(p.clone());
        let mut highs = 0;
        let n = 4000;
        for j in 0..n {
            let t = j as f64 * 0.5;
            let v = s.value(t);
            assert!(v == 0.1 + 0.3 || v == 0.1 - 0.3, "value {v}");
            // Constant over the switching interval.
            assert_eq!(s.value(t + 0.25), v);
            assert_eq!(s.value(t + 0.4999), v);
            highs += usize::from(v > 0.1);
        }
        let frac = highs as f64 / n as f64;
        assert!((frac - 0.5).abs() < 0.03, "fraction high {frac}");
        // It switches, and a run of the same bit is short.
        let bits: Vec<bool> = (0..200).map(|j| p.bit(j)).collect();
        assert!(bits.windows(2).filter(|w| w[0] != w[1]).count() > 60);
        // Deterministic: the same seed gives the same sequence, another seed another one.
        let again = Prbs { ..p.clone() };
        assert!((0..500).all(|j| again.bit(j) == p.bit(j)));
        let other = Prbs {
            seed: 8,
            ..p.clone()
        };
        assert!((0..500).any(|j| other.bit(j) != p.bit(j)));
    }

    #[test]
    fn prbs_jump_ahead_equals_lfsr_stepping() {
        let p = Prbs {
            amplitude: 1.0,
            period: 1.0,
            seed: 42,
            offset: 0.0,
        };
        // The Galois LFSR: s ← x·s mod P, output the top bit.
        let mut s = p.initial_state();
        for j in 0..3000 {
            assert_eq!(p.bit(j), (s >> 30) & 1 == 1, "bit {j}");
            s = gf2_mulmod(s, 2);
        }
        // The sequence's period is 2³¹ − 1 (P is primitive): x^(2³¹−1) = 1.
        assert_eq!(gf2_xpow((1 << 31) - 1), 1);
        assert_ne!(gf2_xpow(((1 << 31) - 1) / 7), 1);
    }

    #[test]
    fn sum_signal() {
        let text = r#"{"model": "m.json", "duration": 10, "dt": 0.1,
            "input": {"u": {"sum": [0.25, {"steps": [[0, 1], [2, -1]]},
                                    {"sine": {"amplitude": 2, "frequency": 1, "phase": 0.5, "offset": 1}}]}}}"#;
        let sc = scenario(text);
        let model = scalar_model(1.0, 1.0, 0.0, 1e-6);
        let sig = sc.input_signals(&model).unwrap()[0];
        for t in [0.0f64, 1.0, 2.0, 3.3] {
            let steps = if t < 2.0 { 1.0 } else { -1.0 };
            let want = 0.25 + steps + 1.0 + 2.0 * (t + 0.5).sin();
            assert!((sig.value(t) - want).abs() < 1e-15, "t {t}");
        }
        // A list gives the signals by position.
        let list = scenario(
            r#"{"model": "m.json", "duration": 1, "dt": 0.1, "input": [{"prbs": {"amplitude": 1, "period": 0.2}}]}"#,
        );
        assert!(matches!(
            list.input_signals(&model).unwrap()[0],
            Signal::Prbs(Prbs { seed: 1, .. })
        ));
    }

    #[test]
    fn case_files_parse_as_specified() {
        let a = scenario(CASE_A);
        assert_eq!(a.model, "../models/robot-joint.json");
        assert_eq!(
            (a.duration, a.dt, a.substeps, a.window),
            (31.4, 0.1, 100, Some(30))
        );
        assert_eq!(a.sample_count(), 315);
        assert_eq!(a.fine_dt(), 0.001);
        assert_eq!(
            a.faults,
            vec![Fault {
                t: 10.0,
                parameters: vec![("theta".into(), 1.5), ("sigma".into(), 10.0)]
            }]
        );
        let sig = a.input_signals(&robot()).unwrap()[0];
        assert_eq!(
            (
                sig.value(4.9),
                sig.value(5.0),
                sig.value(19.9),
                sig.value(20.0)
            ),
            (0.1, -0.5, -0.5, 0.2)
        );
        a.validate(&robot()).unwrap();
        let b = scenario(CASE_B);
        assert_eq!((b.window, b.sample_count()), (Some(10), 315));
        assert_eq!(
            b.faults[0].parameters,
            vec![("theta".into(), 0.5), ("sigma".into(), 1.5)]
        );
        b.validate(&robot()).unwrap();
        let s = scenario(SIGMA_FAULT);
        assert_eq!(
            s.faults,
            vec![Fault {
                t: 12.0,
                parameters: vec![("sigma".into(), 5.0)]
            }]
        );
        assert_eq!(s.input, a.input);
        s.validate(&robot()).unwrap();
        let th = scenario(THETA_FAULT);
        assert_eq!(
            th.faults,
            vec![Fault {
                t: 12.0,
                parameters: vec![("theta".into(), 0.8)]
            }]
        );
        assert_eq!((&th.input, th.sample_count()), (&a.input, a.sample_count()));
        th.validate(&robot()).unwrap();
        // Default substeps: the fine step is at most 1 ms.
        let d = scenario(r#"{"model": "m", "duration": 1, "dt": 0.25}"#);
        assert_eq!(d.substeps, 250);
        assert_eq!(
            a.model_path(Path::new("config/scenarios/case-a.json")),
            Path::new("config/scenarios/../models/robot-joint.json")
        );
    }

    #[test]
    fn parse_errors_name_the_field() {
        let (origin, field) = field_error(r#"{"model": "m.json", "dt": 0.1}"#);
        assert_eq!((origin.as_str(), field.as_str()), ("bad.json", "duration"));
        let err = Scenario::from_json(r#"{"model": "m.json", "dt": 0.1}"#, "bad.json").unwrap_err();
        assert!(
            err.to_string()
                .starts_with("bad.json: field duration: missing"),
            "{err}"
        );

        let (_, field) = field_error(r#"{"model": "m", "duration": 1, "dt": 0.1, "durration": 2}"#);
        assert_eq!(field, "durration");
        let (_, field) = field_error(
            r#"{"model": "m", "duration": 1, "dt": 0.1, "input": {"u": {"sine": {"amplitude": 1}}}}"#,
        );
        assert_eq!(field, "input.u.sine.frequency");
        let (_, field) = field_error(
            r#"{"model": "m", "duration": 1, "dt": 0.1, "input": {"u": {"steps": [[0, 1], [0, 2]]}}}"#,
        );
        assert_eq!(field, "input.u.steps[1]");
        let (_, field) =
            field_error(r#"{"model": "m", "duration": 1, "dt": 0.1, "input": {"u": {"ramp": 1}}}"#);
        assert_eq!(field, "input.u");
        let (_, field) = field_error(
            r#"{"model": "m", "duration": 1, "dt": 0.1, "faults": [{"t": -1, "parameters": {"a": 1}}]}"#,
        );
        assert_eq!(field, "faults[0].t");
        let (_, field) = field_error(r#"{"model": "m", "duration": 1, "dt": 0.1, "jitter": 0.05}"#);
        assert_eq!(field, "jitter");
        assert!(matches!(
            Scenario::from_json("{", "bad.json"),
            Err(SimError::Json { .. })
        ));
    }

    #[test]
    fn every_rule_has_its_message_and_path() {
        // (the fields after model, duration and dt; the error's field; its reason).
        let cases = [
            (r#""durration": 2"#, "durration", "unknown field `durration`, expected one of `name`, `description`, `model`, `truth_model`, `duration`, `dt`, `substeps`, `window`, `hold`, `input`, `faults`, `jitter`"),
            (r#""name": 3"#, "name", "invalid type: integer `3`, expected a string"),
            (r#""duration": "1""#, "duration", "invalid type: string \"1\", expected a number"),
            (r#""duration": 0"#, "duration", "0 is not positive"),
            (r#""dt": -0.1"#, "dt", "-0.1 is not positive"),
            (r#""dt": 2"#, "dt", "the sampling period 2 exceeds the duration 1"),
            (r#""substeps": 0"#, "substeps", "invalid value: integer `0`, expected a positive integer"),
            (r#""substeps": 1.5"#, "substeps", "invalid type: floating point `1.5`, expected a positive integer"),
            (r#""window": -3"#, "window", "invalid value: integer `-3`, expected a positive integer"),
            (r#""window": null"#, "window", "invalid type: null, expected a positive integer"),
            (r#""hold": "cubic""#, "hold", "unknown input hold \"cubic\" (expected zoh or foh)"),
            (r#""jitter": -0.01"#, "jitter", "-0.01 s is outside [0, 0.2·dt]"),
            (r#""input": 3"#, "input", "invalid type: integer `3`, expected an object keyed by input name or a list of signals"),
            (r#""input": ["x"]"#, "input[0]", "invalid type: string \"x\", expected a signal (a number, or an object with one of steps, sine, prbs, sum)"),
            (r#""input": {"u": {}}"#, "input.u", "a signal object has exactly one key: steps, sine, prbs or sum"),
            (r#""input": {"u": {"steps": [[0, 1]], "sine": 1}}"#, "input.u", "a signal object has exactly one key"),
            (r#""input": {"u": {"ramp": 1}}"#, "input.u", "unknown signal kind \"ramp\" (expected a number, steps, sine, prbs or sum)"),
            (r#""input": {"u": {"steps": []}}"#, "input.u.steps", "needs at least one [t, value] pair"),
            (r#""input": {"u": {"steps": [[0]]}}"#, "input.u.steps[0]", "invalid length 1, expected a [t, value] pair"),
            (r#""input": {"u": {"steps": [[0, 1, 2]]}}"#, "input.u.steps[0]", "invalid length 3, expected a [t, value] pair"),
            (r#""input": {"u": {"steps": [[0, "a"]]}}"#, "input.u.steps[0][1]", "invalid type: string \"a\", expected a number"),
            (r#""input": {"u": {"steps": [[1, 0], [0.5, 1]]}}"#, "input.u.steps[1]", "time 0.5 is not after the previous step's 1"),
            (r#""input": {"u": {"sine": [1, 2]}}"#, "input.u.sine", "invalid type: sequence, expected a sine object"),
            (r#""input": {"u": {"sine": {"frequency": 1}}}"#, "input.u.sine.amplitude", "missing (the sine's amplitude)"),
            (r#""input": {"u": {"sine": {"amplitude": 1, "frequency": 1, "phaze": 0}}}"#, "input.u.sine.phaze", "unknown field `phaze`, expected one of `amplitude`, `frequency`, `phase`, `offset`"),
            (r#""input": {"u": {"prbs": {"amplitude": 1}}}"#, "input.u.prbs.period", "missing (the switching interval, s)"),
            (r#""input": {"u": {"prbs": {"amplitude": 1, "period": -1}}}"#, "input.u.prbs.period", "-1 is not positive"),
            (r#""input": {"u": {"prbs": {"amplitude": 1, "period": 1, "seed": -1}}}"#, "input.u.prbs.seed", "invalid value: integer `-1`, expected a non-negative integer"),
            (r#""input": {"u": {"prbs": {"period": 1}}}"#, "input.u.prbs.amplitude", "missing (the PRBS's amplitude)"),
            (r#""input": {"u": {"sum": []}}"#, "input.u.sum", "needs at least one signal"),
            (r#""input": {"u": {"sum": [1, {"ramp": 2}]}}"#, "input.u.sum[1]", "unknown signal kind \"ramp\""),
            (r#""faults": {}"#, "faults", "invalid type: map, expected a sequence"),
            (r#""faults": [[1, {"a": 1}]]"#, "faults[0]", "invalid type: sequence, expected a fault object"),
            (r#""faults": [{"t": "x", "parameters": {"a": 1}}]"#, "faults[0].t", "invalid type: string \"x\", expected a number"),
            (r#""faults": [{"parameters": {"a": 1}}]"#, "faults[0].t", "missing (the fault's onset time, s)"),
            (r#""faults": [{"t": -1, "parameters": {"a": 1}}]"#, "faults[0].t", "-1 is negative"),
            (r#""faults": [{"t": 1}]"#, "faults[0].parameters", "missing (the parameters' values from t on)"),
            (r#""faults": [{"t": 1, "parameters": {}}]"#, "faults[0].parameters", "names no parameter"),
            (r#""faults": [{"t": 1, "parameters": {"a": true}}]"#, "faults[0].parameters.a", "invalid type: boolean `true`, expected a number"),
            (r#""faults": [{"t": 1, "parameters": {"a": 1}, "when": 2}]"#, "faults[0].when", "unknown field `when`, expected one of `t`, `parameters`, `description`"),
        ];
        for (extra, want_field, want_reason) in cases {
            let text = format!(r#"{{"model": "m", "duration": 1, "dt": 0.1, {extra}}}"#);
            match Scenario::from_json(&text, "bad.json") {
                Err(SimError::Field { field, reason, .. }) => {
                    assert_eq!(field, want_field, "{text}");
                    assert!(reason.starts_with(want_reason), "{text}: {reason}");
                }
                other => panic!("{text}: expected a field error, got {other:?}"),
            }
        }
        // The whole message: the file, the field's path, what is wrong.
        let err = Scenario::from_json(
            r#"{"model": "m", "duration": 1, "dt": 0.1, "faults": [{"t": "x", "parameters": {"a": 1}}]}"#,
            "bad.json",
        )
        .unwrap_err();
        assert_eq!(
            err.to_string(),
            "bad.json: field faults[0].t: invalid type: string \"x\", expected a number"
        );
        for top in ["[1]", "3", "null"] {
            let (_, field) = field_error(top);
            assert_eq!(field, "(top level)", "{top}");
        }
        let (_, field) = field_error(r#"{"duration": 1, "dt": 0.1}"#);
        assert_eq!(field, "model");
        let (_, field) = field_error(r#"{"model": "m", "duration": 1}"#);
        assert_eq!(field, "dt");
        // A fault's description is free text of any kind; JSON cannot hold a non-finite number.
        scenario(
            r#"{"model": "m", "duration": 1, "dt": 0.1, "faults": [{"t": 1, "parameters": {"a": 1}, "description": {"why": 2}}]}"#,
        );
        assert!(matches!(
            Scenario::from_json(
                r#"{"model": "m", "duration": 1e999, "dt": 0.1}"#,
                "bad.json"
            ),
            Err(SimError::Json { .. })
        ));
    }

    #[test]
    fn validation_errors_name_the_field() {
        let model = robot();
        let unknown_input = scenario(
            r#"{"model": "m", "duration": 1, "dt": 0.1, "input": {"i_c": 0, "torque": 1}}"#,
        );
        let err = unknown_input.validate(&model).unwrap_err();
        assert!(
            matches!(&err, SimError::Field { field, .. } if field == "input.torque"),
            "{err}"
        );
        assert!(err.to_string().contains("has no input \"torque\""), "{err}");

        let missing_input = scenario(r#"{"model": "m", "duration": 1, "dt": 0.1}"#);
        let err = missing_input.validate(&model).unwrap_err();
        assert!(
            matches!(&err, SimError::Field { field, .. } if field == "input.i_c"),
            "{err}"
        );

        let wrong_count = scenario(r#"{"model": "m", "duration": 1, "dt": 0.1, "input": [0, 1]}"#);
        assert!(wrong_count.validate(&model).is_err());

        let unknown_param = scenario(
            r#"{"model": "m", "duration": 1, "dt": 0.1, "input": {"i_c": 0},
                "faults": [{"t": 0.5, "parameters": {"theta": 2}}, {"t": 0.7, "parameters": {"gain": 2}}]}"#,
        );
        let err = unknown_param.validate(&model).unwrap_err();
        assert!(
            matches!(&err, SimError::Field { field, .. } if field == "faults[1].parameters.gain"),
            "{err}"
        );
        assert!(err.to_string().contains("theta, sigma"), "{err}");
        assert!(simulate(&model, &unknown_param, 1).is_err());
    }

    #[test]
    fn same_seed_same_data_other_seed_other_data() {
        let model = robot();
        let sc = scenario(CASE_B);
        let one = simulate(&model, &sc, 7).unwrap();
        let two = simulate(&model, &sc, 7).unwrap();
        assert_eq!(one, two);
        let bits = |d: &DataSet| d.y.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&one), bits(&two));
        let other = simulate(&model, &sc, 8).unwrap();
        assert_eq!(one.t, other.t);
        assert_eq!(one.u, other.u);
        assert_ne!(one.y, other.y);
        assert_ne!(one.x, other.x);
    }

    #[test]
    fn noiseless_first_order_step_response_is_exact() {
        // dx = (−x + u) dt, u = 1 from t = 0: x(t) = 1 − e^{−t}.
        let model = scalar_model(1.0, 1.0, 0.0, 1e-30);
        let sc = scenario(
            r#"{"model": "m", "duration": 10, "dt": 0.1, "input": {"u": {"steps": [[0, 1]]}}}"#,
        );
        let d = simulate(&model, &sc, 3).unwrap();
        assert_eq!(d.len(), 101);
        let x = d.x.as_ref().unwrap();
        for (k, (&t, &xk)) in d.t.iter().zip(x).enumerate() {
            assert_eq!(t, k as f64 * 0.1);
            let want = 1.0 - (-t).exp();
            assert!((xk - want).abs() < 1e-9, "t {t}: {xk} vs {want}");
            assert!((d.y[k] - xk).abs() < 1e-12);
            assert_eq!(d.u[k], 1.0);
        }
    }

    #[test]
    fn jittered_samples_are_irregular_and_exact() {
        let model = scalar_model(1.0, 1.0, 0.0, 1e-30);
        let sc = scenario(
            r#"{"model": "m", "duration": 10, "dt": 0.1, "jitter": 0.01, "input": {"u": 1}}"#,
        );
        let d = simulate(&model, &sc, 11).unwrap();
        assert_eq!(d.len(), 101);
        assert_eq!(d.t[0], 0.0);
        assert!(d.t.windows(2).all(|w| w[1] > w[0]));
        let offsets: Vec<f64> =
            d.t.iter()
                .enumerate()
                .map(|(k, t)| t - k as f64 * 0.1)
                .collect();
        let rms = (offsets.iter().map(|e| e * e).sum::<f64>() / 100.0).sqrt();
        assert!((0.007..0.013).contains(&rms), "jitter rms {rms}");
        assert!(offsets.iter().all(|e| e.abs() <= 0.04 + 1e-12));
        let x = d.x.as_ref().unwrap();
        for (&t, &xk) in d.t.iter().zip(x) {
            let want = 1.0 - (-t).exp();
            assert!((xk - want).abs() < 1e-9, "t {t}: {xk} vs {want}");
        }
        assert_eq!(d, simulate(&model, &sc, 11).unwrap());
    }

    #[test]
    fn ornstein_uhlenbeck_stationary_variance() {
        // dx = −λx dt + g dW: stationary variance g²/(2λ), lag-dt correlation e^{−λ dt}.
        let (lambda, g) = (5.0, 1.0);
        let model = scalar_model(lambda, 0.0, g, 1e-30);
        let sc = scenario(
            r#"{"model": "m", "duration": 4000, "dt": 0.1, "substeps": 10, "input": {"u": 0}}"#,
        );
        let d = simulate(&model, &sc, 2024).unwrap();
        let x = &d.x.as_ref().unwrap()[100..]; // drop the first 10 s
        let len = x.len() as f64;
        let mean = x.iter().sum::<f64>() / len;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (len - 1.0);
        let want = g * g / (2.0 * lambda);
        assert!((var / want - 1.0).abs() < 0.04, "variance {var} vs {want}");
        assert!(mean.abs() < 0.02, "mean {mean}");
        let lag1 = x
            .windows(2)
            .map(|w| (w[0] - mean) * (w[1] - mean))
            .sum::<f64>()
            / (len - 1.0)
            / var;
        let rho = (-lambda * 0.1f64).exp();
        assert!(
            (lag1 - rho).abs() < 0.03,
            "lag-1 correlation {lag1} vs {rho}"
        );
    }

    #[test]
    fn model_without_inputs() {
        let model = Model::from_json(
            r#"{"name": "free", "states": ["x"], "inputs": [], "outputs": ["y"],
                "parameters": {"g": {"nominal": 0.5, "initial": 0.5, "positive": true}},
                "A": [[-1]], "G": [["g"]], "C": [[2]], "R": [["1e-4"]], "x0": [1], "P0": [[1]]}"#,
            "free.json",
        )
        .unwrap();
        let sc = scenario(
            r#"{"model": "m", "duration": 2, "dt": 0.5, "faults": [{"t": 1, "parameters": {"g": 2}}]}"#,
        );
        sc.validate(&model).unwrap();
        let d = simulate(&model, &sc, 9).unwrap();
        assert_eq!((d.len(), d.u.len(), d.y.len()), (5, 0, 5));
        assert_eq!(d.x.as_ref().unwrap()[0], 1.0);
        assert_eq!(d.p, Some(vec![0.5, 0.5, 2.0, 2.0, 2.0]));
    }

    #[test]
    fn robot_increments_have_the_sampling_interval_qd() {
        // The fine steps' noise composes to the exact Qd over dt (rank-deficient G: the psd
        // square root path), and the states follow Φ, Γ of the sampling interval.
        let model = robot();
        let sc = scenario(
            r#"{"model": "m", "duration": 500, "dt": 0.1, "substeps": 10,
                "input": {"i_c": {"prbs": {"amplitude": 0.3, "period": 0.5, "seed": 3}}}}"#,
        );
        let d = simulate(&model, &sc, 5).unwrap();
        let disc = discretize(&model.matrices(&model.nominal()), 0.1);
        let x = d.x.as_ref().unwrap();
        let n = 4;
        let mut cov = DMatrix::<f64>::zeros(n, n);
        let count = d.len() - 1;
        for k in 0..count {
            let xk = DVector::from_column_slice(&x[k * n..(k + 1) * n]);
            let xk1 = DVector::from_column_slice(&x[(k + 1) * n..(k + 2) * n]);
            let e = xk1 - &disc.phi * xk - &disc.gamma * d.u[k];
            cov += &e * e.transpose();
        }
        cov /= count as f64;
        for i in 0..n {
            let ratio = cov[(i, i)] / disc.qd[(i, i)];
            assert!((ratio - 1.0).abs() < 0.08, "Qd({i},{i}): ratio {ratio}");
            for j in 0..i {
                let want = disc.qd[(i, j)] / (disc.qd[(i, i)] * disc.qd[(j, j)]).sqrt();
                let got = cov[(i, j)] / (cov[(i, i)] * cov[(j, j)]).sqrt();
                assert!((got - want).abs() < 0.06, "corr({i},{j}) {got} vs {want}");
            }
        }
    }

    #[test]
    fn robot_case_a_matches_the_peer_in_shape_and_size() {
        let model = robot();
        let sc = scenario(CASE_A);
        let d = simulate(&model, &sc, 1).unwrap();
        let peer = crate::testdata::case_data("a");
        assert_eq!(d.len(), 315);
        // The peer writes k/10 (the double nearest 0.1·k); we write k·dt: an ulp apart at times.
        for (ours, theirs) in d.t.iter().zip(&peer.t) {
            assert!((ours - theirs).abs() <= 1e-12, "t {ours} vs {theirs}");
        }
        assert_eq!(d.u, peer.u);
        assert_eq!(d.p, peer.p);
        let p = d.p.as_ref().unwrap();
        assert_eq!((p[2 * 99], p[2 * 99 + 1]), (1.0, 1.0));
        assert_eq!((d.t[100], p[2 * 100], p[2 * 100 + 1]), (10.0, 1.5, 10.0));
        assert_eq!(&d.x.as_ref().unwrap()[..4], model.x0.as_slice());
        let max_abs = |data: &DataSet, j: usize| {
            (0..data.len())
                .map(|k| data.y[2 * k + j].abs())
                .fold(0.0, f64::max)
        };
        for (j, what) in [(0, "encoder"), (1, "tacho")] {
            let ratio = max_abs(&d, j) / max_abs(&peer, j);
            assert!(
                (0.5..2.0).contains(&ratio),
                "max |{what}|: ratio {ratio} to the peer's"
            );
        }
        // The encoder (Ω+ε) before the fault, where the noise is small, follows the peer's.
        let enc = |data: &DataSet, k: usize| data.y[2 * k];
        for k in [20, 50, 90] {
            let (ours, theirs) = (enc(&d, k), enc(&peer, k));
            assert!(
                (ours - theirs).abs() < 0.5 * theirs.abs().max(0.01),
                "encoder at k {k}: {ours} vs {theirs}"
            );
        }
    }

    #[test]
    fn robot_case_b_and_sigma_fault_schedules() {
        let model = robot();
        let b = simulate(&model, &scenario(CASE_B), 1).unwrap();
        let peer = crate::testdata::case_data("b");
        assert_eq!(b.len(), 315);
        assert_eq!(b.p, peer.p);
        for (ours, theirs) in b.u.iter().zip(&peer.u) {
            assert!((ours - theirs).abs() < 1e-12);
        }
        let s = simulate(&model, &scenario(SIGMA_FAULT), 1).unwrap();
        let p = s.p.as_ref().unwrap();
        assert_eq!((p[2 * 119], p[2 * 119 + 1]), (1.0, 1.0));
        assert_eq!((s.t[120], p[2 * 120], p[2 * 120 + 1]), (12.0, 1.0, 5.0));
        assert_eq!((p[2 * 314], p[2 * 314 + 1]), (1.0, 5.0));
        let th = simulate(&model, &scenario(THETA_FAULT), 1).unwrap();
        let p = th.p.as_ref().unwrap();
        assert_eq!((p[2 * 119], p[2 * 119 + 1]), (1.0, 1.0));
        assert_eq!((th.t[120], p[2 * 120], p[2 * 120 + 1]), (12.0, 0.8, 1.0));
    }
}
