//! What every method shares: time integrators, interpolation kernels,
//! grids, particle-mesh transfers, remeshing, FFT Poisson solvers, finite
//! differences, direct and fast Biot-Savart summation, run-time vector
//! instruction-set dispatch, SPH kernels and cell-list
//! neighbour search, level-set reinitialisation, regularised delta functions
//! and interface geometry, and a seeded PRNG.
//!
//! **Invariant:** nothing here knows of scenes, jobs, tokio, tonic, axum or MCAP.
pub mod biot_savart;
pub mod delta;
pub mod finite_difference;
pub mod fmm2d;
pub mod geometry;
pub mod grid;
pub mod integrators;
pub mod interpolation;
pub mod isa;
pub mod m4;
pub mod neighbours;
pub mod parallel;
pub mod poisson;
pub mod quadtree;
pub mod reinitialize;
pub mod remesh;
pub mod rng;
pub mod sph_kernels;
pub mod treecode2d;
