// 2-D convolution as an implicit GEMM, mirroring `engine/src/ops/conv2d.rs`.
//
// Activations are HWC (`[H, W, Cin]` in, `[Ho, Wo, Cout]` out). The GEMM is
//
//     out[m, co] = sum_kk A[m, kk] * Wt[co, kk]
//
// with m = oy*Wo + ox, kk = (ky*KW + kx)*Cin + ci, and A gathered on the fly
// from the input (zero padding). The weight is repacked on the host from
// PyTorch's `[Cout, Cin, kh, kw]` to `[Cout, kh, kw, Cin]` and stays in its
// stored dtype `wt` (unfolded: BatchNorm is applied in the epilogue, since
// folded F16 weights would no longer be F16-exact). Fused epilogue:
//
//     v = acc * scale[co] + bias[co]   (inference BatchNorm)
//     v += residual[m, co]             (HAS_RES)
//     v = max(v, 0)                    (RELU)
//
// Tiling is that of `gemm.wgsl` (`common/tile.wgsl`, appended by the host):
// (4*WG_Y) x (4*WG_X) outputs per workgroup, 4x4 per invocation, BK = 16. `conv_vec4` needs Cin % 16 == 0 (a K tile
// then lies in one input pixel: vec4 loads, no index arithmetic per
// element); `conv_scalar` takes any Cin.

struct Params {
    h: u32,
    w: u32,
    cin: u32,
    ho: u32,
    wo: u32,
    cout: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    m: u32,
    kdim: u32,
    // Split-K (see gemm.wgsl): K range per split, tiles per split, splits.
    k_chunk: u32,
    tiles: u32,
    splits: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    _pad3: u32,
}

// Invocations per workgroup along N and M (see common/tile.wgsl).
override WG_X: u32 = 16u;
override WG_Y: u32 = 16u;
// Bounds checks on M, N and K (spatial padding is always checked).
override CHECK_BOUNDS: bool = true;
override HAS_RES: bool = false;
override RELU: bool = true;
// Split-K partials instead of the output.
override SPLIT: bool = false;

const BK: u32 = 16u;
override BM: u32 = 4u * WG_Y;
override BN: u32 = 4u * WG_X;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<wt>;
@group(0) @binding(2) var<storage, read> w4: array<vec4<wt>>;
// scale[0..Cout] then bias[Cout..2*Cout].
@group(0) @binding(3) var<storage, read> sb: array<f32>;
@group(0) @binding(4) var<storage, read> res: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

// Input offset of A[m, kk] (ci of a group of four for the vec4 path), or
// 0xffffffff where it falls into the zero padding or out of range.
fn a_offset(m: u32, kk: u32, k_hi: u32) -> u32 {
    if (CHECK_BOUNDS && (m >= p.m || kk >= k_hi)) {
        return 0xffffffffu;
    }
    let oy = m / p.wo;
    let ox = m % p.wo;
    let pix = kk / p.cin;
    let ci = kk % p.cin;
    let ky = pix / p.kw;
    let kx = pix % p.kw;
    let iy = i32(oy * p.stride + ky) - i32(p.pad);
    let ix = i32(ox * p.stride + kx) - i32(p.pad);
    if (iy < 0 || ix < 0 || iy >= i32(p.h) || ix >= i32(p.w)) {
        return 0xffffffffu;
    }
    return (u32(iy) * p.w + u32(ix)) * p.cin + ci;
}

// out[row, col] = BN(acc) (+ residual) (ReLU).
fn finish(row: u32, col: u32, acc: f32) {
    let o = row * p.cout + col;
    var v = acc * sb[col] + sb[p.cout + col];
    if (HAS_RES) {
        v += res[o];
    }
    if (RELU) {
        v = max(v, 0.0);
    }
    out[o] = v;
}

// Most loads of a tile stay within one input pixel when Cin is a multiple
// of BK: the K loop then runs over (ky, kx, channel chunk) with no integer
// division at all, each invocation's tile rows decoded once up front.
const MAX_ITEMS: u32 = 4u;

