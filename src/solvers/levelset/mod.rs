//! `levelset2d` and `levelset3d`: Lagrangian particle level sets (section 5
//! of the notes; Hieber & Koumoutsakos 2005).
//!
//! The level-set function is material, `D phi / Dt = 0`, so particles carry
//! it exactly along their trajectories. Particles live only in a narrow
//! band `|phi| < band h` around the interface. Every step:
//!
//! 1. (curvature flow only) the normal velocity `-b kappa n` is computed on
//!    the grid from the current `phi` (frozen during the step, `|kappa| <= 1/h`);
//! 2. the particles move with the prescribed flow plus that velocity (the
//!    scene's Runge-Kutta integrator; the step is bounded by the Lagrangian
//!    CFL `dt |grad u| <= lcfl`, not by the grid CFL, which is reported);
//! 3. remeshing: M4' P2M of `phi` and of `1` (the support) onto the grid;
//!    nodes with full support (`|support - 1| <= 0.1`) get `phi = sum
//!    phi_p W / support`, the others are marked far (their sign kept); the
//!    interface nodes whose stencil reaches across a medial axis (thin
//!    filaments) are refitted from their own sheet's particles
//!    ([`sheet_fit`], `method.sheet_fit`, on by default in 2D);
//! 4. (transport, by default; `method.markers`) the escaped-marker
//!    correction of Enright et al. 2002 ([`enright_markers`]): markers that
//!    are never remeshed hold what the grid cannot (filaments under a cell
//!    wide) and give it back when the flow thickens them again;
//! 5. reinitialisation (every `reinit_every` steps) to a signed distance on
//!    the band, which refills the band nodes the remeshing left unsupported;
//! 6. new particles at the nodes with `|phi| < band h`.
//!
//! A band too thin for the displacement of one step leaves interface nodes
//! unsupported: [`Solver::check`] reports `band_too_thin`. Without
//! reinitialisation the band erodes by the same mechanism.
//!
//! Presets: `ellipse` (static), `zalesak_disk`, `single_vortex`,
//! `shrinking_circle` (2D) and `enright_sphere` (3D); see [`PRESETS_2D`].
use std::f64::consts::PI;

use rayon::prelude::*;

use super::advection::flows::{norm2, Flow2d, SingleVortex, SolidRotation};
use super::advection::flows3d::{EnrightDeformation, Flow3d};
use super::{select_fields, Configured, Diagnostics, Estimate, Failure, Frame, GridField, Solver};
use crate::core::delta::{enclosed_measure, interface_measure, DeltaKind};
use crate::core::geometry::{ellipse_distance, normals_and_curvature};
use crate::core::grid::{GridSpec2, GridSpec3};
use crate::core::integrators::{Integrator, LowStorageRk};
use crate::core::interpolation::{m2p_2d, Boundary, P2m};
use crate::core::reinitialize::{InterfaceInit, ReinitMethod, Reinitializer};
use crate::scene::{Bound, Errors, Scene, SceneError, TableReader};
use enright_markers::Markers;
use sheet_fit::{Particles, SheetFit};

mod enright_markers;
mod sheet_fit;

/// Presets of `levelset2d`.
pub const PRESETS_2D: &[&str] = &[
    "ellipse",
    "zalesak_disk",
    "single_vortex",
    "shrinking_circle",
];
/// Presets of `levelset3d`.
pub const PRESETS_3D: &[&str] = &["enright_sphere"];
/// Particle fields of `levelset2d`.
pub const FIELDS_2D: &[&str] = &["phi", "curvature", "nx", "ny"];
/// Particle fields of `levelset3d`.
pub const FIELDS_3D: &[&str] = &["phi", "curvature", "nx", "ny", "nz"];
/// Default half-width of the particle band, in cells: M4' needs 2 cells of
/// particles on each side of a node, plus the displacement of one step
/// (`cfl` cells) and a cell of margin.
pub const DEFAULT_BAND: f64 = 6.0;
/// Default Lagrangian CFL number `dt max|grad u|`.
pub const DEFAULT_LCFL: f64 = 0.1;
/// Default step bound of curvature flow, `dt <= C h^2 / b`.
pub const DEFAULT_CURVATURE_CFL: f64 = 0.2;
/// Default half-width, in cells, of the tube around the interface whose
/// particle-carried values reinitialisation keeps (`method.keep_tube`).
pub const DEFAULT_KEEP_TUBE: f64 = 0.0;
/// A node has full support when `|sum_p W - 1|` is at most this.
pub const SUPPORT_TOL: f64 = 0.1;
/// Guard: largest allowed drift of the enclosed area/volume against its
/// expected value (relative).
pub const MAX_AREA_DRIFT: f64 = 0.25;
/// Guard: the mean `|grad phi|` over interface nodes must stay in
/// `[1 / MAX_GRADIENT_DRIFT, MAX_GRADIENT_DRIFT]`.
pub const MAX_GRADIENT_DRIFT: f64 = 2.0;

/// The initial (and where known, exact) shape of a preset.
#[derive(Debug, Clone)]
enum Shape {
    Ellipse {
        a: f64,
        b: f64,
        center: [f64; 2],
        angle: f64,
    },
    Zalesak {
        center: [f64; 2],
        radius: f64,
        slot_width: f64,
        slot_depth: f64,
    },
    Disk {
        center: [f64; 3],
        radius: f64,
    },
}

impl Shape {
    /// Whether [`Shape::phi`] is an exact signed distance (no initial
    /// reinitialisation needed, none of its error added).
    fn is_distance(&self) -> bool {
        !matches!(self, Shape::Zalesak { .. })
    }

    /// A level-set function of the shape: the signed distance for
    /// ellipses, disks and spheres, a CSG of distances for Zalesak's disk
    /// (the initial reinitialisation makes it a distance).
    fn phi(&self, p: [f64; 3]) -> f64 {
        match *self {
            Shape::Ellipse {
                a,
                b,
                center,
                angle,
            } => {
                let (s, c) = angle.sin_cos();
                let (x, y) = (p[0] - center[0], p[1] - center[1]);
                let (u, v) = (c * x + s * y, -s * x + c * y);
                ellipse_distance(a, b, u, v)
            }
            Shape::Zalesak {
                center,
                radius,
                slot_width,
                slot_depth,
            } => {
                let disk = (p[0] - center[0]).hypot(p[1] - center[1]) - radius;
                // Slot: |x - cx| < w/2, from the bottom of the disk up to depth.
                let bottom = center[1] - radius;
                let hx = 0.5 * slot_width;
                let hy = 0.5 * (slot_depth + radius); // extends below the disk
                let cy = bottom + slot_depth - hy;
                let (qx, qy) = ((p[0] - center[0]).abs() - hx, (p[1] - cy).abs() - hy);
                let slot = qx.max(0.0).hypot(qy.max(0.0)) + qx.max(qy).min(0.0);
                disk.max(-slot)
            }
            Shape::Disk { center, radius } => {
                ((p[0] - center[0]).powi(2)
                    + (p[1] - center[1]).powi(2)
                    + (p[2] - center[2]).powi(2))
                .sqrt()
                    - radius
            }
        }
    }
}

