//! The benchmark tables: which method runs on which reference problem, at
//! which resolutions. Each family adds its sweeps here.
use super::{StabilitySweep, Sweep};
use crate::core::geometry::ellipse_perimeter;
use crate::core::rng::SplitMix64;
use crate::solvers::sph::liquid::martin_moyce_deviation;
use crate::solvers::Diagnostics;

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
            measure: None,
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
        measure: None,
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
    // vortex2d: Lamb-Oseen (free space) for every velocity method, with the
    // step tied to h so that space and time errors are both O(h^2).
    let hs: &[f64] = if quick {
        &[0.25, 0.125]
    } else {
        &[0.25, 0.125, 0.0625]
    };
    for velocity in ["vic", "direct", "fmm", "treecode"] {
        if quick && velocity == "treecode" {
            continue;
        }
        out.push(Sweep {
            case: "lamb_oseen",
            solver: "vortex2d",
            method: velocity.to_string(),
            error_key: "error_l2",
            measure: None,
            variable: "h",
            expected_order: Some((1.8, 3.2)),
            runs: hs
                .iter()
                .map(|&h| {
                    let scene = format!(
                        "name = \"bench lamb_oseen\"\nsolver = \"vortex2d\"\npreset = \"lamb_oseen\"\n\
                         [params]\nnu = 0.01\nt0 = 25\n[resolution]\nh = {h}\n[time]\nend = 1.0\ndt = {}\n\
                         [method]\nvelocity = \"{velocity}\"\ntolerance = 1e-6\n",
                        h / 2.0
                    );
                    (h, "nu=0.01 t0=25 dt=h/2".to_string(), scene)
                })
                .collect(),
        });
    }
    // vortex2d: the fast sums' tolerance at fixed h: the error falls with
    // the tolerance until it meets the discretisation error (the direct
    // sum's), the cost grows with the expansion order.
    let tols: &[f64] = if quick {
        &[1e-1, 1e-3]
    } else {
        &[1e-1, 1e-2, 1e-3, 1e-4, 1e-6, 1e-9]
    };
    for velocity in ["fmm", "treecode"] {
        out.push(Sweep {
            case: "lamb_oseen_tolerance",
            solver: "vortex2d",
            method: velocity.to_string(),
            error_key: "error_l2",
            measure: None,
            variable: "tolerance",
            expected_order: None,
            runs: tols
                .iter()
                .map(|&tol| {
                    let scene = format!(
                        "name = \"bench lamb_oseen tolerance\"\nsolver = \"vortex2d\"\npreset = \"lamb_oseen\"\n\
                         [params]\nnu = 0.01\nt0 = 25\n[resolution]\nh = 0.125\n[time]\nend = 1.0\ndt = 0.0625\n\
                         [method]\nvelocity = \"{velocity}\"\ntolerance = {tol:e}\n"
                    );
                    (tol, "h=0.125 nu=0.01 t0=25 dt=h/2".to_string(), scene)
                })
                .collect(),
        });
    }
    let ns: &[usize] = if quick { &[16, 32] } else { &[16, 32, 64, 128] };
    out.push(Sweep {
        case: "taylor_green",
        solver: "vortex2d",
        method: "vic".to_string(),
        error_key: "error_l2",
        measure: None,
        variable: "h",
        expected_order: Some((1.8, 2.4)),
        runs: ns
            .iter()
            .map(|&n| {
                let h = 2.0 * std::f64::consts::PI / n as f64;
                let scene = format!(
                    "name = \"bench taylor_green\"\nsolver = \"vortex2d\"\npreset = \"taylor_green\"\n\
                     [params]\nnu = 0.02\n[resolution]\nh = {h}\n[time]\nend = 1.0\ndt = {}\n",
                    h / 4.0
                );
                (h, "nu=0.02 dt=h/4".to_string(), scene)
            })
            .collect(),
    });
    // sph1d: Sod's shock tube, L1 density error at t = 0.2 (first order: shocks).
    let lefts: &[usize] = if quick {
        &[160, 320]
    } else {
        &[160, 320, 640, 1280]
    };
    out.push(Sweep {
        case: "sod_shock_tube",
        solver: "sph1d",
        method: "monaghan_av".to_string(),
        error_key: "error_l1",
        measure: None,
        variable: "h",
        expected_order: Some((0.7, 1.3)),
        runs: lefts
            .iter()
            .map(|&n| {
                let h = 0.5 / n as f64;
                let scene = format!(
                    "name = \"bench sod\"\nsolver = \"sph1d\"\npreset = \"sod_shock_tube\"\n\
                     [resolution]\nh = {h}\n[time]\nend = 0.2\n"
                );
                (h, format!("particles={}", n + n / 8), scene)
            })
            .collect(),
    });
    // levelset2d: shape error (in h) of Zalesak's disk after one revolution,
    // and of the single vortex (LeVeque) reversed at T = 8, whose exact
    // shape at the end is the initial disk (coarser grids than 1/128 trip
    // its area-drift guard: thin filaments).
    let zalesak: &[f64] = if quick {
        &[0.04, 0.02]
    } else {
        &[0.04, 0.02, 0.01]
    };
    let vortex: &[f64] = if quick {
        &[1.0 / 128.0]
    } else {
        &[1.0 / 128.0, 1.0 / 256.0]
    };
    // The single vortex also without the escaped markers (the grid drops
    // the tail where it thins under a cell) and without the sheet fit
    // either (plain M4' remeshing, whose filaments stop thinning at about
    // 3 h).
    let variants: [(&str, &str); 3] = [
        ("markers", ""),
        ("no_markers", "markers = false\n"),
        ("plain_m4", "sheet_fit = false\nmarkers = false\n"),
    ];
    for (case, preset, hs, end, variants) in [
        ("zalesak_disk", "zalesak_disk", zalesak, 1.0, &variants[..1]),
        (
            "single_vortex_interface",
            "single_vortex",
            vortex,
            8.0,
            &variants[..],
        ),
    ] {
        for &(method, extra) in variants {
            out.push(Sweep {
                case,
                solver: "levelset2d",
                method: method.to_string(),
                error_key: "shape_error",
                measure: None,
                variable: "h",
                expected_order: None,
                runs: hs
                    .iter()
                    .map(|&h| {
                        let scene = format!(
                            "name = \"bench {case}\"\nsolver = \"levelset2d\"\npreset = \"{preset}\"\n\
                             [resolution]\nh = {h}\n[method]\n{extra}[time]\nend = {end}\n"
                        );
                        (h, format!("T={end}"), scene)
                    })
                    .collect(),
            });
        }
    }
    // levelset2d: arc length of the notes' ellipse (a = 1.5, b = 0.75, off
    // the grid's axes) through each regularised delta.
    let eh: &[f64] = if quick {
        &[0.1, 0.05, 0.025]
    } else {
        &[0.2, 0.1, 0.05, 0.025, 0.0125, 0.00625]
    };
    for (delta, order) in [
        ("geometric", (1.7, 2.6)),
        ("smereka", (1.5, 2.6)),
        ("cosine", (0.8, 2.6)),
    ] {
        out.push(Sweep {
            case: "ellipse_arc_length",
            solver: "levelset2d",
            method: delta.to_string(),
            error_key: "arc_length_error",
            measure: Some(arc_length_error),
            variable: "h",
            expected_order: Some(order),
            runs: eh
                .iter()
                .flat_map(|&h| {
                    // The error of a placement fluctuates with its offset
                    // from the grid: as in the notes, several seeded random
                    // centres and orientations per h.
                    let mut rng = SplitMix64::new(2005);
                    (0..ELLIPSE_PLACEMENTS)
                        .map(|_| {
                            let (cx, cy) = (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1));
                            let angle = rng.uniform(0.0, std::f64::consts::PI);
                            let scene = format!(
                                "name = \"bench ellipse\"\nsolver = \"levelset2d\"\npreset = \"ellipse\"\n\
                                 [params]\na = {ELLIPSE_A}\nb = {ELLIPSE_B}\ncenter = [{cx}, {cy}]\nangle = {angle}\n\
                                 [resolution]\nh = {h}\n[time]\nend = 0.0\n[method]\ndelta = \"{delta}\"\n"
                            );
                            (h, format!("center=({cx:.4},{cy:.4}) angle={angle:.4}"), scene)
                        })
                        .collect::<Vec<_>>()
                })
                .collect(),
        });
    }
    // sph2d: the dam-break surge front against Martin & Moyce (1952), mean
    // relative deviation over their points (experimental data: no order).
    let dh: &[f64] = if quick {
        &[0.125]
    } else {
        &[0.125, 0.0625, 0.03125]
    };
    for pressure in ["wcsph", "dfsph"] {
        let keys = format!("pressure = \"{pressure}\"\n");
        out.push(front_sweep(
            ("dam_break_front", "sph2d", pressure),
            ("bench dam break", &keys, "a=1"),
            dh,
        ));
    }
    // sph3d: the same front for dfsph at its default support (Wendland C2,
    // h/dx = 1.3, about 74 neighbours) and at SPlisHSPlasH's (cubic
    // spline, h/dx = 1.0, about 33): the pairs per step against the front.
    let dh3: &[f64] = if quick {
        &[0.125]
    } else {
        &[0.125, 1.0 / 12.0, 1.0 / 17.0, 1.0 / 24.0]
    };
    for (label, keys) in [
        ("dfsph", "pressure = \"dfsph\"\n"),
        (
            "dfsph cubic h/dx 1.0",
            "pressure = \"dfsph\"\nkernel = \"cubic_spline\"\nh_ratio = 1.0\n",
        ),
    ] {
        out.push(front_sweep(
            ("dam_break_front_3d", "sph3d", label),
            ("bench dam break 3d", keys, "a=1 depth=1"),
            dh3,
        ));
    }
    out
}

