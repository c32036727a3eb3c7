//! The CPU reference of every op of the decoder, one file per op. Each has a
//! WGSL twin of the same name in `kernels/`. The `*_fast` modules are the
//! optimised CPU twins the decoder runs, each tested against its reference;
//! [`isa`] picks their instruction set.
//!
//! Layouts: token sequences are row-major `[tokens, channels]`; images and
//! feature maps are row-major HWC `[rows, cols, channels]`.

pub mod activation;
pub mod conv1d;
pub mod conv2d;
pub mod conv2d_fast;
pub mod flip;
pub mod gate;
pub mod gemm;
pub mod head;
pub mod image_norm;
pub mod isa;
pub mod layer_norm;
pub mod linear;
pub mod mamba;
pub mod mamba_fast;
pub mod maxpool;
pub mod maxpool_fast;
pub mod scan_order;
pub mod selective_scan;
pub mod selective_scan_fast;
pub mod tokens;
pub mod winograd;
