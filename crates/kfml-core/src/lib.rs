//! # kfml-core — the KF-ML estimation core, with no I/O
//!
//! kfml implements "Joint Parametric Fault Diagnosis and State Estimation Using KF-ML Method"
//! (Sun & Yang): a Kalman filter plus maximum likelihood over a sliding window, re-fitted on every
//! new sample, on a continuous–discrete linear SDE model of a machine
//!
//! ```text
//! dx = (A(p) x + B(p) u) dt + G(p) dW,      y_k = C(p) x(t_k) + D(p) u(t_k) + v_k,  v_k ~ N(0, R(p))
//! ```
//!
//! with n states, m inputs, r outputs, q Brownian motions and a parameter vector p in the order of
//! the model file. The window holds the N newest measurements; k indexes samples, M the newest.
//!
//! ## Layout
//!
//! The estimation core does no I/O (no files, no Zenoh, no tokio):
//! - [`model`]: model files as data — matrices whose entries are numbers or expressions, their
//!   values and symbolic derivatives at a parameter point, parameter domains and transforms;
//! - [`discretize`]: exact discretisation Φ, Γ, Qd per sampling interval, cached per dt;
//! - [`filter`]: the filter step — time update, measurement update (Cholesky of S, Joseph form) —
//!   written once over nalgebra's dimension types, in the window pass's fast arithmetic and the
//!   running filter's reference one, and on a heap [`filter::Gaussian`];
//! - [`kernel`]: the step's small dense products (fused multiply-adds in the AVX2 variant), S⁻¹
//!   from the Cholesky factor, the factored Joseph product;
//! - [`pass`]: the window filter pass, the one recursion over a span — with or without the
//!   parameter sensitivities, its trace, each sample's innovation and factor for callers — on
//!   stack matrices for the common model sizes, on heap matrices otherwise;
//! - [`likelihood`]: the window NLL and its exact gradient (the model, its derivatives and the
//!   discretisations at p, then one [`pass`]);
//! - [`fit`]: BFGS (argmin) over unconstrained coordinates, standard errors from the Hessian;
//! - [`smoother`]: the RTS smoother over the window;
//! - [`stats`]: the quantile rule of the printed figures;
//! - [`adequacy`]: whether the model at p̂ explains the window (NIS and whiteness tests);
//! - [`detect`]: the fault decision (the paper's threshold rule, Wald, likelihood ratio);
//! - [`isolate`]: which parameters changed and when — the change-point search of the `lrt`
//!   decision;
//! - [`baseline`]: a stream's learnt healthy baseline — the reference parameters and spread the
//!   decision tests against instead of the model file's nominal values;
//! - [`estimator`]: one stream — window, running filter, window prior, warm start → [`wire::Estimate`];
//! - [`monitor`]: the stream's outputs as values — estimates with their `seq` and fault events;
//! - [`sink`]: where outputs go — the [`sink::OutputSink`] trait and the JSON-lines writer;
//! - [`settings`]: the estimator settings as written in a config file or given as flags, validated;
//! - [`sim`]: the simulator of the model class and scenario files;
//! - [`data`], [`wire`]: CSV data and the JSON payloads of the wire contract;
//! - [`keys`]: the Zenoh key expressions of the wire contract and the checks of a prefix and a
//!   stream id.
//!
//! The shell around it is other crates: `kfml-io` (loading files, the Zenoh flags, logging,
//! publishing simulated streams), `kfml` (the command, its config file, the Zenoh daemon) and
//! `sim-publisher`. Nothing here depends on them.
//!
//! ## The paper's equations and where they are implemented
//!
//! | paper | what | implemented by |
//! |---|---|---|
//! | (1), (10) | the SDE model and the robot joint | [`model::Model`], `config/models/robot-joint.json` |
//! | (3) time update | x⁻ = Φx + Γu, P⁻ = ΦPΦᵀ + Qd (exact, not the paper's Euler step) | [`discretize::Discretizer`], [`filter::time_update`] |
//! | (3) innovation covariance, gain | S = CP⁻Cᵀ + R, K = P⁻CᵀS⁻¹ | [`filter::measure`] |
//! | (4) measurement update | r = y − Cx⁻ − Du, x = x⁻ + Kr, P (Joseph form) | [`filter::measure`], [`filter::correct`] (both: [`filter::update`]) |
//! | (5) window likelihood | Σ ½rᵀS⁻¹r + ½ ln det S + (r/2) ln 2π | [`pass::run`], by [`likelihood::WindowLikelihood::nll`], gradient [`likelihood::WindowLikelihood::nll_grad`] |
//! | (6) ML estimate | p̂ = argmin NLL (BFGS, warm-started) | [`fit::fit_window`], driven per sample by [`estimator::Estimator::step`] |
//! | §3.3 fault decision | threshold rule (and calibrated tests) | [`detect::Detector`] |
//! | (7) Kalman smoother | RTS over the window with p̂ | [`smoother::rts`] |
//! | §3.5 the whole loop | window prior, fit, smoother, decision, running filter | [`estimator::Estimator`] |
//!
//! Departures from the paper, all from the specification: exact discretisation (the paper's Euler
//! step is unstable at dt = 0.1 for the robot's ≈ 45 rad/s mode), the NLL constant is (r/2) ln 2π,
//! the corrected A(4,3) entry of the robot joint, and a second window prior (`refilter`, the
//! default) that does not lag behind parameter changes like the paper's (`running`).
// Numerical code: `!(a < b)` is deliberate where NaN must count as "not less" (a failed
// evaluation), and index loops over matrix dimensions read like the equations they implement.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod adequacy;
pub mod baseline;
pub mod data;
pub mod detect;
pub mod discretize;
pub mod estimator;
pub mod filter;
pub mod fit;
pub mod isolate;
pub mod kernel;
pub mod keys;
pub mod likelihood;
pub mod model;
pub mod monitor;
pub mod pass;
pub mod settings;
pub mod sim;
pub mod sink;
pub mod smoother;
pub mod stats;
pub mod wire;

#[cfg(test)]
pub(crate) mod testdata;
