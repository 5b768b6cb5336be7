//! kfml: online parametric fault diagnosis with the KF-ML method.
pub mod cli;
pub mod data;
pub mod detect;
pub mod discretize;
pub mod estimator;
pub mod filter;
pub mod fit;
pub mod io;
pub mod likelihood;
pub mod model;
pub mod sim;
pub mod smoother;
pub mod wire;

#[cfg(test)]
pub(crate) mod testdata;
