//! 3D dam break throughput of salva3d's DFSPH, the peer of
//! `examples/bench_dam3d.rs` (not part of CI).
//!
//! Same geometry and lattice as the `dam_break` preset of `sph3d`: a water
//! column of 1 x 2 x 1 m (`round(1 / dx)` x `round(2 / dx)` x `round(1 /
//! dx)` particles at `(i + 1/2) dx`) at the left wall of a 5 x 3 x 1 m tank
//! with an open top, whose walls are the same `layers` (default 3) lattice
//! layers of boundary particles (salva computes their volumes, Akinci et
//! al. 2012). Particle radius `dx / 2`, kernel radius `2.6 dx` (that of
//! `sph3d`: Wendland support `2 h`, `h = 1.3 dx`), rest density 1000,
//! gravity 9.81, DFSPH with the density tolerance 0.05 % (salva's
//! `max_density_error` is a fraction; its divergence tolerance 0.1 % per
//! step, as SPlisHSPlasH's), a fixed time step `dt` (one substep
//! per step) and no viscosity. salva computes in `f32`.
//!
//! Prints the fluid and wall particle counts and fluid particle-steps per
//! second by wall clock and by CPU time (user + system, all threads).
//!
//! Run, from this folder (2 threads):
//!
//! ```text
//! RAYON_NUM_THREADS=2 cargo run --release -- <dx> <dt> [steps] [layers]
//! ```
use nalgebra::Vector3;
use salva3d::object::interaction_groups::InteractionGroups;
use salva3d::object::{Boundary, Fluid};
use salva3d::solver::{DFSPHSolver, DfsphParameters};
use salva3d::LiquidWorld;

/// CPU seconds of this process (user + system) from `/proc/self/stat`.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the command name (which ends with ')'): utime, stime are 14 and 15.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |k: usize| {
        f.get(k - 3)
            .and_then(|s| s.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(14) + ticks(15)) / 100.0
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |k: usize, d: f64| args.get(k).and_then(|s| s.parse().ok()).unwrap_or(d);
    let dx = num(0, 0.0588);
    let dt = num(1, 0.002) as f32;
    let steps = num(2, 20.0) as usize;
    let layers = num(3, 3.0) as i64;
    let count = |len: f64| (len / dx).round() as i64;
    let lat = |i: i64| ((i as f64 + 0.5) * dx) as f32;
    let mut fluid = Vec::new();
    for k in 0..count(1.0) {
        for j in 0..count(2.0) {
            for i in 0..count(1.0) {
                fluid.push(Vector3::new(lat(i), lat(j), lat(k)));
            }
        }
    }
    let nt = [count(5.0), count(3.0), count(1.0)];
    let mut walls = Vec::new();
    for k in -layers..nt[2] + layers {
        for j in -layers..nt[1] {
            for i in -layers..nt[0] + layers {
                let outside = i < 0 || j < 0 || k < 0 || i >= nt[0] || k >= nt[2];
                if outside {
                    walls.push(Vector3::new(lat(i), lat(j), lat(k)));
                }
            }
        }
    }
    let (n_fluid, n_walls) = (fluid.len(), walls.len());
    let params = DfsphParameters {
        min_pressure_iter: 2,
        max_pressure_iter: 100,
        max_density_error: 0.0005,
        min_divergence_iter: 1,
        max_divergence_iter: 100,
        max_divergence_error: 0.1,
    };
    let solver: DFSPHSolver = DFSPHSolver::with_parameters(params);
    let r = (0.5 * dx) as f32;
    let mut world = LiquidWorld::new(solver, r, 2.6, 1.0);
    let _ = world.add_fluid(Fluid::new(fluid, r, 1000.0, InteractionGroups::default()));
    let _ = world.add_boundary(Boundary::new(walls, InteractionGroups::default()));
    let g = Vector3::new(0.0, -9.81, 0.0);
    for _ in 0..3 {
        world.step(dt, &g);
    }
    let (t0, c0) = (std::time::Instant::now(), cpu_seconds());
    for _ in 0..steps {
        world.step(dt, &g);
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - c0;
    let ps = (n_fluid * steps) as f64;
    println!(
        "salva3d dfsph fluid {n_fluid} walls {n_walls} dt {dt:.3e}: {:.3e} fluid particle-steps/s wall, {:.3e} per CPU-second ({:.2} cores busy)",
        ps / wall,
        ps / cpu,
        cpu / wall
    );
}