/// The motion of a preset.
#[derive(Debug, Clone)]
enum Motion {
    Static,
    Rotation(SolidRotation),
    Vortex(SingleVortex),
    Curvature,
    Enright(EnrightDeformation),
}

/// A validated `levelset2d`/`levelset3d` scene.
#[derive(Debug, Clone)]
pub struct LevelSetConfig {
    preset: String,
    dim: usize,
    shape: Shape,
    motion: Motion,
    /// Curvature coefficient `b` of the normal speed `-b kappa`.
    b: f64,
    /// `[xmin, xmax, ymin, ymax, zmin, zmax]`.
    domain: [f64; 6],
    h: f64,
    band: f64,
    reinit: Option<ReinitMethod>,
    reinit_every: usize,
    interface_init: InterfaceInit,
    delta: DeltaKind,
    lcfl: f64,
    curvature_cfl: f64,
    integrator: Integrator,
    /// One-sided refit of the interface nodes whose stencil crosses a
    /// medial axis ([`sheet_fit`]).
    sheet_fit: bool,
    /// Escaped-marker correction ([`enright_markers`]): markers per cell,
    /// `None` when off.
    markers: Option<usize>,
    /// Steps between reseedings of the markers.
    reseed_every: u64,
    fields: Vec<String>,
}

/// Reads the `levelset2d` or `levelset3d` part of a scene.
pub fn configure(scene: &Scene) -> Result<Box<dyn Configured>, SceneError> {
    Ok(Box::new(LevelSetConfig::from_scene(scene)?))
}

impl LevelSetConfig {
    /// Validates `[params]`, `[method]` and the output fields.
    pub fn from_scene(scene: &Scene) -> Result<Self, SceneError> {
        let errors = Errors::default();
        let dim = if scene.solver == "levelset3d" { 3 } else { 2 };
        let p = TableReader::new("params", &scene.params, &errors);
        let unit = [0.0, 1.0, 0.0, 1.0, 0.0, 1.0];
        let mut b = 0.0;
        let mut default_h = 1.0 / 128.0;
        let spec = match (dim, scene.preset.as_str()) {
            (2, "ellipse") => {
                let a = p.f64("a", 1.5, Bound::Positive);
                let bb = p.f64("b", 0.75, Bound::Positive);
                let center = p.array("center", [0.0, 0.0]);
                let angle = p.f64("angle", 0.0, Bound::Any);
                let d = p.array("domain", [-2.0, 2.0, -2.0, 2.0]);
                let r = a.max(bb);
                if !(d[0] < center[0] - r
                    && d[1] > center[0] + r
                    && d[2] < center[1] - r
                    && d[3] > center[1] + r)
                {
                    p.error(
                        "domain",
                        format!(
                            "{d:?} must contain the ellipse (centre {center:?}, semi-axis {r})"
                        ),
                    );
                }
                default_h = 0.05;
                let shape = Shape::Ellipse {
                    a: a.max(bb),
                    b: a.min(bb),
                    center,
                    angle: if bb > a { angle + PI / 2.0 } else { angle },
                };
                Some((shape, Motion::Static, [d[0], d[1], d[2], d[3], 0.0, 0.0]))
            }
            (2, "zalesak_disk") => {
                let period = p.f64("period", 1.0, Bound::Positive);
                b = p.f64("b", 0.0, Bound::NonNegative);
                default_h = 0.01;
                Some((
                    Shape::Zalesak {
                        center: [0.5, 0.75],
                        radius: 0.15,
                        slot_width: 0.05,
                        slot_depth: 0.25,
                    },
                    Motion::Rotation(SolidRotation {
                        axis: [0.5, 0.5],
                        period,
                    }),
                    unit,
                ))
            }
            (2, "single_vortex") => {
                let period = p.f64("period", 8.0, Bound::Positive);
                b = p.f64("b", 0.0, Bound::NonNegative);
                let c = p.array("center", [0.5, 0.75]);
                let radius = p.f64("radius", 0.15, Bound::Within(1e-3, 0.5));
                Some((
                    Shape::Disk {
                        center: [c[0], c[1], 0.0],
                        radius,
                    },
                    Motion::Vortex(SingleVortex { period }),
                    unit,
                ))
            }
            (2, "shrinking_circle") => {
                b = p.f64("b", 1.0, Bound::Positive);
                let radius = p.f64("radius", 0.3, Bound::Within(1e-3, 0.45));
                let c = p.array("center", [0.5, 0.5]);
                let extinction = radius * radius / (2.0 * b);
                if scene.time.end >= 0.9 * extinction {
                    errors.push(
                        "time.end",
                        format!("must be < 0.9 r0^2 / (2 b) = {:.4} (the circle vanishes at {extinction:.4})", 0.9 * extinction),
                    );
                }
                default_h = 1.0 / 64.0;
                Some((
                    Shape::Disk {
                        center: [c[0], c[1], 0.0],
                        radius,
                    },
                    Motion::Curvature,
                    unit,
                ))
            }
            (3, "enright_sphere") => {
                let period = p.f64("period", 3.0, Bound::Positive);
                b = p.f64("b", 0.0, Bound::NonNegative);
                let center = p.array("center", [0.35, 0.35, 0.35]);
                let radius = p.f64("radius", 0.15, Bound::Within(1e-3, 0.5));
                default_h = 1.0 / 32.0;
                Some((
                    Shape::Disk { center, radius },
                    Motion::Enright(EnrightDeformation { period }),
                    unit,
                ))
            }
            (_, other) => {
                let presets = if dim == 2 { PRESETS_2D } else { PRESETS_3D };
                errors.push(
                    "preset",
                    format!(
                        "unknown preset \"{other}\" for {}; expected one of {}",
                        scene.solver,
                        presets.join(", ")
                    ),
                );
                None
            }
        };
        p.finish();
        let m = TableReader::new("method", &scene.method, &errors);
        let band = m.f64("band", DEFAULT_BAND, Bound::Within(1.0, 50.0));
        let reinit = match m
            .choice(
                "reinit",
                "fast_marching",
                &["fast_marching", "fast_sweeping", "none"],
            )
            .as_str()
        {
            "fast_marching" => Some(ReinitMethod::FastMarching),
            "fast_sweeping" => Some(ReinitMethod::FastSweeping),
            _ => None,
        };
        let reinit_every = m.usize("reinit_every", 1, 1, 1000);
        let interface_init = match m
            .choice(
                "reinit_interface",
                // Transport keeps phi a distance, so the particles' values are
                // kept; curvature flow changes |grad phi|, so it is renormalised.
                if scene.preset == "shrinking_circle" {
                    "normalised"
                } else {
                    "keep"
                },
                &["normalised", "keep", "crossings"],
            )
            .as_str()
        {
            "crossings" => InterfaceInit::Crossings,
            "normalised" => InterfaceInit::Normalised,
            _ => InterfaceInit::Keep {
                tube: m.f64("keep_tube", DEFAULT_KEEP_TUBE, Bound::Within(0.0, 20.0)),
            },
        };
        let delta = match m
            .choice("delta", "geometric", &["geometric", "smereka", "cosine"])
            .as_str()
        {
            "cosine" => DeltaKind::Cosine {
                width: m.f64("delta_width", 1.5, Bound::Within(0.5, 10.0)),
            },
            other => {
                if m.has("delta_width") {
                    m.error("delta_width", "only used with delta = \"cosine\"");
                }
                if other == "smereka" {
                    DeltaKind::Smereka
                } else {
                    DeltaKind::Geometric
                }
            }
        };
        let curvature_cfl = m.f64(
            "curvature_cfl",
            DEFAULT_CURVATURE_CFL,
            Bound::Within(1e-4, 10.0),
        );
        // Off by default in 3D: on the Enright sphere at h = 1/64 the refit
        // loses more volume than plain M4' (see `sheet_fit`).
        let sheet_fit = m.bool("sheet_fit", dim == 2);
        // On by default for transport. Per cell: 16 in 2D (Enright et
        // al.'s number); 8 in 3D, where on the Enright sphere at h = 1/64
        // they give -4.9% volume and 0.23 h at 2.8x the cost of a step
        // without markers (-11.1%, 1.18 h), and 32 give -4.1%, 0.19 h at
        // about 8x.
        let markers_on = m.bool("markers", b == 0.0);
        let per_cell = m.usize("markers_per_cell", if dim == 2 { 16 } else { 8 }, 1, 1000);
        let reseed_every = m.usize("reseed_every", 20, 1, 100_000) as u64;
        if markers_on && b > 0.0 {
            m.error(
                "markers",
                "markers are material; they cannot follow curvature flow (params.b > 0)",
            );
        }
        m.finish();
        let fields = select_fields(
            scene.output.fields.as_ref(),
            if dim == 2 { FIELDS_2D } else { FIELDS_3D },
            &["phi"],
            &errors,
        );
        let h = scene.h.unwrap_or(default_h);
        if h < 1e-4 {
            errors.push("resolution.h", format!("must be >= 1e-4, got {h}"));
        }
        let config = spec.map(|(shape, motion, domain)| {
            // Snap h so that the domain holds a whole number of cells.
            let n = ((domain[1] - domain[0]) / h).round().max(4.0);
            LevelSetConfig {
                preset: scene.preset.clone(),
                dim,
                shape,
                motion,
                b,
                domain,
                h: (domain[1] - domain[0]) / n,
                band,
                reinit,
                reinit_every,
                interface_init,
                delta,
                lcfl: scene.time.lcfl.unwrap_or(DEFAULT_LCFL),
                curvature_cfl,
                integrator: scene.time.integrator,
                sheet_fit,
                markers: markers_on.then_some(per_cell),
                reseed_every,
                fields,
            }
        });
        errors
            .into_result(config)
            .map(|c| c.expect("a preset when there is no error"))
    }

