//! Geometry and initial state of the liquid presets (`sph2d`, `sph3d`):
//! fluid particles on a lattice of spacing `dx`, and several layers of wall
//! (dummy) particles on the same lattice outside the fluid domain.
use std::f64::consts::PI;

/// Liquid presets.
pub const PRESETS: &[&str] = &[
    "dam_break",
    "hydrostatic_tank",
    "taylor_green",
    "poiseuille",
];

/// A validated preset with its physical parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Preset {
    /// Water column `a` x `2a` (x `depth`) at the left wall of a `5a` x `3a` tank.
    DamBreak {
        /// Column width.
        a: f64,
        /// Tank depth (3D).
        depth: f64,
    },
    /// Water at rest of depth `depth` in a tank of width `width`.
    HydrostaticTank {
        /// Water depth `H`.
        depth: f64,
        /// Tank width (and depth in 3D).
        width: f64,
        /// Gravity ramp time (`params.ramp_time`, Adami et al. 2012, sec.
        /// 4.1); 0, the default, starts in hydrostatic equilibrium with
        /// full gravity (densities from the inverted Tait equation of
        /// `rho0 g (H - y)`, the column's layers compressed to match).
        ramp: f64,
    },
    /// Periodic unit box, `u = -U cos(2 pi x) sin(2 pi y)`, `v = U sin(2 pi x) cos(2 pi y)`.
    TaylorGreen {
        /// Reynolds number `U L / nu` (U = L = 1).
        re: f64,
    },
    /// Channel of width `width` between walls at y = 0 and y = width,
    /// periodic in x, driven by a body force giving centreline speed `u_max`.
    Poiseuille {
        /// Channel width.
        width: f64,
        /// Centreline speed of the steady profile.
        u_max: f64,
        /// Reynolds number `u_max width / nu`.
        re: f64,
    },
}

/// Particle layout of a preset.
#[derive(Debug, Clone)]
pub struct Layout<const D: usize> {
    /// Fluid positions.
    pub fluid: Vec<[f64; D]>,
    /// Wall positions.
    pub walls: Vec<[f64; D]>,
    /// Neighbour-search box.
    pub lo: [f64; D],
    /// Neighbour-search box.
    pub hi: [f64; D],
    /// Periodic axes.
    pub periodic: [bool; D],
    /// Inner faces of the container (where fluid may be): `[lo, hi]` per axis.
    pub inner_lo: [f64; D],
    /// Inner faces of the container.
    pub inner_hi: [f64; D],
}

impl Preset {
    /// Kinematic viscosity.
    pub fn nu(&self, nu_param: f64) -> f64 {
        match self {
            Preset::TaylorGreen { re } => 1.0 / re,
            Preset::Poiseuille { width, u_max, re } => u_max * width / re,
            _ => nu_param,
        }
    }

    /// Largest expected speed (for `c0 = 10 v_max`).
    pub fn v_max(&self, g: f64) -> f64 {
        match self {
            Preset::DamBreak { a, .. } => (2.0 * g * 2.0 * a).sqrt(),
            Preset::HydrostaticTank { depth, .. } => (2.0 * g * depth).sqrt(),
            Preset::TaylorGreen { .. } => 1.0,
            Preset::Poiseuille { u_max, .. } => *u_max,
        }
    }

    /// Body force per unit mass along x (Poiseuille).
    pub fn body_force(&self) -> f64 {
        match self {
            Preset::Poiseuille { width, u_max, re } => {
                8.0 * (u_max * width / re) * u_max / (width * width)
            }
            _ => 0.0,
        }
    }

    /// Fraction of gravity acting at time `t`: the ramp
    /// `(sin((t / ramp - 1/2) pi) + 1) / 2` of Adami et al. for `t < ramp`.
    pub fn gravity_factor(&self, t: f64) -> f64 {
        match self {
            Preset::HydrostaticTank { ramp, .. } if *ramp > 0.0 && t < *ramp => {
                0.5 * (((t / ramp) - 0.5) * PI).sin() + 0.5
            }
            _ => 1.0,
        }
    }

    /// Whether gravity acts (free-surface presets).
    pub fn has_gravity(&self) -> bool {
        matches!(
            self,
            Preset::DamBreak { .. } | Preset::HydrostaticTank { .. }
        )
    }

    /// Height of the free surface at rest (hydrostatic initial pressure).
    pub fn surface(&self) -> Option<f64> {
        match self {
            Preset::DamBreak { a, .. } => Some(2.0 * a),
            Preset::HydrostaticTank { depth, ramp, .. } if *ramp == 0.0 => Some(*depth),
            _ => None,
        }
    }

    /// Height of the free surface at rest, whether or not the initial
    /// state is hydrostatic (the reference of the density diffusion's
    /// hydrostatic part).
    pub fn rest_surface(&self) -> Option<f64> {
        match self {
            Preset::DamBreak { a, .. } => Some(2.0 * a),
            Preset::HydrostaticTank { depth, .. } => Some(*depth),
            _ => None,
        }
    }

