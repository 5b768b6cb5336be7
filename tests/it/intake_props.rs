//! Property tests of every path a sample takes in the daemon (issue 6, item 1): the key's
//! stream id, the size limit, payload parsing, dimension and finiteness checks, timestamps, the
//! pairing of inputs with measurements, and the estimator's window. They drive the daemon's own
//! functions in-process ([`stream_id`], [`parse_input`], [`parse_measurement`], [`Pairing`],
//! [`Estimator::step`]) in the order its receiver calls them, with a virtual clock.
//!
//! Properties and generated cases (release build; `PROPTEST_CASES` overrides them all):
//!
//! | property | cases |
//! |---|---|
//! | `any_bytes_on_any_key_never_panic_and_are_counted` | 40 000 |
//! | `hostile_samples_are_counted_by_reason_and_touch_nothing` | 50 000 |
//! | `timestamps_accepted_iff_after_the_last_and_never_break_the_estimator` | 10 000 |
//! | `estimates_after_bad_samples_equal_the_clean_stream` (full fits, N = 5) | 1 000 |
//! | `well_formed_measurements_round_trip` | 5 000 |
//! | `json_like_garbage_in_measurements_is_rejected_not_panicking` | 5 000 |
//! | `mutated_model_files_never_panic` | 2 000 |
//! | total | 113 000 |

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, LazyLock};
use std::time::{Duration, Instant};

use kfml::config::InputPairing;
use kfml::service::intake::{parse_input, parse_measurement, Reason, Rejection};
use kfml::service::pairing::{Pairing, Ready};
use kfml::service::stream_id;
use kfml_core::data::{parse_csv, DataSet};
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::model::Model;
use kfml_core::wire::Estimate;
use proptest::prelude::*;
use serde_json::json;

const PREFIX: &str = "kfml";
/// The harness's payload limit (the daemon's default is 64 KiB; smaller keeps cases cheap).
const MAX_PAYLOAD: usize = 512;
/// The wall-clock wait of a measurement for its input.
const WAIT: Duration = Duration::from_millis(100);

/// The robot joint model, parsed once.
fn robot() -> Arc<Model> {
    static MODEL: LazyLock<Arc<Model>> = LazyLock::new(|| {
        let text = include_str!("../../config/models/robot-joint.json");
        Arc::new(Model::from_json(text, "robot-joint.json").unwrap())
    });
    MODEL.clone()
}

/// Case a, seed 1 (the peer's data), parsed once.
fn case_a() -> &'static DataSet {
    static DATA: LazyLock<DataSet> = LazyLock::new(|| {
        parse_csv(
            include_str!("../data/case_a_seed1.data.csv"),
            &robot(),
            "case a",
        )
        .unwrap()
    });
    &DATA
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Input,
    Measurement,
}

impl Kind {
    fn suffix(self) -> &'static str {
        match self {
            Kind::Input => "input",
            Kind::Measurement => "measurement",
        }
    }
}

/// One stream's receive state, as in the daemon's receiver.
struct Stream {
    pairing: Pairing,
    rejected: BTreeMap<Reason, u64>,
    accepted: u64,
    ready: Vec<Ready>,
    /// Latest accepted input time (inputs, and measurements carrying `u`), for stale inputs.
    last_input_t: Option<f64>,
    last_measurement_t: Option<f64>,
}

/// The receive path of the daemon with a virtual clock: key → stream, size, parse, pairing.
struct Harness {
    m: usize,
    r: usize,
    streams: HashMap<String, Stream>,
    bad_key: u64,
    now: Instant,
}

impl Harness {
    fn new(model: &Model) -> Harness {
        Harness {
            m: model.m(),
            r: model.r(),
            streams: HashMap::new(),
            bad_key: 0,
            now: Instant::now(),
        }
    }