    /// Nodes per axis `[nx, ny, nz]`.
    fn nodes(&self) -> [usize; 3] {
        let n = |lo: f64, hi: f64| ((hi - lo) / self.h).round() as usize + 1;
        [
            n(self.domain[0], self.domain[1]),
            n(self.domain[2], self.domain[3]),
            if self.dim == 3 {
                n(self.domain[4], self.domain[5])
            } else {
                1
            },
        ]
    }

    fn node(&self, n: [usize; 3], i: usize) -> [f64; 3] {
        [
            self.domain[0] + (i % n[0]) as f64 * self.h,
            self.domain[2] + ((i / n[0]) % n[1]) as f64 * self.h,
            if self.dim == 3 {
                self.domain[4] + (i / (n[0] * n[1])) as f64 * self.h
            } else {
                0.0
            },
        ]
    }

    /// The exact level-set function at `t`, where the exact shape is known.
    fn exact_phi(&self, p: [f64; 3], t: f64) -> Option<f64> {
        match &self.motion {
            Motion::Static => Some(self.shape.phi(p)),
            Motion::Rotation(r) => {
                // Rotate back by the angle turned.
                let (s, c) = (-2.0 * PI * t / r.period).sin_cos();
                let (dx, dy) = (p[0] - r.axis[0], p[1] - r.axis[1]);
                Some(self.shape.phi([
                    r.axis[0] + c * dx - s * dy,
                    r.axis[1] + s * dx + c * dy,
                    0.0,
                ]))
            }
            Motion::Vortex(v) => v.exact(0.0, 0.0, t).map(|_| self.shape.phi(p)),
            Motion::Enright(e) => e.returns_at(t).then(|| self.shape.phi(p)),
            Motion::Curvature => match self.shape {
                Shape::Disk { center, radius } => {
                    let r2 = radius * radius - 2.0 * self.b * t;
                    (r2 > 0.0).then(|| (p[0] - center[0]).hypot(p[1] - center[1]) - r2.sqrt())
                }
                _ => None,
            },
        }
    }
}

impl Configured for LevelSetConfig {
    fn fields(&self) -> &[String] {
        &self.fields
    }

    fn estimate(&self) -> Estimate {
        let n = self.nodes();
        // Nodes in the particle band and, for the markers, cells (about
        // one per node) in their seeding band: one pass.
        let (w, wm) = (self.band * self.h, enright_markers::BAND_MAX * self.h);
        let (particles, cells) = (0..n[0] * n[1] * n[2])
            .into_par_iter()
            .map(|i| {
                let d = self.shape.phi(self.node(n, i)).abs();
                (usize::from(d < w), u64::from(d < wm))
            })
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        // Positions, phi, two RK registers per coordinate, node index.
        let per = (3 * self.dim + 2) as u64 * 8;
        // Grid: phi, deposit, support, 4 geometry fields, status; with
        // markers, their two correction candidates and flag.
        let nodes = (n[0] * n[1] * n[2]) as u64;
        let mut bytes = particles as u64 * per + nodes * 8 * 9;
        if let Some(per_cell) = self.markers {
            // Positions, two RK registers per coordinate, sign, radius,
            // sample.
            bytes += cells * per_cell as u64 * (3 * self.dim as u64 + 3) * 8 + nodes * 17;
        }
        Estimate {
            particles,
            state_bytes: bytes,
        }
    }

