//! Regularised delta and Heaviside functions: interface integrals (length in
//! 2D, area in 3D) and enclosed area/volume of `{phi < 0}` on a node-centred
//! grid (section 5 of the notes).
//!
//! - [`DeltaKind::Smereka`]: Smereka's (2006) first-order discrete delta,
//!   built from the crossings of the zero level set with the grid axes,
//!   `delta_i = sum_{axes a, sides s} [phi_i phi_s <= 0]
//!   |phi_s D0_a phi_i| / (h |phi_s - phi_i| |grad_0 phi_i|)`: no smoothing
//!   width, exact for straight interfaces. Its Heaviside companion is the
//!   geometric one: the exact measure of `{L < 0}` of the piecewise-linear
//!   interpolant `L` on a simplex split of the cells (2 triangles per square,
//!   6 Kuhn tetrahedra per cube; Min & Gibou 2007), second order.
//! - [`DeltaKind::Geometric`]: the geometric delta of Min & Gibou (2007):
//!   the measure of `{L = 0}` of the same piecewise-linear interpolant on
//!   the same simplices (a segment per cut triangle, a triangle or planar
//!   quadrilateral per cut tetrahedron), with the cut-simplex Heaviside.
//!   Second order for any smooth `phi`, distance or not: the crossings on
//!   the simplex edges are `O(h^2)` off the curve, and the polygon's length
//!   differs from the curve's by `O(kappa^2 h^2)`.
//! - [`DeltaKind::Cosine`]: the smooth cosine kernel of width `eps = m h`,
//!   `delta_eps(phi) = (1 + cos(pi phi / eps)) / (2 eps)` for `|phi| < eps`,
//!   times `|grad phi|`, and `H_eps(phi) = (1 + phi/eps + sin(pi phi/eps)/pi)/2`.
//!   Needs `phi` to be a distance near the interface.
//!
//! Grids have shape `[nx, ny, nz]` (`nz = 1` in 2D), x-fastest. All sums are
//! parallel reductions over nodes (or cells) and allocate nothing.
use std::f64::consts::PI;

use rayon::prelude::*;

/// A delta/Heaviside discretisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DeltaKind {
    /// Smereka's discrete delta with the geometric (cut-simplex) Heaviside.
    Smereka,
    /// Min & Gibou's geometric delta (cut simplices) and Heaviside.
    Geometric,
    /// Smooth cosine kernel of half-width `eps = width * h`.
    Cosine {
        /// Half-width in units of `h`.
        width: f64,
    },
}

impl DeltaKind {
    /// The scene name of the discretisation.
    pub fn name(self) -> &'static str {
        match self {
            DeltaKind::Smereka => "smereka",
            DeltaKind::Geometric => "geometric",
            DeltaKind::Cosine { .. } => "cosine",
        }
    }
}

#[inline]
fn strides(n: [usize; 3]) -> [usize; 3] {
    [1, n[0], n[0] * n[1]]
}

#[inline]
fn dims(n: [usize; 3]) -> usize {
    if n[2] > 1 {
        3
    } else {
        2
    }
}

/// Whether node `i` is interior along every axis in use (centred
/// differences defined).
#[inline]
fn interior(n: [usize; 3], i: usize) -> bool {
    let s = strides(n);
    (0..dims(n)).all(|a| {
        let c = (i / s[a]) % n[a];
        c > 0 && c + 1 < n[a]
    })
}

