//! 3D dam break throughput of `sph3d`: particle-steps per second (fluid +
//! wall particles) and the share of each stage, for `wcsph` and `dfsph`.
//! Threads: set `RAYON_NUM_THREADS`.
//!
//! `cargo run --release --example bench_dam3d -- [steps] [method] [spacings]`
//! with `method` one of `wcsph`, `dfsph`, `both` (default) and `spacings` a
//! comma-separated list of `resolution.h` (default `0.0833,0.05,0.0385`,
//! about 1e4, 3.5e4 and 6.5e4 particles).
use partiflow::scene::Scene;
use partiflow::solvers::sph::liquid::{Liquid, LiquidConfig};
use partiflow::solvers::Solver;

fn main() {
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(20);
    let methods: Vec<&str> = match args.next().as_deref() {
        Some("wcsph") => vec!["wcsph"],
        Some("dfsph") => vec!["dfsph"],
        _ => vec!["wcsph", "dfsph"],
    };
    let spacings: Vec<f64> = args
        .next()
        .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| vec![1.0 / 12.0, 1.0 / 20.0, 1.0 / 26.0]);
    println!("threads {}", rayon::current_num_threads());
    for method in methods {
        for &dx in &spacings {
            let text = format!(
                "name = \"b\"\nsolver = \"sph3d\"\npreset = \"dam_break\"\n[resolution]\nh = {dx}\n[time]\nend = 1.0\n[method]\npressure = \"{method}\""
            );
            let scene = Scene::parse(&text).unwrap();
            let mut s = Liquid::<3>::new(LiquidConfig::<3>::from_scene(&scene).unwrap());
            let n = s.n_particles();
            let fluid = s.fluid_state().len();
            // Warm up into the flow, then time.
            for _ in 0..3 {
                let dt = s.stable_dt();
                s.step(dt);
            }
            let t0 = s.stage_seconds();
            let (mut iters, mut div) = (0, 0);
            let start = std::time::Instant::now();
            for _ in 0..steps {
                let dt = s.stable_dt();
                s.step(dt);
                let r = s.solve_report();
                iters += r.iterations;
                div += r.divergence_iterations;
            }
            let wall = start.elapsed().as_secs_f64();
            let t1 = s.stage_seconds();
            let stages: Vec<String> = t0
                .iter()
                .zip(&t1)
                .map(|((name, a), (_, b))| format!("{name} {:.1}%", 100.0 * (b - a) / wall))
                .collect();
            let solves = if method == "dfsph" {
                format!(
                    ", iterations {:.1} + {:.1} per step",
                    iters as f64 / steps as f64,
                    div as f64 / steps as f64
                )
            } else {
                String::new()
            };
            println!(
                "{method} fluid {fluid} total {n}: {:.3e} particle-steps/s, t = {:.3}{solves}; {}",
                (n * steps) as f64 / wall,
                s.time(),
                stages.join(", ")
            );
        }
    }
}
