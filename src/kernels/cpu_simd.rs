//! Which vector instructions the CPU fast paths' inner loops are compiled
//! for. Those loops are plain array arithmetic that LLVM vectorises; for
//! x86-64 it may assume SSE2 only (16-byte vectors, no 32-bit multiply).
//! [`Simd::run`] runs a loop ([`Kernel`]) compiled a second time with AVX2 enabled
//! (32-byte vectors, `vpmulld`) where the CPU has it. The code is the same
//! Rust, so the results are the same: integer arithmetic is exact, and f32
//! arithmetic keeps its IEEE operations (Rust never fuses a * b + c, and
//! AVX2 does not enable FMA).
//!
//! The only `unsafe` of that is here: calling a function compiled for a
//! feature the CPU was checked to have.

/// An instruction set the fast paths' loops can be compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Simd {
    /// What every CPU of the target has (SSE2 on x86-64).
    Baseline,
    /// AVX2 (x86-64 only); [`Simd::run`] falls back to the baseline where
    /// the CPU lacks it.
    Avx2,
}

impl Simd {
    /// The widest this CPU has.
    pub fn best() -> Simd {
        if Simd::Avx2.available() {
            Simd::Avx2
        } else {
            Simd::Baseline
        }
    }

    /// Every choice this CPU can run (for tests that compare them).
    pub fn available_here() -> Vec<Simd> {
        [Simd::Baseline, Simd::Avx2]
            .into_iter()
            .filter(|s| s.available())
            .collect()
    }

    pub fn available(self) -> bool {
        match self {
            Simd::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
            #[cfg(not(target_arch = "x86_64"))]
            Simd::Avx2 => false,
        }
    }

    /// `kernel.run()`, compiled for this instruction set where the CPU has
    /// it (else for the baseline).
    #[inline(always)]
    pub fn run<K: Kernel>(self, kernel: K) -> K::Output {
        #[cfg(target_arch = "x86_64")]
        if self == Simd::Avx2 && self.available() {
            // SAFETY: `with_avx2` only needs the CPU to have AVX2, which
            // `available` has just checked.
            return unsafe { with_avx2(kernel) };
        }
        kernel.run()
    }
}

/// A loop to compile once per [`Simd`]. `run` and what it calls must be
/// `#[inline(always)]` (so that they are compiled into [`with_avx2`]) and
/// hold no parallel iterator (whose tasks would be compiled apart). A trait
/// rather than a closure because a closure cannot be marked always-inline.
pub trait Kernel {
    type Output;
    fn run(self) -> Self::Output;
}

/// `kernel.run()` with AVX2 enabled for it and everything inlined into it.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn with_avx2<K: Kernel>(kernel: K) -> K::Output {
    kernel.run()
}
