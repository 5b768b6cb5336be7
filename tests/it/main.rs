//! kfml's integration tests as one test binary (Zenoh linked into tests once): the CLI run as a
//! child process, the daemon and sim-publisher over Zenoh sessions on loopback (each test on its
//! own port, multicast scouting off), accuracy against the reference implementation, property
//! tests of the intake. Run one group with `cargo test --release --test it serve_floods`.

mod accuracy;
mod cli;
mod common;
mod dashboard;
mod dc_motor;
mod fit_cli;
mod intake_props;
mod numerical_faults;
mod python_client;
mod ros2_real;
mod serve_auth;
mod serve_bad_samples;
mod serve_baseline;
mod serve_floods;
mod serve_numerical_faults;
mod serve_restarts;
mod serve_ros2;
mod serve_shutdown;
mod serve_sim;
mod ux;
