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
// - `splitk_reduce`: sums the split-K partials (bound in A's slot), adds the
//   bias (and C's previous contents) and writes C.
//
// Workgroups are numbered linearly (x fastest, then y) so the host can fold
// more than 65535 tiles onto a 2-D grid.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    lda: u32,
    ldc: u32,
    a_off: u32,
    c_off: u32,
    // Split-K: each split covers k_chunk of K (a multiple of BK) ...
    k_chunk: u32,
    // ... and the grid holds `splits` copies of the `tiles` output tiles.
    tiles: u32,
    splits: u32,
    _pad0: u32,
    _pad1: u32,
}

// Invocations per workgroup along N and M; each computes a 4x4 block, so a
// tile is (4*WG_X) columns by (4*WG_Y) rows.
override WG_X: u32 = 16u;
override WG_Y: u32 = 16u;
// No bounds checks at all: only when M, N are multiples of the tile and K of BK.
override CHECK_BOUNDS: bool = true;
override HAS_BIAS: bool = true;
// Add the previous contents of C (in-place residual `x += f(x)`).
override ACCUMULATE: bool = false;
// Split-K: write raw partial sums to c[split][m][n] (dense) for
// `splitk_reduce` to add up and finish; used when the output has too few
// tiles to occupy the device.
override SPLIT: bool = false;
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
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

// K-major tiles: as_[k*(BM/4) + i] holds rows 4i..4i+3 of column k.
var<workgroup> as_: array<vec4<f32>, BK * BM / 4u>;
var<workgroup> bs_: array<vec4<f32>, BK * BN / 4u>;
var<workgroup> red: array<f32, MV_WG>;

fn tile_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

fn store_a(row: u32, kk: u32, v: f32) {
    as_[kk * (BM / 4u) + row / 4u][row % 4u] = v;
}

fn store_b(col: u32, kk: u32, v: f32) {
    bs_[kk * (BN / 4u) + col / 4u][col % 4u] = v;
}

fn load_tiles_vec4(m0: u32, n0: u32, k0: u32, k_hi: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    let kq_per_row = BK / 4u;
    for (var i = lid; i < BM * kq_per_row; i += nthreads) {
        let r = i / kq_per_row;
        let kq = i % kq_per_row;
        let row = m0 + r;
        let kk = k0 + kq * 4u;
        var v = vec4<f32>(0.0);
        if (!CHECK_BOUNDS || (row < p.m && kk < k_hi)) {
            v = a4[(p.a_off + row * p.lda + kk) / 4u];
        }
        store_a(r, kq * 4u, v.x);
        store_a(r, kq * 4u + 1u, v.y);
        store_a(r, kq * 4u + 2u, v.z);
        store_a(r, kq * 4u + 3u, v.w);
    }
    for (var i = lid; i < BN * kq_per_row; i += nthreads) {
        let r = i / kq_per_row;
        let kq = i % kq_per_row;
        let col = n0 + r;
        let kk = k0 + kq * 4u;
        var v = vec4<f32>(0.0);
        if (!CHECK_BOUNDS || (col < p.n && kk < k_hi)) {
            v = vec4<f32>(w4[(col * p.k + kk) / 4u]);
        }
        store_b(r, kq * 4u, v.x);
        store_b(r, kq * 4u + 1u, v.y);
        store_b(r, kq * 4u + 2u, v.z);
        store_b(r, kq * 4u + 3u, v.w);
    }
}

fn load_tiles_scalar(m0: u32, n0: u32, k0: u32, k_hi: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    for (var i = lid; i < BM * BK; i += nthreads) {
        let r = i / BK;
        let kk = i % BK;
        let row = m0 + r;
        var v = 0.0;
        if (!CHECK_BOUNDS || (row < p.m && k0 + kk < k_hi)) {
            v = a[p.a_off + row * p.lda + k0 + kk];
        }
        store_a(r, kk, v);
    }
    for (var i = lid; i < BN * BK; i += nthreads) {
        let r = i / BK;
        let kk = i % BK;
        let col = n0 + r;
        var v = 0.0;
        if (!CHECK_BOUNDS || (col < p.n && k0 + kk < k_hi)) {
            v = f32(w[col * p.k + k0 + kk]);
        }
        store_b(r, kk, v);
    }
}

