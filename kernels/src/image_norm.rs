//! `image_norm.wgsl`: ImageNet normalisation of the packed RGB8 frame.

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `image_norm.wgsl` (`struct Params`).
    pub struct Params for Kernel::ImageNorm {
        /// Pixels in the frame.
        pub len: u32,
        /// Padding to 16 bytes.
        pub _pad0: u32,
        /// Padding to 16 bytes.
        pub _pad1: u32,
        /// Padding to 16 bytes.
        pub _pad2: u32,
    }
}

/// Entry points of `image_norm.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["main"];

/// The declarations of `image_norm.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "image_norm",
    include_str!("../image_norm.wgsl"),
    false,
    ENTRY_POINTS,
    &["WG"],
    &[Access::Read, Access::ReadWrite],
);