    fn stream(&mut self, id: &str) -> &mut Stream {
        let (m, r) = (self.m, self.r);
        self.streams
            .entry(id.to_string())
            .or_insert_with(|| Stream {
                pairing: Pairing::new(m, r, InputPairing::Current, WAIT),
                rejected: BTreeMap::new(),
                accepted: 0,
                ready: vec![],
                last_input_t: None,
                last_measurement_t: None,
            })
    }

    /// Advances the virtual clock and releases what waited long enough (the receiver's timer).
    fn tick(&mut self, ms: u64) {
        self.now += Duration::from_millis(ms);
        let now = self.now;
        for s in self.streams.values_mut() {
            if s.pairing.deadline().is_some_and(|d| d <= now) {
                s.pairing.release(now, false, &mut s.ready);
            }
        }
    }

    /// One sample on `key`: `Ok` if accepted, else the rejection (`None`: a bad key).
    fn handle(&mut self, kind: Kind, key: &str, payload: &[u8]) -> Result<(), Option<Reason>> {
        let id = match stream_id(PREFIX, key) {
            Ok(id) => id.to_string(),
            Err(_) => {
                self.bad_key += 1;
                return Err(None);
            }
        };
        let now = self.now;
        let s = self.stream(&id);
        let result: Result<(), Rejection> = if payload.len() > MAX_PAYLOAD {
            Err(Rejection::new(Reason::TooLarge, "too large"))
        } else {
            match kind {
                Kind::Input => parse_input(payload).and_then(|i| {
                    let t = i.t;
                    s.pairing.accept_input(i)?;
                    s.last_input_t = Some(s.last_input_t.map_or(t, |l| l.max(t)));
                    Ok(())
                }),
                Kind::Measurement => parse_measurement(payload).and_then(|mm| {
                    let (t, has_u) = (mm.t, mm.u.is_some());
                    s.pairing.accept_measurement(mm, now)?;
                    s.accepted += 1;
                    s.last_measurement_t = Some(t);
                    if has_u {
                        s.last_input_t = Some(s.last_input_t.map_or(t, |l| l.max(t)));
                    }
                    Ok(())
                }),
            }
        };
        match result {
            Ok(()) => {
                s.pairing.release(now, false, &mut s.ready);
                Ok(())
            }
            Err(rej) => {
                *s.rejected.entry(rej.reason).or_default() += 1;
                Err(Some(rej.reason))
            }
        }
    }

    /// Releases every waiting measurement (shutdown).
    fn flush(&mut self) {
        let now = self.now;
        for s in self.streams.values_mut() {
            s.pairing.release(now, true, &mut s.ready);
        }
    }
}

fn key(id: &str, kind: Kind) -> String {
    format!("{PREFIX}/{id}/{}", kind.suffix())
}

/// A clean event of a stream: a sample and the virtual milliseconds before it.
#[derive(Debug, Clone)]
struct Event {
    kind: Kind,
    payload: String,
    delay_ms: u64,
}

/// A clean stream of the robot model (m = 1, r = 2): k samples, irregular dt, each with an input
/// sent before or after its measurement, or carried in it, or missing (then held).
fn clean_stream(max_len: usize) -> impl Strategy<Value = Vec<Event>> {
    let sample = (
        prop_oneof![Just(0.1), Just(0.05), Just(0.2), Just(0.13)],
        -1.0f64..1.0,
        (-5.0f64..5.0, -5.0f64..5.0),
        0u8..10,
        0u64..40,
        0u64..40,
    );
    (
        -100.0f64..100.0,
        proptest::collection::vec(sample, 1..max_len),
    )
        .prop_map(|(t0, samples)| {
            let mut t = t0;
            let mut events = vec![];
            for (dt, u, (y0, y1), how, d1, d2) in samples {
                t += dt;
                let input = json!({"t": t, "u": [u]}).to_string();
                let meas = json!({"t": t, "y": [y0, y1]}).to_string();
                let ev = |kind, payload: String, delay_ms| Event {
                    kind,
                    payload,
                    delay_ms,
                };
                match how {
                    0..=5 => {
                        events.push(ev(Kind::Input, input, d1));
                        events.push(ev(Kind::Measurement, meas, d2));
                    }
                    6 | 7 => {
                        events.push(ev(Kind::Measurement, meas, d1));
                        events.push(ev(Kind::Input, input, d2));
                    }
                    8 => {
                        let with_u = json!({"t": t, "y": [y0, y1], "u": [u]}).to_string();
                        events.push(ev(Kind::Measurement, with_u, d1));
                    }
                    _ => events.push(ev(Kind::Measurement, meas, d1 + d2)),
                }
            }
            events
        })
}

