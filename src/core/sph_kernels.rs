//! SPH smoothing kernels `W(r, h) = sigma_D / h^D f(r / h)` with their
//! radial derivatives, in 1D, 2D and 3D.
//!
//! - cubic spline (Monaghan & Lattanzio 1985), support `2h`;
//! - Wendland C2 (Wendland 1995; Dehnen & Aly 2012), support `2h`; its 1D
//!   form is the C2 Wendland function of the line, `(1 - q/2)^3 (1.5 q + 1)`;
//! - quintic spline (Morris et al. 1997), support `3h`.
//!
//! Static dispatch: every shape is a zero-sized type implementing
//! [`KernelShape`], so `Kernel<CubicSpline>` inlines into a solver's loops.
//! [`KernelKind`] is the run-time choice read from a scene; its methods
//! dispatch with a `match` (one predictable branch per call).
//!
//! Cost: a kernel value or derivative is a handful of flops (no
//! transcendental functions, no division beyond the cached `1/h`), and no
//! branch: the piecewise shapes are sums of truncated powers, so loops over
//! pairs vectorise ([`FixedKernel::w_and_gradient`]).

/// The dimensionless shape `f(q)` of a kernel, `q = r / h`.
pub trait KernelShape: Copy + Send + Sync + 'static {
    /// Support radius in units of `h`.
    const SUPPORT: f64;
    /// `f(q)`, zero for `q >= SUPPORT`.
    fn f(q: f64, dim: usize) -> f64;
    /// `df/dq`.
    fn df(q: f64, dim: usize) -> f64;
    /// Normalisation `sigma_D` so that `W` integrates to 1 in `dim` dimensions.
    fn sigma(dim: usize) -> f64;
}

/// `max(t, 0)` as one select (the shapes' truncated powers, without a
/// branch, so that a loop over pairs vectorises).
#[inline(always)]
fn positive(t: f64) -> f64 {
    if t > 0.0 {
        t
    } else {
        0.0
    }
}

/// Monaghan's cubic B-spline, support `2h`.
#[derive(Debug, Clone, Copy, Default)]
pub struct CubicSpline;

/// Wendland's C2 function, support `2h`.
#[derive(Debug, Clone, Copy, Default)]
pub struct WendlandC2;

/// The quintic B-spline, support `3h`.
#[derive(Debug, Clone, Copy, Default)]
pub struct QuinticSpline;

const PI: f64 = std::f64::consts::PI;

impl KernelShape for CubicSpline {
    const SUPPORT: f64 = 2.0;
    #[inline]
    fn f(q: f64, _dim: usize) -> f64 {
        // 1 - 1.5 q^2 + 0.75 q^3 below 1, 0.25 (2 - q)^3 to 2: the
        // truncated powers, without a branch.
        let (a, b) = (positive(1.0 - q), positive(2.0 - q));
        0.25 * b * b * b - a * a * a
    }
    #[inline]
    fn df(q: f64, _dim: usize) -> f64 {
        let (a, b) = (positive(1.0 - q), positive(2.0 - q));
        3.0 * a * a - 0.75 * b * b
    }
    fn sigma(dim: usize) -> f64 {
        match dim {
            1 => 2.0 / 3.0,
            2 => 10.0 / (7.0 * PI),
            _ => 1.0 / PI,
        }
    }
}

impl KernelShape for WendlandC2 {
    const SUPPORT: f64 = 2.0;
    #[inline]
    fn f(q: f64, dim: usize) -> f64 {
        let t = positive(1.0 - 0.5 * q);
        if dim == 1 {
            t * t * t * (1.5 * q + 1.0)
        } else {
            t * t * t * t * (2.0 * q + 1.0)
        }
    }
    #[inline]
    fn df(q: f64, dim: usize) -> f64 {
        let t = positive(1.0 - 0.5 * q);
        if dim == 1 {
            -3.0 * q * t * t
        } else {
            -5.0 * q * t * t * t
        }
    }
    fn sigma(dim: usize) -> f64 {
        match dim {
            1 => 5.0 / 8.0,
            2 => 7.0 / (4.0 * PI),
            _ => 21.0 / (16.0 * PI),
        }
    }
}

