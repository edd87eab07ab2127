//! Smoothed particle hydrodynamics (section 2.2.1 of the notes): `sph1d`
//! (compressible gas, [`gas1d`]) and `sph2d`/`sph3d` (free-surface liquids,
//! [`liquid`]: weakly compressible [`wcsph`], `method.pressure = "wcsph"`,
//! or divergence-free [`dfsph`], `method.pressure = "dfsph"`).
//!
//! Shared mechanisms live in `core`: kernels in
//! [`crate::core::sph_kernels`], cell lists in [`crate::core::neighbours`].
pub mod adami2012_walls;
pub mod dfsph;
pub mod gas1d;
pub mod lattice;
pub mod liquid;
pub mod presets;
pub mod sod;
pub mod wcsph;

use crate::scene::{Errors, Scene, SceneError};
use crate::solvers::Configured;

/// Reads an SPH scene (`sph1d`, `sph2d` or `sph3d`).
pub fn configure(scene: &Scene) -> Result<Box<dyn Configured>, SceneError> {
    match scene.solver.as_str() {
        "sph1d" => gas1d::configure(scene),
        "sph2d" => liquid::configure::<2>(scene),
        "sph3d" => liquid::configure::<3>(scene),
        other => Err(SceneError::one(
            "solver",
            format!("\"{other}\" is not an SPH solver"),
        )),
    }
}

/// SPH steps are chosen by the method's own limits (`method.cfl`):
/// `time.lcfl` does not apply and is rejected by name.
pub(crate) fn check_time_section(scene: &Scene, errors: &Errors, solver: &str) {
    if scene.time.lcfl.is_some() {
        errors.push(
            "time.lcfl",
            format!("not used by {solver}; its step follows method.cfl (acoustic/velocity CFL)"),
        );
    }
}

/// The `q`-quantile (0..1) of `|x|` over `values`, sorting `scratch` (a
/// select, O(N)).
pub(crate) fn percentile_abs(
    values: impl Iterator<Item = f64>,
    q: f64,
    scratch: &mut Vec<f64>,
) -> f64 {
    scratch.clear();
    scratch.extend(values.map(f64::abs));
    if scratch.is_empty() {
        return 0.0;
    }
    let k = ((scratch.len() - 1) as f64 * q).round() as usize;
    let (_, v, _) = scratch.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *v
}