/// The dam-break front sweep of `solver` against Martin & Moyce (column
/// width a = 1, to t = 0.8, frames of 0.02) over the spacings `hs`: the
/// scene named `name` with the `[method]` keys `keys`, `knobs` its row's.
fn front_sweep(
    (case, solver, label): (&'static str, &'static str, &str),
    (name, keys, knobs): (&str, &str, &str),
    hs: &[f64],
) -> Sweep {
    Sweep {
        case,
        solver,
        method: label.to_string(),
        error_key: "front_deviation",
        measure: Some(front_deviation),
        variable: "h",
        expected_order: None,
        runs: hs
            .iter()
            .map(|&h| {
                let scene = format!(
                    "name = \"{name}\"\nsolver = \"{solver}\"\npreset = \"dam_break\"\n\
                     [params]\na = 1.0\n[resolution]\nh = {h}\n[method]\n{keys}\
                     [time]\nend = 0.8\n[output]\nevery = 0.02\n"
                );
                (h, knobs.to_string(), scene)
            })
            .collect(),
    }
}

/// Random placements of the ellipse per resolution.
const ELLIPSE_PLACEMENTS: usize = 4;

/// Semi-axes of the ellipse case (the notes' test).
const ELLIPSE_A: f64 = 1.5;
const ELLIPSE_B: f64 = 0.75;

