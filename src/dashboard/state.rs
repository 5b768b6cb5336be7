//! The dashboard's memory of the fleet: per stream the latest row, a bounded history of the few
//! numbers the plots need, the fault events and the reference values, fed by the Zenoh
//! callbacks and read by the HTTP handlers.
//!
//! A history point holds t (f64) and, as f32 (a plot needs no more digits), p̂ and std per
//! parameter, the fault code and the mask of the named parameters, the adequacy p-values (NIS,
//! then the whiteness test of each output), and per output y and ŷ = C x̂ + D u. The last
//! [`RECENT_POINTS`] points are kept at full rate; older ones are thinned to one per
//! [`THIN_S`] seconds up to the history span. At the robot joint's 2 parameters and 2 outputs a
//! point takes 60 bytes, a stream at most ≈ 54 kB.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

use indexmap::IndexMap;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use kfml_core::detect::FaultKind;
use kfml_core::model::Model;
use kfml_core::wire::{Digest, FaultEvent, InputSample, MeasurementSample};

/// Points kept at full rate per stream (60 s at 10 Hz).
pub const RECENT_POINTS: usize = 600;
/// Spacing of the thinned points older than the full-rate ones, seconds.
pub const THIN_S: f64 = 1.0;
/// Fault events kept per stream.
pub const MAX_EVENTS: usize = 200;
/// An estimate older in seq and t than the last is taken for a late reply within this long of
/// the last one, ms (a stream's restart after that is taken as it comes).
const OLD_REPLY_MS: f64 = 5000.0;
/// Measurements (and inputs) kept per stream while their estimates are awaited.
const PENDING: usize = 32;

/// Wall-clock time in milliseconds since the Unix epoch (what the page compares ages with).
pub fn wall_ms() -> f64 {
    kfml_io::since_epoch().as_secs_f64() * 1e3
}

/// The part of an estimate the dashboard reads (the smoothed window and fit details are
/// skipped unparsed).
#[derive(Debug, Deserialize)]
pub struct EstimateView {
    /// The stream id.
    pub stream: String,
    /// Sample time.
    pub t: f64,
    /// Index of the measurement.
    pub seq: u64,
    /// p̂ by name, in the model's order.
    pub parameters: IndexMap<String, f64>,
    /// Standard errors by name.
    pub std: IndexMap<String, Option<f64>>,
    /// The fault decision.
    pub fault: FaultView,
    /// The filtered state.
    pub state: StateView,
    /// The adequacy tests, absent while warming up.
    #[serde(default)]
    pub adequacy: Option<AdequacyView>,
    /// `learning`, `learnt`, `file`; absent for nominal.
    #[serde(default)]
    pub baseline: Option<String>,
}

/// An estimate's fault part.
#[derive(Debug, Deserialize)]
pub struct FaultView {
    /// Whether a fault is active.
    pub active: bool,
    /// When it became active.
    #[serde(default)]
    pub since: Option<f64>,
    /// The named parameters.
    #[serde(default)]
    pub parameters: Vec<String>,
    /// `parameter` or `mismatch` while active.
    #[serde(default)]
    pub kind: Option<FaultKind>,
    /// The change-point estimate τ̂.
    #[serde(default)]
    pub onset: Option<f64>,
}

/// An estimate's filtered state (only the mean is read).
#[derive(Debug, Deserialize)]
pub struct StateView {
    /// x̂, n.
    pub x: Vec<f64>,
}

/// An estimate's adequacy tests (only the p-values are read).
#[derive(Debug, Deserialize)]
pub struct AdequacyView {
    /// No test rejects.
    pub adequate: bool,
    /// The tests' level.
    pub alpha: f64,
    /// The NIS test.
    pub nis: PValue,
    /// The whiteness test per output.
    pub whiteness: IndexMap<String, PValue>,
}

/// A test's p-value.
#[derive(Debug, Deserialize)]
pub struct PValue {
    /// The p-value.
    pub p_value: f64,
}

/// The part of a baseline the dashboard reads: each parameter's reference.
#[derive(Debug, Deserialize)]
pub struct BaselineView {
    /// The stream id.
    pub stream: String,
    /// Per parameter, its learnt reference.
    pub parameters: IndexMap<String, ReferenceView>,
}

/// A baseline parameter's reference.
#[derive(Debug, Deserialize)]
pub struct ReferenceView {
    /// The learnt value the decision tests against.
    pub reference: f64,
}

/// The part of a stream's status the dashboard reads: its last estimate.
#[derive(Debug, Deserialize)]
pub struct StatusView {
    /// The last published estimate.
    #[serde(default)]
    pub last_estimate: Option<EstimateView>,
}

/// Parses an estimate. The smoothed window (N × n numbers, most of the payload) is cut out
/// unread when it sits where the daemon writes it, between `,"smoothed":` and `,"fit":` (a JSON
/// string cannot hold either: its quotes would be escaped); else the whole payload is parsed.
pub fn parse_estimate(bytes: &[u8]) -> Option<EstimateView> {
    use memchr::memmem::find;
    if let Some(a) = find(bytes, b",\"smoothed\":") {
        if let Some(len) = find(&bytes[a..], b",\"fit\":") {
            let mut cut = Vec::with_capacity(bytes.len() - len);
            cut.extend_from_slice(&bytes[..a]);
            cut.extend_from_slice(&bytes[a + len..]);
            if let Ok(e) = serde_json::from_slice(&cut) {
                return Some(e);
            }
        }
    }
    serde_json::from_slice(bytes).ok()
}