/// Interface measure `sum_i delta_i h^d`: the length of `{phi = 0}` in 2D,
/// its area in 3D. Cost: `2 d` neighbour reads per node (geometric: the
/// cut simplices of each cut cell, see [`cut_simplex_sum`]), parallel.
pub fn interface_measure(kind: DeltaKind, n: [usize; 3], h: f64, phi: &[f64]) -> f64 {
    assert_eq!(phi.len(), n[0] * n[1] * n[2]);
    if kind == DeltaKind::Geometric {
        return cut_simplex_sum(n, phi, |_| 0.0, zero_set_measure_2d, zero_set_measure_3d)
            * h.powi(dims(n) as i32 - 1);
    }
    let d = dims(n);
    let s = strides(n);
    let cell = h.powi(d as i32);
    let sum: f64 = (0..phi.len())
        .into_par_iter()
        .filter(|&i| interior(n, i))
        .map(|i| {
            let p = phi[i];
            let mut g = [0.0; 3];
            for a in 0..d {
                g[a] = (phi[i + s[a]] - phi[i - s[a]]) / (2.0 * h);
            }
            let gn = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            match kind {
                DeltaKind::Smereka => {
                    let mut delta = 0.0;
                    if gn == 0.0 {
                        return 0.0;
                    }
                    for a in 0..d {
                        for q in [phi[i + s[a]], phi[i - s[a]]] {
                            if p * q <= 0.0 && p != q {
                                delta += (q * g[a]).abs() / (h * (q - p).abs() * gn);
                            }
                        }
                    }
                    delta
                }
                DeltaKind::Geometric => unreachable!("summed over simplices"),
                DeltaKind::Cosine { width } => {
                    let eps = width * h;
                    if p.abs() >= eps {
                        0.0
                    } else {
                        (1.0 + (PI * p / eps).cos()) / (2.0 * eps) * gn
                    }
                }
            }
        })
        .sum();
    sum * cell
}

/// Fraction of an `m`-simplex where the linear interpolant of the vertex
/// values `v` is negative: `sum_{v_i < 0} (-v_i)^m / prod_{j != i} (v_j - v_i)`
/// (the divided-difference form of the simplex's volume distribution),
/// with the values first separated by at least `gap` (a perturbation of
/// `O(gap)` in the interface position) so that the sum is well conditioned.
fn simplex_negative_fraction<const K: usize>(mut v: [f64; K], gap: f64) -> f64 {
    let neg = v.iter().filter(|&&x| x < 0.0).count();
    if neg == 0 {
        return 0.0;
    }
    if neg == K {
        return 1.0;
    }
    v.sort_unstable_by(f64::total_cmp);
    for k in 1..K {
        if v[k] < v[k - 1] + gap {
            v[k] = v[k - 1] + gap;
        }
    }
    let m = (K - 1) as i32;
    // Sum over the smaller sign set for conditioning.
    let (neg_side, sign) = if 2 * neg <= K {
        (true, 1.0)
    } else {
        (false, -1.0)
    };
    let mut f = 0.0;
    for i in 0..K {
        if (v[i] < 0.0) != neg_side {
            continue;
        }
        let mut den = 1.0;
        for (j, &vj) in v.iter().enumerate() {
            if j != i {
                den *= sign * (vj - v[i]);
            }
        }
        f += (-sign * v[i]).powi(m) / den;
    }
    if neg_side {
        f
    } else {
        1.0 - f
    }
}

/// Enclosed measure of `{phi < 0}`: area in 2D, volume in 3D.
/// Cost: Smereka (geometric): 2 triangles (2D) or 6 tetrahedra (3D) per
/// cell; cosine: one `sin` per node. Parallel over cells/nodes.
pub fn enclosed_measure(kind: DeltaKind, n: [usize; 3], h: f64, phi: &[f64]) -> f64 {
    assert_eq!(phi.len(), n[0] * n[1] * n[2]);
    let d = dims(n);
    let s = strides(n);
    let cell = h.powi(d as i32);
    match kind {
        DeltaKind::Cosine { width } => {
            let eps = width * h;
            let sum: f64 = (0..phi.len())
                .into_par_iter()
                .map(|i| {
                    let p = phi[i];
                    let inside = if p <= -eps {
                        1.0
                    } else if p >= eps {
                        0.0
                    } else {
                        1.0 - 0.5 * (1.0 + p / eps + (PI * p / eps).sin() / PI)
                    };
                    // Trapezoidal weights at the border.
                    let mut w = 1.0;
                    for a in 0..d {
                        let c = (i / s[a]) % n[a];
                        if c == 0 || c + 1 == n[a] {
                            w *= 0.5;
                        }
                    }
                    w * inside
                })
                .sum();
            sum * cell
        }
        DeltaKind::Smereka | DeltaKind::Geometric => {
            let gap = 1e-9 * h;
            let inside = |v: f64| if v < 0.0 { 1.0 } else { 0.0 };
            cut_simplex_sum(
                n,
                phi,
                inside,
                |v| {
                    0.5 * (simplex_negative_fraction(v[0], gap)
                        + simplex_negative_fraction(v[1], gap))
                },
                |v| {
                    v.iter()
                        .map(|&t| simplex_negative_fraction(t, gap))
                        .sum::<f64>()
                        / 6.0
                },
            ) * cell
        }
    }
}

