//! The aarch64 plug: NEON (Advanced SIMD, part of every ARMv8-A core).

use super::Plug;
use crate::ops::isa::Isa;

pub(crate) mod neon;

/// NEON.
pub(crate) const NEON: Plug = Plug {
    isa: Isa::Neon,
    detect: || std::arch::is_aarch64_feature_detected!("neon"),
    table: || neon::plug(super::generic()),
};