@compute @workgroup_size(WG_X, WG_Y, 1)
fn conv_vec4(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let o = tile_origin(wid, nwg, p.m, p.cout, p.tiles, p.splits);
    let n0 = o.x;
    let m0 = o.y;
    if (m0 >= p.m) {
        return;
    }
    let nthreads = WG_X * WG_Y;
    let kq_per_row = BK / 4u;
    // The A rows this invocation loads: input origin (iy0, ix0) of each.
    var iy0: array<i32, MAX_ITEMS>;
    var ix0: array<i32, MAX_ITEMS>;
    var live: array<bool, MAX_ITEMS>;
    for (var j = 0u; j < MAX_ITEMS; j++) {
        let i = lid + j * nthreads;
        let m = m0 + i / kq_per_row;
        live[j] = i < BM * kq_per_row && m < p.m;
        let oy = m / p.wo;
        let ox = m % p.wo;
        iy0[j] = i32(oy * p.stride) - i32(p.pad);
        ix0[j] = i32(ox * p.stride) - i32(p.pad);
    }
    let k_lo = o.z * p.k_chunk;
    let k_hi = min(p.kdim, k_lo + p.k_chunk);
    var acc: array<vec4<f32>, 4>;
    var kbase = 0u;
    for (var ky = 0u; ky < p.kw; ky++) {
        for (var kx = 0u; kx < p.kw; kx++) {
            for (var ci0 = 0u; ci0 < p.cin; ci0 += BK) {
                if (kbase < k_lo || kbase >= k_hi) {
                    kbase += BK;
                    continue;
                }
                for (var j = 0u; j < MAX_ITEMS; j++) {
                    let i = lid + j * nthreads;
                    if (i >= BM * kq_per_row) {
                        break;
                    }
                    let r = i / kq_per_row;
                    let kq = i % kq_per_row;
                    let iy = iy0[j] + i32(ky);
                    let ix = ix0[j] + i32(kx);
                    var v = vec4<f32>(0.0);
                    if (live[j] && iy >= 0 && ix >= 0 && iy < i32(p.h) && ix < i32(p.w)) {
                        v = x4[((u32(iy) * p.w + u32(ix)) * p.cin + ci0) / 4u + kq];
                    }
                    store_a4(r, kq * 4u, v);
                }
                load_b_vec4(n0, p.cout, p.kdim, kbase, k_hi, lid);
                workgroupBarrier();
                accumulate(lid3.x, lid3.y, &acc);
                workgroupBarrier();
                kbase += BK;
            }
        }
    }
    epilogue(m0, n0, o.z, lid3.x, lid3.y, acc, p.m, p.cout);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn conv_scalar(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let o = tile_origin(wid, nwg, p.m, p.cout, p.tiles, p.splits);
    let n0 = o.x;
    let m0 = o.y;
    if (m0 >= p.m) {
        return;
    }
    let nthreads = WG_X * WG_Y;
    let k_lo = o.z * p.k_chunk;
    let k_hi = min(p.kdim, k_lo + p.k_chunk);
    var acc: array<vec4<f32>, 4>;
    for (var k0 = k_lo; k0 < k_hi; k0 += BK) {
        for (var i = lid; i < BM * BK; i += nthreads) {
            let r = i / BK;
            let kk = i % BK;
            let off = a_offset(m0 + r, k0 + kk, k_hi);
            var v = 0.0;
            if (off != 0xffffffffu) {
                v = x[off];
            }
            store_a(r, kk, v);
        }
        load_b_scalar(n0, p.cout, p.kdim, k0, k_hi, lid);
        workgroupBarrier();
        accumulate(lid3.x, lid3.y, &acc);
        workgroupBarrier();
    }
    epilogue(m0, n0, o.z, lid3.x, lid3.y, acc, p.m, p.cout);
}

// Sum the split-K partials (bound in x's slot) and apply the epilogue.
@compute @workgroup_size(256, 1, 1)
fn splitk_reduce(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = tile_index(wid, nwg) * 256u + lid;
    let mn = p.m * p.cout;
    if (i >= mn) {
        return;
    }
    var v = 0.0;
    for (var sp = 0u; sp < p.splits; sp++) {
        v += x[sp * mn + i];
    }
    finish(i / p.cout, i % p.cout, v);
}
