//! `maxpool.wgsl`: max pooling over HWC activations.

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `maxpool.wgsl` (`struct Params`).
    pub struct Params for Kernel::Maxpool {
        /// Input height.
        pub h: u32,
        /// Input width.
        pub w: u32,
        /// Channels.
        pub c: u32,
        /// Output height.
        pub ho: u32,
        /// Output width.
        pub wo: u32,
        /// Window size.
        pub kernel: u32,
        /// Stride.
        pub stride: u32,
        /// Padding (ignored cells).
        pub pad: u32,
    }
}

/// Entry points of `maxpool.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["main"];

/// The declarations of `maxpool.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "maxpool",
    include_str!("../maxpool.wgsl"),
    false,
    ENTRY_POINTS,
    &["WG"],
    &[Access::Read, Access::ReadWrite],
);