/// A bad sample and the reason it must be counted under.
#[derive(Debug, Clone)]
enum Hostile {
    /// A valid payload cut short.
    Truncated(Kind, usize),
    /// Valid JSON of the wrong shape.
    WrongShape(Kind, u8),
    /// A required field missing.
    Missing(Kind, bool),
    /// An input with a field it does not have.
    Unknown,
    /// A vector of the wrong length.
    Dimension(Kind, usize),
    /// A non-finite token in a number field.
    NonFinite(Kind, u8, u8),
    /// A well-formed sample at or before the last accepted one of its kind.
    Stale(Kind, u8),
    /// A payload over the size limit.
    Large(Kind),
    /// Any bytes.
    Bytes(Kind, Vec<u8>),
}

fn kind() -> impl Strategy<Value = Kind> {
    prop_oneof![Just(Kind::Input), Just(Kind::Measurement)]
}

fn hostile() -> impl Strategy<Value = Hostile> {
    prop_oneof![
        (kind(), 0usize..1000).prop_map(|(k, n)| Hostile::Truncated(k, n)),
        (kind(), 0u8..6).prop_map(|(k, n)| Hostile::WrongShape(k, n)),
        (kind(), any::<bool>()).prop_map(|(k, b)| Hostile::Missing(k, b)),
        Just(Hostile::Unknown),
        (kind(), 0usize..6).prop_map(|(k, n)| Hostile::Dimension(k, n)),
        (kind(), 0u8..4, 0u8..5).prop_map(|(k, w, v)| Hostile::NonFinite(k, w, v)),
        (kind(), 0u8..5).prop_map(|(k, n)| Hostile::Stale(k, n)),
        kind().prop_map(Hostile::Large),
        (kind(), proptest::collection::vec(any::<u8>(), 0..64))
            .prop_map(|(k, b)| Hostile::Bytes(k, b)),
    ]
}

