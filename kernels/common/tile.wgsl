// The GEMM tile machinery shared by gemm.wgsl and conv2d.wgsl.
//
// A workgroup of WG_X x WG_Y x SK invocations computes one BM x BN output
// tile (BM = 4*WG_Y rows, BN = 4*WG_X columns). Each of its SK k-groups
// (local_invocation_id.z) holds a 4x4 block per invocation in registers and
// covers every SK-th BK-deep tile of K (k-group g takes K tiles g, g+SK,
// ...), staged K-major in its own slice of workgroup memory: A rows
// 4i..4i+3 of column k at a_base(g) + k*(BM/4) + i, the B (weight) tile
// likewise at b_base(g). This is split-K inside one workgroup: after the K
// loop the k-groups 1.. leave their partial sums in the (then free) staging
// memory, and k-group 0 adds them in order and runs the fused epilogue.
// Every ordering it needs is a workgroupBarrier, so there is no second
// launch and no cross-workgroup synchronisation (which WGSL's memory model
// does not order).
//
// The including kernel declares the tiling constants (declared there, in
// this order, since naga 30 mis-compacts overrides derived from others
// declared in a later part of the module):
//     override WG_X, WG_Y, SK: u32; override CHECK_BOUNDS: bool;
//     const BK: u32 = 16u; override BM = 4u * WG_Y; override BN = 4u * WG_X;
// (CHECK_BOUNDS false: no bounds checks on M, N and K, only when M, N are
// multiples of the tile and K of BK; the host keeps
// (SK-1)*BM*BN <= SK*BK*(BM+BN), so the partials fit the staging memory),
// and:
// - `w` / `w4`: the weights as rows of K values (`array<wt>` and
//   `array<vec4<wt>>` at the same binding), one row per output column;
// - `fn finish(row: u32, col: u32, v: f32)`: the fused epilogue of one
//   output element.
// Workgroups are numbered linearly (x fastest, then y) so the host can fold
// more than 65535 tiles onto a 2-D grid.

var<workgroup> tile_mem: array<vec4<f32>, SK * BK * (BM + BN) / 4u>;

fn tile_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// First vec4 of k-group g's A and B staging.
fn a_base(g: u32) -> u32 {
    return g * (BK * BM / 4u);
}

fn b_base(g: u32) -> u32 {
    return SK * (BK * BM / 4u) + g * (BK * BN / 4u);
}

fn store_a(g: u32, row: u32, kk: u32, v: f32) {
    tile_mem[a_base(g) + kk * (BM / 4u) + row / 4u][row % 4u] = v;
}

fn store_b(g: u32, col: u32, kk: u32, v: f32) {
    tile_mem[b_base(g) + kk * (BN / 4u) + col / 4u][col % 4u] = v;
}

fn store_a4(g: u32, row: u32, kk: u32, v: vec4<f32>) {
    store_a(g, row, kk, v.x);
    store_a(g, row, kk + 1u, v.y);
    store_a(g, row, kk + 2u, v.z);
    store_a(g, row, kk + 3u, v.w);
}

fn store_b4(g: u32, col: u32, kk: u32, v: vec4<f32>) {
    store_b(g, col, kk, v.x);
    store_b(g, col, kk + 1u, v.y);
    store_b(g, col, kk + 2u, v.z);
    store_b(g, col, kk + 3u, v.w);
}

// K-tile rounds of the K loop: every k-group runs this many (uniform), and
// round r of k-group g covers K from (r*SK + g)*BK, skipped where that is
// past `k_len`.
fn k_rounds(k_len: u32) -> u32 {
    return (k_len + BK * SK - 1u) / (BK * SK);
}

// k-group g's B tile of K range k0..k0+BK (clipped to k_len): columns n0..
// of `n`, each a weight row of `k_len` values, loaded by the k-group's
// invocations (lid: index within the k-group); vec4 loads (k_len, k0
// multiples of 4).
fn load_b_vec4(g: u32, n0: u32, n: u32, k_len: u32, k0: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    let kq_per_row = BK / 4u;
    for (var i = lid; i < BN * kq_per_row; i += nthreads) {
        let r = i / kq_per_row;
        let kq = i % kq_per_row;
        let col = n0 + r;
        let kk = k0 + kq * 4u;
        var v = vec4<f32>(0.0);
        if (!CHECK_BOUNDS || (col < n && kk < k_len)) {
            v = vec4<f32>(w4[(col * k_len + kk) / 4u]);
        }
        store_b4(g, r, kq * 4u, v);
    }
}

// As `load_b_vec4` with scalar loads (any k_len).
fn load_b_scalar(g: u32, n0: u32, n: u32, k_len: u32, k0: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    for (var i = lid; i < BN * BK; i += nthreads) {
        let r = i / BK;
        let kk = i % BK;
        let col = n0 + r;
        var v = 0.0;
        if (!CHECK_BOUNDS || (col < n && k0 + kk < k_len)) {
            v = f32(w[col * k_len + k0 + kk]);
        }
        store_b(g, r, kk, v);
    }
}

// acc += k-group g's staged A tile rows of this invocation x its B tile
// columns.
fn accumulate(g: u32, tx: u32, ty: u32, acc: ptr<function, array<vec4<f32>, 4>>) {
    for (var kk = 0u; kk < BK; kk++) {
        let av = tile_mem[a_base(g) + kk * (BM / 4u) + ty];
        let bv = tile_mem[b_base(g) + kk * (BN / 4u) + tx];
        (*acc)[0] += av.x * bv;
        (*acc)[1] += av.y * bv;
        (*acc)[2] += av.z * bv;
        (*acc)[3] += av.w * bv;
    }
}

// (n0, m0) of this workgroup's tile of an m x n output; m0 >= m for the
// folded grid's surplus.
fn tile_origin(wid: vec3<u32>, nwg: vec3<u32>, n: u32) -> vec2<u32> {
    let t = tile_index(wid, nwg);
    let tiles_n = (n + BN - 1u) / BN;
    return vec2<u32>((t % tiles_n) * BN, (t / tiles_n) * BM);
}

// The split-K reduction: k-groups 1.. store their partial sums, k-group 0
// adds them (in k-group order) to its own. Called by every invocation of
// the workgroup after the K loop's last barrier (uniform control flow).
fn reduce_k_groups(g: u32, tx: u32, ty: u32, acc: ptr<function, array<vec4<f32>, 4>>) {
    if (SK == 1u) {
        return;
    }
    let per_group = BM * BN / 4u;
    if (g > 0u) {
        for (var i = 0u; i < 4u; i++) {
            tile_mem[(g - 1u) * per_group + (ty * 4u + i) * (BN / 4u) + tx] = (*acc)[i];
        }
    }
    workgroupBarrier();
    if (g == 0u) {
        for (var h = 1u; h < SK; h++) {
            for (var i = 0u; i < 4u; i++) {
                (*acc)[i] += tile_mem[(h - 1u) * per_group + (ty * 4u + i) * (BN / 4u) + tx];
            }
        }
    }
}

// k-group 0 writes this invocation's 4x4 block of the m x n output through
// the kernel's `finish`.
fn epilogue(g: u32, m0: u32, n0: u32, tx: u32, ty: u32, acc: array<vec4<f32>, 4>, m: u32, n: u32) {
    if (g != 0u) {
        return;
    }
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
            finish(row, col, acc[i][j]);
        }
    }
}