/// One estimate as [`Fleet`] takes it in, borrowed from an [`EstimateView`] or a digest's point.
struct Update<'a> {
    stream: &'a str,
    t: f64,
    seq: u64,
    /// Parameter names, the order of `p` and `s` (read only when the stream is new).
    names: &'a [String],
    p: &'a [f64],
    s: &'a [Option<f64>],
    x: &'a [f64],
    /// `none`, `parameter` or `mismatch`.
    fault: &'static str,
    /// The named parameters.
    named: &'a [String],
    since: Option<f64>,
    onset: Option<f64>,
    adequate: Option<bool>,
    alpha: Option<f64>,
    /// NIS, then whiteness per output (empty without adequacy).
    pv: &'a [f64],
    baseline: &'a str,
}

/// The fault state of a row: `none`, `parameter` or `mismatch`.
fn fault_state(f: &FaultView) -> &'static str {
    match (f.active, f.kind) {
        (false, _) => "none",
        (true, Some(FaultKind::Mismatch)) => "mismatch",
        (true, _) => "parameter",
    }
}

/// One stream's row of the fleet view (what the page's table shows).
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// The stream id.
    pub id: String,
    /// Sample time of the last estimate.
    pub t: f64,
    /// Its seq.
    pub seq: u64,
    /// Parameter names.
    #[serde(serialize_with = "slice")]
    pub names: Arc<[String]>,
    /// p̂.
    pub p: Vec<f64>,
    /// std (null where not available).
    pub s: Vec<Option<f64>>,
    /// `none`, `parameter` or `mismatch`.
    pub fault: &'static str,
    /// The named parameters.
    pub fp: Vec<String>,
    /// When the fault became active.
    pub since: Option<f64>,
    /// The fault's onset τ̂.
    pub onset: Option<f64>,
    /// `nominal`, `learning`, `learnt` or `file`.
    pub baseline: String,
    /// The adequacy verdict (null while warming up).
    pub adequate: Option<bool>,
    /// Wall time at which the estimate was received, ms since the epoch.
    pub w: f64,
    /// Estimates per second over the last rate period.
    pub rate: f64,
    /// The last estimate with an active fault: a fault raised and cleared between two pushes
    /// still reaches the page.
    pub last_fault: Option<LastFault>,
}

/// The last estimate of a stream with an active fault.
#[derive(Debug, Clone, Serialize)]
pub struct LastFault {
    /// Its sample time.
    pub t: f64,
    /// When it was received, ms since the epoch.
    pub w: f64,
    /// `parameter` or `mismatch`.
    pub fault: &'static str,
    /// The named parameters.
    pub fp: Vec<String>,
}

/// A fault event as kept and shown: the wire event and the wall time it was received.
#[derive(Debug, Clone, Serialize)]
pub struct EventRecord {
    /// The event.
    #[serde(flatten)]
    pub event: FaultEvent,
    /// Received at, ms since the epoch.
    pub w: f64,
}

/// A ring of points: times and a fixed number of f32 values per point.
#[derive(Debug, Default)]
struct Ring {
    t: VecDeque<f64>,
    v: VecDeque<f32>,
}

impl Ring {
    fn with_capacity(points: usize, stride: usize) -> Ring {
        Ring {
            t: VecDeque::with_capacity(points),
            v: VecDeque::with_capacity(points * stride),
        }
    }
    fn len(&self) -> usize {
        self.t.len()
    }
    fn push(&mut self, t: f64, vals: impl IntoIterator<Item = f32>) {
        self.t.push_back(t);
        self.v.extend(vals);
    }
    fn pop_front(&mut self, stride: usize) -> Option<(f64, Vec<f32>)> {
        let t = self.t.pop_front()?;
        Some((t, self.v.drain(..stride).collect()))
    }
    fn clear(&mut self) {
        self.t.clear();
        self.v.clear();
    }
}

/// The columns of a history point (see the module docs): counts per group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Layout {
    params: usize,
    tests: usize,
    outputs: usize,
}

impl Layout {
    fn stride(&self) -> usize {
        2 * self.params + 2 + self.tests + 2 * self.outputs
    }
}

/// A stream's bounded history: the last [`RECENT_POINTS`] at full rate, older ones thinned.
#[derive(Debug)]
struct History {
    layout: Layout,
    recent: Ring,
    older: Ring,
    /// Points pushed so far (the index of the next one), for the page's cursor.
    pushed: u64,
    span_s: f64,
    /// Most thinned points kept.
    older_cap: usize,
}

impl History {
    fn new(layout: Layout, span_s: f64) -> History {
        let stride = layout.stride();
        let older_cap = ((span_s / THIN_S).ceil() as usize).min(4096);
        History {
            layout,
            recent: Ring::with_capacity(RECENT_POINTS, stride),
            older: Ring::with_capacity(older_cap, stride),
            pushed: 0,
            span_s,
            older_cap,
        }
    }

