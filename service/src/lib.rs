//! rcp-service: the `rcpd` daemon as a library (the binary is a thin clap layer over
//! [`daemon::run`], so tests and other tools can start a daemon in-process too).
//!
//! - [`estimator`]: the [`estimator::Estimator`] trait and the `--estimator` registry.
//! - [`icp`]: the classical rigid ICP estimator.
//! - [`rcp`]: the RCP networks (scene flow and registration) with the shipped weights.
//! - [`daemon`]: receive loop, workers, stats.
//! - [`scheduler`]: the bounded work queue, round-robin and fair across clients.

pub mod daemon;
pub mod estimator;
pub mod icp;
pub mod rcp;
pub mod scheduler;
