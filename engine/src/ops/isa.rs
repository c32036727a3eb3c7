//! Which instruction set the fast CPU kernels use, chosen at run time: a
//! name for one of the kernel tables of [`super::kernels`].

/// An instruction-set path of the fast kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// [`Isa::Avx512`], with the convolution and linear GEMMs on the
    /// AMX-BF16 tile unit at f32 accuracy ([`super::amx`]; x86-64 Linux
    /// only).
    Amx,
    /// AVX-512F intrinsics (x86-64 only).
    Avx512,
    /// AVX2 with FMA: intrinsics micro-kernel, the other kernels
    /// compiled for AVX2+FMA (x86-64 only).
    Avx2Fma,
    /// NEON intrinsics (aarch64 only).
    Neon,
    /// Plain Rust, vectorised by the compiler for the build's baseline
    /// (SSE2 on x86-64, NEON on aarch64).
    Portable,
}

impl Isa {
    /// The fastest path this CPU supports: AMX, AVX-512, then AVX2+FMA
    /// (or NEON), then portable (the library reads no environment; a caller forces a path
    /// with `CpuDecoder::with_isa`).
    pub fn detect() -> Self {
        Self::available()[0]
    }

    /// Every path this CPU can run, fastest first (always ends with
    /// [`Isa::Portable`]).
    pub fn available() -> Vec<Self> {
        [
            Self::Amx,
            Self::Avx512,
            Self::Avx2Fma,
            Self::Neon,
            Self::Portable,
        ]
        .into_iter()
        .filter(|isa| isa.is_available())
        .collect()
    }

    /// Whether this CPU can run the path (its plug in
    /// [`super::kernels::PLUGS`] detects its features).
    pub fn is_available(self) -> bool {
        super::kernels::runs(self)
    }

    /// The kernel table of this path ([`super::kernels::kernels`]: the
    /// generic one where this CPU cannot run it).
    pub fn kernels(self) -> &'static super::kernels::Kernels {
        super::kernels::kernels(self)
    }

    /// Parse `amx`, `avx512`, `avx2`, `neon` or `portable`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name.trim().to_ascii_lowercase().as_str() {
            "amx" => Some(Self::Amx),
            "avx512" => Some(Self::Avx512),
            "avx2" => Some(Self::Avx2Fma),
            "neon" => Some(Self::Neon),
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
            Self::Neon => "neon",
            Self::Portable => "portable",
        }
    }
}
