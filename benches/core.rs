//! Criterion benchmarks of the estimation core on the robot joint (case a data, seed 1).
//!
//! `cargo bench --bench core`. Inputs are the shipped reference data; setup (model, priors,
//! warm-start state) is outside the timed part.

use std::hint::black_box;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use kfml_core::data::{parse_csv, DataSet};
use kfml_core::discretize::{discretize, Discretizer};
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::fit::{fit_window, FitOptions};
use kfml_core::likelihood::{Span, Trace, WindowLikelihood, WindowPrior};
use kfml_core::model::Model;

fn setup() -> (Model, DataSet) {
    let model = Model::from_json(
        include_str!("../config/models/robot-joint.json"),
        "robot-joint.json",
    )
    .unwrap();
    let data = parse_csv(
        include_str!("../tests/data/case_a_seed1.data.csv"),
        &model,
        "case_a",
    )
    .unwrap();
    (model, data)
}

fn span(data: &DataSet, s: usize, n: usize) -> Span<'_> {
    Span {
        t: &data.t[s..s + n],
        u: &data.u[s..s + n],
        y: &data.y[2 * s..2 * (s + n)],
        nll_from: 0,
    }
}

fn prior(model: &Model) -> WindowPrior {
    WindowPrior::initial(model)
}

fn bench_discretize(c: &mut Criterion) {
    let (model, _) = setup();
    let sys = model.matrices(&[1.2, 3.0]);
    c.bench_function("discretize/exact (expm, Van Loan)", |b| {
        b.iter(|| discretize(black_box(&sys), 0.1))
    });
    let mut cached = Discretizer::new(true);
    cached.discretize(&sys, 0.1);
    c.bench_function("discretize/cached per dt", |b| {
        b.iter(|| cached.discretize(black_box(&sys), 0.1))
    });
}

fn bench_nll(c: &mut Criterion) {
    let (model, data) = setup();
    let pr = prior(&model);
    let mut lik = WindowLikelihood::new(&model);
    let mut g = c.benchmark_group("window NLL");
    for n in [10usize, 30, 100] {
        g.bench_with_input(BenchmarkId::new("nll", n), &n, |b, &n| {
            b.iter(|| {
                lik.nll(&model, black_box(&[1.0, 1.0]), &pr, span(&data, 0, n), None)
                    .unwrap()
            })
        });
        g.bench_with_input(BenchmarkId::new("nll+gradient", n), &n, |b, &n| {
            let mut grad = [0.0; 2];
            b.iter(|| {
                lik.nll_grad(
                    &model,
                    black_box(&[1.0, 1.0]),
                    &pr,
                    span(&data, 0, n),
                    &mut grad,
                    None,
                )
                .unwrap()
            })
        });
    }
    g.finish();
}

fn bench_fit(c: &mut Criterion) {
    let (model, data) = setup();
    let model = Arc::new(model);
    // Warm state: an estimator that has seen the first 99 samples; each iteration fits the
    // window ending at sample 99 from the estimate at 98 (cloned, so every fit is the same).
    for (n, prior) in [(30usize, "refilter"), (30, "running"), (10, "refilter")] {
        let cfg = EstimatorConfig {
            window: n,
            prior: prior.parse().unwrap(),
            ..Default::default()
        };
        let mut est = Estimator::new("bench", model.clone(), cfg);
        for k in 0..99 {
            est.step(
                data.t[k],
                &data.u[k..k + 1],
                &data.y[2 * k..2 * k + 2],
                true,
            )
            .unwrap();
        }
        c.bench_function(
            &format!("warm window step with fit (N = {n}, {prior})"),
            |b| {
                b.iter_batched(
                    || est.clone(),
                    |mut e| {
                        e.step(data.t[99], &data.u[99..100], &data.y[198..200], true)
                            .unwrap()
                    },
                    criterion::BatchSize::SmallInput,
                )
            },
        );
    }
    let mut lik = WindowLikelihood::new(&model);
    let pr = prior(&model);
    c.bench_function("cold fit_window (N = 30, first window)", |b| {
        b.iter(|| {
            fit_window(
                &model,
                &mut lik,
                &pr,
                span(&data, 0, 30),
                &model.initial(),
                None,
                &FitOptions::default(),
            )
        })
    });
}

fn bench_smoother(c: &mut Criterion) {
    let (model, data) = setup();
    let mut lik = WindowLikelihood::new(&model);
    let mut trace = Trace::default();
    lik.nll(
        &model,
        &[1.0, 1.0],
        &prior(&model),
        span(&data, 0, 30),
        Some(&mut trace),
    )
    .unwrap();
    c.bench_function("RTS smoother (N = 30)", |b| {
        b.iter(|| kfml_core::smoother::rts(black_box(&trace), 0))
    });
    c.bench_function("RTS smoother, means only (N = 30)", |b| {
        b.iter(|| kfml_core::smoother::rts_means(black_box(&trace), 0))
    });
}

criterion_group!(
    benches,
    bench_discretize,
    bench_nll,
    bench_fit,
    bench_smoother
);
criterion_main!(benches);