/// The simplex split of a cell: 2D, the triangles (v00, v10, v11) and
/// (v00, v01, v11); 3D, the 6 Kuhn tetrahedra along the paths 0 -> 7 by
/// the axes in each order (vertex `b` at offset `(b & 1, b >> 1 & 1, b >> 2)`).
const KUHN_PATHS: [[usize; 2]; 6] = [[1, 3], [1, 5], [2, 3], [2, 6], [4, 5], [4, 6]];

/// A sum over the cells of the grid: an uncut cell (all vertex values
/// `>= 0`, or all `< 0`) adds `uncut(its first vertex value)`, a cut one
/// `tri(the vertex values of its two triangles)` in 2D or `tet(those of its
/// 6 tetrahedra)` in 3D. Parallel over cells; allocates nothing.
fn cut_simplex_sum(
    n: [usize; 3],
    phi: &[f64],
    uncut: impl Fn(f64) -> f64 + Sync,
    tri: impl Fn([[f64; 3]; 2]) -> f64 + Sync,
    tet: impl Fn([[f64; 4]; 6]) -> f64 + Sync,
) -> f64 {
    let d = dims(n);
    let s = strides(n);
    let cells = (n[0] - 1) * (n[1] - 1) * if d == 3 { n[2] - 1 } else { 1 };
    let (cx, cy) = (n[0] - 1, n[1] - 1);
    (0..cells)
        .into_par_iter()
        .map(|c| {
            let (i, j, k) = (c % cx, (c / cx) % cy, c / (cx * cy));
            let base = i + s[1] * j + s[2] * k;
            if d == 2 {
                let v00 = phi[base];
                let v10 = phi[base + 1];
                let v01 = phi[base + s[1]];
                let v11 = phi[base + 1 + s[1]];
                if v00.min(v10).min(v01).min(v11) >= 0.0 || v00.max(v10).max(v01).max(v11) < 0.0 {
                    return uncut(v00);
                }
                tri([[v00, v10, v11], [v00, v01, v11]])
            } else {
                let mut v = [0.0; 8];
                for (b, vb) in v.iter_mut().enumerate() {
                    *vb = phi[base + (b & 1) + s[1] * ((b >> 1) & 1) + s[2] * (b >> 2)];
                }
                let (lo, hi) = v
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, u), &x| {
                        (l.min(x), u.max(x))
                    });
                if lo >= 0.0 || hi < 0.0 {
                    return uncut(v[0]);
                }
                tet(KUHN_PATHS.map(|p| [v[0], v[p[0]], v[p[1]], v[7]]))
            }
        })
        .sum()
}

/// Unit-square vertex positions of the two triangles of [`cut_simplex_sum`].
const TRIANGLES: [[[f64; 2]; 3]; 2] = [
    [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]],
    [[0.0, 0.0], [0.0, 1.0], [1.0, 1.0]],
];

/// Where the linear interpolant crosses zero on the edge from `(xa, va)`
/// to `(xb, vb)` (values of opposite sign, `v >= 0` counting as positive).
#[inline]
fn crossing<const D: usize>(xa: [f64; D], va: f64, xb: [f64; D], vb: f64) -> [f64; D] {
    let t = va / (va - vb);
    std::array::from_fn(|k| xa[k] + t * (xb[k] - xa[k]))
}

