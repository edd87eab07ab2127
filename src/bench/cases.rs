//! The benchmark tables: which method runs on which reference problem, at
//! which resolutions. Each family adds its sweeps here.
use super::{StabilitySweep, Sweep};

fn advect_scene(preset: &str, h: f64, end: f64, time: &str) -> String {
    format!(
        "name = \"bench {preset}\"\nsolver = \"advect2d\"\npreset = \"{preset}\"\n\
         [params]\nregion = \"disk\"\n[resolution]\nh = {h}\n[time]\nend = {end}\n{time}\n"
    )
}

/// Every accuracy sweep (`quick`: the small sizes CI runs).
pub fn accuracy(quick: bool) -> Vec<Sweep> {
    let mut out = Vec::new();
    // advect2d: transport is exact along trajectories, so the error is the
    // integrator's: sweep the step (lcfl), not h.
    let lcfls: &[f64] = if quick {
        &[0.2, 0.1, 0.05]
    } else {
        &[0.4, 0.2, 0.1, 0.05, 0.025, 0.0125]
    };
    let h = if quick { 0.02 } else { 0.005 };
    for (integrator, order, scale) in [
        ("rk3", (2.7, 3.3), 1.0),
        ("rk2", (1.8, 2.2), 1.0),
        ("euler", (0.8, 1.2), 0.125),
    ] {
        // Euler's radius grows by (lcfl^2 / 2) per step: smaller steps keep it on its circle.
        out.push(Sweep {
            case: "solid_rotation",
            solver: "advect2d",
            method: integrator.to_string(),
            error_key: "error_max",
            variable: "lcfl",
            expected_order: Some(order),
            runs: lcfls
                .iter()
                .map(|&c| {
                    let c = c * scale;
                    let time = format!("lcfl = {c}\nintegrator = \"{integrator}\"");
                    (
                        c,
                        format!("h={h}"),
                        advect_scene("solid_rotation", h, 0.25, &time),
                    )
                })
                .collect(),
        });
    }
    out.push(Sweep {
        case: "single_vortex",
        solver: "advect2d",
        method: "rk3".to_string(),
        error_key: "error_max",
        variable: "lcfl",
        expected_order: Some((2.7, 3.3)),
        runs: lcfls
            .iter()
            .map(|&c| {
                let time = format!("lcfl = {c}");
                (
                    c,
                    format!("h={h}"),
                    advect_scene("single_vortex", h, 8.0, &time),
                )
            })
            .collect(),
    });
    out
}

/// Every stability sweep (`quick`: the small sizes CI runs).
pub fn stability(quick: bool) -> Vec<StabilitySweep> {
    let mut out = Vec::new();
    // advect2d: the step as a multiple of the rotation rate; RK3 is stable
    // to lcfl = sqrt(3) on rotation, the guard fires past 2.
    let hs: &[f64] = if quick { &[0.05] } else { &[0.05, 0.02, 0.01] };
    let lcfls: &[f64] = if quick {
        &[0.03, 0.5, 1.5, 2.5]
    } else {
        &[0.03, 0.1, 0.5, 1.0, 1.5, 1.9, 2.5, 4.0]
    };
    for integrator in ["rk3", "euler"] {
        let mut runs = Vec::new();
        for &h in hs {
            for &c in lcfls {
                let time = format!("lcfl = {c}\nintegrator = \"{integrator}\"");
                runs.push((c, h, advect_scene("solid_rotation", h, 1.0, &time)));
            }
        }
        out.push(StabilitySweep {
            solver: "advect2d",
            method: integrator.to_string(),
            knob: "lcfl",
            error_key: "error_max",
            bound: 1e-3,
            runs,
            defaults: if integrator == "rk3" {
                vec![0.03]
            } else {
                vec![]
            },
        });
    }
    out
}
