//! The x86-64 plugs: AVX2+FMA, AVX-512F, and AMX (AVX-512 with the 1×1
//! layers on the AMX-BF16 tile unit, [`crate::ops::amx`]).

use super::{Kernels, Plug};
use crate::ops::isa::Isa;

pub(crate) mod avx2;
pub(crate) mod avx512;

/// AVX2 with FMA.
pub(crate) const AVX2: Plug = Plug {
    isa: Isa::Avx2Fma,
    detect: || {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    },
    table: || avx2::plug(super::generic()),
};

/// AVX-512F (the generic bodies compiled for it where it has no
/// intrinsics).
pub(crate) const AVX512: Plug = Plug {
    isa: Isa::Avx512,
    detect: || std::arch::is_x86_feature_detected!("avx512f"),
    table: || avx512::plug(super::generic()),
};

/// AMX: the AVX-512 table, with 1×1 layers of AMX-packed weights on the
/// tile unit.
pub(crate) const AMX: Plug = Plug {
    isa: Isa::Amx,
    detect: crate::ops::amx::available,
    table: || {
        let mut k: Kernels = (AVX512.table)();
        k.isa = Isa::Amx;
        k.amx = true;
        k.names.tile = "amx-bf16x3 16x32 + avx512 12x32";
        k
    },
};