/// Length, in units of `h`, of the zero set of the linear interpolants on
/// the two triangles of a cut square: a segment between the two crossed
/// edges of each cut triangle (`v >= 0` counts as positive, so the
/// segments close up into the boundary of `{L < 0}`). Cost: 3 edge tests
/// and up to 2 crossings per triangle.
fn zero_set_measure_2d(v: [[f64; 3]; 2]) -> f64 {
    let mut total = 0.0;
    for (vals, xs) in v.iter().zip(&TRIANGLES) {
        let mut pts = [[0.0; 2]; 2];
        let mut m = 0;
        for (a, b) in [(0, 1), (1, 2), (2, 0)] {
            if (vals[a] < 0.0) != (vals[b] < 0.0) && m < 2 {
                pts[m] = crossing(xs[a], vals[a], xs[b], vals[b]);
                m += 1;
            }
        }
        if m == 2 {
            total += (pts[0][0] - pts[1][0]).hypot(pts[0][1] - pts[1][1]);
        }
    }
    total
}

/// Area, in units of `h^2`, of the zero set of the linear interpolants on
/// the 6 Kuhn tetrahedra of a cut cube: a triangle where one vertex is on
/// its own side, a planar quadrilateral where two are (half the cross
/// product of its diagonals). Cost: 6 edge tests and up to 4 crossings per
/// tetrahedron.
fn zero_set_measure_3d(v: [[f64; 4]; 6]) -> f64 {
    let corner = |b: usize| [(b & 1) as f64, ((b >> 1) & 1) as f64, (b >> 2) as f64];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let norm = |a: [f64; 3]| (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let mut total = 0.0;
    for (vals, path) in v.iter().zip(&KUHN_PATHS) {
        let xs = [corner(0), corner(path[0]), corner(path[1]), corner(7)];
        let neg: [bool; 4] = vals.map(|x| x < 0.0);
        let count = neg.iter().filter(|&&b| b).count();
        if count == 0 || count == 4 {
            continue;
        }
        if count == 1 || count == 3 {
            // The lone vertex and the crossings on its three edges.
            let lone = (0..4).find(|&k| neg[k] == (count == 1)).unwrap_or(0);
            let mut p = [[0.0; 3]; 3];
            for (m, k) in (0..4).filter(|&k| k != lone).enumerate() {
                p[m] = crossing(xs[lone], vals[lone], xs[k], vals[k]);
            }
            total += 0.5 * norm(cross(sub(p[1], p[0]), sub(p[2], p[0])));
        } else {
            // Two against two: the crossings on a-c, a-d, b-d, b-c in turn.
            let mut side = [0; 4];
            let (mut i, mut j) = (0, 2);
            for (k, &is_neg) in neg.iter().enumerate() {
                if is_neg {
                    side[i] = k;
                    i += 1;
                } else {
                    side[j] = k;
                    j += 1;
                }
            }
            let [a, b, c, d] = side;
            let q = |x: usize, y: usize| crossing(xs[x], vals[x], xs[y], vals[y]);
            let (p0, p1, p2, p3) = (q(a, c), q(a, d), q(b, d), q(b, c));
            total += 0.5 * norm(cross(sub(p2, p0), sub(p3, p1)));
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::geometry::{ellipse_distance, ellipse_perimeter};
    use crate::core::rng::SplitMix64;

    #[test]
    fn ellipse_distance_and_perimeter_are_exact() {
        let p = ellipse_perimeter(1.5, 0.75);
        assert!((p - 7.266336165).abs() < 1e-8, "perimeter {p}");
        assert!((ellipse_distance(1.5, 0.75, 2.0, 0.0) - 0.5).abs() < 1e-14);
        assert!((ellipse_distance(1.5, 0.75, 0.0, 0.5) + 0.25).abs() < 1e-14);
    }

    /// Mean relative arc-length error over `samples` random centres and
    /// orientations on a grid of spacing `h` over `[-2, 2]^2`.
    pub(crate) fn arc_length_error(kind: DeltaKind, h: f64, samples: usize, seed: u64) -> f64 {
        let (a, b) = (1.5, 0.75);
        let exact = ellipse_perimeter(a, b);
        let n = (4.0 / h).round() as usize + 1;
        let mut rng = SplitMix64::new(seed);
        let mut phi = vec![0.0; n * n];
        let mut total = 0.0;
        for _ in 0..samples {
            let (cx, cy) = (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1));
            let th = rng.uniform(0.0, PI);
            let (s, c) = th.sin_cos();
            phi.par_iter_mut().enumerate().for_each(|(k, p)| {
                let (x, y) = (
                    -2.0 + (k % n) as f64 * h - cx,
                    -2.0 + (k / n) as f64 * h - cy,
                );
                let (u, v) = (c * x + s * y, -s * x + c * y);
                // Far from the curve only the sign matters.
                let rough = ((u / a).powi(2) + (v / b).powi(2)).sqrt() - 1.0;
                *p = if rough.abs() > 0.3 {
                    rough
                } else {
                    ellipse_distance(a, b, u, v)
                };
            });
            let l = interface_measure(kind, [n, n, 1], h, &phi);
            total += ((l - exact) / exact).abs();
        }
        total / samples as f64
    }

    #[test]
    fn ellipse_arc_length_meets_the_notes_table() {
        // Notes: renormalised delta / Smereka's, relative arc-length error.
        let table: [(f64, f64, f64); 6] = [
            (0.2, 1.5e-1, 9.38e-3),
            (0.1, 5e-3, 2.23e-3),
            (0.05, 1.3e-3, 8.12e-4),
            (0.025, 3e-4, 2.71e-4),
            (0.0125, 8e-5, 7.58e-5),
            (0.00625, 2e-5, 3.04e-5),
        ];
        let mut report = String::new();
        let mut ok = true;
        for &(h, renorm, smereka) in &table {
            let samples = if h < 0.01 { 4 } else { 16 };
            let es = arc_length_error(DeltaKind::Smereka, h, samples, 7);
            let ec = arc_length_error(DeltaKind::Cosine { width: 2.0 }, h, samples, 7);
            let eg = arc_length_error(DeltaKind::Geometric, h, samples, 7);
            report += &format!(
                "h {h}: smereka {es:.3e} cosine(2h) {ec:.3e} geometric {eg:.3e} \
                 (notes {renorm:.2e} / {smereka:.2e}); "
            );
            // Our Smereka reproduces the notes' column (sampling spread
            // included); the geometric delta meets the smaller of the
            // notes' two errors at every h <= 0.05.
            ok &= es <= 1.5 * smereka;
            if h <= 0.05 {
                ok &= eg <= renorm.min(smereka);
            }
        }
        assert!(ok, "{report}");
        eprintln!("{report}");
    }

    /// `f` of each node's offset from (0.5, 0.49, 0.51), the centre of the
    /// tests' spheres, on the `n^3` grid of spacing `h` from the origin.
    fn off_centre_sphere(n: usize, h: f64, f: impl Fn([f64; 3]) -> f64) -> Vec<f64> {
        (0..n * n * n)
            .map(|k| {
                f([
                    (k % n) as f64 * h - 0.5,
                    ((k / n) % n) as f64 * h - 0.49,
                    (k / (n * n)) as f64 * h - 0.51,
                ])
            })
            .collect()
    }

    #[test]
    fn enclosed_area_and_volume_converge_at_second_order() {
        let (a, b) = (1.5, 0.75);
        let mut errs = Vec::new();
        for h in [0.1f64, 0.05, 0.025] {
            let n = (4.0 / h).round() as usize + 1;
            let phi: Vec<f64> = (0..n * n)
                .map(|k| {
                    let (x, y) = (-2.0 + (k % n) as f64 * h - 0.013, -2.0 + (k / n) as f64 * h);
                    ellipse_distance(a, b, x, y)
                })
                .collect();
            let exact = PI * a * b;
            let g = enclosed_measure(DeltaKind::Smereka, [n, n, 1], h, &phi);
            let c = enclosed_measure(DeltaKind::Cosine { width: 1.5 }, [n, n, 1], h, &phi);
            errs.push((((g - exact) / exact).abs(), ((c - exact) / exact).abs()));
        }
        let order = (errs[1].0 / errs[2].0).log2();
        eprintln!("enclosed area errors (geometric, cosine) at h = 0.1, 0.05, 0.025: {errs:?}");
        assert!(
            order > 1.7 && errs[2].0 < 2e-4 && errs[2].1 < 2e-3,
            "relative area errors (geometric, cosine) {errs:?}, geometric order {order:.2}"
        );
        // Sphere of radius 0.3: volume and area.
        let n = 41;
        let h = 1.0 / 40.0;
        let phi = off_centre_sphere(n, h, |[x, y, z]| (x * x + y * y + z * z).sqrt() - 0.3);
        let v = enclosed_measure(DeltaKind::Smereka, [n, n, n], h, &phi);
        let s = interface_measure(DeltaKind::Smereka, [n, n, n], h, &phi);
        let (ve, se) = (4.0 / 3.0 * PI * 0.027, 4.0 * PI * 0.09);
        eprintln!(
            "sphere h = 1/40: volume error {:.2e}, area error {:.2e}",
            (v - ve) / ve,
            (s - se) / se
        );
        assert!(
            ((v - ve) / ve).abs() < 5e-3 && ((s - se) / se).abs() < 5e-3,
            "sphere volume {v} vs {ve}, area {s} vs {se}"
        );
    }

    #[test]
    fn geometric_delta_is_exact_for_planes_and_second_order_on_spheres() {
        // A plane cutting the unit cube's grid: the zero set of the
        // interpolant is the plane itself, whose section of the cube
        // (normal (1, 1, 1)/sqrt 3 through the centre) is the regular
        // hexagon of side sqrt(2)/2: area 3 sqrt(3)/4. In 2D, the line
        // x + 2y = 1.3 crosses the unit square from (0, 0.65) to (1, 0.15).
        let n = 17;
        let h = 1.0 / 16.0;
        let node = |k: usize| {
            [
                (k % n) as f64 * h,
                ((k / n) % n) as f64 * h,
                (k / (n * n)) as f64 * h,
            ]
        };
        let plane: Vec<f64> = (0..n * n * n)
            .map(|k| {
                let x = node(k);
                (x[0] + x[1] + x[2] - 1.5) / 3f64.sqrt()
            })
            .collect();
        let hex = interface_measure(DeltaKind::Geometric, [n, n, n], h, &plane);
        let exact = 3.0 * 3f64.sqrt() / 4.0;
        assert!((hex - exact).abs() < 1e-12, "hexagon {hex} vs {exact}");
        let line: Vec<f64> = (0..n * n)
            .map(|k| node(k)[0] + 2.0 * node(k)[1] - 1.3)
            .collect();
        let seg = interface_measure(DeltaKind::Geometric, [n, n, 1], h, &line);
        let exact = 1f64.hypot(0.5);
        assert!((seg - exact).abs() < 1e-12, "segment {seg} vs {exact}");
        // Sphere of radius 0.3 off the grid's centre, given as a
        // non-distance: area error and its order.
        let mut errs = Vec::new();
        for n in [21usize, 41, 81] {
            let h = 1.0 / (n - 1) as f64;
            let phi =
                off_centre_sphere(n, h, |[x, y, z]| (x * x + y * y + z * z - 0.09) * (1.0 + x));
            let s = interface_measure(DeltaKind::Geometric, [n, n, n], h, &phi);
            errs.push(((s - 0.36 * PI) / (0.36 * PI)).abs());
        }
        let order = (errs[1] / errs[2]).log2();
        eprintln!(
            "geometric sphere area errors at h = 1/20, 1/40, 1/80: {errs:?}, order {order:.2}"
        );
        assert!(
            order > 1.7 && errs[2] < 1e-3,
            "sphere area errors {errs:?}, order {order:.2}"
        );
    }
}
