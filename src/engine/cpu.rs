//! Which loops the machine runs: the AVX2 ones where the CPU has AVX2, the portable
//! ones elsewhere, and everywhere when `FACECOMPOSE_PORTABLE` is set (to `1`, `true` or
//! `yes`), so that the portable loops are tested on machines that have AVX2 too. Both
//! write the same bytes.

use std::sync::OnceLock;

/// The variable that forces the portable loops.
pub const PORTABLE_VAR: &str = "FACECOMPOSE_PORTABLE";

/// Whether `FACECOMPOSE_PORTABLE` asks for the portable loops (read once).
pub fn portable_forced() -> bool {
    static FORCED: OnceLock<bool> = OnceLock::new();
    *FORCED.get_or_init(|| flag(PORTABLE_VAR) == Some(true))
}

/// A yes/no variable: `1`, `true` or `yes`; `0`, `false` or `no`; else (or unset)
/// `None`.
fn flag(name: &str) -> Option<bool> {
    match std::env::var(name)
        .ok()?
        .trim()
        .to_ascii_lowercase()
        .as_str()
    {
        "1" | "true" | "yes" => Some(true),
        "0" | "false" | "no" => Some(false),
        _ => None,
    }
}

/// The variable that chooses the warp's vector loop: `1` (or `true`, `yes`) the gather
/// one, `0` (or `false`, `no`) the row one; unset, the faster on a timed warp.
pub const GATHER_VAR: &str = "FACECOMPOSE_GATHER";

/// What `FACECOMPOSE_GATHER` asks of the warp's vector loop, if anything.
pub fn gather_forced() -> Option<bool> {
    flag(GATHER_VAR)
}

/// Whether the AVX2 loops run: the CPU has AVX2 and the portable ones are not forced.
#[inline]
pub fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && !portable_forced()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the AVX2 loops that also convert half precision (F16C) run.
#[inline]
pub fn f16c() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        avx2() && std::arch::is_x86_feature_detected!("f16c")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Which loops run, for test output: a test that compares the two says which it ran.
#[cfg(test)]
pub fn loops() -> &'static str {
    if avx2() {
        "AVX2 loops"
    } else if portable_forced() {
        "portable loops (FACECOMPOSE_PORTABLE set)"
    } else {
        "portable loops (no AVX2 on this machine: the vector loops are not compared)"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `FACECOMPOSE_PORTABLE=1` turns the vector loops off (the test suite runs once
    /// with it).
    #[test]
    fn the_portable_switch_turns_the_vector_loops_off() {
        eprintln!("{}", loops());
        if portable_forced() {
            assert!(!avx2());
        }
        match std::env::var(PORTABLE_VAR).as_deref() {
            Ok("1") => assert!(portable_forced()),
            Err(_) => assert!(!portable_forced()),
            Ok(_) => {}
        }
    }
}
