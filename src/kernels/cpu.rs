//! The CPU's vector features, detected once for the process: every run-time choice of a
//! kernel asks here (the default target stops at SSE2).

use std::sync::LazyLock;

/// What the kernels may use on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuFeatures {
    /// AVX2 + FMA: the float row loops, the integer block products.
    pub avx2_fma: bool,
    /// F16C: the f16 block scales converted in registers.
    pub f16c: bool,
    /// `vpdpbusd` on 256-bit vectors (AVX-VNNI, or AVX512-VNNI with VL): one instruction for
    /// the int8 dot products that AVX2 takes three for.
    pub vnni: Vnni,
}

/// Which encoding of `vpdpbusd` this CPU has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vnni {
    None,
    /// AVX512-VNNI with AVX512 F, BW, DQ and VL (Ice Lake and later Xeons, Zen 4).
    Avx512,
    /// AVX-VNNI (Alder Lake and later cores without AVX-512).
    Avx,
}

static FEATURES: LazyLock<CpuFeatures> = LazyLock::new(detect);

/// This CPU's features.
pub fn features() -> CpuFeatures {
    *FEATURES
}

#[cfg(target_arch = "x86_64")]
fn detect() -> CpuFeatures {
    use std::arch::is_x86_feature_detected as has;
    let avx2_fma = has!("avx2") && has!("fma");
    let avx512 = has!("avx512f") && has!("avx512bw") && has!("avx512dq") && has!("avx512vl");
    let vnni = if avx2_fma && avx512 && has!("avx512vnni") {
        Vnni::Avx512
    } else if avx2_fma && has!("avxvnni") {
        Vnni::Avx
    } else {
        Vnni::None
    };
    CpuFeatures {
        avx2_fma,
        f16c: has!("f16c"),
        vnni,
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> CpuFeatures {
    CpuFeatures {
        avx2_fma: false,
        f16c: false,
        vnni: Vnni::None,
    }
}

/// Whether this CPU runs the kernels compiled for AVX2 + FMA.
pub fn has_avx2_fma() -> bool {
    features().avx2_fma
}
