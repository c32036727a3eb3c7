//! `conv2d.wgsl`: 2-D convolution as an implicit GEMM with the BatchNorm, residual and ReLU epilogue fused (split-K inside the workgroup), the stem on RGB8 frames with the image normalisation fused, and a max pool folded into the input and residual reads.

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `conv2d.wgsl` (`struct Params`).
    pub struct Params for Kernel::Conv2d {
        /// Input height.
        pub h: u32,
        /// Input width.
        pub w: u32,
        /// Input channels.
        pub cin: u32,
        /// Output height.
        pub ho: u32,
        /// Output width.
        pub wo: u32,
        /// Output channels.
        pub cout: u32,
        /// Kernel size (square).
        pub kw: u32,
        /// Stride.
        pub stride: u32,
        /// Zero padding.
        pub pad: u32,
        /// Output pixels ho*wo (the GEMM M).
        pub m: u32,
        /// The GEMM K: kw*kw*cin.
        pub kdim: u32,
        /// HAS_DS: the block input's height.
        pub ds_h: u32,
        /// HAS_DS: the block input's width.
        pub ds_w: u32,
        /// HAS_DS: the block input's channels.
        pub ds_cin: u32,
        /// HAS_DS: the downsample's stride.
        pub ds_stride: u32,
        /// POOL_A / POOL_RES: the height of the map before the pool.
        pub pool_h: u32,
        /// POOL_A / POOL_RES: its width.
        pub pool_w: u32,
        /// POOL_A / POOL_RES: the pool window's side.
        pub pool_k: u32,
        /// POOL_A / POOL_RES: the pool's stride.
        pub pool_stride: u32,
        /// POOL_A / POOL_RES: the pool's padding (cells that never win).
        pub pool_pad: u32,
    }
}

/// Entry points of `conv2d.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["conv_vec4", "conv_scalar", "conv_rgb8"];

/// The declarations of `conv2d.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "conv2d",
    concat!(
        include_str!("../conv2d.wgsl"),
        include_str!("../common/tile.wgsl"),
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
        "HAS_RES",
        "HAS_DS",
        "RELU",
        "POOL_A",
        "POOL_RES",
    ],
    &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
);
