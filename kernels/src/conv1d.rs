//! `conv1d.wgsl`: causal depthwise conv1d + SiLU on the Mamba input branch.

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `conv1d.wgsl` (`struct Params`).
    pub struct Params for Kernel::Conv1d {
        /// Sequence length.
        pub len: u32,
        /// Channels.
        pub d_inner: u32,
        /// Kernel taps.
        pub k: u32,
        /// Row stride of the input.
        pub ld: u32,
        /// Tokens under the (conditional) flip.
        pub l_rev: u32,
        /// 1 when the sequence is read flipped.
        pub rev: u32,
        /// Padding to 16 bytes.
        pub _pad0: u32,
        /// Padding to 16 bytes.
        pub _pad1: u32,
    }
}

/// Entry points of `conv1d.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["main"];

/// The declarations of `conv1d.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "conv1d",
    include_str!("../conv1d.wgsl"),
    false,
    ENTRY_POINTS,
    &["WG"],
    &[Access::Read, Access::Read, Access::ReadWrite],
);