    fn build(self: Box<Self>) -> Box<dyn Solver> {
        Box::new(LevelSet::new(*self))
    }
}

/// The Runge-Kutta registers of one particle population, in either
/// dimension.
struct Pusher {
    rk2: LowStorageRk<2>,
    rk3: LowStorageRk<3>,
}

impl Pusher {
    fn new(integrator: Integrator) -> Self {
        Pusher {
            rk2: LowStorageRk::new(integrator),
            rk3: LowStorageRk::new(integrator),
        }
    }

    /// Moves `pos` (`pos[2]` unused in 2D) over `[t0, t0 + dt]` with
    /// `velocity(t, pos, out)`.
    fn step(
        &mut self,
        dim: usize,
        t0: f64,
        dt: f64,
        pos: &mut [Vec<f64>; 3],
        velocity: impl Fn(f64, &[Vec<f64>], &mut [Vec<f64>]),
    ) {
        if dim == 2 {
            let mut state = [std::mem::take(&mut pos[0]), std::mem::take(&mut pos[1])];
            self.rk2
                .step(t0, dt, &mut state, |t, p, o| velocity(t, p, o));
            let [x, y] = state;
            (pos[0], pos[1]) = (x, y);
        } else {
            self.rk3.step(t0, dt, pos, |t, p, o| velocity(t, p, o));
        }
    }
}

/// The phi grid of a level-set solver, for `/grid/phi` (`foxglove.Grid`).
#[derive(Debug, Clone, Copy)]
pub struct PhiGrid<'a> {
    /// Coordinates of node (0, 0, 0).
    pub origin: [f64; 3],
    /// Node spacing.
    pub spacing: f64,
    /// Nodes along x.
    pub nx: usize,
    /// Nodes along y.
    pub ny: usize,
    /// Nodes along z (1 in 2D).
    pub nz: usize,
    /// Values, x fastest (`i + nx (j + ny k)`).
    pub values: &'a [f64],
}

/// The `levelset2d`/`levelset3d` state: band particles (structure of
/// arrays), the phi grid and the solver's scratch.
pub struct LevelSet {
    config: LevelSetConfig,
    n: [usize; 3],
    t: f64,
    steps: u64,
    /// Particle positions (`z` empty in 2D) and `phi`.
    pos: [Vec<f64>; 3],
    phi_p: Vec<f64>,
    /// Node each particle was emitted at.
    node_p: Vec<usize>,
    /// Gradient of the grid `phi` at emission (`z` empty in 2D), for the
    /// sheet test of [`sheet_fit`].
    grad_p: [Vec<f64>; 3],
    sheet: SheetFit,
    /// Interface nodes refitted by the last remeshing.
    refitted: usize,
    /// Grid `phi`.
    phi: Vec<f64>,
    /// Scratch: deposited phi and support.
    dep: Vec<f64>,
    support: Vec<f64>,
    ones: Vec<f64>,
    /// Geometry: nx, ny, nz, kappa at the nodes.
    geom: [Vec<f64>; 4],
    /// Curvature-flow velocity on the grid (x, y, z).
    speed: [Vec<f64>; 3],
    p2m: P2m,
    reinit: Reinitializer,
    pusher: Pusher,
    /// Escaped-marker correction, when on, with its integrator.
    markers: Option<Markers>,
    marker_pusher: Pusher,
    /// Markers that escaped in the last step.
    escaped: usize,
    flow2: Option<Box<dyn Flow2d>>,
    flow3: Option<EnrightDeformation>,
    grad_max: f64,
    max_speed: f64,
    last_dt: f64,
    area0: f64,
    /// Interface nodes left without full support by the last remeshing.
    unsupported_interface: usize,
    /// The lowest-index node among them (`usize::MAX` when none).
    first_unsupported: usize,
    geometry_valid: bool,
}

impl LevelSet {
    /// The initial state of `config`: `phi` on the grid, reinitialised,
    /// and the band particles.
    pub fn new(config: LevelSetConfig) -> Self {
        let n = config.nodes();
        let len = n[0] * n[1] * n[2];
        let phi: Vec<f64> = (0..len)
            .into_par_iter()
            .map(|i| config.shape.phi(config.node(n, i)))
            .collect();
        let flow2: Option<Box<dyn Flow2d>> = match &config.motion {
            Motion::Rotation(r) => Some(Box::new(r.clone())),
            Motion::Vortex(v) => Some(Box::new(v.clone())),
            _ => None,
        };
        let flow3 = match &config.motion {
            Motion::Enright(e) => Some(e.clone()),
            _ => None,
        };
        // Largest |grad u| of the pattern over the grid (time factor <= 1).
        let grad_max = (0..len)
            .into_par_iter()
            .map(|i| {
                let p = config.node(n, i);
                match (&flow2, &flow3) {
                    (Some(f), _) => norm2(f.pattern_gradient(p[0], p[1])),
                    (_, Some(f)) => f.pattern_gradient_norm(p),
                    _ => 0.0,
                }
            })
            .reduce(|| 0.0, f64::max);
        let mut s = LevelSet {
            pusher: Pusher::new(config.integrator),
            markers: None,
            marker_pusher: Pusher::new(config.integrator),
            escaped: 0,
            n,
            t: 0.0,
            steps: 0,
            pos: [Vec::new(), Vec::new(), Vec::new()],
            phi_p: Vec::new(),
            node_p: Vec::new(),
            grad_p: [Vec::new(), Vec::new(), Vec::new()],
            sheet: SheetFit::new(),
            refitted: 0,
            phi,
            dep: vec![0.0; len],
            support: vec![0.0; len],
            ones: Vec::new(),
            geom: std::array::from_fn(|_| vec![0.0; len]),
            speed: std::array::from_fn(|_| {
                if config.b > 0.0 {
                    vec![0.0; len]
                } else {
                    Vec::new()
                }
            }),
            p2m: P2m::new(),
            reinit: Reinitializer::new(),
            flow2,
            flow3,
            grad_max,
            max_speed: 0.0,
            last_dt: 0.0,
            area0: 0.0,
            unsupported_interface: 0,
            first_unsupported: usize::MAX,
            geometry_valid: false,
            config,
        };
        if !s.config.shape.is_distance() {
            s.reinitialise(ReinitMethod::FastMarching, InterfaceInit::Crossings);
        }
        if let Some(per_cell) = s.config.markers {
            s.markers = Some(Markers::new(&s.marker_grid(), &s.phi, per_cell));
        }
        s.emit();
        s.area0 = s.area();
        s
    }

