//! What every method shares: time integrators, interpolation kernels,
//! grids, particle-mesh transfers, remeshing, FFT Poisson solvers, finite
//! differences, direct and fast Biot-Savart summation, and a seeded PRNG.
//!
//! **Invariant:** nothing here knows of scenes, jobs, tokio, tonic, axum or MCAP.
pub mod biot_savart;
pub mod finite_difference;
pub mod fmm2d;
pub mod grid;
pub mod integrators;
pub mod interpolation;
pub mod m4;
pub mod parallel;
pub mod poisson;
pub mod quadtree;
pub mod remesh;
pub mod rng;
pub mod treecode2d;
