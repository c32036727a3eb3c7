//! `layer_norm.wgsl`: LayerNorm and two-norm (two parameter sets split by token range).

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `layer_norm.wgsl` (`struct Params`).
    pub struct Params for Kernel::LayerNorm {
        /// Tokens.
        pub rows: u32,
        /// Token width.
        pub d: u32,
        /// Rows before this use the first parameter set.
        pub split: u32,
        /// The variance epsilon.
        pub eps: f32,
    }
}

/// Entry points of `layer_norm.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["main"];

/// The declarations of `layer_norm.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "layer_norm",
    concat!(
        include_str!("../layer_norm.wgsl"),
        include_str!("../common/welford.wgsl"),
    ),
    false,
    ENTRY_POINTS,
    &["WG"],
    &[Access::Read, Access::Read, Access::ReadWrite],
);
