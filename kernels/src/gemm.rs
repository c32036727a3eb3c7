//! `gemm.wgsl`: tiled GEMM / linear with bias (split-K inside the workgroup) the matrix-vector kernel, and fused A prologues (two-norm, conv1d + SiLU), and token assembly fused into image_proj's epilogue.

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `gemm.wgsl` (`struct Params`).
    pub struct Params for Kernel::Gemm {
        /// Rows of A and C.
        pub m: u32,
        /// Columns of C (rows of W).
        pub n: u32,
        /// The reduction length.
        pub k: u32,
        /// Row stride of A.
        pub lda: u32,
        /// Row stride of C.
        pub ldc: u32,
        /// First element of A.
        pub a_off: u32,
        /// First element of C.
        pub c_off: u32,
        /// NORM_A: rows before this use gain/bias set 0, the rest set 1.
        pub norm_split: u32,
        /// NORM_A: the LayerNorm epsilon.
        pub norm_eps: f32,
        /// CONV_A: taps of the causal conv.
        pub conv_k: u32,
        /// CONV_A: length of the reversible prefix of the index map.
        pub l_rev: u32,
        /// CONV_A: whether the prefix is reversed (0 or 1).
        pub rev: u32,
        /// TOKENS: the latent size Z.
        pub tok_latent: u32,
        /// TOKENS: the proprio width J+F.
        pub tok_proprio: u32,
        /// TOKENS: the proprio history p.
        pub tok_history: u32,
        /// Padding to 16 bytes.
        pub _pad0: u32,
    }
}

/// Entry points of `gemm.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["gemm_vec4", "gemm_scalar", "matvec"];

/// The declarations of `gemm.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "gemm",
    concat!(
        include_str!("../gemm.wgsl"),
        include_str!("../common/tile.wgsl"),
        include_str!("../common/token_rows.wgsl"),
    ),
    true,
    ENTRY_POINTS,
    &[
        "WG_X",
        "WG_Y",
        "SK",
        "CHECK_BOUNDS",
        "BK",
        "BM",
        "BN",
        "TILE_MEM",
        "SPLITS",
        "PREFETCH",
        "HAS_BIAS",
        "ACCUMULATE",
        "NORM_A",
        "NORM_TWO_PASS",
        "CONV_A",
        "TOKENS",
        "MV_T",
        "MV_WG",
    ],
    &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
        Access::Read,
    ],
);
