//! # kfml — online parametric fault diagnosis with the KF-ML method, served over Zenoh
//!
//! The shell around the estimation core: the `kfml` command (serve, fit, simulate, eval, demo,
//! check, report), its config file and the Zenoh daemon.
//!
//! ## Layout
//!
//! The workspace's crates draw the boundaries, and the compiler keeps them:
//! - `kfml-core` (`crates/kfml-core`): the estimation core, no I/O — model, discretisation,
//!   filter, likelihood, fit, smoother, decision, estimator, simulator, CSV data, the wire
//!   payloads and key builders. It depends on no Zenoh, tokio, plotters or anyhow.
//! - `kfml-io` (`crates/kfml-io`): loading files, the Zenoh flags, logging, the shutdown
//!   signal and the publishing of simulated streams, shared by this crate and `sim-publisher`.
//! - `kfml` (this crate): [`cli`] and [`config`] (flags and the daemon's
//!   config file), [`service`] (the daemon: intake, input pairing, fit workers, publishing,
//!   status), [`calibrate`] (`kfml calibrate`, `kfml baseline`: baselines offline and from a
//!   daemon), [`dashboard`] (`kfml dashboard`: the fleet in a browser), [`demo`], [`eval`],
//!   [`check`] (`kfml check`: a model file's matrices and discretisation), [`report`]
//!   (`kfml report`: SVG figures of a run) and the `kfml` binary.
//! - `sim-publisher`: the companion publisher, over `kfml-core` and `kfml-io`.
//!
//! The paper's equations and the functions that implement them are tabled in `kfml-core`'s
//! crate docs.
// Numerical code: `!(a < b)` is deliberate where NaN must count as "not less" (a failed
// evaluation), and index loops over matrix dimensions read like the equations they implement.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod calibrate;
pub mod check;
pub mod cli;
pub mod config;
pub mod dashboard;
pub mod demo;
pub mod eval;
pub mod fleet_cli;
pub mod report;
pub mod ros2;
pub mod service;