/// The payload of a bad sample on stream `s`, and the reason it must get (`None`: whatever
/// reason, as long as it is rejected). `None` overall when it cannot be made (nothing to be
/// stale against yet).
fn make_hostile(
    h: &Hostile,
    s: Option<&Stream>,
    t: f64,
) -> Option<(Kind, Vec<u8>, Option<Reason>)> {
    let good = |k: Kind| match k {
        Kind::Input => json!({"t": t, "u": [0.5]}).to_string(),
        Kind::Measurement => json!({"t": t, "y": [0.5, 1.5]}).to_string(),
    };
    let vec_field = |k: Kind| if k == Kind::Input { "u" } else { "y" };
    Some(match h {
        Hostile::Truncated(k, n) => {
            let g = good(*k);
            (
                *k,
                g.as_bytes()[..n % g.len()].to_vec(),
                Some(Reason::NotJson),
            )
        }
        Hostile::WrongShape(k, n) => {
            let f = vec_field(*k);
            let text = match n {
                0 => "[1, 2]".to_string(),
                1 => "42".to_string(),
                2 => "\"measurement\"".to_string(),
                3 => format!("{{\"t\": \"soon\", \"{f}\": [1, 2]}}"),
                4 => format!("{{\"t\": {t}, \"{f}\": 3}}"),
                _ => format!("{{\"t\": {t}, \"{f}\": [1, true]}}"),
            };
            (*k, text.into_bytes(), Some(Reason::WrongType))
        }
        Hostile::Missing(k, drop_t) => {
            let f = vec_field(*k);
            let text = if *drop_t {
                format!("{{\"{f}\": [1, 2]}}")
            } else {
                format!("{{\"t\": {t}}}")
            };
            (*k, text.into_bytes(), Some(Reason::MissingField))
        }
        Hostile::Unknown => (
            Kind::Input,
            json!({"t": t, "u": [0.5], "extra": 1})
                .to_string()
                .into_bytes(),
            Some(Reason::UnknownField),
        ),
        Hostile::Dimension(k, n) => {
            let (right, f) = if *k == Kind::Input {
                (1, "u")
            } else {
                (2, "y")
            };
            let len = if *n == right { right + 1 } else { *n };
            let v: Vec<f64> = (0..len).map(|i| i as f64).collect();
            let text = match k {
                Kind::Input => json!({"t": t, f: v}),
                // A measurement's optional u of the wrong length, or y.
                Kind::Measurement if *n == 5 => json!({"t": t, "y": [1, 2], "u": [1, 2]}),
                Kind::Measurement => json!({"t": t, f: v}),
            };
            (
                *k,
                text.to_string().into_bytes(),
                Some(Reason::WrongDimension),
            )
        }
        Hostile::NonFinite(k, which, token) => {
            let tok = ["null", "\"NaN\"", "1e999", "\"-inf\"", "-1e400"][*token as usize];
            let tok_t = if *token == 0 { "1e999" } else { tok }; // t: null is not a number either
            let text = match (k, which) {
                (_, 0) => format!("{{\"t\": {tok_t}, \"{}\": [1, 2]}}", vec_field(*k))
                    .replace("[1, 2]", if *k == Kind::Input { "[1]" } else { "[1, 2]" }),
                (Kind::Input, _) => format!("{{\"t\": {t}, \"u\": [{tok}]}}"),
                (Kind::Measurement, 1) => format!("{{\"t\": {t}, \"y\": [{tok}, 0]}}"),
                (Kind::Measurement, 2) => format!("{{\"t\": {t}, \"y\": [0, {tok}]}}"),
                (Kind::Measurement, _) => format!("{{\"t\": {t}, \"y\": [0, 1], \"u\": [{tok}]}}"),
            };
            (*k, text.into_bytes(), Some(Reason::NonFinite))
        }
        Hostile::Stale(k, n) => {
            let s = s?;
            let last = match k {
                Kind::Input => s.last_input_t?,
                Kind::Measurement => s.last_measurement_t?,
            };
            let back = [0.0, 1e-12, 4e-10, 0.05, 1e6][*n as usize];
            (*k, good_at(*k, last - back), Some(Reason::TimeOrder))
        }
        Hostile::Large(k) => {
            let mut text = good(*k);
            text.insert_str(1, &" ".repeat(MAX_PAYLOAD));
            (*k, text.into_bytes(), Some(Reason::TooLarge))
        }
        Hostile::Bytes(k, b) => (*k, b.clone(), None),
    })
}

fn good_at(k: Kind, t: f64) -> Vec<u8> {
    match k {
        Kind::Input => json!({"t": t, "u": [0.5]}),
        Kind::Measurement => json!({"t": t, "y": [0.5, 1.5]}),
    }
    .to_string()
    .into_bytes()
}

/// A key whose stream chunk is not a valid stream id.
fn bad_key() -> impl Strategy<Value = String> {
    let bad = prop_oneof![
        Just("*"),
        Just("**"),
        Just("$*"),
        Just("#"),
        Just("?"),
        Just("a/b")
    ];
    ("[a-z]{0,4}", bad, "[a-z]{0,4}", kind(), 0u8..6).prop_map(|(a, b, c, k, form)| {
        let sfx = k.suffix();
        match form {
            0 | 1 => format!("{PREFIX}/{a}{b}{c}/{sfx}"),
            2 => format!("other/{a}{c}x/{sfx}"),
            3 => format!("{PREFIX}/{}/{sfx}", "x".repeat(300)),
            4 => format!("{PREFIX}/@{c}/{sfx}"),
            _ => format!("{PREFIX}//{sfx}"),
        }
    })
}