    /// The phi grid (origin, spacing, node counts, values).
    pub fn phi_grid(&self) -> PhiGrid<'_> {
        let d = &self.config.domain;
        PhiGrid {
            origin: [d[0], d[2], d[4]],
            spacing: self.config.h,
            nx: self.n[0],
            ny: self.n[1],
            nz: self.n[2],
            values: &self.phi,
        }
    }

    /// The node grid as the markers see it.
    fn marker_grid(&self) -> enright_markers::Grid {
        let d = &self.config.domain;
        enright_markers::Grid {
            n: self.n,
            origin: [d[0], d[2], d[4]],
            h: self.config.h,
            dim: self.config.dim,
        }
    }

    /// Moves `pos` over `[t0, t0 + dt]` with the particles' velocity and
    /// the registers of `pusher`.
    fn advance(&self, pusher: &mut Pusher, pos: &mut [Vec<f64>; 3], t0: f64, dt: f64) {
        pusher.step(self.config.dim, t0, dt, pos, |t, p, o| {
            self.velocity(t, p, o)
        });
    }

    /// Moves the band particles, then the markers, over `[t0, t0 + dt]`.
    fn move_particles(&mut self, t0: f64, dt: f64) {
        let integrator = self.config.integrator;
        let mut pos = std::mem::take(&mut self.pos);
        let mut pusher = std::mem::replace(&mut self.pusher, Pusher::new(integrator));
        self.advance(&mut pusher, &mut pos, t0, dt);
        (self.pos, self.pusher) = (pos, pusher);
        if let Some(mut m) = self.markers.take() {
            let mut pusher = std::mem::replace(&mut self.marker_pusher, Pusher::new(integrator));
            self.advance(&mut pusher, &mut m.pos, t0, dt);
            (self.markers, self.marker_pusher) = (Some(m), pusher);
        }
    }

    /// Applies the escaped markers' correction to the grid.
    fn correct_with_markers(&mut self) {
        let grid = self.marker_grid();
        if let Some(m) = self.markers.as_mut() {
            self.escaped = m.correct(&grid, &mut self.phi);
            self.geometry_valid = false;
        }
    }

    /// Grid spacing.
    pub fn h(&self) -> f64 {
        self.config.h
    }

    /// Reinitialisation on the band: the initial field from its axis
    /// crossings, later ones keeping the interface values the particles carry.
    fn reinitialise(&mut self, method: ReinitMethod, init: InterfaceInit) {
        let h = self.config.h;
        let width = (self.config.band + 2.0) * h;
        let init = match init {
            InterfaceInit::Keep { tube } => InterfaceInit::Keep { tube: tube * h },
            other => other,
        };
        self.reinit
            .run_with(method, init, self.n, h, width, &mut self.phi);
        self.geometry_valid = false;
    }

    /// Enclosed area (2D) or volume (3D) of `{phi < 0}`.
    pub fn area(&self) -> f64 {
        enclosed_measure(self.config.delta, self.n, self.config.h, &self.phi)
    }

    /// Interface length (2D) or area (3D).
    pub fn interface_measure(&self) -> f64 {
        interface_measure(self.config.delta, self.n, self.config.h, &self.phi)
    }

    /// Expected enclosed measure now, where known (exact shape, or the
    /// initial one for area-preserving flows).
    fn expected_area(&self) -> f64 {
        match (&self.config.motion, &self.config.shape) {
            (Motion::Curvature, Shape::Disk { center: _, radius }) => {
                PI * (radius * radius - 2.0 * self.config.b * self.t).max(0.0)
            }
            _ => self.area0,
        }
    }

    /// Particles at the nodes with `|phi| < band h`. Cost: one pass over
    /// the grid (parallel count) and one sequential copy of the band.
    fn emit(&mut self) {
        let w = self.config.band * self.config.h;
        let phi = &self.phi;
        for v in self.pos.iter_mut() {
            v.clear();
        }
        for v in self.grad_p.iter_mut() {
            v.clear();
        }
        self.phi_p.clear();
        self.node_p.clear();
        let three = self.config.dim == 3;
        let n = self.n;
        let strides = [1, n[0], n[0] * n[1]];
        let inv2h = 0.5 / self.config.h;
        for (i, &p) in phi.iter().enumerate() {
            if p.abs() < w {
                let x = self.config.node(self.n, i);
                self.pos[0].push(x[0]);
                self.pos[1].push(x[1]);
                if three {
                    self.pos[2].push(x[2]);
                }
                self.phi_p.push(p);
                self.node_p.push(i);
                // Central differences, one-sided on the domain's faces.
                for a in 0..self.config.dim {
                    let c = (i / strides[a]) % n[a];
                    let up = if c + 1 < n[a] { phi[i + strides[a]] } else { p };
                    let down = if c > 0 { phi[i - strides[a]] } else { p };
                    let scale = if c > 0 && c + 1 < n[a] {
                        inv2h
                    } else {
                        2.0 * inv2h
                    };
                    self.grad_p[a].push((up - down) * scale);
                }
            }
        }
    }

    fn update_geometry(&mut self) {
        if self.geometry_valid {
            return;
        }
        let [a, b, c, d] = &mut self.geom;
        normals_and_curvature(self.n, self.config.h, &self.phi, [a, b, c, d]);
        self.geometry_valid = true;
    }

    /// Remeshing: M4' P2M of phi and of the support; fully supported nodes
    /// take the normalised deposit, the others are marked far with their
    /// sign kept. Cost: 2 x 16 (2D) or 2 x 64 (3D) node updates per
    /// particle, one pass over the grid; parallel.
    fn remesh(&mut self) {
        let h = self.config.h;
        let d = &self.config.domain;
        let np = self.phi_p.len();
        self.ones.resize(np, 1.0);
        let len = self.phi.len();
        self.dep.resize(len, 0.0);
        self.support.resize(len, 0.0);
        if self.config.dim == 2 {
            let g = GridSpec2::new(d[0], d[2], h, self.n[0], self.n[1]);
            self.p2m.p2m_2d(
                &g,
                Boundary::Free,
                &self.pos[0],
                &self.pos[1],
                &self.phi_p,
                &mut self.dep,
            );
            self.p2m.p2m_2d(
                &g,
                Boundary::Free,
                &self.pos[0],
                &self.pos[1],
                &self.ones,
                &mut self.support,
            );
        } else {
            let g = GridSpec3::new([d[0], d[2], d[4]], h, self.n);
            self.p2m.p2m_3d(
                &g,
                Boundary::Free,
                &self.pos[0],
                &self.pos[1],
                &self.pos[2],
                &self.phi_p,
                &mut self.dep,
            );
            self.p2m.p2m_3d(
                &g,
                Boundary::Free,
                &self.pos[0],
                &self.pos[1],
                &self.pos[2],
                &self.ones,
                &mut self.support,
            );
        }
        let far = (self.config.band + 2.0) * h;
        let (dep, support) = (&self.dep, &self.support);
        self.phi.par_iter_mut().enumerate().for_each(|(i, p)| {
            let s = support[i];
            if (s - 1.0).abs() <= SUPPORT_TOL {
                *p = dep[i] / s;
            } else {
                let sign = if s > 0.25 { dep[i] } else { *p };
                *p = if sign < 0.0 { -far } else { far };
            }
        });
        self.refitted = if self.config.sheet_fit {
            let particles = Particles {
                n: self.n,
                origin: [d[0], d[2], d[4]],
                h,
                dim: self.config.dim,
                pos: &self.pos,
                phi: &self.phi_p,
                grad: [&self.grad_p[0], &self.grad_p[1], &self.grad_p[2]],
            };
            self.sheet.apply(&particles, &mut self.phi, |i| {
                (support[i] - 1.0).abs() <= SUPPORT_TOL
            })
        } else {
            0
        };
        // Interface nodes (sign change to an axis neighbour) without support.
        let n = self.n;
        let strides = [1, n[0], n[0] * n[1]];
        let dims = self.config.dim;
        let phi = &self.phi;
        let unsupported = (0..len)
            .into_par_iter()
            .filter(|&i| {
                (0..dims).any(|a| {
                    let c = (i / strides[a]) % n[a];
                    c + 1 < n[a] && phi[i] * phi[i + strides[a]] <= 0.0 && {
                        let j = i + strides[a];
                        (support[i] - 1.0).abs() > SUPPORT_TOL
                            || (support[j] - 1.0).abs() > SUPPORT_TOL
                    }
                })
            })
            .fold(
                || (0, usize::MAX),
                |(count, first), i| (count + 1, first.min(i)),
            )
            .reduce(|| (0, usize::MAX), |a, b| (a.0 + b.0, a.1.min(b.1)));
        self.unsupported_interface = unsupported.0;
        self.first_unsupported = unsupported.1;
        self.geometry_valid = false;
    }

    /// Curvature-flow velocity `-b kappa n` on the grid, `|kappa| <= 1/h`.
    fn update_speed(&mut self) {
        self.update_geometry();
        let (b, kmax) = (self.config.b, 1.0 / self.config.h);
        let g = &self.geom;
        let [sx, sy, sz] = &mut self.speed;
        sx.par_iter_mut()
            .zip(sy.par_iter_mut())
            .zip(sz.par_iter_mut())
            .enumerate()
            .for_each(|(i, ((x, y), z))| {
                let k = -b * g[3][i].clamp(-kmax, kmax);
                (*x, *y, *z) = (k * g[0][i], k * g[1][i], k * g[2][i]);
            });
    }

    /// Mean `|grad phi|` over the interface nodes (centred differences).
    fn interface_gradient(&self) -> f64 {
        let n = self.n;
        let h = self.config.h;
        let strides = [1, n[0], n[0] * n[1]];
        let dims = self.config.dim;
        let phi = &self.phi;
        let (sum, count) = (0..phi.len())
            .into_par_iter()
            .filter_map(|i| {
                let mut g2 = 0.0;
                let mut cross = false;
                for a in 0..dims {
                    let c = (i / strides[a]) % n[a];
                    if c == 0 || c + 1 == n[a] {
                        return None;
                    }
                    let (m, p) = (phi[i - strides[a]], phi[i + strides[a]]);
                    cross |= phi[i] * p < 0.0;
                    g2 += ((p - m) / (2.0 * h)).powi(2);
                }
                cross.then(|| (g2.sqrt(), 1usize))
            })
            .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        if count == 0 {
            1.0
        } else {
            sum / count as f64
        }
    }

    /// Area of the symmetric difference between `{phi < 0}` (bilinear or
    /// trilinear interpolant) and the exact region, divided by the exact
    /// interface measure, in units of `h`; `None` where the exact shape is
    /// unknown. Sampled with 8 (2D) or 4 (3D) points per axis in the cells
    /// near either interface. Cost: 64 (2D) / 64 (3D) samples per band cell,
    /// parallel over cells.
    pub fn shape_error(&self) -> Option<f64> {
        let t = self.t;
        self.config.exact_phi([0.5; 3], t)?;
        let c = &self.config;
        let n = self.n;
        let h = c.h;
        let three = c.dim == 3;
        let m = if three { 4 } else { 8 };
        let cells = [n[0] - 1, n[1] - 1, if three { n[2] - 1 } else { 1 }];
        let strides = [1, n[0], n[0] * n[1]];
        let phi = &self.phi;
        let near = 3.0 * h;
        let sub = 1.0 / m as f64;
        let vol: f64 = (0..cells[0] * cells[1] * cells[2])
            .into_par_iter()
            .map(|cell| {
                let (i, j, k) = (
                    cell % cells[0],
                    (cell / cells[0]) % cells[1],
                    cell / (cells[0] * cells[1]),
                );
                let base = i + strides[1] * j + strides[2] * k;
                let corner = |a: usize, b: usize, cc: usize| {
                    phi[base + a + strides[1] * b + strides[2] * cc]
                };
                let x0 = c.node(n, base);
                let kk = if three { 2 } else { 1 };
                let mut close = false;
                for cc in 0..kk {
                    for b in 0..2 {
                        for a in 0..2 {
                            close |= corner(a, b, cc).abs() < near;
                        }
                    }
                }
                let centre = [
                    x0[0] + 0.5 * h,
                    x0[1] + 0.5 * h,
                    if three { x0[2] + 0.5 * h } else { 0.0 },
                ];
                let ex = c.exact_phi(centre, t).unwrap_or(0.0);
                if !close && ex.abs() > near {
                    return 0.0;
                }
                let mut bad = 0usize;
                let mz = if three { m } else { 1 };
                for sz in 0..mz {
                    let fz = if three { (sz as f64 + 0.5) * sub } else { 0.0 };
                    for sy in 0..m {
                        let fy = (sy as f64 + 0.5) * sub;
                        for sx in 0..m {
                            let fx = (sx as f64 + 0.5) * sub;
                            let lerp2 = |cc: usize| {
                                (1.0 - fy) * ((1.0 - fx) * corner(0, 0, cc) + fx * corner(1, 0, cc))
                                    + fy * ((1.0 - fx) * corner(0, 1, cc) + fx * corner(1, 1, cc))
                            };
                            let v = if three {
                                (1.0 - fz) * lerp2(0) + fz * lerp2(1)
                            } else {
                                lerp2(0)
                            };
                            let p = [x0[0] + fx * h, x0[1] + fy * h, x0[2] + fz * h];
                            let e = c.exact_phi(p, t).unwrap_or(0.0);
                            if (v < 0.0) != (e < 0.0) {
                                bad += 1;
                            }
                        }
                    }
                }
                bad as f64 * (sub * h).powi(c.dim as i32)
            })
            .sum();
        let measure = self.exact_interface_measure()?;
        Some(vol / measure / h)
    }

    /// Exact perimeter (2D) or surface area (3D) of the exact shape now.
    fn exact_interface_measure(&self) -> Option<f64> {
        match (&self.config.shape, &self.config.motion) {
            (Shape::Ellipse { a, b, .. }, _) => {
                let q = ((a - b) / (a + b)).powi(2);
                let (mut term, mut sum) = (1.0, 1.0);
                for k in 1..60 {
                    let c = (0.5 - (k as f64 - 1.0)) / k as f64;
                    term *= c * c * q;
                    sum += term;
                }
                Some(PI * (a + b) * sum)
            }
            (
                Shape::Zalesak {
                    radius,
                    slot_width,
                    slot_depth,
                    ..
                },
                _,
            ) => {
                // Arc outside the slot, two slot walls and the slot top.
                let half = (0.5 * slot_width / radius).asin();
                let wall = slot_depth - radius * (1.0 - half.cos());
                Some(radius * (2.0 * PI - 2.0 * half) + 2.0 * wall + slot_width)
            }
            (Shape::Disk { radius, .. }, Motion::Curvature) => Some(
                2.0 * PI
                    * (radius * radius - 2.0 * self.config.b * self.t)
                        .max(0.0)
                        .sqrt(),
            ),
            (Shape::Disk { radius, .. }, _) => Some(if self.config.dim == 3 {
                4.0 * PI * radius * radius
            } else {
                2.0 * PI * radius
            }),
        }
    }

    /// Velocities of the particles at time `t` (flow plus curvature) into
    /// `out`. Cost: one flow evaluation and, for curvature flow, a 16/64-node
    /// M2P per particle; parallel.
    fn velocity(&self, t: f64, pos: &[Vec<f64>], out: &mut [Vec<f64>]) {
        let three = self.config.dim == 3;
        if self.config.b > 0.0 {
            let d = &self.config.domain;
            if three {
                let g = GridSpec3::new([d[0], d[2], d[4]], self.config.h, self.n);
                let [o0, o1, o2] = out else {
                    unreachable!("3 components")
                };
                crate::core::interpolation::m2p_3d(
                    &g,
                    Boundary::Free,
                    [&self.speed[0], &self.speed[1], &self.speed[2]],
                    [&pos[0], &pos[1], &pos[2]],
                    [o0, o1, o2],
                );
            } else {
                let g = GridSpec2::new(d[0], d[2], self.config.h, self.n[0], self.n[1]);
                let [o0, o1] = out else {
                    unreachable!("2 components")
                };
                m2p_2d(
                    &g,
                    Boundary::Free,
                    [&self.speed[0], &self.speed[1]],
                    &pos[0],
                    &pos[1],
                    [o0, o1],
                );
            }
        } else {
            for o in out.iter_mut() {
                o.par_iter_mut().for_each(|v| *v = 0.0);
            }
        }
        if let Some(f) = &self.flow2 {
            let [o0, o1] = out else {
                unreachable!("2 components")
            };
            // u = f(t) U(x, y): the time factor once per call.
            let k = f.factor(t);
            o0.par_iter_mut()
                .zip(o1.par_iter_mut())
                .zip(pos[0].par_iter().zip(pos[1].par_iter()))
                .for_each(|((u, v), (&x, &y))| {
                    let (a, b) = f.pattern(x, y);
                    *u += k * a;
                    *v += k * b;
                });
        }
        if let Some(f) = &self.flow3 {
            let [o0, o1, o2] = out else {
                unreachable!("3 components")
            };
            o0.par_iter_mut()
                .zip(o1.par_iter_mut())
                .zip(o2.par_iter_mut())
                .enumerate()
                .for_each(|(p, ((u, v), w))| {
                    let q = f.velocity([pos[0][p], pos[1][p], pos[2][p]], t);
                    *u += q[0];
                    *v += q[1];
                    *w += q[2];
                });
        }
    }
}