impl KernelShape for QuinticSpline {
    const SUPPORT: f64 = 3.0;
    #[inline]
    fn f(q: f64, _dim: usize) -> f64 {
        let p5 = |t: f64| {
            let t = positive(t);
            let t2 = t * t;
            t2 * t2 * t
        };
        p5(3.0 - q) - 6.0 * p5(2.0 - q) + 15.0 * p5(1.0 - q)
    }
    #[inline]
    fn df(q: f64, _dim: usize) -> f64 {
        let p4 = |t: f64| {
            let t = positive(t);
            let t2 = t * t;
            t2 * t2
        };
        -5.0 * p4(3.0 - q) + 30.0 * p4(2.0 - q) - 75.0 * p4(1.0 - q)
    }
    fn sigma(dim: usize) -> f64 {
        match dim {
            1 => 1.0 / 120.0,
            2 => 7.0 / (478.0 * PI),
            _ => 1.0 / (120.0 * PI),
        }
    }
}

/// A kernel shape bound to a dimension and smoothing length, with the
/// normalisation cached.
#[derive(Debug, Clone, Copy)]
pub struct Kernel<K: KernelShape> {
    dim: usize,
    h: f64,
    inv_h: f64,
    norm: f64,
    _shape: K,
}

impl<K: KernelShape + Default> Kernel<K> {
    /// `K` in `dim` dimensions (1, 2 or 3) with smoothing length `h > 0`.
    pub fn new(dim: usize, h: f64) -> Self {
        let inv_h = 1.0 / h;
        Kernel {
            dim,
            h,
            inv_h,
            norm: K::sigma(dim) * inv_h.powi(dim as i32),
            _shape: K::default(),
        }
    }

    /// The smoothing length.
    pub fn h(&self) -> f64 {
        self.h
    }

    /// Support radius `SUPPORT * h`.
    pub fn radius(&self) -> f64 {
        K::SUPPORT * self.h
    }

    /// `W(r)`.
    #[inline]
    pub fn w(&self, r: f64) -> f64 {
        self.norm * K::f(r * self.inv_h, self.dim)
    }

    /// `dW/dr`.
    #[inline]
    pub fn dw(&self, r: f64) -> f64 {
        self.norm * self.inv_h * K::df(r * self.inv_h, self.dim)
    }

    /// `(dW/dr) / r`, so that `grad_i W_ij = factor * (x_i - x_j)`; finite at `r = 0`.
    #[inline]
    pub fn grad_factor(&self, r: f64) -> f64 {
        if r > 1e-12 * self.h {
            self.dw(r) / r
        } else {
            0.0
        }
    }
}

/// Which kernel a scene asks for (`method.kernel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelKind {
    /// `"cubic_spline"`.
    CubicSpline,
    /// `"wendland_c2"`.
    WendlandC2,
    /// `"quintic_spline"`.
    QuinticSpline,
}

impl KernelKind {
    /// Names as written in scenes.
    pub const NAMES: &'static [&'static str] = &["cubic_spline", "wendland_c2", "quintic_spline"];
    /// Every kind, in the order of [`KernelKind::NAMES`].
    pub const ALL: [KernelKind; 3] = [
        KernelKind::CubicSpline,
        KernelKind::WendlandC2,
        KernelKind::QuinticSpline,
    ];

    /// The kind named `name` (one of [`KernelKind::NAMES`]).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "cubic_spline" => Some(KernelKind::CubicSpline),
            "wendland_c2" => Some(KernelKind::WendlandC2),
            "quintic_spline" => Some(KernelKind::QuinticSpline),
            _ => None,
        }
    }

    /// Name as written in scenes.
    pub fn name(self) -> &'static str {
        match self {
            KernelKind::CubicSpline => "cubic_spline",
            KernelKind::WendlandC2 => "wendland_c2",
            KernelKind::QuinticSpline => "quintic_spline",
        }
    }

    /// Support radius in units of `h`.
    pub fn support(self) -> f64 {
        match self {
            KernelKind::CubicSpline => CubicSpline::SUPPORT,
            KernelKind::WendlandC2 => WendlandC2::SUPPORT,
            KernelKind::QuinticSpline => QuinticSpline::SUPPORT,
        }
    }

    /// `(f(q), df/dq, sigma_D)` of this shape.
    #[inline]
    fn shape(self, q: f64, dim: usize) -> (f64, f64) {
        match self {
            KernelKind::CubicSpline => (CubicSpline::f(q, dim), CubicSpline::df(q, dim)),
            KernelKind::WendlandC2 => (WendlandC2::f(q, dim), WendlandC2::df(q, dim)),
            KernelKind::QuinticSpline => (QuinticSpline::f(q, dim), QuinticSpline::df(q, dim)),
        }
    }

    /// Normalisation `sigma_D`.
    pub fn sigma(self, dim: usize) -> f64 {
        match self {
            KernelKind::CubicSpline => CubicSpline::sigma(dim),
            KernelKind::WendlandC2 => WendlandC2::sigma(dim),
            KernelKind::QuinticSpline => QuinticSpline::sigma(dim),
        }
    }

    /// `W(r, h)` in `dim` dimensions.
    #[inline]
    pub fn w(self, r: f64, h: f64, dim: usize) -> f64 {
        let inv_h = 1.0 / h;
        self.sigma(dim) * inv_h.powi(dim as i32) * self.shape(r * inv_h, dim).0
    }

    /// `(W, dW/dr, dW/dh)` at `(r, h)` in `dim` dimensions; `dW/dh` is the
    /// grad-h term `-(D f + q f') sigma / h^(D+1)`.
    #[inline]
    pub fn eval(self, r: f64, h: f64, dim: usize) -> (f64, f64, f64) {
        let inv_h = 1.0 / h;
        let q = r * inv_h;
        let norm = self.sigma(dim) * inv_h.powi(dim as i32);
        let (f, df) = self.shape(q, dim);
        (
            norm * f,
            norm * inv_h * df,
            -norm * inv_h * (dim as f64 * f + q * df),
        )
    }
}

