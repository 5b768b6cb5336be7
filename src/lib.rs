//! kfml: online parametric fault diagnosis with the KF-ML method.
pub mod data;
pub mod discretize;
pub mod filter;
pub mod likelihood;
pub mod model;

#[cfg(test)]
pub(crate) mod testdata;
