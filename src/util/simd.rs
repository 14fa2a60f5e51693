//! Running an element-wise loop with the widest vector instructions the CPU has.
//!
//! The release binary targets baseline x86-64 (SSE2), so a loop the compiler
//! vectorizes runs two f64 lanes wide; faer's GEMMs pick AVX2 or AVX-512 kernels at
//! run time, gse's own loops (decode, encode, `W̃0`'s pass, verify's invariant) did
//! not. [`dispatch`] compiles the closure it is given a second and third time, inside
//! functions with `target_feature(enable = …)`, and calls the widest one the CPU
//! supports and `--simd` allows ([`set_ceiling`]). The SVD's block products
//! (`svd::kernel`) are written with intrinsics for each level and read [`level`].
//!
//! Results do not depend on the instruction set: Rust never contracts `a * b + c`
//! into a fused multiply-add and never reorders floating-point sums, so every
//! version performs the same IEEE operations in the same order and the outputs are
//! bit-identical (`tests/it/digests.rs` runs init, verify and merge at every level
//! and compares the bytes).

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// An instruction-set level, ordered from narrowest to widest.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// What the binary was compiled for (SSE2 on x86-64).
    Baseline = 0,
    /// AVX2 and FMA.
    Avx2 = 1,
    /// AVX-512 F, BW, DQ and VL.
    Avx512 = 2,
}

static CEILING: AtomicU8 = AtomicU8::new(Level::Avx512 as u8);

/// Caps the level [`dispatch`] uses (`--simd`); the default is no cap.
pub fn set_ceiling(level: Level) {
    CEILING.store(level as u8, Ordering::Relaxed);
}

/// The widest level this CPU supports (detected once).
pub fn detected() -> Level {
    static DETECTED: OnceLock<Level> = OnceLock::new();
    *DETECTED.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") && has!("avx512bw") && has!("avx512dq") && has!("avx512vl") {
                return Level::Avx512;
            }
            if has!("avx2") && has!("fma") {
                return Level::Avx2;
            }
        }
        Level::Baseline
    })
}

/// The level [`dispatch`] uses now: the detected one, capped by [`set_ceiling`].
pub fn level() -> Level {
    match CEILING.load(Ordering::Relaxed).min(detected() as u8) {
        2 => Level::Avx512,
        1 => Level::Avx2,
        _ => Level::Baseline,
    }
}

/// Calls `f` compiled for [`level`]. Callers mark the closure
/// `#[inline(always)]` so that its body is compiled inside each version (without it
/// the versions only call the baseline closure); calls it makes to functions that
/// are not inlined run those functions' baseline code.
#[inline(always)]
pub fn dispatch<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    match level() {
        // SAFETY: `level` never exceeds what the CPU was detected to support.
        Level::Avx512 => return unsafe { avx512(f) },
        Level::Avx2 => return unsafe { avx2(f) },
        Level::Baseline => {}
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}