impl Solver for LevelSet {
    fn time(&self) -> f64 {
        self.t
    }

    fn n_particles(&self) -> usize {
        self.phi_p.len()
    }

    fn stable_dt(&self) -> f64 {
        let mut dt = f64::INFINITY;
        if self.grad_max > 0.0 {
            dt = self.config.lcfl / self.grad_max;
        }
        if self.config.b > 0.0 {
            dt = dt.min(self.config.curvature_cfl * self.config.h * self.config.h / self.config.b);
        }
        dt
    }

    /// Cost per step: advection (one flow evaluation per particle and stage,
    /// plus a 16/64-node M2P for curvature flow), remeshing (2 x 16/64 node
    /// updates per particle), reinitialisation (`O(n_band log n_band)` for
    /// fast marching) and emission (one pass over the grid).
    fn step(&mut self, dt: f64) {
        if self.config.b > 0.0 {
            self.update_speed();
        }
        let t0 = self.t;
        self.move_particles(t0, dt);
        // Largest particle speed at the start of the step, for the CFL report.
        self.max_speed = self.max_particle_speed(t0);
        self.remesh();
        self.steps += 1;
        // Enright et al. correct again after the reinitialisation; here that
        // second pass leaves its nodes' neighbours un-reinitialised, holes
        // in the next band (band_too_thin at h = 1/128 on the single
        // vortex), so the markers correct once, before it.
        self.correct_with_markers();
        if let Some(method) = self.config.reinit {
            if self.steps.is_multiple_of(self.config.reinit_every as u64) {
                self.reinitialise(method, self.config.interface_init);
            }
        }
        let grid = self.marker_grid();
        let reseed = self.steps.is_multiple_of(self.config.reseed_every);
        if let Some(m) = self.markers.as_mut() {
            m.update(&grid, &self.phi, reseed);
        }
        self.emit();
        self.t += dt;
        self.last_dt = dt;
    }