/// A stream's pairing outcome, replayed alone on the same virtual timeline.
fn solo(model: &Model, id: &str, timeline: &[(u64, Option<(Kind, String)>)]) -> (Vec<Ready>, u64) {
    let mut h = Harness::new(model);
    h.stream(id);
    for (delay, ev) in timeline {
        h.tick(*delay);
        if let Some((kind, payload)) = ev {
            h.handle(*kind, &key(id, *kind), payload.as_bytes())
                .expect("clean samples are accepted");
        }
    }
    h.flush();
    let s = &h.streams[id];
    (s.ready.clone(), s.accepted)
}

/// Runs the ready measurements through an estimator; every one must be accepted.
/// The fit's wall time (`micros`) is zeroed, the one field that differs between two runs.
fn estimate(
    model: &Arc<Model>,
    cfg: &EstimatorConfig,
    ready: &[Ready],
    fit: bool,
) -> Vec<Estimate> {
    let mut est = Estimator::new("s", model.clone(), cfg.clone());
    ready
        .iter()
        .map(|r| {
            let mut e = est
                .step(r.t, &r.u, &r.y, fit)
                .expect("the intake's checks are the estimator's");
            if let Some(f) = e.fit.as_mut() {
                f.micros = 0;
            }
            e
        })
        .collect()
}

fn assert_finite(e: &Estimate) {
    let all = e.parameters.values().chain(&e.state.x).chain(&e.state.var);
    for v in all {
        assert!(v.is_finite(), "non-finite number in {e:?}");
    }
}

/// Where hostile samples go in the mixed run.
#[derive(Debug, Clone)]
enum Target {
    /// Stream `a` or `b`.
    Stream(bool),
    /// A key without a valid stream id (the payload is a good sample).
    BadKey(String),
}

fn target() -> impl Strategy<Value = Target> {
    prop_oneof![
        3 => any::<bool>().prop_map(Target::Stream),
        1 => bad_key().prop_map(Target::BadKey),
    ]
}