/// Evaluates `$body` with the type `$s` naming the [`KernelShape`] of the
/// run-time [`KernelKind`] `$kind`: one `match` outside a loop over pairs
/// whose body calls [`FixedKernel::w_and_grad_of::<$s>`], instead of one
/// per pair.
macro_rules! with_shape {
    ($kind:expr, $s:ident => $body:expr) => {
        match $kind {
            $crate::core::sph_kernels::KernelKind::CubicSpline => {
                type $s = $crate::core::sph_kernels::CubicSpline;
                $body
            }
            $crate::core::sph_kernels::KernelKind::WendlandC2 => {
                type $s = $crate::core::sph_kernels::WendlandC2;
                $body
            }
            $crate::core::sph_kernels::KernelKind::QuinticSpline => {
                type $s = $crate::core::sph_kernels::QuinticSpline;
                $body
            }
        }
    };
}
pub(crate) use with_shape;

/// A run-time kernel with cached normalisation for a fixed `h` and dimension.
#[derive(Debug, Clone, Copy)]
pub struct FixedKernel {
    kind: KernelKind,
    dim: usize,
    h: f64,
    inv_h: f64,
    norm: f64,
}

impl FixedKernel {
    /// `kind` in `dim` dimensions with smoothing length `h`.
    pub fn new(kind: KernelKind, dim: usize, h: f64) -> Self {
        let inv_h = 1.0 / h;
        FixedKernel {
            kind,
            dim,
            h,
            inv_h,
            norm: kind.sigma(dim) * inv_h.powi(dim as i32),
        }
    }

    /// The smoothing length.
    pub fn h(&self) -> f64 {
        self.h
    }

    /// The shape.
    pub fn kind(&self) -> KernelKind {
        self.kind
    }

    /// Support radius.
    pub fn radius(&self) -> f64 {
        self.kind.support() * self.h
    }

    /// `W(0)`, the self contribution.
    pub fn w0(&self) -> f64 {
        self.w(0.0)
    }

    /// `W(r)`.
    #[inline]
    pub fn w(&self, r: f64) -> f64 {
        self.norm * self.kind.shape(r * self.inv_h, self.dim).0
    }

    /// `(W(r), (dW/dr)/r)`: value and gradient factor, `grad_i W_ij = factor * (x_i - x_j)`.
    #[inline]
    pub fn w_and_grad(&self, r: f64) -> (f64, f64) {
        with_shape!(self.kind, S => self.w_and_grad_at::<S>(r))
    }

    /// [`FixedKernel::w_and_grad`] at `r` for the shape `S` (this kernel's
    /// [`Self::kind`]).
    #[inline(always)]
    fn w_and_grad_at<S: KernelShape>(&self, r: f64) -> (f64, f64) {
        debug_assert!(S::SUPPORT == self.kind.support());
        let q = r * self.inv_h;
        let (f, df) = (S::f(q, self.dim), S::df(q, self.dim));
        let g = if r > 1e-12 * self.h {
            self.norm * self.inv_h * df / r
        } else {
            0.0
        };
        (self.norm * f, g)
    }

