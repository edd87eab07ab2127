use super::*;
use crate::solvers::driver::{run, Outcome, Plan};
use std::sync::atomic::AtomicBool;

fn scene(solver: &str, preset: &str, body: &str) -> Scene {
    Scene::parse(&format!(
        "name = \"t\"\nsolver = \"{solver}\"\npreset = \"{preset}\"\n{body}"
    ))
    .unwrap()
}

fn build(solver: &str, preset: &str, body: &str) -> LevelSet {
    LevelSet::new(LevelSetConfig::from_scene(&scene(solver, preset, body)).unwrap())
}

/// Runs to `end` with frames at 0 and `end`; returns the outcome, the
/// final diagnostics and the number of steps.
fn run_to(s: &mut LevelSet, end: f64) -> (Outcome, Diagnostics, u64) {
    let plan = Plan {
        frame_times: vec![0.0, end],
        dt: None,
        fields: vec!["phi".into(), "curvature".into()],
    };
    let mut frames = Vec::new();
    let r = run(s, &plan, &mut frames, &AtomicBool::new(false), &mut |_| {}).unwrap();
    let d = frames.last().map(|f| f.1.clone()).unwrap_or_default();
    (r.outcome, d, s.steps)
}

#[test]
fn static_ellipse_interface_integrals() {
    // Random-ish centre and angle, h = 0.025.
    let mut s = build(
        "levelset2d",
        "ellipse",
        "[resolution]\nh = 0.025\n[params]\ncenter = [0.037, -0.052]\nangle = 0.61\n[time]\nend = 0",
    );
    let (outcome, d, _) = run_to(&mut s, 0.0);
    assert_eq!(outcome, Outcome::Completed);
    let exact_l = s.exact_interface_measure().unwrap();
    let exact_a = PI * 1.5 * 0.75;
    let (l, a) = (d.get("interface_length").unwrap(), d.get("area").unwrap());
    let (el, ea) = (
        ((l - exact_l) / exact_l).abs(),
        ((a - exact_a) / exact_a).abs(),
    );
    let shape = d.get("shape_error").unwrap();
    eprintln!(
        "ellipse h = 0.025: length error {el:.2e}, area error {ea:.2e}, shape error {shape:.4} h"
    );
    assert!(
        // The geometric delta (the default): the notes' smaller error at
        // this h is 2.7e-4.
        el < 1e-4 && ea < 1e-3 && shape < 0.02,
        "after reinitialisation: length error {el:.2e}, area error {ea:.2e}, shape error {shape:.4} h"
    );
}

#[test]
fn zalesak_disk_one_revolution_at_h_001() {
    let mut s = build(
        "levelset2d",
        "zalesak_disk",
        "[resolution]\nh = 0.01\n[time]\nend = 1.0",
    );
    let (outcome, d, steps) = run_to(&mut s, 1.0);
    assert_eq!(outcome, Outcome::Completed, "{d:?}");
    let (da, shape) = (d.get("area_change").unwrap(), d.get("shape_error").unwrap());
    eprintln!(
        "Zalesak: {steps} steps, cfl {:.2}, area change {:.3}%, shape error {shape:.4} h",
        d.get("cfl").unwrap(),
        100.0 * da
    );
    assert!(
        da.abs() <= 3e-3 && shape <= 0.1,
        "Zalesak after one revolution ({steps} steps, cfl {:.2}): area change {:.3}%, shape error {shape:.4} h, {} particles",
        d.get("cfl").unwrap(),
        100.0 * da,
        d.get("n_particles").unwrap()
    );
}

/// A ring 2.5 h wide, off the rotation axis, turned a quarter revolution:
/// its medial axis lies 1.25 h from both interfaces, inside the M4'
/// stencil of every interface node. Returns the area change.
fn thin_ring_area_change(sheet_fit: bool) -> (f64, u64) {
    let h = 1.0 / 128.0;
    let mut s = build(
        "levelset2d",
        "zalesak_disk",
        &format!("[resolution]\nh = {h}\n[method]\nsheet_fit = {sheet_fit}\nmarkers = false\n[time]\nend = 0.25"),
    );
    let (r0, w) = (0.12, 2.5 * h);
    let n = s.n;
    for i in 0..s.phi.len() {
        let x = s.config.node(n, i);
        let r = (x[0] - 0.5).hypot(x[1] - 0.68);
        s.phi[i] = (r0 - r).max(r - r0 - w);
    }
    s.emit();
    s.area0 = s.area();
    let exact = PI * ((r0 + w).powi(2) - r0 * r0);
    assert!(
        (s.area0 / exact - 1.0).abs() < 0.01,
        "ring area {} vs {exact}",
        s.area0
    );
    let (outcome, _, _) = run_to(&mut s, 0.25);
    assert_eq!(outcome, Outcome::Completed);
    (s.area() / s.area0 - 1.0, s.refitted as u64)
}