/// Interleaves two clean streams with hostile samples on a shared virtual timeline, and checks
/// each stream against a solo replay of its clean samples. Returns the ready measurements of
/// `a` and of its solo replay.
fn mixed_run(
    model: &Arc<Model>,
    a: &[Event],
    b: &[Event],
    bad: &[(usize, Target, Hostile, u64)],
    order: &[bool],
) -> Result<(Vec<Ready>, Vec<Ready>), TestCaseError> {
    let mut h = Harness::new(model);
    let (mut ia, mut ib) = (0, 0);
    // Per stream, the timeline of (delay, own clean sample) for its solo replay.
    let mut tl_a: Vec<(u64, Option<(Kind, String)>)> = vec![];
    let mut tl_b = tl_a.clone();
    let mut expected: [BTreeMap<Reason, u64>; 2] = Default::default();
    let mut expected_bad_key = 0;
    let mut bad = bad.to_vec();
    bad.sort_by_key(|x| x.0);
    let mut bad = bad.into_iter().peekable();
    let mut step = 0;
    let mut pick = order.iter().cycle();
    while ia < a.len() || ib < b.len() {
        while let Some((_, target, hst, delay)) = bad.next_if(|x| x.0 <= step) {
            h.tick(delay);
            tl_a.push((delay, None));
            tl_b.push((delay, None));
            let t = 1000.0 + step as f64;
            match target {
                Target::Stream(on_a) => {
                    let id = if on_a { "a" } else { "b" };
                    let Some((kind, payload, reason)) = make_hostile(&hst, h.streams.get(id), t)
                    else {
                        continue;
                    };
                    let got = h.handle(kind, &key(id, kind), &payload);
                    let Err(Some(r)) = got else {
                        return Err(TestCaseError::fail(format!("{hst:?} on {id}: {got:?}")));
                    };
                    if let Some(want) = reason {
                        prop_assert_eq!(
                            r,
                            want,
                            "{:?} → {:?}",
                            hst,
                            String::from_utf8_lossy(&payload)
                        );
                    }
                    *expected[!on_a as usize].entry(r).or_default() += 1;
                }
                Target::BadKey(k) => {
                    let kind = if k.ends_with("input") {
                        Kind::Input
                    } else {
                        Kind::Measurement
                    };
                    prop_assert_eq!(h.handle(kind, &k, &good_at(kind, t)), Err(None), "{}", k);
                    expected_bad_key += 1;
                }
            }
        }
        let take_a = ib >= b.len() || (ia < a.len() && *pick.next().unwrap());
        let (ev, id) = if take_a {
            ia += 1;
            (&a[ia - 1], "a")
        } else {
            ib += 1;
            (&b[ib - 1], "b")
        };
        h.tick(ev.delay_ms);
        let own = Some((ev.kind, ev.payload.clone()));
        let (mine, other) = if take_a {
            (&mut tl_a, &mut tl_b)
        } else {
            (&mut tl_b, &mut tl_a)
        };
        mine.push((ev.delay_ms, own));
        other.push((ev.delay_ms, None));
        let got = h.handle(ev.kind, &key(id, ev.kind), ev.payload.as_bytes());
        prop_assert_eq!(got, Ok(()), "clean {:?} on {}", ev, id);
        step += 1;
    }
    h.flush();
    prop_assert_eq!(h.bad_key, expected_bad_key);
    let mut ready_a = vec![];
    for (i, (id, tl)) in [("a", &tl_a), ("b", &tl_b)].into_iter().enumerate() {
        let Some(s) = h.streams.get(id) else {
            prop_assert!(expected[i].is_empty());
            continue;
        };
        prop_assert_eq!(&s.rejected, &expected[i], "stream {}", id);
        let (ready, accepted) = solo(model, id, tl);
        prop_assert_eq!(s.accepted, accepted);
        prop_assert_eq!(&s.ready, &ready, "stream {}", id);
        if id == "a" {
            ready_a = ready;
        }
    }
    prop_assert_eq!(h.streams.len(), 2, "no stream besides a and b");
    let mixed_a = h.streams["a"].ready.clone();
    Ok((mixed_a, ready_a))
}

