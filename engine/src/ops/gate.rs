//! The Mamba layer's output gate, `y · silu(g)`.

use super::activation::silu;
use super::need;
use crate::error::EngineError;

/// `y[t,c] *= silu(g[t,c])`; `y` is `len×channels`, `g` rows are
/// `g_stride` apart (the second half of `in_proj`'s output). Zero
/// channels, a stride below `channels` or a `g` too short for every row of
/// `y` is an [`EngineError::Shape`] (nothing is written).
pub fn gate_silu(
    y: &mut [f32],
    channels: usize,
    g: &[f32],
    g_stride: usize,
) -> Result<(), EngineError> {
    need("gate_silu", "channels (at least)", Some(1), channels)?;
    need(
        "gate_silu",
        "gate row stride (at least)",
        Some(channels),
        g_stride,
    )?;
    let rows = y.len() / channels;
    let g_need = match rows {
        0 => Some(0),
        r => (r - 1)
            .checked_mul(g_stride)
            .and_then(|v| v.checked_add(channels)),
    };
    need("gate_silu", "gate values (at least)", g_need, g.len())?;
    for (t, row) in y.chunks_exact_mut(channels).enumerate() {
        let gr = &g[t * g_stride..][..channels];
        row.iter_mut().zip(gr).for_each(|(v, g)| *v *= silu(*g));
    }
    Ok(())
}
