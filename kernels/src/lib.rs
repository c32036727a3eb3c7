//! The WGSL kernels of autograsp's GPU engine, one module per kernel file,
//! each declaring once what the host must agree on: the source, its entry
//! points, its `override` constants, its storage bindings and its uniform
//! `Params` block.
//!
//! `tests/reflect.rs` parses every kernel with naga and checks that the
//! WGSL and these declarations agree (binding numbers and access, the
//! `Params` field names, offsets and sizes, entry points and overrides), so
//! a change to one side that the other does not follow fails CI.
//!
//! Kernels that read weights declare them as `wt`; the host prepends one of
//! two fixed lines (`alias wt = f32;` or `enable f16; alias wt = f16;`),
//! since an override cannot change a type. Pieces shared by several kernels
//! (the GEMM tile machinery, the Welford row statistics) live once in
//! `kernels/common/` and are appended to the kernels that use them (naga
//! wants overrides derived from other overrides declared last).

pub mod conv1d;
pub mod conv2d;
pub mod gemm;
pub mod head;
pub mod image_norm;
pub mod layer_norm;
pub mod maxpool;
pub mod selective_scan;
pub mod tokens;

/// How a storage binding is accessed by the kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// `var<storage, read>`.
    Read,
    /// `var<storage, read_write>`.
    ReadWrite,
}

/// One field of a kernel's uniform `Params` block, as laid out by the Rust
/// struct (the reflection test compares it with the WGSL struct).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamField {
    /// Field name, identical in WGSL and Rust.
    pub name: &'static str,
    /// Byte offset in the block.
    pub offset: usize,
    /// Byte size.
    pub size: usize,
}

/// A kernel's uniform parameter block: plain old data whose layout is
/// declared field by field, bound to the kernel it belongs to, so a launch
/// cannot be given another kernel's parameters.
pub trait KernelParams: bytemuck::Pod {
    /// The kernel these parameters are for.
    const KERNEL: Kernel;
    /// The fields in declaration order.
    const FIELDS: &'static [ParamField];
}

/// Declare a kernel's `Params` struct (`#[repr(C)]`, `Pod`) and its
/// [`KernelParams`] layout in one place.
macro_rules! kernel_params {
    (
        $(#[$meta:meta])*
        pub struct $name:ident for $kernel:path {
            $($(#[$fmeta:meta])* pub $field:ident : $ty:ty),* $(,)?
        }
    ) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Debug, Clone, Copy, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
        pub struct $name {
            $($(#[$fmeta])* pub $field: $ty),*
        }

        impl $crate::KernelParams for $name {
            const KERNEL: $crate::Kernel = $kernel;
            const FIELDS: &'static [$crate::ParamField] = &[$($crate::ParamField {
                name: stringify!($field),
                offset: core::mem::offset_of!($name, $field),
                size: core::mem::size_of::<$ty>(),
            }),*];
        }
    };
}
pub(crate) use kernel_params;

/// Everything the host needs to know about one kernel file.
#[derive(Debug)]
pub struct KernelSpec {
    /// The file stem in `kernels/` (and of the CPU op it mirrors).
    pub name: &'static str,
    /// The WGSL source, shared pieces included, without the weight-type
    /// prelude.
    pub source: &'static str,
    /// Whether the kernel reads weights of type `wt`.
    pub weight_type: bool,
    /// Its compute entry points.
    pub entry_points: &'static [&'static str],
    /// Its `override` constants (the host may set exactly these).
    pub overrides: &'static [&'static str],
    /// Storage bindings 1.. (binding 0 is always the uniform `Params`).
    pub storage: &'static [Access],
    /// The uniform block's fields.
    pub params: &'static [ParamField],
    /// The uniform block's size in bytes.
    pub params_size: usize,
}

impl KernelSpec {
    /// Build a spec whose parameter layout comes from `P`.
    pub(crate) const fn new<P: KernelParams>(
        name: &'static str,
        source: &'static str,
        weight_type: bool,
        entry_points: &'static [&'static str],
        overrides: &'static [&'static str],
        storage: &'static [Access],
    ) -> Self {
        KernelSpec {
            name,
            source,
            weight_type,
            entry_points,
            overrides,
            storage,
            params: P::FIELDS,
            params_size: core::mem::size_of::<P>(),
        }
    }
}

/// One WGSL kernel file of `kernels/`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Kernel {
    /// `gemm.wgsl`: tiled GEMM / linear and the matrix-vector kernel.
    Gemm,
    /// `conv2d.wgsl`: implicit-GEMM conv with fused BN / residual / ReLU.
    Conv2d,
    /// `maxpool.wgsl`.
    Maxpool,
    /// `image_norm.wgsl`.
    ImageNorm,
    /// `layer_norm.wgsl`: LayerNorm and two-norm.
    LayerNorm,
    /// `conv1d.wgsl`: causal depthwise conv + SiLU.
    Conv1d,
    /// `selective_scan.wgsl`: scan with softplus, D skip and gate fused.
    SelectiveScan,
    /// `selective_scan_subgroup.wgsl`: the same scan reducing over the
    /// state with subgroup operations.
    SelectiveScanSubgroup,
    /// `selective_scan_emulated.wgsl`: the subgroup variant's reduction
    /// with its shuffles through workgroup memory (tests its widths on any
    /// device).
    SelectiveScanEmulated,
    /// `tokens.wgsl`: token assembly.
    Tokens,
    /// `head.wgsl`: head LayerNorm, action head, un-normalisation.
    Head,
}

impl Kernel {
    /// Every kernel.
    pub const ALL: [Kernel; 11] = [
        Kernel::Gemm,
        Kernel::Conv2d,
        Kernel::Maxpool,
        Kernel::ImageNorm,
        Kernel::LayerNorm,
        Kernel::Conv1d,
        Kernel::SelectiveScan,
        Kernel::SelectiveScanSubgroup,
        Kernel::SelectiveScanEmulated,
        Kernel::Tokens,
        Kernel::Head,
    ];

    /// The kernel's declarations (the one place a new kernel is added).
    pub fn spec(self) -> &'static KernelSpec {
        match self {
            Kernel::Gemm => &gemm::SPEC,
            Kernel::Conv2d => &conv2d::SPEC,
            Kernel::Maxpool => &maxpool::SPEC,
            Kernel::ImageNorm => &image_norm::SPEC,
            Kernel::LayerNorm => &layer_norm::SPEC,
            Kernel::Conv1d => &conv1d::SPEC,
            Kernel::SelectiveScan => &selective_scan::SPEC,
            Kernel::SelectiveScanSubgroup => &selective_scan::SUBGROUP_SPEC,
            Kernel::SelectiveScanEmulated => &selective_scan::EMULATED_SPEC,
            Kernel::Tokens => &tokens::SPEC,
            Kernel::Head => &head::SPEC,
        }
    }

    /// The file stem in `kernels/`.
    pub fn name(self) -> &'static str {
        self.spec().name
    }

    /// Number of storage buffers bound (at most 8, the portable limit).
    pub fn storage_bindings(self) -> usize {
        self.spec().storage.len()
    }

    /// The source with the weight-type prelude: `wt` is `f16` when
    /// `weights_f16`, otherwise `f32` (kernels without weights ignore it).
    pub fn specialised_source(self, weights_f16: bool) -> String {
        let spec = self.spec();
        let prelude = match (spec.weight_type, weights_f16) {
            (false, _) => "",
            (true, false) => "alias wt = f32;\n",
            (true, true) => "enable f16;\nalias wt = f16;\n",
        };
        format!("{prelude}{}", spec.source)
    }
}