    fn push(&mut self, t: f64, vals: Vec<f32>) {
        let stride = self.layout.stride();
        if self.recent.t.back().is_some_and(|&last| t < last) {
            // The stream's clock started over: its old points would be drawn over the new.
            self.recent.clear();
            self.older.clear();
        }
        // Room is made before each push, so the rings never outgrow their first allocation.
        while self.older.t.front().is_some_and(|&t0| t0 < t - self.span_s)
            || self.older.len() >= self.older_cap
        {
            self.older.pop_front(stride);
        }
        while self.recent.len() >= RECENT_POINTS {
            let (t0, v0) = self.recent.pop_front(stride).expect("not empty");
            if t0 >= t - self.span_s
                && self.older.len() < self.older_cap
                && self.older.t.back().is_none_or(|&last| t0 >= last + THIN_S)
            {
                self.older.push(t0, v0);
            }
        }
        self.recent.push(t, vals);
        self.pushed += 1;
    }

    /// Sets y of the last point when it is at `t` and has none (its measurement came after its
    /// estimate).
    fn late_measurement(&mut self, t: f64, y: &[f64]) -> bool {
        let l = self.layout;
        let stride = l.stride();
        if self.recent.t.back() != Some(&t) {
            return false;
        }
        let at = (self.recent.len() - 1) * stride + 2 * l.params + 2 + l.tests;
        let mut changed = false;
        for (i, &v) in y.iter().enumerate().take(l.outputs) {
            if let Some(slot) = self.recent.v.get_mut(at + i) {
                if slot.is_nan() {
                    *slot = v as f32;
                    changed = true;
                }
            }
        }
        changed
    }

    /// The points from index `from` on (all kept ones for `None`), as columns.
    fn columns(&self, from: Option<u64>) -> Columns {
        let l = self.layout;
        let stride = l.stride();
        let first_recent = self.pushed - self.recent.len() as u64;
        let mut rings: Vec<(&Ring, usize)> = Vec::new();
        match from {
            None => {
                rings.push((&self.older, 0));
                rings.push((&self.recent, 0));
            }
            Some(k) => {
                let skip = k.saturating_sub(first_recent) as usize;
                rings.push((&self.recent, skip.min(self.recent.len())));
            }
        }
        let mut c = Columns::new(l);
        for (ring, skip) in rings {
            for i in skip..ring.len() {
                let v: Vec<f32> = ring
                    .v
                    .range(i * stride..(i + 1) * stride)
                    .copied()
                    .collect();
                c.push(ring.t[i], &v);
            }
        }
        c
    }
}

/// Optional f32 written as a JSON number, or null when not finite.
#[derive(Debug, Clone, Copy)]
pub struct Num(f32);

impl Serialize for Num {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if self.0.is_finite() {
            s.serialize_f32(self.0)
        } else {
            s.serialize_none()
        }
    }
}

/// History points as columns (what the page plots): `t`, and per parameter / test / output one
/// array.
#[derive(Debug, Serialize)]
pub struct Columns {
    /// Sample times.
    pub t: Vec<f64>,
    /// p̂ per parameter.
    pub p: Vec<Vec<Num>>,
    /// std per parameter.
    pub s: Vec<Vec<Num>>,
    /// Fault code: 0 none, 1 parameter, 2 mismatch.
    pub f: Vec<u8>,
    /// Bit i set when parameter i is named.
    pub fm: Vec<u32>,
    /// Adequacy p-values: NIS, then the whiteness test of each output.
    pub pv: Vec<Vec<Num>>,
    /// Measured outputs y (null where no measurement was seen).
    pub y: Vec<Vec<Num>>,
    /// C x̂ + D u (null without a model).
    pub yh: Vec<Vec<Num>>,
}

impl Columns {
    fn new(l: Layout) -> Columns {
        Columns {
            t: vec![],
            p: vec![vec![]; l.params],
            s: vec![vec![]; l.params],
            f: vec![],
            fm: vec![],
            pv: vec![vec![]; l.tests],
            y: vec![vec![]; l.outputs],
            yh: vec![vec![]; l.outputs],
        }
    }