fn epilogue(m0: u32, n0: u32, split: u32, tx: u32, ty: u32, acc: array<vec4<f32>, 4>) {
    for (var i = 0u; i < 4u; i++) {
        let row = m0 + ty * 4u + i;
        if (CHECK_BOUNDS && row >= p.m) {
            break;
        }
        for (var j = 0u; j < 4u; j++) {
            let col = n0 + tx * 4u + j;
            if (CHECK_BOUNDS && col >= p.n) {
                break;
            }
            if (SPLIT) {
                c[(split * p.m + row) * p.n + col] = acc[i][j];
                continue;
            }
            var v = acc[i][j];
            if (HAS_BIAS) {
                v += bias[col];
            }
            let o = p.c_off + row * p.ldc + col;
            if (ACCUMULATE) {
                v += c[o];
            }
            c[o] = v;
        }
    }
}

// (n0, m0, split) of this workgroup; m0 >= M for the folded grid's surplus.
fn tile_origin(wid: vec3<u32>, nwg: vec3<u32>) -> vec3<u32> {
    let linear = tile_index(wid, nwg);
    let split = linear / p.tiles;
    let t = linear % p.tiles;
    let tiles_n = (p.n + BN - 1u) / BN;
    var m0 = (t / tiles_n) * BM;
    if (split >= p.splits) {
        m0 = p.m;
    }
    return vec3<u32>((t % tiles_n) * BN, m0, split);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn gemm_vec4(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let o = tile_origin(wid, nwg);
    let n0 = o.x;
    let m0 = o.y;
    if (m0 >= p.m) {
        return; // a whole padding workgroup of the folded grid (uniform)
    }
    let k_lo = o.z * p.k_chunk;
    let k_hi = min(p.k, k_lo + p.k_chunk);
    var acc: array<vec4<f32>, 4>;
    for (var k0 = k_lo; k0 < k_hi; k0 += BK) {
        load_tiles_vec4(m0, n0, k0, k_hi, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let av = as_[kk * (BM / 4u) + lid3.y];
            let bv = bs_[kk * (BN / 4u) + lid3.x];
            acc[0] += av.x * bv;
            acc[1] += av.y * bv;
            acc[2] += av.z * bv;
            acc[3] += av.w * bv;
        }
        workgroupBarrier();
    }
    epilogue(m0, n0, o.z, lid3.x, lid3.y, acc);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn gemm_scalar(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let o = tile_origin(wid, nwg);
    let n0 = o.x;
    let m0 = o.y;
    if (m0 >= p.m) {
        return;
    }
    let k_lo = o.z * p.k_chunk;
    let k_hi = min(p.k, k_lo + p.k_chunk);
    var acc: array<vec4<f32>, 4>;
    for (var k0 = k_lo; k0 < k_hi; k0 += BK) {
        load_tiles_scalar(m0, n0, k0, k_hi, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let av = as_[kk * (BM / 4u) + lid3.y];
            let bv = bs_[kk * (BN / 4u) + lid3.x];
            acc[0] += av.x * bv;
            acc[1] += av.y * bv;
            acc[2] += av.z * bv;
            acc[3] += av.w * bv;
        }
        workgroupBarrier();
    }
    epilogue(m0, n0, o.z, lid3.x, lid3.y, acc);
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
        var v = red[lid];
        if (HAS_BIAS) {
            v += bias[col];
        }
        let o = p.c_off + col;
        if (ACCUMULATE) {
            v += c[o];
        }
        c[o] = v;
    }
}

@compute @workgroup_size(MV_WG, 1, 1)
fn splitk_reduce(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = tile_index(wid, nwg) * MV_WG + lid;
    let mn = p.m * p.n;
    if (i >= mn) {
        return;
    }
    var v = 0.0;
    for (var sp = 0u; sp < p.splits; sp++) {
        v += a[sp * mn + i];
    }
    let row = i / p.n;
    let col = i % p.n;
    if (HAS_BIAS) {
        v += bias[col];
    }
    let o = p.c_off + row * p.ldc + col;
    if (ACCUMULATE) {
        v += c[o];
    }
    c[o] = v;
}
