// The GEMM tile machinery shared by gemm.wgsl and conv2d.wgsl.
//
// A workgroup of WG_X x WG_Y invocations computes a BM x BN output tile
// (BM = 4*WG_Y rows, BN = 4*WG_X columns), each invocation a 4x4 block held
// in registers, over K in BK-deep steps staged K-major in workgroup memory:
// as_[k*(BM/4) + i] holds rows 4i..4i+3 of column k of the A tile, bs_ the
// same for the B (weight) tile.
//
// The including kernel declares the tiling constants (declared there, in
// this order, since naga 30 mis-compacts overrides derived from others
// declared in a later part of the module):
//     override WG_X, WG_Y: u32; override CHECK_BOUNDS, SPLIT: bool;
//     const BK: u32 = 16u; override BM = 4u * WG_Y; override BN = 4u * WG_X;
// (CHECK_BOUNDS false: no bounds checks on M, N and K, only when M, N are
// multiples of the tile and K of BK; SPLIT: write raw partial sums to
// out[split][m][n] for the kernel's `splitk_reduce`), and:
// - `w` / `w4`: the weights as rows of K values (`array<wt>` and
//   `array<vec4<wt>>` at the same binding), one row per output column;
// - `out`: the output, `array<f32>`;
// - `fn finish(row: u32, col: u32, v: f32)`: the fused epilogue of one
//   output element.
// Workgroups are numbered linearly (x fastest, then y) so the host can fold
// more than 65535 tiles onto a 2-D grid; split-K grids hold `splits` copies
// of the `tiles` output tiles.

var<workgroup> as_: array<vec4<f32>, BK * BM / 4u>;
var<workgroup> bs_: array<vec4<f32>, BK * BN / 4u>;

fn tile_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

fn store_a(row: u32, kk: u32, v: f32) {
    as_[kk * (BM / 4u) + row / 4u][row % 4u] = v;
}

fn store_b(col: u32, kk: u32, v: f32) {
    bs_[kk * (BN / 4u) + col / 4u][col % 4u] = v;
}

fn store_a4(row: u32, kk: u32, v: vec4<f32>) {
    store_a(row, kk, v.x);
    store_a(row, kk + 1u, v.y);
    store_a(row, kk + 2u, v.z);
    store_a(row, kk + 3u, v.w);
}

fn store_b4(col: u32, kk: u32, v: vec4<f32>) {
    store_b(col, kk, v.x);
    store_b(col, kk + 1u, v.y);
    store_b(col, kk + 2u, v.z);
    store_b(col, kk + 3u, v.w);
}

// The B tile of K range k0..k0+BK (clipped to k_hi): columns n0.. of `n`,
// each a weight row of `k_len` values; vec4 loads (k_len, k0 multiples of 4).
fn load_b_vec4(n0: u32, n: u32, k_len: u32, k0: u32, k_hi: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    let kq_per_row = BK / 4u;
    for (var i = lid; i < BN * kq_per_row; i += nthreads) {
        let r = i / kq_per_row;
        let kq = i % kq_per_row;
        let col = n0 + r;
        let kk = k0 + kq * 4u;
        var v = vec4<f32>(0.0);
        if (!CHECK_BOUNDS || (col < n && kk < k_hi)) {
            v = vec4<f32>(w4[(col * k_len + kk) / 4u]);
        }
        store_b4(r, kq * 4u, v);
    }
}

// As `load_b_vec4` with scalar loads (any k_len).
fn load_b_scalar(n0: u32, n: u32, k_len: u32, k0: u32, k_hi: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    for (var i = lid; i < BN * BK; i += nthreads) {
        let r = i / BK;
        let kk = i % BK;
        let col = n0 + r;
        var v = 0.0;
        if (!CHECK_BOUNDS || (col < n && k0 + kk < k_hi)) {
            v = f32(w[col * k_len + k0 + kk]);
        }
        store_b(r, kk, v);
    }
}

// acc += the staged A tile rows of this invocation x its B tile columns.
fn accumulate(tx: u32, ty: u32, acc: ptr<function, array<vec4<f32>, 4>>) {
    for (var kk = 0u; kk < BK; kk++) {
        let av = as_[kk * (BM / 4u) + ty];
        let bv = bs_[kk * (BN / 4u) + tx];
        (*acc)[0] += av.x * bv;
        (*acc)[1] += av.y * bv;
        (*acc)[2] += av.z * bv;
        (*acc)[3] += av.w * bv;
    }
}

// (n0, m0, split) of this workgroup for an m x n output split `splits` ways
// into `tiles` tiles each; m0 >= m for the folded grid's surplus.
fn tile_origin(wid: vec3<u32>, nwg: vec3<u32>, m: u32, n: u32, tiles: u32, splits: u32) -> vec3<u32> {
    let linear = tile_index(wid, nwg);
    let split = linear / tiles;
    let t = linear % tiles;
    let tiles_n = (n + BN - 1u) / BN;
    var m0 = (t / tiles_n) * BM;
    if (split >= splits) {
        m0 = m;
    }
    return vec3<u32>((t % tiles_n) * BN, m0, split);
}

// Write this invocation's 4x4 block of the m x n output: raw partials of
// `split` under SPLIT, otherwise through the kernel's `finish`.
fn epilogue(m0: u32, n0: u32, split: u32, tx: u32, ty: u32, acc: array<vec4<f32>, 4>, m: u32, n: u32) {
    for (var i = 0u; i < 4u; i++) {
        let row = m0 + ty * 4u + i;
        if (CHECK_BOUNDS && row >= m) {
            break;
        }
        for (var j = 0u; j < 4u; j++) {
            let col = n0 + tx * 4u + j;
            if (CHECK_BOUNDS && col >= n) {
                break;
            }
            if (SPLIT) {
                out[(split * m + row) * n + col] = acc[i][j];
            } else {
                finish(row, col, acc[i][j]);
            }
        }
    }
}