    fn push(&mut self, t: f64, v: &[f32]) {
        let np = self.p.len();
        let nt = self.pv.len();
        let no = self.y.len();
        self.t.push(t);
        for i in 0..np {
            self.p[i].push(Num(v[i]));
            self.s[i].push(Num(v[np + i]));
        }
        self.f.push(v[2 * np] as u8);
        self.fm.push(v[2 * np + 1] as u32);
        for i in 0..nt {
            self.pv[i].push(Num(v[2 * np + 2 + i]));
        }
        let o = 2 * np + 2 + nt;
        for i in 0..no {
            self.y[i].push(Num(v[o + i]));
            self.yh[i].push(Num(v[o + no + i]));
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

/// C and D of the model, for ŷ = C x̂ + D u (at p̂ when they depend on the parameters).
#[derive(Debug)]
pub struct OutputModel {
    model: Arc<Model>,
    /// C and D at the nominal parameters (used when they do not depend on p).
    c: DMatrix<f64>,
    d: DMatrix<f64>,
    depends: bool,
    d_zero: bool,
}

impl OutputModel {
    /// The output map of `model`.
    pub fn new(model: Arc<Model>) -> OutputModel {
        let m = model.matrices(&model.nominal());
        let depends = model.dependence().output;
        let d_zero = !depends && m.d.iter().all(|&v| v == 0.0);
        OutputModel {
            c: m.c,
            d: m.d,
            depends,
            d_zero,
            model,
        }
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Whether ŷ needs the input (D is not zero, or depends on the parameters).
    pub fn needs_input(&self) -> bool {
        !self.d_zero && self.model.m() > 0
    }

    /// C x + D u at `p` (u ignored where D is zero); None when the dimensions do not fit.
    fn output(&self, p: &[f64], x: &[f64], u: Option<&[f64]>) -> Option<Vec<f64>> {
        let (n, m) = (self.model.n(), self.model.m());
        if x.len() != n || (self.depends && p.len() != self.model.n_params()) {
            return None;
        }
        let owned;
        let (c, d) = if self.depends {
            owned = self.model.matrices(p);
            (&owned.c, &owned.d)
        } else {
            (&self.c, &self.d)
        };
        let x = nalgebra::DVector::from_column_slice(x);
        let mut y = c * x;
        if !self.d_zero && m > 0 {
            let u = nalgebra::DVector::from_column_slice(u.filter(|u| u.len() == m)?);
            y += d * u;
        }
        Some(y.iter().copied().collect())
    }
}

/// One stream's state in the dashboard.
#[derive(Debug)]
struct Stream {
    row: Row,
    /// The fleet's change counter at this stream's last change.
    version: u64,
    /// Estimates received; and at the last rate update.
    count: u64,
    counted: u64,
    history: History,
    events: VecDeque<EventRecord>,
    events_total: u64,
    /// Output names (the model's, else the whiteness tests').
    outputs: Vec<String>,
    /// Nominal values by parameter (from the model, else from fault events).
    nominal: Vec<Option<f64>>,
    /// The learnt baseline's references, while one is in use.
    reference: Option<Vec<Option<f64>>>,
    /// Measurements awaiting their estimate: t, y, u.
    measurements: VecDeque<(f64, Vec<f64>, Option<Vec<f64>>)>,
    /// The last inputs: t, u.
    inputs: VecDeque<(f64, Vec<f64>)>,
}

/// A stream view's snapshot: the history (or the points after a cursor) and what goes with it.
#[derive(Debug, Serialize)]
pub struct StreamUpdate {
    /// The stream id.
    pub id: String,
    /// Whether this is the whole history (the first message to a page) or only what is new.
    pub full: bool,
    /// Server wall time, ms since the epoch.
    pub now: f64,
    /// Parameter names.
    #[serde(serialize_with = "slice")]
    pub names: Arc<[String]>,
    /// Output names.
    pub outputs: Vec<String>,
    /// Test names of the `pv` columns: `nis`, then one per output.
    pub tests: Vec<String>,
    /// Nominal values (null where unknown).
    pub nominal: Vec<Option<f64>>,
    /// The baseline's references while one is in use.
    pub reference: Option<Vec<Option<f64>>>,
    /// The adequacy tests' level.
    pub alpha: Option<f64>,
    /// Whether ŷ = C x̂ + D u is computed (a model was given).
    pub has_model: bool,
    /// The latest row.
    pub row: Row,
    /// The points.
    pub points: Columns,
    /// The fault events (all kept ones, or the new ones).
    pub events: Vec<EventRecord>,
    /// Seconds of history kept.
    pub history_s: f64,
}

/// A stream view's cursor: the next point and event to send.
#[derive(Debug, Clone, Copy, Default)]
pub struct Cursor {
    points: u64,
    events: u64,
    version: u64,
    started: bool,
}

/// The fleet as the dashboard knows it.
#[derive(Debug)]
pub struct Fleet {
    streams: HashMap<String, Stream>,
    version: u64,
    output: Option<OutputModel>,
    history_s: f64,
    alpha: Option<f64>,
    /// Wall time of the last rate update, ms.
    rate_mark: f64,
}

impl Fleet {
    /// An empty fleet keeping `history_s` seconds per stream; ŷ is computed with `model`.
    pub fn new(model: Option<Arc<Model>>, history_s: f64) -> Fleet {
        Fleet {
            streams: HashMap::new(),
            version: 0,
            output: model.map(OutputModel::new),
            history_s,
            alpha: None,
            rate_mark: wall_ms(),
        }
    }

    /// Whether ŷ is computed and needs the inputs.
    pub fn needs_input(&self) -> bool {
        self.output.as_ref().is_some_and(OutputModel::needs_input)
    }

    /// Streams known.
    pub fn len(&self) -> usize {
        self.streams.len()
    }

    /// Whether no stream is known.
    pub fn is_empty(&self) -> bool {
        self.streams.is_empty()
    }

    /// Takes in an estimate (received at wall time `w`); an older one than the last is ignored
    /// unless the stream's clock started over. True when the stream's fault state changed (the
    /// push channels then go before their next tick).
    pub fn estimate(&mut self, e: EstimateView, w: f64) -> bool {
        // The names are read only for a stream seen for the first time.
        let names: Vec<String> = match self.streams.contains_key(&e.stream) {
            true => vec![],
            false => e.parameters.keys().cloned().collect(),
        };
        let p: Vec<f64> = e.parameters.values().copied().collect();
        let s: Vec<Option<f64>> = e.std.values().copied().collect();
        let pv: Vec<f64> = match &e.adequacy {
            Some(a) => std::iter::once(a.nis.p_value)
                .chain(a.whiteness.values().map(|w| w.p_value))
                .collect(),
            None => vec![],
        };
        self.update(
            Update {
                stream: &e.stream,
                t: e.t,
                seq: e.seq,
                names: &names,
                p: &p,
                s: &s,
                x: &e.state.x,
                fault: fault_state(&e.fault),
                named: &e.fault.parameters,
                since: e.fault.since,
                onset: e.fault.onset,
                adequate: e.adequacy.as_ref().map(|a| a.adequate),
                alpha: e.adequacy.as_ref().map(|a| a.alpha),
                pv: &pv,
                baseline: e.baseline.as_deref().unwrap_or("nominal"),
            },
            w,
        )
    }

    /// Takes in every estimate of a daemon's digest (received at wall time `w`). True when a
    /// stream's fault state changed.
    pub fn digest(&mut self, d: &Digest, w: f64) -> bool {
        let mut changed = false;
        for s in &d.streams {
            for pt in &s.points {
                let f = pt.fault.as_ref();
                changed |= self.update(
                    Update {
                        stream: &s.stream,
                        t: pt.t,
                        seq: pt.seq,
                        names: &d.parameters,
                        p: &pt.p,
                        s: &pt.std,
                        x: &pt.x,
                        fault: match f.map(|f| f.kind) {
                            None => "none",
                            Some(Some(FaultKind::Mismatch)) => "mismatch",
                            Some(_) => "parameter",
                        },
                        named: f.map_or(&[][..], |f| &f.parameters),
                        since: f.and_then(|f| f.since),
                        onset: f.and_then(|f| f.onset),
                        adequate: pt.adequate,
                        alpha: pt.adequate.and(d.alpha),
                        pv: pt.pv.as_deref().unwrap_or(&[]),
                        baseline: pt.baseline.name(),
                    },
                    w,
                );
            }
        }
        changed
    }

    fn update(&mut self, e: Update<'_>, w: f64) -> bool {
        self.version += 1;
        let version = self.version;
        let history_s = self.history_s;
        let output = self.output.as_ref();
        if let Some(a) = e.alpha {
            self.alpha = Some(a);
        }
        let names = e.names;
        let tests = e.pv.len();
        if !self.streams.contains_key(e.stream) {
            let outputs: Vec<String> = match output {
                Some(o) => o.model().outputs.clone(),
                None => vec![],
            };
            let nominal = names
                .iter()
                .map(|n| {
                    output.and_then(|o| {
                        o.model()
                            .parameters
                            .iter()
                            .find(|p| &p.name == n)
                            .map(|p| p.nominal)
                    })
                })
                .collect();
            let layout = Layout {
                params: names.len(),
                // NIS plus a whiteness test per output: known from the model, else from the
                // first estimate that has them.
                tests: if output.is_some() {
                    outputs.len() + 1
                } else {
                    tests
                },
                outputs: outputs.len(),
            };
            let stream = Stream {
                row: Row {
                    id: e.stream.to_string(),
                    t: f64::NAN,
                    seq: 0,
                    names: names.iter().cloned().collect(),
                    p: vec![],
                    s: vec![],
                    fault: "none",
                    fp: vec![],
                    since: None,
                    onset: None,
                    baseline: "nominal".into(),
                    adequate: None,
                    w,
                    rate: 0.0,
                    last_fault: None,
                },
                version,
                count: 0,
                counted: 0,
                history: History::new(layout, history_s),
                events: VecDeque::new(),
                events_total: 0,
                outputs,
                nominal,
                reference: None,
                measurements: VecDeque::new(),
                inputs: VecDeque::new(),
            };
            self.streams.insert(e.stream.to_string(), stream);
        }
        let stream = self.streams.get_mut(e.stream).expect("inserted");
        // A duplicate or an old status reply is no newer in seq nor in t; a restarted daemon
        // starts seq over (t goes on), a stream's restarted clock starts t over (seq goes on);
        // after a silence of OLD_REPLY_MS anything starts the stream afresh.
        let old = stream.count > 0
            && e.seq <= stream.row.seq
            && e.t <= stream.row.t
            && w - stream.row.w < OLD_REPLY_MS;
        if old {
            return false;
        }
        let l = stream.history.layout;
        if l.params != e.p.len() || e.s.len() != e.p.len() {
            return false; // another model's stream under the same id: not mixed into the plots
        }
        let fault = e.fault;
        let mask = e
            .named
            .iter()
            .filter_map(|n| stream.row.names.iter().position(|m| m == n))
            .fold(0u32, |m, i| m | (1 << i.min(31)));

        // The measurement of this estimate, and the input in force at its time.
        let meas = {
            while stream.measurements.front().is_some_and(|m| m.0 < e.t) {
                stream.measurements.pop_front();
            }
            match stream.measurements.front() {
                Some(m) if m.0 == e.t => stream.measurements.pop_front(),
                _ => None,
            }
        };
        let u = meas.as_ref().and_then(|m| m.2.clone()).or_else(|| {
            stream
                .inputs
                .iter()
                .rev()
                .find(|(t, _)| *t <= e.t)
                .map(|(_, u)| u.clone())
        });
        let yh = output.and_then(|o| o.output(e.p, e.x, u.as_deref()));

        let mut vals = Vec::with_capacity(l.stride());
        vals.extend(e.p.iter().map(|&v| v as f32));
        vals.extend(e.s.iter().map(|v| v.map_or(f32::NAN, |v| v as f32)));
        vals.push(match fault {
            "parameter" => 1.0,
            "mismatch" => 2.0,
            _ => 0.0,
        });
        vals.push(mask as f32);
        vals.extend((0..l.tests).map(|i| e.pv.get(i).map_or(f32::NAN, |&v| v as f32)));
        for i in 0..l.outputs {
            let y = meas.as_ref().and_then(|m| m.1.get(i).copied());
            vals.push(y.map_or(f32::NAN, |v| v as f32));
        }
        for i in 0..l.outputs {
            let v = yh.as_ref().and_then(|y| y.get(i).copied());
            vals.push(v.map_or(f32::NAN, |v| v as f32));
        }
        stream.history.push(e.t, vals);

        if e.baseline == "learning" || e.baseline == "nominal" {
            stream.reference = None;
        }
        let row = &mut stream.row;
        if fault != "none" {
            row.last_fault = Some(LastFault {
                t: e.t,
                w,
                fault,
                fp: e.named.to_vec(),
            });
        }
        row.t = e.t;
        row.seq = e.seq;
        row.p.clear();
        row.p.extend_from_slice(e.p);
        row.s.clear();
        row.s.extend_from_slice(e.s);
        let changed = row.fault != fault || row.fp != e.named;
        row.fault = fault;
        if changed {
            row.fp = e.named.to_vec();
        }
        row.since = e.since;
        row.onset = e.onset;
        if row.baseline != e.baseline {
            row.baseline = e.baseline.to_string();
        }
        row.adequate = e.adequate;
        row.w = w;
        stream.count += 1;
        stream.version = version;
        changed
    }

    /// Takes in a measurement of `stream` (its y is kept for the estimate at the same t).
    pub fn measurement(&mut self, stream: &str, m: MeasurementSample) {
        if let Some(s) = self.streams.get_mut(stream) {
            if s.history.layout.outputs == 0 {
                return;
            }
            if let Some(u) = &m.u {
                push_bounded(&mut s.inputs, (m.t, u.clone()));
            }
            if s.history.late_measurement(m.t, &m.y) {
                // Its estimate came first (the two travel different paths). A page that already
                // has the point shows it without y until it reloads.
                return;
            }
            push_bounded(&mut s.measurements, (m.t, m.y, m.u));
        } else if self.output.is_some() {
            // Before the stream's first estimate: its row does not exist yet, and the first
            // estimate comes a window later anyway.
        }
    }

    /// Takes in an input of `stream`.
    pub fn input(&mut self, stream: &str, i: InputSample) {
        if let Some(s) = self.streams.get_mut(stream) {
            if s.history.layout.outputs > 0 {
                push_bounded(&mut s.inputs, (i.t, i.u));
            }
        }
    }

    /// Takes in a fault event (received at wall time `w`).
    pub fn fault(&mut self, event: FaultEvent, w: f64) {
        let Some(s) = self.streams.get_mut(&event.stream) else {
            return;
        };
        for (name, dev) in &event.parameters {
            if let Some(i) = s.row.names.iter().position(|n| n == name) {
                s.nominal[i].get_or_insert(dev.nominal);
            }
        }
        if s.events.len() == MAX_EVENTS {
            s.events.pop_front();
        }
        s.events.push_back(EventRecord { event, w });
        s.events_total += 1;
        self.version += 1;
        s.version = self.version;
    }

    /// Takes in a learnt baseline.
    pub fn baseline(&mut self, b: BaselineView) {
        let Some(s) = self.streams.get_mut(&b.stream) else {
            return;
        };
        s.reference = Some(
            s.row
                .names
                .iter()
                .map(|n| b.parameters.get(n).map(|r| r.reference))
                .collect(),
        );
        self.version += 1;
        s.version = self.version;
    }

    /// Updates every stream's estimates per second (called about once a second); a changed
    /// rate is a change of the row.
    pub fn update_rates(&mut self) {
        let now = wall_ms();
        let dt = (now - self.rate_mark) / 1e3;
        if dt <= 0.0 {
            return;
        }
        self.rate_mark = now;
        for s in self.streams.values_mut() {
            let rate = (s.count - s.counted) as f64 / dt;
            s.counted = s.count;
            if (rate - s.row.rate).abs() > 0.05 * s.row.rate.max(0.1) {
                s.row.rate = rate;
                self.version += 1;
                s.version = self.version;
            }
        }
    }

    /// The rows changed after `since` (all for 0), and the fleet's version now.
    pub fn rows_since(&self, since: u64) -> (Vec<Row>, u64) {
        let rows = self
            .streams
            .values()
            .filter(|s| s.version > since && s.count > 0)
            .map(|s| s.row.clone())
            .collect();
        (rows, self.version)
    }

    /// A stream view's update after `cursor` (the whole history on its first call); None when
    /// the stream is unknown, or nothing changed.
    pub fn stream_update(&self, id: &str, cursor: &mut Cursor) -> Option<StreamUpdate> {
        let s = self.streams.get(id)?;
        if cursor.started && s.version <= cursor.version {
            return None;
        }
        let full = !cursor.started;
        let points = s.history.columns((!full).then_some(cursor.points));
        let skip_events = if full {
            0
        } else {
            let kept_from = s.events_total - s.events.len() as u64;
            cursor.events.saturating_sub(kept_from) as usize
        };
        let events: Vec<EventRecord> = s.events.iter().skip(skip_events).cloned().collect();
        let tests = if s.history.layout.tests == 0 {
            vec![]
        } else {
            std::iter::once("nis".to_string())
                .chain((1..s.history.layout.tests).map(|i| {
                    s.outputs
                        .get(i - 1)
                        .cloned()
                        .unwrap_or(format!("output {i}"))
                }))
                .collect()
        };
        *cursor = Cursor {
            points: s.history.pushed,
            events: s.events_total,
            version: s.version,
            started: true,
        };
        Some(StreamUpdate {
            id: id.to_string(),
            full,
            now: wall_ms(),
            names: s.row.names.clone(),
            outputs: s.outputs.clone(),
            tests,
            nominal: s.nominal.clone(),
            reference: s.reference.clone(),
            alpha: self.alpha,
            has_model: self.output.is_some(),
            row: s.row.clone(),
            points,
            events,
            history_s: self.history_s,
        })
    }
}

fn slice<S: serde::Serializer>(v: &Arc<[String]>, s: S) -> Result<S::Ok, S::Error> {
    v.as_ref().serialize(s)
}

fn push_bounded<T>(q: &mut VecDeque<T>, v: T) {
    if q.len() == PENDING {
        q.pop_front();
    }
    q.push_back(v);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimate(stream: &str, t: f64, seq: u64, theta: f64, fault: &str) -> EstimateView {
        let text = format!(
            r#"{{"stream":"{stream}","t":{t},"seq":{seq},"parameters":{{"theta":{theta},"sigma":1.0}},
            "std":{{"theta":0.01,"sigma":null}},"fault":{fault},"state":{{"x":[0.1,0.2,0.3,0.4],"var":[1,1,1,1]}},
            "smoothed":{{"t":[0.0],"x":[[1,2,3,4]]}},
            "adequacy":{{"adequate":true,"alpha":0.01,"nis":{{"statistic":1,"dof":2,"p_value":0.5}},
            "whiteness":{{"encoder":{{"statistic":1,"lags":3,"p_value":0.25}},"tacho":{{"statistic":1,"lags":3,"p_value":0.75}}}}}}}}"#
        );
        serde_json::from_str(&text).unwrap()
    }

    const NONE: &str = r#"{"active":false,"since":null,"parameters":[]}"#;
    const THETA: &str =
        r#"{"active":true,"since":10.0,"parameters":["theta"],"kind":"parameter","onset":9.95}"#;

    fn model() -> Arc<Model> {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/models/robot-joint.json"
        ))
        .unwrap();
        Arc::new(Model::from_json(&text, "robot-joint.json").unwrap())
    }

