//! Allocation-free data parallelism over several output arrays at once.
//!
//! Particle kernels write several structure-of-arrays outputs (u, v, and
//! velocity gradients, ...). Rayon's `par_chunks_mut` zips only a fixed number
//! of slices; [`for_each_block`] instead splits an array of `F` equally long
//! mutable slices recursively with `rayon::join`, so it needs no heap
//! allocation per call and works for any `F`.

/// The least number of entries per task of a light parallel pass (a copy,
/// a gather or a few flops per entry): shorter passes run on the calling
/// thread. Handing a task to another thread of the pool costs about what
/// copying this many doubles does, more where the thread has to be woken:
/// on the 3D dam break at 1e4 fluid particles the cell sort's permutation
/// of ten fields took 0.24-0.34 ms per step on 2 threads against 0.07 ms
/// on one.
pub const LIGHT_PASS_MIN_LEN: usize = 1 << 15;

/// `with_min_len` of a light pass over a fixed number `chunks` of chunks
/// (fixed for a deterministic order) covering `entries` entries: all of
/// them on the calling thread below [`LIGHT_PASS_MIN_LEN`] entries (the
/// same order), one per task otherwise.
pub fn light_chunks_min_len(entries: usize, chunks: usize) -> usize {
    if entries < LIGHT_PASS_MIN_LEN {
        chunks
    } else {
        1
    }
}

/// A slice that parallel tasks share to write entries no two of them
/// touch (a scatter to distinct indices: cells of a counting sort, the
/// active walls of a sweep). It holds the slice's mutable borrow, so the
/// slice itself cannot be used meanwhile; each access is `unsafe`: the
/// caller guarantees that no other task reads or writes that entry.
pub struct DisjointWrites<'a, T> {
    ptr: *mut T,
    len: usize,
    _slice: std::marker::PhantomData<&'a mut [T]>,
}

impl<T> Clone for DisjointWrites<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for DisjointWrites<'_, T> {}

// SAFETY: tasks access distinct entries only (the contract of `write` and
// `read`); a write moves a `T` in from the writing thread.
unsafe impl<T: Send> Send for DisjointWrites<'_, T> {}
unsafe impl<T: Send> Sync for DisjointWrites<'_, T> {}

impl<'a, T> DisjointWrites<'a, T> {
    /// Shares `out` for disjoint accesses while the result lives.
    pub fn new(out: &'a mut [T]) -> Self {
        DisjointWrites {
            ptr: out.as_mut_ptr(),
            len: out.len(),
            _slice: std::marker::PhantomData,
        }
    }

    /// Writes `v` at `i` (panics out of bounds).
    ///
    /// # Safety
    /// No other task reads or writes entry `i` meanwhile.
    #[inline]
    pub unsafe fn write(self, i: usize, v: T) {
        assert!(i < self.len, "index {i} out of {}", self.len);
        // SAFETY: in bounds; exclusive by the caller's contract.
        unsafe { *self.ptr.add(i) = v }
    }

    /// Reads entry `i` (panics out of bounds).
    ///
    /// # Safety
    /// No other task writes entry `i` meanwhile.
    #[inline]
    pub unsafe fn read(self, i: usize) -> T
    where
        T: Copy,
    {
        assert!(i < self.len, "index {i} out of {}", self.len);
        // SAFETY: in bounds; no concurrent write by the caller's contract.
        unsafe { *self.ptr.add(i) }
    }
}

/// Calls `f(start, outs)` in parallel on disjoint blocks of at most `block`
/// consecutive indices; `outs[k]` is the sub-slice `[start, start + len)` of
/// the `k`-th output. All outputs must have the same length.
pub fn for_each_block<const F: usize, Op>(outs: [&mut [f64]; F], block: usize, f: &Op)
where
    Op: Fn(usize, [&mut [f64]; F]) + Sync,
{
    let n = if F == 0 { 0 } else { outs[0].len() };
    for o in outs.iter() {
        assert_eq!(o.len(), n, "for_each_block: outputs differ in length");
    }
    recurse(outs, 0, block.max(1), f);
}

fn recurse<const F: usize, Op>(outs: [&mut [f64]; F], start: usize, block: usize, f: &Op)
where
    Op: Fn(usize, [&mut [f64]; F]) + Sync,
{
    let n = if F == 0 { 0 } else { outs[0].len() };
    if n <= block {
        if n > 0 {
            f(start, outs);
        }
        return;
    }
    // Split at a multiple of `block` so block boundaries do not depend on the
    // recursion (deterministic work units).
    let nblocks = n.div_ceil(block);
    let mid = (nblocks / 2) * block;
    let mut halves = outs.map(|o| {
        let (a, b) = o.split_at_mut(mid);
        (Some(a), Some(b))
    });
    let left: [&mut [f64]; F] = std::array::from_fn(|k| halves[k].0.take().expect("split"));
    let right: [&mut [f64]; F] = std::array::from_fn(|k| halves[k].1.take().expect("split"));
    rayon::join(
        || recurse(left, start, block, f),
        || recurse(right, start + mid, block, f),
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    #[test]
    fn disjoint_writes_scatter_to_every_index_once() {
        let n = 10_000;
        let mut out = vec![0usize; n];
        let w = DisjointWrites::new(&mut out);
        // A permutation: 7919 is prime to n.
        (0..n).into_par_iter().for_each(|i| {
            let k = (i * 7919) % n;
            // SAFETY: `k` is distinct for distinct `i`.
            unsafe { w.write(k, i + w.read(k)) };
        });
        for (k, &v) in out.iter().enumerate() {
            assert_eq!((v * 7919) % n, k);
        }
    }

    #[test]
    fn blocks_cover_every_index_once() {
        let n = 10_007;
        let mut a = vec![0.0; n];
        let mut b = vec![0.0; n];
        let mut c = vec![0.0; n];
        for_each_block([&mut a, &mut b, &mut c], 64, &|start, [a, b, c]| {
            assert!(a.len() <= 64);
            for k in 0..a.len() {
                a[k] += (start + k) as f64;
                b[k] += 1.0;
                c[k] = a.len() as f64;
            }
        });
        for i in 0..n {
            assert_eq!(a[i], i as f64);
            assert_eq!(b[i], 1.0);
        }
        // Blocks start at multiples of 64: all full except the last.
        assert_eq!(c[0], 64.0);
        assert_eq!(c[n - 1], (n % 64) as f64);
    }
}
