use partiflow::bench::{self, Class};

#[test]
fn bench_accuracy_quick_covers_every_case_and_method_at_its_order() {
    let dir = tempfile::tempdir().unwrap();
    let (rows, fits) = bench::accuracy(true, &mut |_| {}).unwrap();
    bench::write_accuracy(dir.path(), &rows, &fits).unwrap();
    let csv = std::fs::read_to_string(dir.path().join("results.csv")).unwrap();
    assert!(csv.starts_with(
        "case,solver,method,variable,h,n_particles,steps,wall_s,error,error_kind,knobs\n"
    ));
    for sweep in bench::cases::accuracy(true) {
        let prefix = format!("{},{},{},", sweep.case, sweep.solver, sweep.method);
        let n = csv.lines().filter(|l| l.starts_with(&prefix)).count();
        assert_eq!(n, sweep.runs.len(), "rows of {prefix}");
    }
    for fit in &fits {
        assert!(
            fit.ok(),
            "{} {}: order {:.3} outside {:?}",
            fit.case,
            fit.method,
            fit.order,
            fit.expected
        );
    }
    for r in &rows {
        assert!(
            r.error.is_finite() && r.error > 0.0 && r.wall_s > 0.0,
            "{r:?}"
        );
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("results.json")).unwrap())
            .unwrap();
    assert_eq!(json["runs"].as_array().unwrap().len(), rows.len());
    for chart in [
        "solid_rotation_error_vs_wall",
        "solid_rotation_convergence",
        "single_vortex_convergence",
    ] {
        for ext in ["svg", "png"] {
            let path = dir.path().join(format!("{chart}.{ext}"));
            assert!(
                std::fs::metadata(&path)
                    .map(|m| m.len() > 1000)
                    .unwrap_or(false),
                "{path:?}"
            );
        }
    }
    let svg = std::fs::read_to_string(dir.path().join("solid_rotation_convergence.svg")).unwrap();
    assert!(
        svg.contains("rk3 (order 2.9") || svg.contains("rk3 (order 3.0"),
        "the legend carries the order"
    );
}

#[test]
fn bench_stability_quick_catches_the_known_failures_and_passes_the_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let rows = bench::stability(true, &mut |_| {}).unwrap();
    bench::write_stability(dir.path(), &rows).unwrap();
    let class = |method: &str, value: f64| {
        // The first run of this method and knob value (the coarsest h).
        rows.iter()
            .find(|r| r.method == method && r.value == value)
            .unwrap_or_else(|| panic!("no run {method} {value}"))
            .class
    };
    // RK3 on rotation: beyond the guard's lcfl bound, and past its stability limit sqrt(3).
    assert_eq!(class("rk3", 2.5), Class::Failed);
    assert_eq!(
        class("rk3", 1.5),
        Class::Failed,
        "RK3 spirals out at lcfl 1.5 over many steps"
    );
    // Euler is unstable on rotation at any step; the drift guard catches it.
    assert_eq!(class("euler", 0.5), Class::Failed);
    // The vortex method at LCFL 20 (remeshed): the guard fires.
    assert_eq!(class("vic_remeshed", 20.0), Class::Failed);
    // The vortex method without remeshing, strained by the merger: the
    // overlap guard fires (at the default LCFL too).
    assert_eq!(class("vic_no_remesh", 0.5), Class::Failed);
    let no_remesh = rows
        .iter()
        .find(|r| r.method == "vic_no_remesh" && r.value == 0.5)
        .unwrap();
    assert!(
        no_remesh.failure.contains("overlap"),
        "{}",
        no_remesh.failure
    );
    // SPH Taylor-Green without density diffusion and shifting: the particles
    // clump and the decay is far off; at h/dx = 1.5 (the 2D default) their
    // density stays within the guard's 10 % up to t = 1, so the run is
    // inaccurate rather than stopped.
    assert_ne!(class("taylor_green_no_remedies", 0.25), Class::Stable);
    // SPH liquid with a step 20 times its stable limit.
    assert_eq!(class("wcsph", 20.0), Class::Failed);
    // Level sets with a band too thin for the remeshing stencil, or without
    // reinitialisation: the support guard fires.
    assert_eq!(class("lpls_band2", 0.1), Class::Failed);
    assert_eq!(class("lpls_no_reinit", 0.1), Class::Failed);
    // SPH with a step 20 times its acoustic CFL limit.
    assert_eq!(class("sod", 20.0), Class::Failed);
    for sweep in bench::cases::stability(true) {
        for &d in &sweep.defaults {
            let r = rows
                .iter()
                .find(|r| r.method == sweep.method && r.value == d)
                .unwrap();
            assert_eq!(
                r.class,
                Class::Stable,
                "the default {} = {d} of {} must be stable",
                sweep.knob,
                sweep.method
            );
        }
    }
    let failed = rows.iter().find(|r| r.class == Class::Failed).unwrap();
    assert!(failed.failure.contains("at step"), "{}", failed.failure);
    let csv = std::fs::read_to_string(dir.path().join("stability.csv")).unwrap();
    assert!(csv.lines().count() == rows.len() + 1 && csv.contains(",failed,"));
    assert!(dir.path().join("stability_advect2d_rk3.png").exists());
    assert!(dir
        .path()
        .join("stability_vortex2d_vic_remeshed.svg")
        .exists());
}
