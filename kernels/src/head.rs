//! `head.wgsl`: the action head: head LayerNorm, action_head and un-normalisation.

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `head.wgsl` (`struct Params`).
    pub struct Params for Kernel::Head {
        /// First action token in the residual stream.
        pub first_row: u32,
        /// Token width.
        pub d: u32,
        /// Joints J.
        pub joints: u32,
        /// Action tokens k.
        pub chunk: u32,
        /// The LayerNorm epsilon.
        pub eps: f32,
        /// Padding to 16 bytes.
        pub _pad0: u32,
        /// Padding to 16 bytes.
        pub _pad1: u32,
        /// Padding to 16 bytes.
        pub _pad2: u32,
    }
}

/// Entry points of `head.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["main"];

/// The declarations of `head.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "head",
    concat!(
        include_str!("../head.wgsl"),
        include_str!("../common/welford.wgsl"),
    ),
    false,
    ENTRY_POINTS,
    &["WG", "D"],
    &[Access::Read, Access::Read, Access::ReadWrite],
);
