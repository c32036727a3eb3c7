//! The Mamba layer's output gate, `y · silu(g)`.

use super::activation::silu;

/// `y[t,c] *= silu(g[t,c])`; `y` is `len×channels`, `g` rows are
/// `g_stride` apart (the second half of `in_proj`'s output).
pub fn gate_silu(y: &mut [f32], channels: usize, g: &[f32], g_stride: usize) {
    for (t, row) in y.chunks_exact_mut(channels).enumerate() {
        let gr = &g[t * g_stride..][..channels];
        row.iter_mut().zip(gr).for_each(|(v, g)| *v *= silu(*g));
    }
}