    /// [`FixedKernel::w_and_grad`] from the squared distance `r2`, for the
    /// shape `S`, which must be this kernel's [`Self::kind`]: a caller
    /// matches on the kind once, outside its loop over pairs, and calls
    /// this inside it, inlined (no `match` per pair). The same values as
    /// [`FixedKernel::w_and_grad`] of `sqrt(r2)`, bit for bit: a square
    /// root and a division; zero outside the support.
    #[inline(always)]
    pub fn w_and_grad_of<S: KernelShape>(&self, r2: f64) -> (f64, f64) {
        self.w_and_grad_at::<S>(r2.sqrt())
    }

    /// [`FixedKernel::w_and_grad`] of every squared distance in `r2` (each
    /// inside the support), rounded to single precision into `w` and `f`,
    /// and the gradients `grad W = F d` of the offsets `d` (per axis), rounded
    /// once to single precision into `g` (all as long as `r2`): one loop
    /// per shape, monomorphised, without a branch (it vectorises). About 18
    /// flops, a square root and a division per entry.
    #[inline(always)]
    pub fn w_and_gradient<const D: usize>(
        &self,
        r2: &[f64],
        d: [&[f64]; D],
        w: &mut [f32],
        f: &mut [f32],
        g: [&mut [f32]; D],
    ) {
        #[inline(always)]
        fn each<S: KernelShape, const D: usize>(
            k: &FixedKernel,
            r2: &[f64],
            d: [&[f64]; D],
            w: &mut [f32],
            f: &mut [f32],
            g: [&mut [f32]; D],
        ) {
            let (inv_h, dim, eps) = (k.inv_h, k.dim, 1e-12 * k.h);
            let (norm, norm_g) = (k.norm, k.norm * k.inv_h);
            let n = r2.len();
            let (w, f) = (&mut w[..n], &mut f[..n]);
            let d: [&[f64]; D] = std::array::from_fn(|a| &d[a][..n]);
            let g = g.map(|g| &mut g[..n]);
            for t in 0..n {
                let r = r2[t].sqrt();
                let q = r * inv_h;
                let inv_r = if r > eps { 1.0 / r } else { 0.0 };
                w[t] = (norm * S::f(q, dim)) as f32;
                let ft = norm_g * S::df(q, dim) * inv_r;
                f[t] = ft as f32;
                for a in 0..D {
                    g[a][t] = (ft * d[a][t]) as f32;
                }
            }
        }
        debug_assert!(w.len() == r2.len() && f.len() == r2.len());
        debug_assert!(
            d.iter().all(|d| d.len() == r2.len()) && g.iter().all(|g| g.len() == r2.len())
        );
        with_shape!(self.kind, S => each::<S, D>(self, r2, d, w, f, g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Midpoint-rule integral of `W` over its support in `dim` dimensions,
    /// and of `x W`, `x^2 W` (first and second moments) along axis 0.
    fn moments(kind: KernelKind, dim: usize, n: usize) -> (f64, f64) {
        let h = 1.0;
        let r = kind.support() * h;
        let d = 2.0 * r / n as f64;
        let mut sum = 0.0;
        let mut m2 = 0.0;
        let cells = n.pow(dim as u32);
        for c in 0..cells {
            let mut k = c;
            let mut rr = 0.0;
            let mut x0 = 0.0;
            for a in 0..dim {
                let x = -r + (k % n) as f64 * d + 0.5 * d;
                k /= n;
                rr += x * x;
                if a == 0 {
                    x0 = x;
                }
            }
            let w = kind.w(rr.sqrt(), h, dim);
            sum += w;
            m2 += w * x0 * x0;
        }
        let vol = d.powi(dim as i32);
        (sum * vol, m2 * vol)
    }

    #[test]
    fn kernels_integrate_to_one_in_every_dimension() {
        for kind in KernelKind::ALL {
            for (dim, n) in [(1, 4000), (2, 400), (3, 80)] {
                let (m0, _) = moments(kind, dim, n);
                assert!(
                    (m0 - 1.0).abs() < 2e-3,
                    "{} in {dim}D integrates to {m0:.6}",
                    kind.name()
                );
            }
        }
    }

    #[test]
    fn shape_monomorphised_values_are_the_dispatched_ones_bit_for_bit() {
        fn check<S: KernelShape>(k: &FixedKernel) {
            let radius = k.radius();
            // Inside, on and outside the support, and r = 0.
            for t in 0..=130 {
                let r2 = (radius * t as f64 / 120.0).powi(2);
                let (w, f) = k.w_and_grad_of::<S>(r2);
                let (w_dispatch, f_dispatch) = k.w_and_grad(r2.sqrt());
                assert_eq!(w.to_bits(), w_dispatch.to_bits(), "W at r^2 = {r2}");
                assert_eq!(f.to_bits(), f_dispatch.to_bits(), "F at r^2 = {r2}");
                if t == 0 || t > 120 {
                    assert_eq!(f, 0.0);
                }
            }
        }
        for dim in 1..=3 {
            for kind in KernelKind::ALL {
                let k = FixedKernel::new(kind, dim, 0.37);
                with_shape!(kind, S => check::<S>(&k));
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences_and_dw_dh() {
        for kind in KernelKind::ALL {
            for dim in 1..=3 {
                let h = 0.7;
                let mut worst: f64 = 0.0;
                for i in 1..60 {
                    let r = i as f64 * kind.support() * h / 60.0;
                    let e = 1e-6;
                    let (_, dr, dh) = kind.eval(r, h, dim);
                    let fd_r = (kind.w(r + e, h, dim) - kind.w(r - e, h, dim)) / (2.0 * e);
                    let fd_h = (kind.w(r, h + e, dim) - kind.w(r, h - e, dim)) / (2.0 * e);
                    let scale = kind.w(0.0, h, dim) / h;
                    worst = worst.max((dr - fd_r).abs() / scale);
                    worst = worst.max((dh - fd_h).abs() / scale);
                }
                assert!(
                    worst < 1e-6,
                    "{} {dim}D: gradient off finite differences by {worst:e}",
                    kind.name()
                );
                // The static and run-time forms agree.
                let fk = FixedKernel::new(kind, dim, h);
                let r = 0.9 * h;
                let (w, g) = fk.w_and_grad(r);
                let (w2, dr, _) = kind.eval(r, h, dim);
                assert!((w - w2).abs() < 1e-14 && (g * r - dr).abs() < 1e-12);
            }
        }
        let k = Kernel::<CubicSpline>::new(2, 0.5);
        let (w, dr, _) = KernelKind::CubicSpline.eval(0.6, 0.5, 2);
        assert!((k.w(0.6) - w).abs() < 1e-14 && (k.dw(0.6) - dr).abs() < 1e-13);
        let k = Kernel::<WendlandC2>::new(3, 0.5);
        assert!((k.w(0.3) - KernelKind::WendlandC2.w(0.3, 0.5, 3)).abs() < 1e-14);
        let k = Kernel::<QuinticSpline>::new(1, 0.5);
        assert!((k.grad_factor(0.4) * 0.4 - k.dw(0.4)).abs() < 1e-13);
    }

    /// Kernel sums over a lattice reproduce a constant field (partition of
    /// unity) and have zero gradient sum, to the accuracy expected at
    /// `h / dx = 1.3` (cubic, Wendland) in 2D and 3D.
    #[test]
    fn lattice_sums_reproduce_a_constant() {
        for kind in [KernelKind::CubicSpline, KernelKind::WendlandC2] {
            for dim in [1usize, 2, 3] {
                let dx = 1.0;
                let h = 1.3 * dx;
                let fk = FixedKernel::new(kind, dim, h);
                let n = 6i64;
                let mut sum = 0.0;
                let mut gsum = 0.0;
                // Evaluate at an off-lattice point.
                let p = [0.23, 0.41, 0.17];
                let range = |a: usize| if a < dim { -n..=n } else { 0..=0 };
                for i in range(0) {
                    for j in range(1) {
                        for k in range(2) {
                            let x = [i as f64 - p[0], j as f64 - p[1], k as f64 - p[2]];
                            let r = (0..dim).map(|a| x[a] * x[a]).sum::<f64>().sqrt();
                            let (w, g) = fk.w_and_grad(r);
                            sum += w * dx.powi(dim as i32);
                            gsum += g * x[0] * dx.powi(dim as i32);
                        }
                    }
                }
                let tol = if kind == KernelKind::CubicSpline {
                    1e-2
                } else {
                    2e-2
                };
                assert!(
                    (sum - 1.0).abs() < tol && gsum.abs() < 5.0 * tol,
                    "{} {dim}D at h/dx = 1.3: sum W = {sum:.5}, sum dW/dx = {gsum:.5}",
                    kind.name()
                );
            }
        }
    }

    /// The shapes' piecewise definitions, as written in the papers (one
    /// branch per piece), against the branch-free truncated powers.
    fn piecewise(kind: KernelKind, q: f64, dim: usize) -> (f64, f64) {
        match kind {
            KernelKind::CubicSpline if q < 1.0 => (
                1.0 - 1.5 * q * q + 0.75 * q * q * q,
                -3.0 * q + 2.25 * q * q,
            ),
            KernelKind::CubicSpline if q < 2.0 => {
                let t = 2.0 - q;
                (0.25 * t * t * t, -0.75 * t * t)
            }
            KernelKind::WendlandC2 if q < 2.0 => {
                let t = 1.0 - 0.5 * q;
                if dim == 1 {
                    (t.powi(3) * (1.5 * q + 1.0), -3.0 * q * t * t)
                } else {
                    (t.powi(4) * (2.0 * q + 1.0), -5.0 * q * t.powi(3))
                }
            }
            KernelKind::QuinticSpline if q < 3.0 => {
                let pieces: [(f64, f64); 3] = [(3.0, 1.0), (2.0, -6.0), (1.0, 15.0)];
                pieces
                    .iter()
                    .filter(|(a, _)| q < *a)
                    .fold((0.0, 0.0), |(f, df), (a, c)| {
                        (f + c * (a - q).powi(5), df - 5.0 * c * (a - q).powi(4))
                    })
            }
            _ => (0.0, 0.0),
        }
    }

    #[test]
    fn branch_free_shapes_match_their_pieces_and_the_batch_matches_w_and_grad() {
        for kind in KernelKind::ALL {
            for dim in 1..=3 {
                // Every piece, the joins and past the support.
                let qs: Vec<f64> = (0..=4000).map(|k| k as f64 * 1e-3).collect();
                for &q in &qs {
                    let (f, df) = kind.shape(q, dim);
                    let (pf, pdf) = piecewise(kind, q, dim);
                    assert!(
                        (f - pf).abs() < 1e-13 && (df - pdf).abs() < 1e-13,
                        "{} {dim}D q = {q}: ({f}, {df}) against ({pf}, {pdf})",
                        kind.name()
                    );
                }
                let h = 0.37;
                let k = FixedKernel::new(kind, dim, h);
                let r2: Vec<f64> = qs
                    .iter()
                    .map(|q| q * h)
                    .filter(|&r| r < k.radius())
                    .map(|r| r * r)
                    .collect();
                // Offsets along each axis, of length `r`, for the gradients.
                let d: Vec<[f64; 3]> = r2
                    .iter()
                    .enumerate()
                    .map(|(t, r2)| {
                        let (c, s) = (t as f64 * 0.7).sin_cos();
                        let r = r2.sqrt();
                        [r * c * 0.6, r * s * 0.6, r * 0.8]
                    })
                    .collect();
                let axis = |a: usize| d.iter().map(|d| d[a]).collect::<Vec<f64>>();
                let (d0, d1, d2) = (axis(0), axis(1), axis(2));
                let (mut w, mut f) = (vec![0.0f32; r2.len()], vec![0.0f32; r2.len()]);
                let mut g: [Vec<f32>; 3] = std::array::from_fn(|_| vec![0.0f32; r2.len()]);
                let [g0, g1, g2] = &mut g;
                k.w_and_gradient::<3>(&r2, [&d0, &d1, &d2], &mut w, &mut f, [g0, g1, g2]);
                for (t, &r2) in r2.iter().enumerate() {
                    let (ew, ef) = k.w_and_grad(r2.sqrt());
                    let ulp = |x: f64| 2.0 * f64::from(f32::EPSILON) * x.abs() + 1e-30;
                    assert!(
                        (f64::from(w[t]) - ew).abs() <= ulp(ew)
                            && (f64::from(f[t]) - ef).abs() <= ulp(ef),
                        "{} {dim}D r^2 = {r2}: ({}, {}) against ({ew}, {ef})",
                        kind.name(),
                        w[t],
                        f[t]
                    );
                }
                // The gradients: `F d`, rounded once.
                for (t, &r2) in r2.iter().enumerate() {
                    let ef = k.w_and_grad(r2.sqrt()).1;
                    for a in 0..3 {
                        let want = ef * d[t][a];
                        let tol = 0.5 * f64::from(f32::EPSILON) * want.abs()
                            + 1e-12 * ef.abs() * r2.sqrt();
                        assert!(
                            (f64::from(g[a][t]) - want).abs() <= tol,
                            "{} {dim}D r^2 = {r2}: grad W {} against {want}",
                            kind.name(),
                            g[a][t]
                        );
                    }
                }
            }
        }
    }
}