/// Without the refit the ring widens (the kink on its medial axis biases
/// M4'); with it the area holds. Measured at h = 1/128 over 16 steps:
/// see the bounds.
#[test]
fn a_thin_ring_keeps_its_width_with_the_sheet_fit() {
    let (plain, _) = thin_ring_area_change(false);
    let (fitted, refitted) = thin_ring_area_change(true);
    eprintln!(
        "ring 2.5 h wide, quarter turn: area change {:.2}% plain M4', {:.2}% with the sheet fit ({refitted} nodes refitted in the last step)",
        100.0 * plain,
        100.0 * fitted
    );
    assert!(refitted > 0, "no node refitted");
    assert!(
        fitted.abs() < 0.2 * plain.abs(),
        "sheet fit {:.2}% against plain M4' {:.2}%",
        100.0 * fitted,
        100.0 * plain
    );
}

/// Runs the single vortex (T = 8) to t = 8 at spacing `h`, with or without
/// the escaped markers; returns the area change, the shape error (in h),
/// the steps and the last cfl.
fn single_vortex_errors(h: f64, markers: bool) -> (f64, f64, u64, f64) {
    let mut s = build(
        "levelset2d",
        "single_vortex",
        &format!("[resolution]\nh = {h}\n[method]\nmarkers = {markers}\n[time]\nend = 8.0"),
    );
    let (outcome, d, steps) = run_to(&mut s, 8.0);
    assert_eq!(outcome, Outcome::Completed, "{d:?}");
    let (da, shape, cfl) = (
        d.get("area_change").unwrap(),
        d.get("shape_error").unwrap(),
        d.get("cfl").unwrap(),
    );
    eprintln!(
        "single vortex T = 8, h = {h}, markers {markers} ({steps} steps, cfl {cfl:.2}): area change {:.3}%, shape error {shape:.4} h",
        100.0 * da
    );
    (da, shape, steps, cfl)
}

/// The target at h = 1/128: |area change| <= 1% and shape error
/// <= 1 h (measured -0.67% and 0.19 h, 503 steps). The escaped markers
/// keep the spiral's tail, under a cell wide at t = T/2, and give it back
/// on the way home.
#[test]
fn single_vortex_at_h_1_128_meets_the_target() {
    let (da, shape, steps, _) = single_vortex_errors(0.0078125, true);
    assert!(
        da.abs() <= 0.01 && shape <= 1.0,
        "single vortex T = 8, h = 1/128 ({steps} steps): area change {:.3}%, shape error {shape:.4} h",
        100.0 * da
    );
}

/// The failure the markers remove: without them the grid drops the tail
/// where it thins under a cell (measured -7.5% and 1.52 h at h = 1/128;
/// +22% and 2.4 h without the sheet fit either).
#[test]
fn single_vortex_without_markers_loses_the_tail() {
    let (da, shape, _, _) = single_vortex_errors(0.0078125, false);
    assert!(
        da < -0.05 && shape > 1.2,
        "without markers: area change {:.3}%, shape error {shape:.4} h",
        100.0 * da
    );
}

/// h = 1/256 is better than the target and than h = 1/128: measured
/// -0.11% and 0.188 h against -0.67% and 0.191 h, so the symmetric
/// difference per perimeter, in length units, halves (about 20 s in the
/// test profile).
#[test]
fn single_vortex_at_h_1_256_is_better_than_at_1_128() {
    let (fine, coarse) = (0.00390625, 0.0078125);
    let (fine_da, fine_shape, steps, _) = single_vortex_errors(fine, true);
    assert!(
        fine_da.abs() <= 0.01 && fine_shape <= 1.0,
        "single vortex T = 8, h = 1/256 ({steps} steps): area change {:.3}%, shape error {fine_shape:.4} h",
        100.0 * fine_da
    );
    let (da, shape, _, _) = single_vortex_errors(coarse, true);
    assert!(
        fine_da.abs() < da.abs() && fine_shape * fine < 0.75 * shape * coarse,
        "h = 1/256 ({:.3}%, {fine_shape:.3} h) is not better than h = 1/128 ({:.3}%, {shape:.3} h)",
        100.0 * fine_da,
        100.0 * da
    );
}

#[test]
fn shrinking_circle_follows_the_exact_radius() {
    // r0 = 0.3, b = 1: r^2 = 0.09 - 2 t; at t = 0.02, r = 0.2236.
    let mut s = build(
        "levelset2d",
        "shrinking_circle",
        "[resolution]\nh = 0.015625\n[time]\nend = 0.02",
    );
    let (outcome, d, steps) = run_to(&mut s, 0.02);
    assert_eq!(outcome, Outcome::Completed, "{d:?}");
    let r = (d.get("area").unwrap() / PI).sqrt();
    let exact = (0.09f64 - 2.0 * 0.02).sqrt();
    let shape = d.get("shape_error").unwrap();
    eprintln!("shrinking circle: r {r:.5} vs {exact:.5} ({:.3} h), shape error {shape:.3} h, {steps} steps", (r - exact) / s.h());
    assert!(
        ((r - exact) / s.h()).abs() < 0.2 && shape < 0.15,
        "radius {r:.5} vs exact {exact:.5} ({:.3} h) after {steps} steps, shape error {shape:.3} h",
        (r - exact) / s.h()
    );
}

