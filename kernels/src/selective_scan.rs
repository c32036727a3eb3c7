//! `selective_scan.wgsl`: the selective scan with dt_proj, softplus, discretisation, D skip and the silu(z) gate fused.

use crate::{Access, Kernel, KernelSpec, kernel_params};

kernel_params! {
    /// The uniform block of `selective_scan.wgsl` (`struct Params`).
    pub struct Params for Kernel::SelectiveScan {
        /// Sequence length.
        pub len: u32,
        /// Channels.
        pub d_inner: u32,
        /// SSM state size.
        pub n_state: u32,
        /// Rank of dt_proj.
        pub dt_rank: u32,
        /// Row stride of xz (2*d_inner).
        pub ld_xz: u32,
        /// Row stride of x_proj's output (dt_rank + 2*n_state).
        pub ld_dbc: u32,
        /// Tokens under the (conditional) flip.
        pub l_rev: u32,
        /// 1 when the sequence is read flipped.
        pub rev: u32,
    }
}

/// Entry points of `selective_scan.wgsl`.
pub const ENTRY_POINTS: &[&str] = &["main"];

/// The declarations of `selective_scan.wgsl`.
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "selective_scan",
    include_str!("../selective_scan.wgsl"),
    true,
    ENTRY_POINTS,
    &["WG", "N_STATE", "DT_RANK", "TCH", "CPW"],
    &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
);