    fn snapshot(&self, fields: &[String]) -> Frame {
        let needs_geometry = fields.iter().any(|f| f != "phi");
        let geom_owned;
        let geom = if needs_geometry && !self.geometry_valid {
            let len = self.phi.len();
            let mut g: [Vec<f64>; 4] = std::array::from_fn(|_| vec![0.0; len]);
            let [a, b, c, d] = &mut g;
            normals_and_curvature(self.n, self.config.h, &self.phi, [a, b, c, d]);
            geom_owned = g;
            &geom_owned
        } else {
            &self.geom
        };
        let at = |k: usize| -> Vec<f64> { self.node_p.iter().map(|&i| geom[k][i]).collect() };
        let fields = fields
            .iter()
            .map(|name| {
                let values = match name.as_str() {
                    "phi" => self.phi_p.clone(),
                    "nx" => at(0),
                    "ny" => at(1),
                    "nz" => at(2),
                    "curvature" => at(3),
                    other => unreachable!("field {other} was validated"),
                };
                (name.clone(), values)
            })
            .collect();
        let mut positions = vec![self.pos[0].clone(), self.pos[1].clone()];
        if self.config.dim == 3 {
            positions.push(self.pos[2].clone());
        }
        // In 2D the phi grid goes to /grid/phi, clamped to the band's reach
        // (nodes far from the interface only keep their sign).
        let mut grids = Vec::new();
        if self.config.dim == 2 {
            let g = self.phi_grid();
            let reach = (self.config.band + 2.0) * self.config.h;
            grids.push(GridField {
                name: "phi".into(),
                origin: [g.origin[0], g.origin[1]],
                spacing: [g.spacing, g.spacing],
                nx: g.nx,
                ny: g.ny,
                values: g.values.iter().map(|v| v.clamp(-reach, reach)).collect(),
            });
        }
        Frame {
            t: self.t,
            dim: self.config.dim,
            positions,
            fields,
            grids,
        }
    }

