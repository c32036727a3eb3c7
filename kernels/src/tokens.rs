//! `tokens.wgsl`: token assembly: latent, proprio and scanned image tokens plus pos_embed.

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `tokens.wgsl` (`struct Params`).
    pub struct Params for Kernel::Tokens {
        /// Token width.
        pub d: u32,
        /// Latent size Z.
        pub latent: u32,
        /// Proprio width J+F.
        pub proprio: u32,
        /// Proprio history p.
        pub history: u32,
        /// Tokens in the sequence.
        pub l1: u32,
        /// Padding to 16 bytes.
        pub _pad0: u32,
        /// Padding to 16 bytes.
        pub _pad1: u32,
        /// Padding to 16 bytes.
        pub _pad2: u32,
    }
}

/// Entry points of `tokens.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["main"];

/// The declarations of `tokens.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "tokens",
    concat!(
        include_str!("../tokens.wgsl"),
        include_str!("../common/token_rows.wgsl"),
    ),
    false,
    ENTRY_POINTS,
    &["WG"],
    &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
);
