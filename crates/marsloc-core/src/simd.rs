//! Run-time choice of instruction set for the crate's hand-vectorised
//! loops: a portable x86-64 build gets only SSE2 (four f32 lanes), so each
//! such kernel is written once and compiled twice, and the AVX2 + FMA copy
//! runs where the CPU has it. The `multiversion` crate does the same with a
//! procedural macro and a dependency tree of its own; this is twenty
//! lines.

/// Defines `$vis fn $name` from a body written once, compiled portable
/// and for AVX2 + FMA, the latter chosen at run time where the CPU has
/// them (detected once). Rust never contracts `a * b + c` into an FMA on
/// its own, so both copies compute bit-identical results.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            if $crate::engine::kernels::has_avx2_fma() {
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) $(-> $ret)? {
                    imp($($arg),*)
                }
                // SAFETY: the CPU supports AVX2 and FMA (checked just
                // above), which is all `target_feature` requires; the body
                // is safe code.
                return unsafe { avx2($($arg),*) };
            }
            imp($($arg),*)
        }
    };
}

pub(crate) use multiversion;
