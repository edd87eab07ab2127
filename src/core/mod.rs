//! What every method shares: time integrators (and, as the method families
//! land, kernels, particle-mesh interpolation, remeshing, neighbour search,
//! grids and FFT Poisson solvers, fast summation).
//!
//! **Invariant:** nothing here knows of scenes, jobs, tokio, tonic, axum or MCAP.
pub mod integrators;
