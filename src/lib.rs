//! partiflow: a simulation service for particle methods in fluid mechanics.
//!
//! # Layout
//! Numerics at the bottom, the service on top; dependencies point down only.
//! - [`core`]: what every method shares (integrators, and as they land
//!   kernels, interpolation, remeshing, neighbour search, FFT Poisson).
//! - [`solvers`]: one module per method family behind the [`solvers::Solver`]
//!   trait, and the [`solvers::driver`] that runs any of them.
//! - [`scene`]: the scene format and its validation.
//! - [`output`]: MCAP logs of particle frames and diagnostics.
//! - [`jobs`]: job store, queue and worker pool.
//! - [`api`]: the gRPC service and the HTTP dashboard.
//! - [`bench`]: speed against accuracy, and stability maps.
//! - [`proto`]: generated API and schema types.
#![deny(missing_docs)]

pub mod api;
pub mod bench;
pub mod core;
pub mod jobs;
pub mod output;
pub mod proto;
pub mod scene;
pub mod solvers;

/// The crate version, as written into every MCAP file.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