    /// Initial velocity at `x`.
    pub fn velocity<const D: usize>(&self, x: &[f64; D]) -> [f64; D] {
        let mut v = [0.0; D];
        if let Preset::TaylorGreen { .. } = self {
            let (k, y) = (2.0 * PI, x[1]);
            v[0] = -(k * x[0]).cos() * (k * y).sin();
            v[1] = (k * x[0]).sin() * (k * y).cos();
        }
        v
    }

    /// Initial dynamic pressure (Taylor-Green), relative to the background.
    pub fn pressure<const D: usize>(&self, x: &[f64; D], rho0: f64) -> f64 {
        if let Preset::TaylorGreen { .. } = self {
            let k = 4.0 * PI;
            -0.25 * rho0 * ((k * x[0]).cos() + (k * x[1]).cos())
        } else {
            0.0
        }
    }

    /// The particles for spacing `dx` and `layers` wall layers.
    pub fn layout<const D: usize>(&self, dx: f64, layers: usize) -> Layout<D> {
        let mut out = Layout::<D> {
            fluid: Vec::new(),
            walls: Vec::new(),
            lo: [0.0; D],
            hi: [0.0; D],
            periodic: [false; D],
            inner_lo: [0.0; D],
            inner_hi: [0.0; D],
        };
        let wl = layers as f64 * dx;
        // (fluid box, container box, which container faces are walls: [lo, hi] per axis, open top)
        let (fluid_hi, tank_hi, walls_lo, walls_hi): ([f64; D], [f64; D], [bool; D], [bool; D]) =
            match *self {
                Preset::DamBreak { a, depth } => (
                    std::array::from_fn(|k| [a, 2.0 * a, depth][k]),
                    std::array::from_fn(|k| [5.0 * a, 3.0 * a, depth][k]),
                    [true; D],
                    std::array::from_fn(|k| k != 1),
                ),
                Preset::HydrostaticTank { depth, width, .. } => (
                    std::array::from_fn(|k| [width, depth, width][k]),
                    std::array::from_fn(|k| [width, 1.5 * depth, width][k]),
                    [true; D],
                    std::array::from_fn(|k| k != 1),
                ),
                Preset::TaylorGreen { .. } => ([1.0; D], [1.0; D], [false; D], [false; D]),
                Preset::Poiseuille { width, .. } => {
                    let len = (8.0 * dx).max(0.5 * width);
                    (
                        std::array::from_fn(|k| [len, width, len][k]),
                        std::array::from_fn(|k| [len, width, len][k]),
                        std::array::from_fn(|k| k == 1),
                        std::array::from_fn(|k| k == 1),
                    )
                }
            };
        for k in 0..D {
            out.periodic[k] = !walls_lo[k] && !walls_hi[k];
            out.inner_lo[k] = 0.0;
            out.inner_hi[k] = tank_hi[k];
            out.lo[k] = if walls_lo[k] { -wl - dx } else { 0.0 };
            out.hi[k] = if walls_hi[k] {
                tank_hi[k] + wl + dx
            } else if out.periodic[k] {
                tank_hi[k]
            } else {
                tank_hi[k] + 2.0 * wl
            };
        }
        // Snap the periodic lengths to the lattice.
        let count = |len: f64| (len / dx).round().max(1.0) as i64;
        let nf: [i64; D] = std::array::from_fn(|k| count(fluid_hi[k]));
        for (k, &n) in nf.iter().enumerate() {
            if out.periodic[k] {
                out.hi[k] = n as f64 * dx;
                out.inner_hi[k] = out.hi[k];
            }
        }
        let lat =
            |idx: &[i64; D]| -> [f64; D] { std::array::from_fn(|k| (idx[k] as f64 + 0.5) * dx) };
        let total: i64 = nf.iter().product();
        for m in 0..total {
            let mut mm = m;
            let idx: [i64; D] = std::array::from_fn(|k| {
                let v = mm % nf[k];
                mm /= nf[k];
                v
            });
            out.fluid.push(lat(&idx));
        }
        // Walls: lattice nodes within `layers` of a wall face, outside the container.
        let nt: [i64; D] = std::array::from_fn(|k| count(tank_hi[k]));
        let lo_i: [i64; D] =
            std::array::from_fn(|k| if walls_lo[k] { -(layers as i64) } else { 0 });
        let hi_i: [i64; D] = std::array::from_fn(|k| {
            if walls_hi[k] {
                nt[k] + layers as i64
            } else if out.periodic[k] {
                nf[k]
            } else {
                nt[k]
            }
        });
        let span: [i64; D] = std::array::from_fn(|k| hi_i[k] - lo_i[k]);
        let total: i64 = span.iter().product();
        for m in 0..total {
            let mut mm = m;
            let idx: [i64; D] = std::array::from_fn(|k| {
                let v = lo_i[k] + mm % span[k];
                mm /= span[k];
                v
            });
            let outside = (0..D).any(|k| idx[k] < 0 || (walls_hi[k] && idx[k] >= nt[k]));
            if outside {
                out.walls.push(lat(&idx));
            }
        }
        out
    }
}
