// Token assembly, mirroring `engine/src/ops/tokens.rs` and `scan_order.rs`:
//
//     row 0          latent_proj(z)
//     rows 1..=p     proprio_proj((h_t - mean) / std), oldest first
//     rows p+1..L1   image_proj(f[r_s, c_s]) in central-aware scan order
//     every row      + pos_embed
//
// image_proj is applied to the whole feature map beforehand by the GEMM
// kernel (a projection commutes with a gather), so the image rows here are
// a gather through the scan-order index map, not a copy of f. The two small
// projections (Z and J+F inputs, `common/token_rows.wgsl`) are computed
// here, one invocation per output value. (The discrete plan assembles the
// tokens in image_proj's epilogue instead: `gemm.wgsl`, TOKENS.)

struct Params {
    d: u32,
    latent: u32,
    proprio: u32,
    history: u32,
    l1: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
// Per-step inputs: z (latent values) then h (history*proprio, raw units).
@group(0) @binding(1) var<storage, read> inputs: array<f32>;
// The token constants (see common/token_rows.wgsl).
@group(0) @binding(2) var<storage, read> consts: array<f32>;
// Scan order: cell index r*Wf + c of image token s.
@group(0) @binding(3) var<storage, read> scan: array<u32>;
// image_proj applied to every cell of f, raster order [Hf*Wf, d].
@group(0) @binding(4) var<storage, read> img: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

fn tok_const(i: u32) -> f32 {
    return consts[i];
}

fn tok_input(i: u32) -> f32 {
    return inputs[i];
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    if (i >= p.l1 * p.d) {
        return;
    }
    let d = p.d;
    let j = i % d;
    let t = i / d;
    var v = 0.0;
    if (t <= p.history) {
        v = token_row_value(t, j, d, p.latent, p.proprio);
    } else {
        let cell = scan[t - 1u - p.history];
        v = img[cell * d + j];
    }
    out[i] = v + consts[tok_pos(d, p.latent, p.proprio) + i];
}