/// h = 1/32 (a radius of 4.8 cells) through the stretching phase; the
/// full period at this grid loses more than the guard's 25%.
#[test]
fn enright_sphere_at_a_small_grid() {
    let mut s = build(
        "levelset3d",
        "enright_sphere",
        "[resolution]\nh = 0.03125\n[time]\nend = 0.2",
    );
    let (outcome, d, steps) = run_to(&mut s, 0.2);
    assert_eq!(outcome, Outcome::Completed, "{d:?}");
    let dv = d.get("area_change").unwrap();
    eprintln!(
        "Enright h = 1/32, t = 0.2: {steps} steps, volume change {:.2}%",
        100.0 * dv
    );
    assert!(
        dv.abs() < 0.04
            && d.get("volume").unwrap() > 0.0
            && d.get("interface_area").unwrap() > 0.28,
        "Enright h = 1/32, t = 0.2 ({steps} steps): volume change {:.2}%, {d:?}",
        100.0 * dv
    );
}

#[test]
fn without_reinitialisation_or_with_a_thin_band_the_guard_fires() {
    for (method, expect) in [
        ("reinit = \"none\"", "band_too_thin"),
        ("band = 2.0", "band_too_thin"),
    ] {
        let mut s = build(
            "levelset2d",
            "single_vortex",
            &format!(
                "[resolution]\nh = 0.015625\n[method]\n{method}\n[time]\nend = 2.0\nlcfl = 0.5"
            ),
        );
        let (outcome, _, steps) = run_to(&mut s, 2.0);
        match outcome {
            Outcome::Failed { failure, .. } => {
                assert_eq!(failure.check, expect, "{method}: {failure}");
                eprintln!("{method}: failed after {steps} steps: {failure}");
            }
            other => panic!("{method}: expected {expect}, got {other:?}"),
        }
    }
}

#[test]
fn bad_params_and_methods_name_their_keys() {
    let s = scene(
        "levelset2d",
        "zalesak_disk",
        "[params]\nperiod = -1\nspin = 2\n[method]\nreinit = \"magic\"\nband = 0.1\n[output]\nfields = [\"phi\", \"nz\"]\n[time]\nend = 1",
    );
    let e = LevelSetConfig::from_scene(&s).unwrap_err();
    let text = e.to_string();
    for key in [
        "params.period",
        "params.spin",
        "method.reinit",
        "method.band",
        "output.fields[1]",
    ] {
        assert!(e.names(key), "{key} missing from: {text}");
    }
    let s = scene(
        "levelset2d",
        "shrinking_circle",
        "[method]\nmarkers = true\n[time]\nend = 0.01",
    );
    assert!(LevelSetConfig::from_scene(&s)
        .unwrap_err()
        .names("method.markers"));
    let s = scene("levelset3d", "zalesak_disk", "[time]\nend = 1");
    assert!(LevelSetConfig::from_scene(&s).unwrap_err().names("preset"));
    let s = scene("levelset2d", "shrinking_circle", "[time]\nend = 1");
    assert!(LevelSetConfig::from_scene(&s)
        .unwrap_err()
        .names("time.end"));
    let s = scene(
        "levelset2d",
        "ellipse",
        "[params]\ndomain = [0, 1, 0, 1]\n[time]\nend = 0",
    );
    assert!(LevelSetConfig::from_scene(&s)
        .unwrap_err()
        .names("params.domain"));
}

#[test]
fn snapshot_fields_and_phi_grid() {
    let s = build(
        "levelset3d",
        "enright_sphere",
        "[resolution]\nh = 0.05\n[output]\nfields = [\"phi\", \"curvature\", \"nz\"]\n[time]\nend = 1",
    );
    let f = s.snapshot(&["phi".into(), "curvature".into(), "nz".into()]);
    assert_eq!(f.dim, 3);
    assert_eq!(f.len(), s.n_particles());
    // Curvature of the sphere near its surface: 2 / r.
    let (phi, k) = (f.field("phi").unwrap(), f.field("curvature").unwrap());
    let near: Vec<f64> = (0..f.len())
        .filter(|&p| phi[p].abs() < 0.03)
        .map(|p| k[p] * (0.15 + phi[p]) / 2.0)
        .collect();
    let mean = near.iter().sum::<f64>() / near.len() as f64;
    assert!((mean - 1.0).abs() < 0.05, "mean kappa r / 2 = {mean}");
    let g = s.phi_grid();
    assert_eq!((g.nx, g.ny, g.nz), (21, 21, 21));
    assert_eq!(g.values.len(), 21 * 21 * 21);
    assert!(configure(&scene("levelset2d", "ellipse", "[time]\nend = 0")).is_ok());
}