    #[test]
    fn a_digest_gives_the_rows_and_points_its_estimates_give() {
        use crate::service::digest::DigestBuffer;
        let es = crate::service::digest::tests::estimates(40);
        let (mut by_estimate, mut by_digest) = (
            Fleet::new(Some(model()), 300.0),
            Fleet::new(Some(model()), 300.0),
        );
        let m = model();
        let names = m.parameters.iter().map(|p| p.name.clone()).collect();
        let buffer = DigestBuffer::new("z1", names, m.outputs.clone());
        for (i, e) in es.iter().enumerate() {
            let w = 1000.0 + i as f64;
            by_estimate.estimate(parse_estimate(&serde_json::to_vec(e).unwrap()).unwrap(), w);
            buffer.push(&e.stream, e);
            if i % 7 == 6 || i == es.len() - 1 {
                for d in buffer.take(&mut 0) {
                    // Through JSON, as the dashboard receives it.
                    let d: Digest =
                        serde_json::from_slice(&serde_json::to_vec(&d).unwrap()).unwrap();
                    by_digest.digest(&d, w);
                }
            }
        }
        let rows = |f: &Fleet| {
            let mut v = serde_json::to_value(f.rows_since(0).0).unwrap();
            v[0]["w"] = serde_json::Value::Null; // received at different times
            v
        };
        assert_eq!(rows(&by_digest), rows(&by_estimate));
        let points = |f: &Fleet| {
            let u = f.stream_update("robot-1", &mut Cursor::default()).unwrap();
            serde_json::to_value(u).unwrap()["points"].clone()
        };
        let p = points(&by_digest);
        assert_eq!(p["t"].as_array().unwrap().len(), 40);
        assert_eq!(p, points(&by_estimate));
        // The adequacy p-values reached the history (the last points are fitted).
        assert!(p["pv"][0].as_array().unwrap()[39].is_number());
    }

