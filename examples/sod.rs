//! Sod shock tube at several resolutions and method settings: L1(rho) at
//! t = 0.2 against the exact solution, and the convergence order.
//! `cargo run --release --example sod -- [method toml lines...]`
use partiflow::scene::Scene;
use partiflow::solvers::driver::{run, Plan};
use partiflow::solvers::sph::gas1d::{Gas1d, Gas1dConfig};
use std::sync::atomic::AtomicBool;

fn main() {
    let method: String = std::env::args().skip(1).collect::<Vec<_>>().join("\n");
    let mut prev: Option<f64> = None;
    for n in [320.0, 640.0, 1280.0, 2560.0] {
        let s = Scene::parse(&format!(
            "name = \"sod\"\nsolver = \"sph1d\"\npreset = \"sod_shock_tube\"\n[resolution]\nh = {}\n[time]\nend = 0.2\n[method]\n{method}",
            1.0 / n
        ))
        .unwrap();
        let mut g = Gas1d::new(Gas1dConfig::from_scene(&s).unwrap());
        let t0 = std::time::Instant::now();
        let plan = Plan {
            frame_times: vec![0.0, 0.2],
            dt: None,
            fields: vec![],
        };
        let r = run(
            &mut g,
            &plan,
            &mut Vec::new(),
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .unwrap();
        let (l1, l2) = g.density_error().unwrap();
        let order = prev.map(|p| (p / l1).log2()).unwrap_or(f64::NAN);
        println!(
            "particles {:5}  steps {:5}  L1 {l1:.4e}  L2 {l2:.4e}  order {order:.2}  wall {:.2}s",
            (n * 0.5 * 9.0 / 8.0) as usize,
            r.steps,
            t0.elapsed().as_secs_f64()
        );
        prev = Some(l1);
    }
}
