//! Run-time choice of the vector instruction set for the hot kernels
//! (pair sums, particle-mesh transfers): each kernel is written once,
//! generically, compiled under `#[target_feature]` for AVX2 and AVX-512, and
//! dispatched on [`detected_isa`]. Where fused multiply-adds are allowed
//! (AVX-512 builds) the generic code calls [`madd`] with `FUSED = true`.

/// `a * b + c`, fused into one rounding when `FUSED` (only used where the
/// CPU has FMA instructions: elsewhere `mul_add` is a slow library call).
#[inline(always)]
pub(crate) fn madd<const FUSED: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FUSED {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Vector instruction set a kernel runs with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// SSE2, 2 lanes (every x86-64 CPU; the only choice elsewhere).
    Baseline,
    /// AVX2, 4 lanes.
    Avx2,
    /// AVX-512F with FMA, 8 lanes, multiply-adds fused (results differ
    /// from the other two in the last bits).
    Avx512,
}

/// The widest instruction set this CPU supports (runtime detection, cached
/// by std).
pub fn detected_isa() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("fma")
        {
            return Isa::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            return Isa::Avx2;
        }
    }
    Isa::Baseline
}
