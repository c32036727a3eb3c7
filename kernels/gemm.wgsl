// GEMM / linear with bias, mirroring `engine/src/ops/gemm.rs` and `linear.rs`:
//
//     C[c_off + m*ldc + n] (+)= sum_k A[a_off + m*lda + k] * W[n*K + k] + bias[n]
//
// A is row-major activations (f32), W is a PyTorch linear weight `[N, K]`
// stored as `wt` (f32, or f16 where the adapter has SHADER_F16; the host
// prepends `alias wt = f32;` or `enable f16; alias wt = f16;`). Arithmetic is
// f32 throughout.
//
// Entry points:
// - `gemm_vec4`: tiled, register-blocked (4x4 outputs per invocation), vec4
//   loads of A and W along K. Needs K, lda and a_off to be multiples of 4.
// - `gemm_scalar`: the same tiling with scalar loads (any K / lda).
// - `matvec`: one row of A (M == 1): a group of MV_T invocations per output
//   reduces a coalesced dot product in workgroup memory.
//
// The tiling (`common/tile.wgsl`, appended by the host) is shared with
// conv2d.wgsl; with SK > 1 a workgroup splits K over SK groups of
// invocations and reduces them itself (one launch, no partials buffer).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    lda: u32,
    ldc: u32,
    a_off: u32,
    c_off: u32,
    _pad0: u32,
}

// Invocations per workgroup along N and M (see common/tile.wgsl).
override WG_X: u32 = 16u;
override WG_Y: u32 = 16u;
// k-groups splitting K inside the workgroup (split-K).
override SK: u32 = 1u;
override CHECK_BOUNDS: bool = true;
override HAS_BIAS: bool = true;
// Add the previous contents of C (in-place residual `x += f(x)`).
override ACCUMULATE: bool = false;
// Invocations cooperating on one output in `matvec`.
override MV_T: u32 = 32u;
override MV_WG: u32 = 256u;

const BK: u32 = 16u;
override BM: u32 = 4u * WG_Y;
override BN: u32 = 4u * WG_X;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<wt>;
@group(0) @binding(2) var<storage, read> w4: array<vec4<wt>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// C.
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

var<workgroup> red: array<f32, MV_WG>;

// C[row, col] = v (+ bias) (+ C's previous contents).
fn finish(row: u32, col: u32, acc: f32) {
    var v = acc;
    if (HAS_BIAS) {
        v += bias[col];
    }
    let o = p.c_off + row * p.ldc + col;
    if (ACCUMULATE) {
        v += out[o];
    }
    out[o] = v;
}

fn load_a_vec4(g: u32, m0: u32, k0: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    let kq_per_row = BK / 4u;
    for (var i = lid; i < BM * kq_per_row; i += nthreads) {
        let r = i / kq_per_row;
        let kq = i % kq_per_row;
        let row = m0 + r;
        let kk = k0 + kq * 4u;
        var v = vec4<f32>(0.0);
        if (!CHECK_BOUNDS || (row < p.m && kk < p.k)) {
            v = a4[(p.a_off + row * p.lda + kk) / 4u];
        }
        store_a4(g, r, kq * 4u, v);
    }
}

fn load_a_scalar(g: u32, m0: u32, k0: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    for (var i = lid; i < BM * BK; i += nthreads) {
        let r = i / BK;
        let kk = i % BK;
        let row = m0 + r;
        var v = 0.0;
        if (!CHECK_BOUNDS || (row < p.m && k0 + kk < p.k)) {
            v = a[p.a_off + row * p.lda + k0 + kk];
        }
        store_a(g, r, kk, v);
    }
}

@compute @workgroup_size(WG_X, WG_Y, SK)
fn gemm_vec4(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let o = tile_origin(wid, nwg, p.n);
    if (o.y >= p.m) {
        return; // a whole padding workgroup of the folded grid (uniform)
    }
    let g = lid3.z;
    let lid = lid3.x + lid3.y * WG_X;
    var acc: array<vec4<f32>, 4>;
    let rounds = k_rounds(p.k);
    for (var r = 0u; r < rounds; r++) {
        let k0 = (r * SK + g) * BK;
        let live = k0 < p.k;
        if (live) {
            load_a_vec4(g, o.y, k0, lid);
            load_b_vec4(g, o.x, p.n, p.k, k0, lid);
        }
        workgroupBarrier();
        if (live) {
            accumulate(g, lid3.x, lid3.y, &acc);
        }
        workgroupBarrier();
    }
    reduce_k_groups(g, lid3.x, lid3.y, &acc);
    epilogue(g, o.y, o.x, lid3.x, lid3.y, acc, p.m, p.n);
}

@compute @workgroup_size(WG_X, WG_Y, SK)
fn gemm_scalar(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let o = tile_origin(wid, nwg, p.n);
    if (o.y >= p.m) {
        return; // a whole padding workgroup of the folded grid (uniform)
    }
    let g = lid3.z;
    let lid = lid3.x + lid3.y * WG_X;
    var acc: array<vec4<f32>, 4>;
    let rounds = k_rounds(p.k);
    for (var r = 0u; r < rounds; r++) {
        let k0 = (r * SK + g) * BK;
        let live = k0 < p.k;
        if (live) {
            load_a_scalar(g, o.y, k0, lid);
            load_b_scalar(g, o.x, p.n, p.k, k0, lid);
        }
        workgroupBarrier();
        if (live) {
            accumulate(g, lid3.x, lid3.y, &acc);
        }
        workgroupBarrier();
    }
    reduce_k_groups(g, lid3.x, lid3.y, &acc);
    epilogue(g, o.y, o.x, lid3.x, lid3.y, acc, p.m, p.n);
}

@compute @workgroup_size(MV_WG, 1, 1)
fn matvec(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let per_wg = MV_WG / MV_T;
    let col = tile_index(wid, nwg) * per_wg + lid / MV_T;
    let lane = lid % MV_T;
    var s = 0.0;
    if (col < p.n) {
        for (var kk = lane; kk < p.k; kk += MV_T) {
            s += a[p.a_off + kk] * f32(w[col * p.k + kk]);
        }
    }
    red[lid] = s;
    workgroupBarrier();
    for (var stride = MV_T / 2u; stride > 0u; stride /= 2u) {
        if (lane < stride) {
            red[lid] += red[lid + stride];
        }
        workgroupBarrier();
    }
    if (lane == 0u && col < p.n) {
        finish(0u, col, red[lid]);
    }
}
