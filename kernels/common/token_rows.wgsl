// The latent and proprio rows of token assembly (rows 0..=history of
// `engine/src/ops/tokens.rs`), shared by `tokens.wgsl` and by the
// image_proj GEMM that assembles the tokens in its epilogue (`gemm.wgsl`,
// TOKENS), with the layout of the token constants both read.
//
// The including kernel declares
// - `fn tok_const(i: u32) -> f32`: value i of the token constants
//   (`engine/src/gpu/tokens.rs`, `token_constants`):
//       latent_proj.weight [d, Z] | proprio_proj.weight [d, J+F] |
//       latent bias [d] | proprio bias [d] | proprio mean [J+F] |
//       proprio std [J+F] | pos_embed [L1, d] |
//       token row of each feature cell [Hf*Wf] (integers, as f32)
// - `fn tok_input(i: u32) -> f32`: value i of the step's inputs, z (Z
//   values) then the proprio history (raw units, oldest row first).

// First constant of pos_embed for width d, latent Z and proprio width pw.
fn tok_pos(d: u32, z: u32, pw: u32) -> u32 {
    return d * (z + pw) + 2u * d + 2u * pw;
}

// Token t's value j before pos_embed, for t <= history: row 0 is
// latent_proj(z), row t proprio_proj((h_t - mean) / std).
fn token_row_value(t: u32, j: u32, d: u32, z: u32, pw: u32) -> f32 {
    let bias = d * (z + pw);
    var v = 0.0;
    if (t == 0u) {
        for (var k = 0u; k < z; k++) {
            v += tok_input(k) * tok_const(j * z + k);
        }
        v += tok_const(bias + j);
    } else {
        let h0 = z + (t - 1u) * pw;
        let w0 = d * z + j * pw;
        let mean = bias + 2u * d;
        for (var k = 0u; k < pw; k++) {
            let hn = (tok_input(h0 + k) - tok_const(mean + k)) / tok_const(mean + pw + k);
            v += hn * tok_const(w0 + k);
        }
        v += tok_const(bias + d + j);
    }
    return v;
}