    #[test]
    fn a_row_follows_the_last_estimate_and_names_the_fault() {
        let mut f = Fleet::new(None, 300.0);
        f.estimate(estimate("r1", 0.1, 0, 1.0, NONE), 1.0);
        f.estimate(estimate("r1", 0.2, 1, 1.5, THETA), 2.0);
        let (rows, _) = f.rows_since(0);
        assert_eq!(rows.len(), 1);
        let r = &rows[0];
        assert_eq!((r.seq, r.p[0], r.s[0], r.s[1]), (1, 1.5, Some(0.01), None));
        assert_eq!(
            (r.fault, r.fp.as_slice()),
            ("parameter", &["theta".to_string()][..])
        );
        assert_eq!((r.since, r.onset, r.w), (Some(10.0), Some(9.95), 2.0));
        // A fault that clears before the next push is still in the row.
        f.estimate(estimate("r1", 0.3, 2, 1.5, NONE), 4.0);
        let (rows, v) = f.rows_since(0);
        let last = rows[0].last_fault.as_ref().unwrap();
        assert_eq!(
            (rows[0].fault, last.t, last.w, last.fault),
            ("none", 0.2, 2.0, "parameter")
        );
        // Nothing changed since: no row; a duplicate seq changes nothing.
        assert!(f.rows_since(v).0.is_empty());
        f.estimate(estimate("r1", 0.2, 1, 9.0, NONE), 3.0);
        assert!(f.rows_since(v).0.is_empty());
        // A restarted daemon's seq starts over while t goes on; a restarted clock the reverse.
        f.estimate(estimate("r1", 0.4, 0, 1.25, NONE), 5.0);
        assert_eq!(f.rows_since(v).0[0].p[0], 1.25);
        f.estimate(estimate("r1", 0.1, 1, 1.5, NONE), 6.0);
        assert_eq!(f.rows_since(v).0[0].p[0], 1.5);
        // Older in both within 5 s: a late reply, ignored; after a silence: taken.
        f.estimate(estimate("r1", 0.0, 0, 2.0, NONE), 7.0);
        assert_eq!(f.rows_since(v).0[0].p[0], 1.5);
        f.estimate(estimate("r1", 0.0, 0, 2.0, NONE), 6000.0);
        assert_eq!(f.rows_since(v).0[0].p[0], 2.0);
    }