    fn diagnostics(&self) -> Diagnostics {
        let mut d = Diagnostics::default();
        let area = self.area();
        let (a_name, l_name) = if self.config.dim == 3 {
            ("volume", "interface_area")
        } else {
            ("area", "interface_length")
        };
        d.num(a_name, area)
            .num("area_change", area / self.area0 - 1.0)
            .num(l_name, self.interface_measure())
            .count("n_particles", self.phi_p.len() as u64)
            .num("cfl", self.last_dt * self.max_speed / self.config.h)
            .num("lcfl", self.last_dt * self.grad_max)
            .num("grad_phi_interface", self.interface_gradient())
            .count(
                "unsupported_interface_nodes",
                self.unsupported_interface as u64,
            )
            .count("refitted_nodes", self.refitted as u64)
            .count(
                "n_markers",
                self.markers.as_ref().map_or(0, |m| m.len() as u64),
            )
            .count("escaped_markers", self.escaped as u64)
            .text(
                "reinit",
                self.config.reinit.map_or("none", ReinitMethod::name),
            )
            .text("delta", self.config.delta.name())
            .text("preset", self.config.preset.clone());
        if matches!(self.config.motion, Motion::Curvature) {
            d.num("exact_area", self.expected_area());
        }
        if let Some(e) = self.shape_error() {
            d.num("shape_error", e);
        }
        d
    }

    fn check(&self) -> Result<(), Failure> {
        let t = self.t;
        if let Some(i) = self.phi.par_iter().position_any(|p| !p.is_finite()) {
            return Err(Failure {
                check: "non_finite",
                detail: format!("grid phi at node {i} is {} at t = {t:.6}", self.phi[i]),
            });
        }
        if let Some(p) = (0..self.phi_p.len()).into_par_iter().find_any(|&p| {
            !(self.pos[0][p].is_finite() && self.pos[1][p].is_finite() && self.phi_p[p].is_finite())
        }) {
            return Err(Failure {
                check: "non_finite",
                detail: format!("particle {p} is not finite at t = {t:.6}"),
            });
        }
        if self.unsupported_interface > 0 {
            let at = self.config.node(self.n, self.first_unsupported);
            let at = &at[..self.config.dim];
            return Err(Failure {
                check: "band_too_thin",
                detail: format!(
                    "{} interface nodes without full M4' support after remeshing at t = {t:.6}, the first at {at:.4?} (band {} cells, cfl {:.2}{})",
                    self.unsupported_interface,
                    self.config.band,
                    self.last_dt * self.max_speed / self.config.h,
                    if self.config.reinit.is_none() { ", no reinitialisation" } else { "" }
                ),
            });
        }
        let (area, expected) = (self.area(), self.expected_area());
        let drift = (area - expected) / expected;
        if drift.abs() > MAX_AREA_DRIFT {
            return Err(Failure {
                check: "area_drift",
                detail: format!(
                    "enclosed measure {area:.5e} vs expected {expected:.5e} ({:+.1}% > {:.0}%) at t = {t:.6}",
                    100.0 * drift,
                    100.0 * MAX_AREA_DRIFT
                ),
            });
        }
        let g = self.interface_gradient();
        if !(1.0 / MAX_GRADIENT_DRIFT..=MAX_GRADIENT_DRIFT).contains(&g) {
            return Err(Failure {
                check: "gradient_drift",
                detail: format!(
                    "mean |grad phi| at the interface is {g:.3}, outside [0.5, 2], at t = {t:.6}"
                ),
            });
        }
        Ok(())
    }
}

impl LevelSet {
    fn max_particle_speed(&self, t: f64) -> f64 {
        let three = self.config.dim == 3;
        (0..self.phi_p.len())
            .into_par_iter()
            .map(|p| {
                let mut s = 0.0;
                if let Some(f) = &self.flow2 {
                    let (u, v) = f.velocity(self.pos[0][p], self.pos[1][p], t);
                    s = u.hypot(v);
                }
                if let (Some(f), true) = (&self.flow3, three) {
                    let q = f.velocity([self.pos[0][p], self.pos[1][p], self.pos[2][p]], t);
                    s = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
                }
                if self.config.b > 0.0 {
                    let i = self.node_p[p];
                    s += self.speed[0][i]
                        .hypot(self.speed[1][i])
                        .hypot(self.speed[2][i]);
                }
                s
            })
            .reduce(|| 0.0, f64::max)
    }
}

#[cfg(test)]
mod tests;
