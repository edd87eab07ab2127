//! Run-time choice of the vector instruction set for the hot kernels
//! (pair sums, particle-mesh transfers): each kernel is written once,
//! generically, compiled under `#[target_feature]` for AVX2 and AVX-512, and
//! dispatched on [`detected_isa`] by [`run_with`], the one place that holds
//! the `#[target_feature]` functions: a kernel call is a small type
//! implementing [`IsaKernel`]. Where fused multiply-adds are allowed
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

/// The widest instruction set without fused multiply-adds: AVX2 where the
/// CPU has it (AVX-512 CPUs included), else the baseline. Kernels run with
/// it give the same results bit for bit on every x86-64 CPU (the vector
/// code does the baseline's operations in the baseline's order, only more
/// lanes at a time).
pub fn unfused_isa() -> Isa {
    match detected_isa() {
        Isa::Avx512 | Isa::Avx2 => Isa::Avx2,
        Isa::Baseline => Isa::Baseline,
    }
}

/// A kernel call compiled for each instruction set by [`run_with`]: the
/// arguments are the fields of the implementing type, and `run` calls the
/// generic kernel with `FUSED` (true only under AVX-512 with FMA). `run`
/// and the kernel are `#[inline(always)]`, so that their code is generated
/// inside the `#[target_feature]` functions below.
pub(crate) trait IsaKernel {
    /// What the kernel returns.
    type Output;
    /// Calls the kernel, with fused multiply-adds when `FUSED`.
    fn run<const FUSED: bool>(self) -> Self::Output;
}

/// Runs `kernel` compiled for `isa` (from [`detected_isa`]): AVX-512 with
/// fused multiply-adds, AVX2 without, or the baseline.
#[inline]
pub(crate) fn run_with<K: IsaKernel>(isa: Isa, kernel: K) -> K::Output {
    match isa {
        // SAFETY: `isa` was detected at run time.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { run_avx512(kernel) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { run_avx2(kernel) },
        _ => kernel.run::<false>(),
    }
}

/// `kernel` compiled for AVX2 (no fused multiply-adds).
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_avx2<K: IsaKernel>(kernel: K) -> K::Output {
    kernel.run::<false>()
}

/// `kernel` compiled for AVX-512 with fused multiply-adds.
///
/// # Safety
/// The CPU must support AVX-512F and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn run_avx512<K: IsaKernel>(kernel: K) -> K::Output {
    kernel.run::<true>()
}