    #[test]
    fn an_estimate_parses_with_its_smoothed_window_cut_out() {
        let model = model();
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/case_a_seed1.data.csv"
        ))
        .unwrap();
        let data = kfml_core::data::parse_csv(&text, &model, "case a").unwrap();
        let cfg = kfml_core::estimator::EstimatorConfig::default();
        let mut est = kfml_core::estimator::Estimator::new("r", model.clone(), cfg);
        let mut checked = 0;
        for k in 0..40 {
            let e = est.step_data(&data, k, true).unwrap();
            let json = serde_json::to_string(&e).unwrap();
            let fast = parse_estimate(json.as_bytes()).unwrap();
            let full: EstimateView = serde_json::from_str(&json).unwrap();
            assert_eq!((fast.t, fast.seq), (e.t, e.seq));
            assert_eq!(fast.parameters["theta"], e.parameters["theta"]);
            assert_eq!(fast.std["sigma"], e.std["sigma"]);
            assert_eq!(fast.state.x, e.state.x);
            let p = |v: &EstimateView| v.adequacy.as_ref().map(|a| a.whiteness["tacho"].p_value);
            assert_eq!(p(&fast), p(&full));
            if e.smoothed.is_some() {
                assert!(json.contains(",\"smoothed\":{") && p(&fast).is_some());
                checked += 1;
            }
        }
        assert!(checked >= 10, "{checked} estimates with a smoothed window");
        // A payload without the usual order still parses, whole.
        let odd = r#"{"smoothed":null,"stream":"r","t":1,"seq":0,"parameters":{},"std":{},
            "fault":{"active":false},"state":{"x":[]}}"#;
        assert_eq!(parse_estimate(odd.as_bytes()).unwrap().seq, 0);
    }

    #[test]
    fn the_history_keeps_recent_points_and_thins_older_ones() {
        let mut f = Fleet::new(None, 300.0);
        // 100 s at 10 Hz: 1000 points, the last 600 kept, the 400 before them thinned to 1 s.
        for k in 0..1000u64 {
            let theta = 1.0 + k as f64 * 1e-3;
            f.estimate(estimate("r", k as f64 * 0.1, k, theta, NONE), 0.0);
        }
        let mut c = Cursor::default();
        let u = f.stream_update("r", &mut c).unwrap();
        assert!(u.full);
        assert_eq!(u.points.len(), 40 + 600);
        assert_eq!(u.points.t[0], 0.0);
        assert!((u.points.t[1] - 1.0).abs() < 1e-9, "{}", u.points.t[1]);
        assert!((u.points.t[40] - 40.0).abs() < 1e-9);
        assert_eq!(u.points.p[0][639].0, (1.0 + 999e-3) as f32);
        assert_eq!(u.points.pv[2][0].0, 0.75);
        // Then only the new points.
        assert!(f.stream_update("r", &mut c).is_none());
        f.estimate(estimate("r", 100.0, 1000, 2.0, THETA), 0.0);
        let u = f.stream_update("r", &mut c).unwrap();
        assert!(!u.full);
        assert_eq!(
            (u.points.t.as_slice(), u.points.f[0], u.points.fm[0]),
            (&[100.0][..], 1, 1)
        );
    }

    #[test]
    fn outputs_pair_the_measurement_with_c_x_plus_d_u() {
        let mut f = Fleet::new(Some(model()), 300.0);
        f.estimate(estimate("r", 0.1, 0, 1.0, NONE), 0.0);
        f.measurement(
            "r",
            MeasurementSample {
                t: 0.2,
                y: vec![0.5, 7.0],
                u: None,
            },
        );
        f.estimate(estimate("r", 0.2, 1, 1.0, NONE), 0.0);
        let u = f.stream_update("r", &mut Cursor::default()).unwrap();
        assert_eq!(u.outputs, ["encoder", "tacho"]);
        // First estimate: no measurement seen; second: y as measured.
        assert!(!u.points.y[0][0].0.is_finite());
        assert_eq!((u.points.y[0][1].0, u.points.y[1][1].0), (0.5, 7.0));
        // C = [[1, 0, 1, 0], [0, N, 0, 0]] at x = (0.1, 0.2, 0.3, 0.4).
        let n = model()
            .constants
            .iter()
            .find(|(k, _)| k == "N")
            .map(|(_, v)| *v)
            .unwrap();
        assert_eq!(u.points.yh[0][1].0, 0.4_f32);
        assert_eq!(u.points.yh[1][1].0, (n * 0.2) as f32);
        assert_eq!(u.nominal, [Some(1.0), Some(1.0)]);
    }
}
