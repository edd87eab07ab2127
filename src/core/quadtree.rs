//! Adaptive quadtree over 2D particles, in Morton (Z-order) layout.
//!
//! The particles are sorted by their Morton key (30 bits per coordinate,
//! relative to the square bounding box of all particles), so that every box
//! owns a contiguous range `start..end` of the sorted arrays. Boxes are split
//! into (up to four, non-empty) children until they hold at most `leaf_size`
//! particles or reach [`MAX_LEVEL`] (coincident particles end up together in
//! one deep leaf). Nodes are stored breadth first: the nodes of level `l` are
//! `level_start[l]..level_start[l + 1]`, and within a level in Morton order.
//!
//! Cost: O(N) key computation, O(N log N) parallel unstable sort (in place),
//! O(nodes * log N) child splitting by binary search on the sorted keys,
//! O(N * depth) for the tight node radii. All passes are rayon-parallel except
//! the O(nodes) serial append of children per level. Buffers are kept in the
//! [`QuadTree`] and reused between builds (no allocation once warm).

use rayon::prelude::*;

/// Deepest level of the tree (root is level 0); Morton keys carry
/// `MAX_LEVEL` bits per coordinate.
pub const MAX_LEVEL: u32 = 30;

/// Sentinel "no node" index (the root's parent).
pub const NO_NODE: u32 = u32::MAX;

/// One box of the quadtree.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Node {
    /// First particle (index into the sorted arrays).
    pub start: u32,
    /// One past the last particle.
    pub end: u32,
    /// Level (root = 0); the box side is `root side / 2^level`.
    pub level: u32,
    /// Parent node, [`NO_NODE`] for the root.
    pub parent: u32,
    /// First child node (children are consecutive), meaningless for leaves.
    pub first_child: u32,
    /// Number of (non-empty) children, 0 for a leaf.
    pub n_children: u32,
    /// Geometric centre of the box, x.
    pub cx: f64,
    /// Geometric centre of the box, y.
    pub cy: f64,
    /// Half of the box side.
    pub half: f64,
    /// Tight radius: largest distance of the box's particles from the centre.
    pub radius: f64,
}

impl Node {
    /// Whether the node has no children.
    #[inline]
    pub fn is_leaf(&self) -> bool {
        self.n_children == 0
    }
    /// Number of particles in the node.
    #[inline]
    pub fn len(&self) -> usize {
        (self.end - self.start) as usize
    }
    /// Whether the node holds no particles (never true for built nodes).
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.end == self.start
    }
    /// Children as a range of node indices.
    #[inline]
    pub fn children(&self) -> std::ops::Range<usize> {
        self.first_child as usize..(self.first_child + self.n_children) as usize
    }
}

/// Adaptive quadtree with particles sorted in Morton order.
#[derive(Clone, Debug, Default)]
pub struct QuadTree {
    /// Nodes, breadth first (root first).
    pub nodes: Vec<Node>,
    /// Nodes of level `l` are `level_start[l]..level_start[l + 1]`.
    pub level_start: Vec<usize>,
    /// Leaf node indices in Morton order (their ranges tile `0..N`).
    pub leaves: Vec<u32>,
    /// `perm[i]` is the original index of the `i`-th sorted particle.
    pub perm: Vec<u32>,
    /// Sorted x coordinates.
    pub xs: Vec<f64>,
    /// Sorted y coordinates.
    pub ys: Vec<f64>,
    keys: Vec<(u64, u32)>,
    splits: Vec<[u32; 5]>,
}

/// Spreads the low 32 bits of `v` to the even bits of a `u64`.
#[inline]
fn spread(v: u64) -> u64 {
    let mut x = v & 0xffff_ffff;
    x = (x | (x << 16)) & 0x0000_ffff_0000_ffff;
    x = (x | (x << 8)) & 0x00ff_00ff_00ff_00ff;
    x = (x | (x << 4)) & 0x0f0f_0f0f_0f0f_0f0f;
    x = (x | (x << 2)) & 0x3333_3333_3333_3333;
    x = (x | (x << 1)) & 0x5555_5555_5555_5555;
    x
}

impl QuadTree {
    /// Empty tree.
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of levels minus one (0 for a single leaf; 0 when empty).
    pub fn depth(&self) -> usize {
        self.level_start.len().saturating_sub(2)
    }

