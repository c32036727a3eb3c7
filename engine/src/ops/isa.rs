//! Which instruction set the fast CPU kernels use, chosen at run time.

/// An instruction-set path of the fast kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// [`Isa::Avx512`], with the convolution and linear GEMMs on the
    /// AMX-BF16 tile unit at f32 accuracy ([`super::amx`]; x86-64 Linux
    /// only).
    Amx,
    /// AVX-512F intrinsics (x86-64 only).
    Avx512,
    /// Code auto-vectorised for AVX2 with FMA (x86-64 only).
    Avx2Fma,
    /// Plain Rust, vectorised by the compiler for the build's baseline
    /// (SSE2 on x86-64, NEON on aarch64).
    Portable,
}

impl Isa {
    /// The fastest path this CPU supports: AMX, AVX-512, then AVX2+FMA,
    /// then portable (the library reads no environment; a caller forces a path
    /// with `CpuDecoder::with_isa`).
    pub fn detect() -> Self {
        Self::available()[0]
    }

    /// Every path this CPU can run, fastest first (always ends with
    /// [`Isa::Portable`]).
    pub fn available() -> Vec<Self> {
        [Self::Amx, Self::Avx512, Self::Avx2Fma, Self::Portable]
            .into_iter()
            .filter(|isa| isa.is_available())
            .collect()
    }

    /// Whether this CPU can run the path.
    pub fn is_available(self) -> bool {
        match self {
            Self::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Self::Amx => super::amx::available(),
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Self::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Parse `amx`, `avx512`, `avx2` or `portable`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name.trim().to_ascii_lowercase().as_str() {
            "amx" => Some(Self::Amx),
            "avx512" => Some(Self::Avx512),
            "avx2" => Some(Self::Avx2Fma),
            "portable" => Some(Self::Portable),
            _ => None,
        }
    }

    /// The name [`Isa::from_name`] reads.
    pub fn name(self) -> &'static str {
        match self {
            Self::Amx => "amx",
            Self::Avx512 => "avx512",
            Self::Avx2Fma => "avx2",
            Self::Portable => "portable",
        }
    }
}

/// Generate `$name(isa, args…)` that runs the `#[inline(always)]` body
/// `$body` compiled for AVX-512F, AVX2+FMA or the baseline.
macro_rules! dispatch {
    ($name:ident, $body:ident, ($($arg:ident: $ty:ty),*)) => {
        #[allow(clippy::too_many_arguments)]
        fn $name(isa: $crate::ops::isa::Isa, $($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                use $crate::ops::isa::Isa;
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx512f")]
                fn v4($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx2,fma")]
                fn v3($($arg: $ty),*) {
                    $body($($arg),*)
                }
                match isa {
                    // SAFETY: the guard checks that the CPU has the
                    // features `v4` is compiled for (AMX implies AVX-512F).
                    Isa::Amx | Isa::Avx512 if isa.is_available() => {
                        return unsafe { v4($($arg),*) };
                    }
                    // SAFETY: the guard checks the features of `v3`.
                    Isa::Avx2Fma if isa.is_available() => return unsafe { v3($($arg),*) },
                    _ => {}
                }
            }
            let _ = isa;
            $body($($arg),*)
        }
    };
}
pub(crate) use dispatch;
