//! End-to-end tests: real servers on 127.0.0.1:0 with temporary data
//! directories, driven through real gRPC and HTTP clients.

/// Shared harness: starting servers, scenes, plain HTTP.
mod harness;

/// `partiflow bench`: accuracy sweeps, orders, stability classes.
mod bench;
/// The dashboard, JSON routes, health, metrics, reflection.
mod http;
/// The job path: submit, stream, download, decode; cancel; bad input.
mod jobs;
/// Jobs and results across restarts and crashes.
mod restart;