    /// Builds the tree over `(x, y)` (equal lengths, finite values, at most
    /// `u32::MAX - 1` particles; checked by the callers). `leaf_size >= 1`.
    pub fn build(&mut self, x: &[f64], y: &[f64], leaf_size: usize) {
        let n = x.len().min(y.len());
        self.nodes.clear();
        self.level_start.clear();
        self.leaves.clear();
        self.perm.clear();
        self.xs.clear();
        self.ys.clear();
        self.keys.clear();
        if n == 0 {
            return;
        }
        let leaf_size = leaf_size.max(1);
        // Bounding box. Cost O(N), parallel reduction.
        let (x0, x1, y0, y1) = x[..n]
            .par_iter()
            .zip(&y[..n])
            .fold(
                || {
                    (
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                    )
                },
                |(a, b, c, d), (&xi, &yi)| (a.min(xi), b.max(xi), c.min(yi), d.max(yi)),
            )
            .reduce(
                || {
                    (
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                    )
                },
                |p, q| (p.0.min(q.0), p.1.max(q.1), p.2.min(q.2), p.3.max(q.3)),
            );
        let mut side = (x1 - x0).max(y1 - y0);
        if !(side > 0.0 && side.is_finite()) {
            side = 1.0;
        }
        // Slight padding so that the largest coordinate quantises inside.
        side *= 1.0 + 1e-12;
        let scale = (1u64 << MAX_LEVEL) as f64 / side;
        let qmax = (1u64 << MAX_LEVEL) - 1;
        // Morton keys. Cost O(N), parallel.
        self.keys.resize(n, (0, 0));
        self.keys.par_iter_mut().enumerate().for_each(|(i, k)| {
            let qx = (((x[i] - x0) * scale) as u64).min(qmax);
            let qy = (((y[i] - y0) * scale) as u64).min(qmax);
            *k = (spread(qx) | (spread(qy) << 1), i as u32);
        });
        // Cost O(N log N), parallel, in place.
        self.keys.par_sort_unstable();
        self.perm.resize(n, 0);
        self.xs.resize(n, 0.0);
        self.ys.resize(n, 0.0);
        let keys = &self.keys;
        self.perm
            .par_iter_mut()
            .zip(self.xs.par_iter_mut().zip(self.ys.par_iter_mut()))
            .enumerate()
            .for_each(|(i, (p, (xs, ys)))| {
                let j = keys[i].1 as usize;
                *p = j as u32;
                *xs = x[j];
                *ys = y[j];
            });
        self.nodes.push(Node {
            start: 0,
            end: n as u32,
            level: 0,
            parent: NO_NODE,
            first_child: 0,
            n_children: 0,
            cx: x0 + 0.5 * side,
            cy: y0 + 0.5 * side,
            half: 0.5 * side,
            radius: 0.0,
        });
        self.level_start.push(0);
        self.level_start.push(1);
        let mut level = 0u32;
        loop {
            let ls = self.level_start[level as usize];
            let le = self.level_start[level as usize + 1];
            if ls == le {
                self.level_start.pop();
                break;
            }
            // Child ranges by binary search on the quadrant digit.
            // Cost O(log N) per node, parallel over the level.
            self.splits.resize(le - ls, [0; 5]);
            let nodes = &self.nodes;
            let keys = &self.keys;
            self.splits.par_iter_mut().enumerate().for_each(|(k, s)| {
                let nd = &nodes[ls + k];
                let (a, b) = (nd.start as usize, nd.end as usize);
                if b - a <= leaf_size || nd.level >= MAX_LEVEL {
                    *s = [a as u32; 5];
                    return;
                }
                let shift = 2 * (MAX_LEVEL - 1 - nd.level);
                let r = &keys[a..b];
                s[0] = a as u32;
                for d in 1..4u64 {
                    s[d as usize] = (a + r.partition_point(|k| (k.0 >> shift) & 3 < d)) as u32;
                }
                s[4] = b as u32;
            });
            // Append children, O(nodes of the level), serial.
            for k in 0..le - ls {
                let s = self.splits[k];
                let pi = ls + k;
                let par = self.nodes[pi];
                let first = self.nodes.len() as u32;
                let q = 0.5 * par.half;
                for d in 0..4 {
                    if s[d + 1] > s[d] {
                        let bx = (d & 1) as f64;
                        let by = (d >> 1) as f64;
                        self.nodes.push(Node {
                            start: s[d],
                            end: s[d + 1],
                            level: par.level + 1,
                            parent: pi as u32,
                            first_child: 0,
                            n_children: 0,
                            cx: par.cx + (2.0 * bx - 1.0) * q,
                            cy: par.cy + (2.0 * by - 1.0) * q,
                            half: q,
                            radius: 0.0,
                        });
                    }
                }
                let nc = self.nodes.len() as u32 - first;
                let pn = &mut self.nodes[pi];
                pn.first_child = first;
                pn.n_children = nc;
            }
            self.level_start.push(self.nodes.len());
            level += 1;
        }
        // Tight radii. Cost O(N * depth), parallel over nodes.
        let (xs, ys) = (&self.xs, &self.ys);
        self.nodes.par_iter_mut().for_each(|nd| {
            let mut r2: f64 = 0.0;
            for i in nd.start as usize..nd.end as usize {
                let dx = xs[i] - nd.cx;
                let dy = ys[i] - nd.cy;
                r2 = r2.max(dx * dx + dy * dy);
            }
            nd.radius = r2.sqrt();
        });
        // Leaves in Morton order: a depth-first walk visits them in order.
        self.leaves.clear();
        let mut stack = [0u32; 4 * MAX_LEVEL as usize + 8];
        let mut top = 1usize;
        stack[0] = 0;
        while top > 0 {
            top -= 1;
            let nd = self.nodes[stack[top] as usize];
            if nd.is_leaf() {
                self.leaves.push(stack[top]);
            } else {
                for c in nd.children().rev() {
                    stack[top] = c as u32;
                    top += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::SplitMix64;

    fn check_invariants(t: &QuadTree, x: &[f64], y: &[f64], leaf_size: usize) {
        let n = x.len();
        // Leaves tile 0..n in order.
        let mut pos = 0u32;
        for &l in &t.leaves {
            let nd = t.nodes[l as usize];
            assert_eq!(nd.start, pos);
            assert!(nd.end > nd.start);
            assert!(
                nd.len() <= leaf_size || nd.level == MAX_LEVEL || {
                    // Only coincident particles may exceed the leaf size.
                    let r = nd.start as usize..nd.end as usize;
                    t.xs[r.clone()]
                        .iter()
                        .all(|&v| v == t.xs[nd.start as usize])
                        && t.ys[r].iter().all(|&v| v == t.ys[nd.start as usize])
                }
            );
            pos = nd.end;
        }
        assert_eq!(pos as usize, n);
        // Permutation is a bijection and xs/ys are gathered through it.
        let mut seen = vec![false; n];
        for (i, &p) in t.perm.iter().enumerate() {
            assert!(!seen[p as usize]);
            seen[p as usize] = true;
            assert_eq!(t.xs[i], x[p as usize]);
            assert_eq!(t.ys[i], y[p as usize]);
        }
        // Children partition their parent; particles lie within the radius.
        for (k, nd) in t.nodes.iter().enumerate() {
            if !nd.is_leaf() {
                let ch = nd.children();
                assert_eq!(t.nodes[ch.start].start, nd.start);
                assert_eq!(t.nodes[ch.end - 1].end, nd.end);
                for c in ch {
                    assert_eq!(t.nodes[c].parent as usize, k);
                    assert_eq!(t.nodes[c].level, nd.level + 1);
                }
            }
            for i in nd.start as usize..nd.end as usize {
                let d = (t.xs[i] - nd.cx).hypot(t.ys[i] - nd.cy);
                assert!(d <= nd.radius * (1.0 + 1e-15));
                // Inside the closed geometric box, up to the round-off of
                // the centres (accumulated over the levels).
                let slack = 1e-14 * (t.nodes[0].half + nd.cx.abs() + nd.cy.abs());
                assert!((t.xs[i] - nd.cx).abs() <= nd.half + slack);
                assert!((t.ys[i] - nd.cy).abs() <= nd.half + slack);
            }
        }
    }

    #[test]
    fn uniform_and_clustered_trees_are_consistent() {
        let mut r = SplitMix64::new(3);
        for &(n, leaf) in &[(1usize, 8usize), (2, 1), (1000, 16), (20_000, 40)] {
            let x: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
            let y: Vec<f64> = (0..n).map(|_| 0.01 * r.normal()).collect();
            let mut t = QuadTree::new();
            t.build(&x, &y, leaf);
            check_invariants(&t, &x, &y, leaf);
            // Rebuilding reuses the buffers and gives the same tree.
            let nodes = t.nodes.clone();
            t.build(&x, &y, leaf);
            assert_eq!(nodes, t.nodes);
        }
    }

    #[test]
    fn edge_cases_empty_coincident_and_boundary() {
        let mut t = QuadTree::new();
        t.build(&[], &[], 4);
        assert!(t.nodes.is_empty() && t.leaves.is_empty());
        assert_eq!(t.depth(), 0);
        // Coincident particles: one leaf at the root (zero extent).
        let x = vec![0.5; 100];
        let y = vec![-0.25; 100];
        t.build(&x, &y, 4);
        check_invariants(&t, &x, &y, 4);
        // Coincident cluster plus a far point: the cluster sits in a deep leaf.
        let mut x2 = x.clone();
        let mut y2 = y.clone();
        x2.push(1.5);
        y2.push(0.75);
        t.build(&x2, &y2, 4);
        check_invariants(&t, &x2, &y2, 4);
        assert_eq!(t.depth(), MAX_LEVEL as usize);
        // Points exactly on the mid lines of the root box.
        let x3 = [0.0, 1.0, 0.5, 0.5, 0.5, 0.25, 0.75];
        let y3 = [0.0, 1.0, 0.5, 0.0, 1.0, 0.5, 0.5];
        t.build(&x3, &y3, 1);
        check_invariants(&t, &x3, &y3, 1);
    }
}
