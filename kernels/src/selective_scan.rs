//! `selective_scan.wgsl` and `selective_scan_subgroup.wgsl`: the selective
//! scan with dt_proj, softplus, discretisation, D skip and the silu(z) gate
//! fused, in two variants that differ only in how they reduce over the
//! state (a tree in workgroup memory, or subgroup operations), and
//! `selective_scan_emulated.wgsl`, the subgroup variant's butterfly with
//! its shuffles through workgroup memory (for testing its 16- and 32-lane
//! widths on narrower subgroups). All follow `common/scan.wgsl` and take
//! the same bindings, overrides and parameters.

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

kernel_params! {
    /// The uniform block of `selective_scan_subgroup.wgsl`: the same fields
    /// as [`Params`] (convert with `From`).
    pub struct SubgroupParams for Kernel::SelectiveScanSubgroup {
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

impl From<Params> for SubgroupParams {
    fn from(p: Params) -> Self {
        bytemuck::cast(p)
    }
}

kernel_params! {
    /// The uniform block of `selective_scan_emulated.wgsl`: the same fields
    /// as [`Params`] (convert with `From`).
    pub struct EmulatedParams for Kernel::SelectiveScanEmulated {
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

impl From<Params> for EmulatedParams {
    fn from(p: Params) -> Self {
        bytemuck::cast(p)
    }
}

/// Entry points of both variants.
pub const ENTRY_POINTS: &[&str] = &["main"];

/// Override constants of both variants: invocations per workgroup, state
/// size, Δ rank, invocations per channel (a power of two), tokens per
/// chunk, the row length of the staging array `s_x` (at least `DT_RANK`,
/// and `WG` in the tree variant, `CPW` in the subgroup one), and the two
/// derived ones, state entries per invocation and channels per workgroup.
pub const OVERRIDES: &[&str] = &[
    "WG", "N_STATE", "DT_RANK", "LANES", "TCH", "XW", "KPL", "CPW",
];

/// State entries one invocation can hold (`MAX_KPL` in `common/scan.wgsl`).
pub const MAX_ENTRIES_PER_INVOCATION: u32 = 32;

/// Most invocations per channel of the subgroup variant (`MAX_LANES` in
/// `common/scan_lanes.wgsl`).
pub const MAX_SUBGROUP_LANES: u32 = 32;

const STORAGE: &[Access] = &[
    Access::Read,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
];

/// The declarations of `selective_scan.wgsl` (reduction in workgroup
/// memory; no subgroup operations, so it builds on every device).
pub static SPEC: KernelSpec = KernelSpec::new::<Params>(
    "selective_scan",
    concat!(
        include_str!("../common/scan.wgsl"),
        include_str!("../selective_scan.wgsl"),
    ),
    true,
    ENTRY_POINTS,
    OVERRIDES,
    STORAGE,
);

/// The declarations of `selective_scan_subgroup.wgsl` (reduction with
/// subgroup operations; needs `Features::SUBGROUP`).
pub static SUBGROUP_SPEC: KernelSpec = KernelSpec::new::<SubgroupParams>(
    "selective_scan_subgroup",
    concat!(
        include_str!("../common/scan.wgsl"),
        include_str!("../common/scan_lanes.wgsl"),
        include_str!("../selective_scan_subgroup.wgsl"),
    ),
    true,
    ENTRY_POINTS,
    OVERRIDES,
    STORAGE,
);

/// The declarations of `selective_scan_emulated.wgsl` (the subgroup
/// variant's butterfly, shuffles through workgroup memory; any device).
pub static EMULATED_SPEC: KernelSpec = KernelSpec::new::<EmulatedParams>(
    "selective_scan_emulated",
    concat!(
        include_str!("../common/scan.wgsl"),
        include_str!("../common/scan_lanes.wgsl"),
        include_str!("../selective_scan_emulated.wgsl"),
    ),
    true,
    ENTRY_POINTS,
    OVERRIDES,
    STORAGE,
);

#[cfg(test)]
mod tests {
    use super::{EMULATED_SPEC, SPEC, SUBGROUP_SPEC};
    use naga::valid::{Capabilities, ValidationFlags, Validator};

    fn validates_without_subgroups(source: &str) -> bool {
        let src = format!("alias wt = f32;\n{source}");
        let module = naga::front::wgsl::parse_str(&src).expect("parses");
        Validator::new(
            ValidationFlags::all(),
            Capabilities::all() - Capabilities::SUBGROUP,
        )
        .validate(&module)
        .is_ok()
    }

    #[test]
    fn named_overrides_come_before_the_array_sizes_anonymous_ones() {
        // naga's pipeline-constant pass panics on an anonymous override
        // (an array size expression) numbered before a named one.
        for spec in [&SPEC, &SUBGROUP_SPEC, &EMULATED_SPEC] {
            let src = format!("alias wt = f32;\n{}", spec.source);
            let module = naga::front::wgsl::parse_str(&src).expect("parses");
            let named: Vec<bool> = module
                .overrides
                .iter()
                .map(|(_, o)| o.name.is_some())
                .collect();
            let first_anonymous = named.iter().position(|n| !n).unwrap_or(named.len());
            assert!(
                named[first_anonymous..].iter().all(|n| !n),
                "{}: override order {named:?}",
                spec.name
            );
        }
    }

    #[test]
    fn only_the_subgroup_variant_needs_subgroups() {
        assert!(
            validates_without_subgroups(SPEC.source),
            "the fallback must build on devices without subgroups"
        );
        assert!(
            validates_without_subgroups(EMULATED_SPEC.source),
            "the emulated butterfly must build on devices without subgroups"
        );
        assert!(
            !validates_without_subgroups(SUBGROUP_SPEC.source),
            "the subgroup variant uses subgroup operations"
        );
    }
}