/// Relative error of the final `interface_length` against the exact
/// perimeter of the ellipse case.
fn arc_length_error(frames: &[(f64, Diagnostics)]) -> Option<f64> {
    let exact = ellipse_perimeter(ELLIPSE_A, ELLIPSE_B);
    let l = frames.last()?.1.get("interface_length")?;
    Some((l / exact - 1.0).abs())
}

/// Mean relative deviation of the `front` history from Martin & Moyce
/// (column width a = 1, g = 9.81).
fn front_deviation(frames: &[(f64, Diagnostics)]) -> Option<f64> {
    let history = frames
        .iter()
        .map(|(t, d)| d.get("front").map(|x| (*t, x)))
        .collect::<Option<Vec<_>>>()?;
    (history.len() >= 2).then(|| martin_moyce_deviation(&history, 1.0, 9.81))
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
    // vortex2d: the Lagrangian CFL, with remeshing every step and never.
    let vh: &[f64] = if quick { &[0.1] } else { &[0.1, 0.05] };
    let vl: &[f64] = if quick {
        &[0.5, 20.0]
    } else {
        &[0.25, 0.5, 1.0, 2.0, 5.0, 20.0]
    };
    for remesh in [true, false] {
        let mut runs = Vec::new();
        for &h in vh {
            for &c in vl {
                let scene = format!(
                    "name = \"stability merger\"\nsolver = \"vortex2d\"\npreset = \"vortex_merger\"\n\
                     [resolution]\nh = {h}\n[time]\nend = 4.0\nlcfl = {c}\n[method]\nremesh = {remesh}\n"
                );
                runs.push((c, h, scene));
            }
        }
        out.push(StabilitySweep {
            solver: "vortex2d",
            method: if remesh {
                "vic_remeshed"
            } else {
                "vic_no_remesh"
            }
            .to_string(),
            knob: "lcfl",
            error_key: "circulation_drift",
            bound: 1e-6,
            runs,
            defaults: if remesh { vec![0.5] } else { vec![] },
        });
    }
    // sph1d: a fixed step as a multiple of the acoustic CFL step.
    let multiples: &[f64] = if quick {
        &[0.5, 20.0]
    } else {
        &[0.25, 0.5, 1.0, 2.0, 5.0, 20.0]
    };
    let mut runs = Vec::new();
    for &k in multiples {
        // The acoustic step at cfl 0.3 on the left state: 0.3 h / c, c = sqrt(1.4).
        let h = 0.5 / 160.0;
        let dt = k * 0.3 * h / 1.4f64.sqrt();
        let scene = format!(
            "name = \"stability sod\"\nsolver = \"sph1d\"\npreset = \"sod_shock_tube\"\n\
             [resolution]\nh = {h}\n[time]\nend = 0.2\ndt = {dt}\n"
        );
        runs.push((k, h, scene));
    }
    out.push(StabilitySweep {
        solver: "sph1d",
        method: "sod".to_string(),
        knob: "dt_over_cfl",
        error_key: "error_l1",
        bound: 0.02,
        runs,
        defaults: vec![0.5],
    });
    // sph2d: the dam break with a fixed step as a multiple of the solver's
    // own stable step at t = 0 (acoustic CFL, viscous and force limits).
    // Same multiples as for sph1d.
    let dh: &[f64] = if quick { &[0.125] } else { &[0.125, 0.0625] };
    let mut runs = Vec::new();
    for &h in dh {
        let base = format!(
            "name = \"stability dam break\"\nsolver = \"sph2d\"\npreset = \"dam_break\"\n\
             [resolution]\nh = {h}\n[method]\npressure = \"wcsph\"\n[time]\nend = 0.3\n"
        );
        let dt0 = stable_dt_at_start(&base);
        for &k in multiples {
            runs.push((k, h, format!("{base}dt = {:e}\n", k * dt0)));
        }
    }
    out.push(StabilitySweep {
        solver: "sph2d",
        method: "wcsph".to_string(),
        knob: "dt_over_limit",
        error_key: "density_error_p99",
        bound: 0.03,
        runs,
        defaults: vec![0.5],
    });
    // sph2d: Taylor-Green (periodic, Re 100) with its remedies (density
    // diffusion, particle shifting) on and off, against the acoustic CFL
    // number: without them the particles clump (tensile instability) and
    // the density guard fires.
    let tgh: &[f64] = if quick {
        &[1.0 / 32.0]
    } else {
        &[1.0 / 32.0, 1.0 / 50.0]
    };
    let tgc: &[f64] = if quick { &[0.25] } else { &[0.1, 0.25, 0.5] };
    for remedies in [true, false] {
        let mut runs = Vec::new();
        for &h in tgh {
            for &c in tgc {
                let scene = format!(
                    "name = \"stability taylor green\"\nsolver = \"sph2d\"\npreset = \"taylor_green\"\n\
                     [resolution]\nh = {h}\n[method]\ncfl = {c}\ndensity_diffusion = {remedies}\n\
                     shifting = {remedies}\n[time]\nend = 1.0\n"
                );
                runs.push((c, h, scene));
            }
        }
        out.push(StabilitySweep {
            solver: "sph2d",
            method: if remedies {
                "taylor_green_remedies"
            } else {
                "taylor_green_no_remedies"
            }
            .to_string(),
            knob: "cfl",
            error_key: "error_l2",
            bound: 0.05,
            runs,
            defaults: if remedies { vec![0.25] } else { vec![] },
        });
    }
    // levelset2d: Zalesak's disk, one revolution, against the Lagrangian
    // CFL; with the defaults, with a band too thin for the M4' remeshing
    // stencil, and without reinitialisation.
    let zh: &[f64] = if quick { &[0.02] } else { &[0.02, 0.01] };
    let zl: &[f64] = if quick {
        &[0.1, 2.5]
    } else {
        &[0.05, 0.1, 0.5, 1.0, 2.5]
    };
    for (method, extra) in [
        ("lpls", ""),
        ("lpls_band2", "band = 2.0\n"),
        ("lpls_no_reinit", "reinit = \"none\"\n"),
    ] {
        let mut runs = Vec::new();
        for &h in zh {
            for &c in zl {
                let scene = format!(
                    "name = \"stability zalesak\"\nsolver = \"levelset2d\"\npreset = \"zalesak_disk\"\n\
                     [resolution]\nh = {h}\n[method]\n{extra}[time]\nend = 1.0\nlcfl = {c}\n"
                );
                runs.push((c, h, scene));
            }
        }
        out.push(StabilitySweep {
            solver: "levelset2d",
            method: method.to_string(),
            knob: "lcfl",
            error_key: "shape_error",
            bound: 0.5,
            runs,
            defaults: if method == "lpls" { vec![0.1] } else { vec![] },
        });
    }
    out
}

/// The stable step of a scene at t = 0, from its built solver (the small
/// benchmark scenes only; NaN if the scene does not validate, which the
/// run then reports).
fn stable_dt_at_start(scene: &str) -> f64 {
    crate::jobs::validate(scene).map_or(f64::NAN, |(_, configured)| configured.build().stable_dt())
}
