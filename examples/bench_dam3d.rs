//! 3D dam break throughput of `sph3d` (`wcsph`): particle-steps per second
//! (fluid + wall particles) and the time of each stage, at about 1e4, 5e4
//! and 1e5 particles. Threads: set `RAYON_NUM_THREADS` (the issue asks 2).
//! `cargo run --release --example bench_dam3d -- [steps]`
use partiflow::scene::Scene;
use partiflow::solvers::sph::liquid::{Liquid, LiquidConfig};
use partiflow::solvers::Solver;

fn main() {
    let steps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    println!("threads {}", rayon::current_num_threads());
    println!(
        "{:>8} {:>8} {:>12} {:>10} {:>10} {:>10} {:>10}",
        "fluid", "total", "p-steps/s", "neigh %", "press %", "rates %", "integ %"
    );
    for dx in [1.0 / 12.0, 1.0 / 20.0, 1.0 / 26.0] {
        let text = format!(
            "name = \"b\"\nsolver = \"sph3d\"\npreset = \"dam_break\"\n[resolution]\nh = {dx}\n[time]\nend = 1.0"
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
        let start = std::time::Instant::now();
        for _ in 0..steps {
            let dt = s.stable_dt();
            s.step(dt);
        }
        let wall = start.elapsed().as_secs_f64();
        let t1 = s.stage_seconds();
        let pct = |k: usize| 100.0 * (t1[k] - t0[k]) / wall;
        println!(
            "{fluid:>8} {n:>8} {:>12.3e} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
            (n * steps) as f64 / wall,
            pct(0),
            pct(1),
            pct(2),
            pct(3)
        );
    }
}
