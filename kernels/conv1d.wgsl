// Causal depthwise conv1d + SiLU of the Mamba layer, mirroring
// `engine/src/ops/conv1d.rs`:
//
//     u[t, c] = silu(b[c] + sum_{j<K} w[c, j] * xi[t - K + 1 + j, c])   (xi[<0] = 0)
//
// over *logical* time t. The sequence is never flipped in memory: logical
// token t lives in physical row `phys(t)` (reversed within the first l_rev
// rows when `rev` is set: the encoder's flip and the decoder's conditional
// flip, see `engine/src/ops/flip.rs`), and u is written at the same physical
// row. xi is the first d_inner columns of in_proj's output (row stride ld).

struct Params {
    len: u32,
    d_inner: u32,
    k: u32,
    ld: u32,
    l_rev: u32,
    rev: u32,
    _pad0: u32,
    _pad1: u32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> xz: array<f32>;
// [weight (d_inner*K) | bias (d_inner)].
@group(0) @binding(2) var<storage, read> wb: array<f32>;
@group(0) @binding(3) var<storage, read_write> u: array<f32>;

fn phys(t: u32) -> u32 {
    if (p.rev != 0u && t < p.l_rev) {
        return p.l_rev - 1u - t;
    }
    return t;
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    if (i >= p.len * p.d_inner) {
        return;
    }
    let c = i % p.d_inner;
    let t = i / p.d_inner;
    var acc = wb[p.d_inner * p.k + c];
    for (var j = 0u; j < p.k; j++) {
        // logical source time t - K + 1 + j, skipped when negative
        if (t + j + 1u >= p.k) {
            let src = t + j + 1u - p.k;
            acc += wb[c * p.k + j] * xz[phys(src) * p.ld + c];
        }
    }
    u[phys(t) * p.d_inner + c] = acc / (1.0 + exp(-acc));
}