fn hostiles(n: usize) -> impl Strategy<Value = Vec<(usize, Target, Hostile, u64)>> {
    proptest::collection::vec((0usize..60, target(), hostile(), 0u64..40), 0..n)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40_000))]

    /// Any bytes on any key (valid stream chunk or not), on an established stream: no panic,
    /// a counted reason, and the stream's pairing state unchanged.
    #[test]
    fn any_bytes_on_any_key_never_panic_and_are_counted(
        key in prop_oneof![
            Just("kfml/a/measurement".to_string()),
            Just("kfml/a/input".to_string()),
            "kfml/[a-c]{1,2}/(input|measurement)",
            "\\PC{0,24}",
        ],
        bytes in proptest::collection::vec(any::<u8>(), 0..200),
    ) {
        let model = robot();
        let mut h = Harness::new(&model);
        h.handle(Kind::Input, "kfml/a/input", &good_at(Kind::Input, 0.0)).unwrap();
        h.handle(Kind::Measurement, "kfml/a/measurement", &good_at(Kind::Measurement, 0.05)).unwrap();
        let before = format!("{:?}", h.streams["a"].pairing);
        let kind = if key.ends_with("input") { Kind::Input } else { Kind::Measurement };
        match h.handle(kind, &key, &bytes) {
            Ok(()) => {
                // Only a valid sample is accepted, and only on its own stream.
                let valid = match kind {
                    Kind::Input => parse_input(&bytes).is_ok(),
                    Kind::Measurement => parse_measurement(&bytes).is_ok(),
                };
                prop_assert!(valid);
            }
            Err(None) => {
                prop_assert!(stream_id(PREFIX, &key).is_err());
                prop_assert_eq!(h.bad_key, 1);
                prop_assert_eq!(format!("{:?}", h.streams["a"].pairing), before);
            }
            Err(Some(_)) => {
                let id = stream_id(PREFIX, &key).unwrap();
                let total: u64 = h.streams[id].rejected.values().sum();
                prop_assert_eq!(total, 1);
                prop_assert_eq!(format!("{:?}", h.streams["a"].pairing), before);
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(50_000))]

    /// Two clean streams interleaved with hostile samples on both and on bad keys: every bad
    /// sample is rejected and counted under its reason on its own stream (or as `bad_key`),
    /// and each stream's paired measurements (what its estimator gets: t, u, y, held) equal
    /// those of its clean samples replayed alone on the same clock.
    #[test]
    fn hostile_samples_are_counted_by_reason_and_touch_nothing(
        a in clean_stream(20),
        b in clean_stream(8),
        bad in hostiles(16),
        order in proptest::collection::vec(any::<bool>(), 1..8),
    ) {
        let model = robot();
        // The estimator is deterministic: equal paired measurements give equal estimates (the
        // full estimator is compared in `estimates_after_bad_samples_equal_the_clean_stream`).
        let (mixed, clean) = mixed_run(&model, &a, &b, &bad, &order)?;
        prop_assert_eq!(mixed, clean);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(10_000))]

    /// Timestamps of any spacing — repeats, steps back, steps below the 1 ns resolution, huge
    /// jumps — are accepted exactly when after the last accepted one by at least the
    /// resolution; every accepted measurement is taken by the estimator and its estimates stay
    /// finite, with or without the gap rule.
    #[test]
    fn timestamps_accepted_iff_after_the_last_and_never_break_the_estimator(
        t0 in prop_oneof![-1e6f64..1e6, Just(0.0), Just(1e15)],
        steps in proptest::collection::vec(
            prop_oneof![
                4 => prop_oneof![Just(0.1), Just(0.05), Just(0.2), Just(0.13)],
                1 => Just(0.0), 1 => Just(1e-12), 1 => Just(4e-10), 1 => Just(2e-9),
                1 => -1.0f64..0.0, 1 => 60.0f64..600.0, 1 => Just(1e12), 1 => Just(1e300),
            ],
            1..30,
        ),
        with_input in proptest::collection::vec(any::<bool>(), 30),
        gap_rule in any::<bool>(),
    ) {
        let model = robot();
        let mut h = Harness::new(&model);
        let mut t = t0;
        let (mut last_m, mut last_i): (Option<f64>, Option<f64>) = (None, None);
        let mut accepted = 0u64;
        let mut stale = [0u64; 2];
        for (i, step) in steps.iter().enumerate() {
            t += step;
            if !t.is_finite() {
                break;
            }
            let after = |last: Option<f64>| last.is_none_or(|l| (t - l) / 1e-9 >= 0.5 + 1e-6);
            let exact = |last: Option<f64>| last.is_some_and(|l| ((t - l) / 1e-9 - 0.5).abs() < 1e-6);
            if exact(last_m) || exact(last_i) {
                continue; // on the rounding boundary of the resolution: either answer is right
            }
            if with_input[i] {
                let got = h.handle(Kind::Input, "kfml/s/input", &good_at(Kind::Input, t));
                if after(last_i) {
                    prop_assert_eq!(got, Ok(()));
                    last_i = Some(t);
                } else {
                    prop_assert_eq!(got, Err(Some(Reason::TimeOrder)));
                    stale[0] += 1;
                }
            }
            let got = h.handle(Kind::Measurement, "kfml/s/measurement", &good_at(Kind::Measurement, t));
            if after(last_m) {
                prop_assert_eq!(got, Ok(()));
                last_m = Some(t);
                accepted += 1;
            } else {
                prop_assert_eq!(got, Err(Some(Reason::TimeOrder)));
                stale[1] += 1;
            }
            h.tick(30);
        }
        h.flush();
        let Some(s) = h.streams.get("s") else { return Ok(()) };
        prop_assert_eq!(s.accepted, accepted);
        prop_assert_eq!(s.ready.len() as u64, accepted);
        prop_assert_eq!(s.rejected.get(&Reason::TimeOrder).copied().unwrap_or(0), stale[0] + stale[1]);
        let cfg = EstimatorConfig { window: 5, max_gap: if gap_rule { 50.0 } else { 0.0 }, ..Default::default() };
        for e in estimate(&model, &cfg, &s.ready, false) {
            assert_finite(&e);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1_000))]

    /// The full estimator (window N = 5, a fit on every sample once the window is full) over
    /// real data (case a) with hostile samples mixed in gives the clean stream's estimates, bit
    /// for bit.
    #[test]
    fn estimates_after_bad_samples_equal_the_clean_stream(
        k0 in 0usize..300,
        len in 6usize..14,
        bad in hostiles(10),
        order in proptest::collection::vec(any::<bool>(), 1..4),
        inputs_first in any::<bool>(),
    ) {
        let model = robot();
        let data = case_a();
        let end = (k0 + len).min(data.len());
        let mut a = vec![];
        for k in k0..end {
            let input = Event { kind: Kind::Input, payload: json!({"t": data.t[k], "u": [data.u[k]]}).to_string(), delay_ms: 5 };
            let meas = Event { kind: Kind::Measurement, payload: json!({"t": data.t[k], "y": &data.y[2 * k..2 * k + 2]}).to_string(), delay_ms: 5 };
            if inputs_first { a.extend([input, meas]); } else { a.extend([meas, input]); }
        }
        let b = a.iter().take(4).cloned().collect::<Vec<_>>();
        let (mixed, clean) = mixed_run(&model, &a, &b, &bad, &order)?;
        prop_assert_eq!(mixed.len(), end - k0);
        let cfg = EstimatorConfig { window: 5, ..Default::default() };
        let e_mixed = estimate(&model, &cfg, &mixed, true);
        let e_clean = estimate(&model, &cfg, &clean, true);
        prop_assert!(e_mixed.iter().filter(|e| e.fit.is_some()).count() >= 2);
        prop_assert_eq!(&e_mixed, &e_clean);
        e_mixed.iter().for_each(assert_finite);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(5_000))]

    #[test]
    fn well_formed_measurements_round_trip(t in -1e6f64..1e6, y in proptest::collection::vec(-1e9f64..1e9, 0..6)) {
        let text = serde_json::json!({"t": t, "y": y}).to_string();
        let m = parse_measurement(text.as_bytes()).expect("a well-formed measurement parses");
        prop_assert_eq!(m.t, t);
        prop_assert_eq!(m.y, y);
    }

    #[test]
    fn json_like_garbage_in_measurements_is_rejected_not_panicking(
        t in prop_oneof![Just("1.5".to_string()), Just("\"x\"".to_string()), Just("null".to_string()), Just("1e999".to_string()), Just("[]".to_string())],
        y in prop_oneof![Just("[1, 2]".to_string()), Just("[\"a\"]".to_string()), Just("{}".to_string()), Just("[1e999]".to_string()), Just("3".to_string())],
        extra in prop_oneof![Just("".to_string()), Just(", \"u\": [0.1]".to_string()), Just(", \"u\": \"x\"".to_string()), Just(", \"z\": 1".to_string())],
    ) {
        let text = format!("{{\"t\": {t}, \"y\": {y}{extra}}}");
        let _ = parse_measurement(text.as_bytes());
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2_000))]

    #[test]
    fn mutated_model_files_never_panic(pos in 0usize..2000, byte in any::<u8>()) {
        let mut text = include_str!("../../config/models/robot-joint.json").as_bytes().to_vec();
        let i = pos % text.len();
        text[i] = byte;
        if let Ok(s) = String::from_utf8(text) {
            if let Err(e) = Model::from_json(&s, "mutated.json") {
                prop_assert!(e.to_string().starts_with("mutated.json"), "{}", e);
            }
        }
    }
}
