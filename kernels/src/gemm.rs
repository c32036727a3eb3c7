//! `gemm.wgsl`: tiled GEMM / linear with bias (split-K inside the workgroup) and the matrix-vector kernel.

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
    ),
    true,
    ENTRY_POINTS,
    &[
        "WG_X",
        "WG_Y",
        "SK",
        "CHECK_BOUNDS",
        "BM",
        "BN",
        "HAS_BIAS",
        "ACCUMULATE",
        "MV_T",
        "MV_WG",
    ],
    &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
);
