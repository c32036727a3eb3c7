// The GEMM tile machinery shared by gemm.wgsl and conv2d.wgsl.
//
// A workgroup of WG_X x WG_Y x SK invocations computes one BM x BN output
// tile (BM = 8*WG_Y rows, BN = 4*WG_X columns). Each of its SK k-groups
// (local_invocation_id.z) holds an 8x4 block per invocation in registers
// (rows 8*ty.., columns 4*tx..) and covers every SK-th BK-deep tile of K
// (k-group g takes K tiles g, g+SK, ...), staged K-major in its own slice
// of workgroup memory: A rows of column k at a_base(g) + k*(SA/4), the B
// (weight) tile likewise at b_base(g), four rows (columns) to a vec4.
//
// The K-major rows are padded by 4 floats (SA = BM + 4, SB = BN + 4, both
// 4 mod 8), and the vec4 loaders give the 32 invocations of a warp 16 rows
// x 2 K quads (`vec_item`): the transposing scalar stores of a warp then
// hit 32 distinct banks (the quads' offsets differ by 4*SA = 16 mod 32
// banks, the rows by 1), where the unpadded layout put four stores in
// each bank. The reads in `accumulate` are a broadcast (A) and
// consecutive vec4s (B), also conflict-free.
//
// Split-K inside one workgroup (SK > 1, the portable plan): after the K
// loop the k-groups 1.. leave their partial sums in the (then free)
// staging memory, and k-group 0 adds them in order and runs the fused
// epilogue. Every ordering it needs is a workgroupBarrier.
//
// Split-K across workgroups (SPLITS > 1, the discrete plan), still one
// dispatch: the SPLITS workgroups of an output tile (workgroup
// split * tiles + tile) each run a contiguous share of the K rounds
// (`split_range`), store their sums in the `splitk` scratch buffer and
// count themselves in at the tile's counter (`split_arrive`); the last to
// arrive adds every split's partials in split order (so the result does
// not depend on which arrives last), runs the epilogue and sets the
// counter back to 0 for the next step: no second launch, no per-step
// reset or allocation. No workgroup ever waits for another.
//
// Memory model: WGSL itself orders storage memory only within a workgroup
// (storageBarrier) and has only relaxed atomics, so this relies on what
// naga emits for SPIR-V (and HLSL/MSL alike): storageBarrier is a control
// barrier with Device memory scope and AcquireRelease|UniformMemory
// semantics, so the barrier before the counter's atomicAdd releases this
// workgroup's partials at device scope and the barrier after it acquires
// the others'. The partials themselves are atomicStore/atomicLoad of the
// f32 bits, so no incoherent per-unit cache can hold a stale copy. The
// host uses this only in the discrete plan; the portable plan keeps to
// what WGSL guarantees.
//
// The including kernel declares the tiling constants (declared there, in
// this order, since naga 30 mis-compacts overrides derived from others
// declared in a later part of the module):
//     override WG_X, WG_Y, SK: u32; override CHECK_BOUNDS: bool;
//     override BK: u32; override BM = 8u * WG_Y; override BN = 4u * WG_X;
//     override TILE_MEM: u32 (vec4s of workgroup memory);
//     override SPLITS: u32 (workgroups per tile's K, 1: none);
//     override PREFETCH: bool (register prefetch of the next K tile, see
//     `fetch_b4`; its vec4 entry points only);
// The host keeps BM and BN multiples of 16, BK a multiple of 4 (at most
// 64, and 8*BK/BN A-load items per invocation at most 8), and TILE_MEM at least the staging (SK*BK*(SA + SB) floats), the
// partials ((SK-1)*BM*BN floats) and, for a fused norm, the row
// statistics; CHECK_BOUNDS false (no bounds checks on M, N and K) only
// when M, N are multiples of the tile and K of BK. It also declares:
// - `w` / `w4`: the weights as rows of K values (`array<wt>` and
//   `array<vec4<wt>>` at the same binding), one row per output column;
// - `fn finish(row: u32, col: u32, v: f32)`: the fused epilogue of one
//   output element;
// - `splitk`: `array<atomic<u32>>`, read_write, the cross-workgroup
//   split's scratch (a placeholder where SPLITS is 1): the per-tile
//   counters at words 0.. (zero when created), then from
//   split_base(tiles) block b of split s of tile t at
//   ((t * SPLITS + s) * blocks + b) * BM * BN, row-major BM x BN.
// Workgroups are numbered linearly (x fastest, then y) so the host can fold
// more than 65535 tiles onto a 2-D grid.

// Outputs per invocation: rows, columns.
const TM: u32 = 8u;
const TN: u32 = 4u;
// Padding of a K-major staging row, in floats.
const PAD: u32 = 4u;

var<workgroup> tile_mem: array<vec4<f32>, TILE_MEM>;
// Whether this workgroup arrived last at its tile (split_arrive).
var<workgroup> split_flag: u32;

// The accumulator of one invocation is an `array<vec4<f32>, 8u>`, row i
// of its block in acc[i] (spelt out everywhere: naga 30's compaction
// mixes up a named alias with the same unnamed array type).

fn tile_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// vec4s per staged K column of A and of B.
fn sa4() -> u32 {
    return (BM + PAD) / 4u;
}

fn sb4() -> u32 {
    return (BN + PAD) / 4u;
}

// First vec4 of k-group g's A and B staging.
fn a_base(g: u32) -> u32 {
    return g * BK * sa4();
}

fn b_base(g: u32) -> u32 {
    return SK * BK * sa4() + g * BK * sb4();
}

fn store_a(g: u32, row: u32, kk: u32, v: f32) {
    tile_mem[a_base(g) + kk * sa4() + row / 4u][row % 4u] = v;
}

fn store_b(g: u32, col: u32, kk: u32, v: f32) {
    tile_mem[b_base(g) + kk * sb4() + col / 4u][col % 4u] = v;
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

// (row, K quad) of vec4 load item i of a tile (i < rows*BK/4, rows a
// multiple of 16): 32 consecutive items take 16 rows x 2 quads, so a
// warp's global loads read 32 contiguous bytes per row and its staging
// stores are conflict-free (see the header).
fn vec_item(i: u32) -> vec2<u32> {
    let per_block = 16u * (BK / 4u);
    let w = i % per_block;
    return vec2<u32>((i / per_block) * 16u + w % 16u, w / 16u);
}

// (row, k) of scalar load item i of a tile with `rows` rows: rows fastest,
// so consecutive invocations store consecutive words.
fn scalar_item(i: u32, rows: u32) -> vec2<u32> {
    return vec2<u32>(i % rows, i / rows);
}

// K-tile rounds of the K loop: every k-group runs this many (uniform), and
// round r of k-group g covers K from (r*SK + g)*BK, skipped where that is
// past `k_len`.
fn k_rounds(k_len: u32) -> u32 {
    return (k_len + BK * SK - 1u) / (BK * SK);
}

// Register prefetch (PREFETCH, the discrete plan's vec4 kernels): round
// r+1's global loads are issued into these registers right after round
// r's staging barrier, before round r's `accumulate`, and stored to
// workgroup memory (`stash_a4`, `stash_b4`) at the top of round r+1, so
// a round waits for its loads only as long as they outlast the previous
// round's arithmetic; the staging itself stays single-buffered (same
// TILE_MEM, same two barriers per round). The host turns it on only
// where a tile's load items per invocation fit: at most PF_A vec4s of A
// (8*BK/BN) and PF_B of B (8*BK/BM).
const PF_A: u32 = 8u;
const PF_B: u32 = 16u;
var<private> pf_a: array<vec4<f32>, PF_A>;
var<private> pf_b: array<vec4<f32>, PF_B>;

// Load item j of this invocation (lid: index within the k-group; past
// the tile's items where it has fewer).
fn pf_item(j: u32, lid: u32) -> u32 {
    return lid + j * WG_X * WG_Y;
}

// k-group g's staged A tile from pf_a (the items of `load_a_vec4`'s order).
fn stash_a4(g: u32, lid: u32) {
    for (var j = 0u; j < PF_A; j++) {
        let i = pf_item(j, lid);
        if (i >= BM * (BK / 4u)) {
            break;
        }
        let it = vec_item(i);
        store_a4(g, it.x, it.y * 4u, pf_a[j]);
    }
}

// k-group g's staged B tile from pf_b.
fn stash_b4(g: u32, lid: u32) {
    for (var j = 0u; j < PF_B; j++) {
        let i = pf_item(j, lid);
        if (i >= BN * (BK / 4u)) {
            break;
        }
        let it = vec_item(i);
        store_b4(g, it.x, it.y * 4u, pf_b[j]);
    }
}

// The B value of `load_b_vec4`'s item `it` (zero out of bounds).
fn b_value4(it: vec2<u32>, n0: u32, n: u32, k_len: u32, k0: u32) -> vec4<f32> {
    let col = n0 + it.x;
    let kk = k0 + it.y * 4u;
    var v = vec4<f32>(0.0);
    if (!CHECK_BOUNDS || (col < n && kk < k_len)) {
        v = vec4<f32>(w4[(col * k_len + kk) / 4u]);
    }
    return v;
}

// `load_b_vec4` into pf_b instead of workgroup memory.
fn fetch_b4(n0: u32, n: u32, k_len: u32, k0: u32, lid: u32) {
    for (var j = 0u; j < PF_B; j++) {
        let i = pf_item(j, lid);
        if (i >= BN * (BK / 4u)) {
            break;
        }
        pf_b[j] = b_value4(vec_item(i), n0, n, k_len, k0);
    }
}

// k-group g's B tile of K range k0..k0+BK (clipped to k_len): columns n0..
// of `n`, each a weight row of `k_len` values, loaded by the k-group's
// invocations (lid: index within the k-group); vec4 loads (k_len, k0
// multiples of 4).
fn load_b_vec4(g: u32, n0: u32, n: u32, k_len: u32, k0: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    for (var i = lid; i < BN * (BK / 4u); i += nthreads) {
        let it = vec_item(i);
        store_b4(g, it.x, it.y * 4u, b_value4(it, n0, n, k_len, k0));
    }
}

// As `load_b_vec4` with scalar loads (any k_len).
fn load_b_scalar(g: u32, n0: u32, n: u32, k_len: u32, k0: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    for (var i = lid; i < BN * BK; i += nthreads) {
        let it = scalar_item(i, BN);
        let col = n0 + it.x;
        var v = 0.0;
        if (!CHECK_BOUNDS || (col < n && k0 + it.y < k_len)) {
            v = f32(w[col * k_len + k0 + it.y]);
        }
        store_b(g, it.x, it.y, v);
    }
}

// acc += k-group g's staged A tile rows of this invocation x its B tile
// columns.
fn accumulate(g: u32, tx: u32, ty: u32, acc: ptr<function, array<vec4<f32>, 8u>>) {
    let a0 = a_base(g) + ty * (TM / 4u);
    let b0 = b_base(g) + tx;
    for (var kk = 0u; kk < BK; kk++) {
        let alo = tile_mem[a0 + kk * sa4()];
        let ahi = tile_mem[a0 + kk * sa4() + 1u];
        let bv = tile_mem[b0 + kk * sb4()];
        (*acc)[0] += alo.x * bv;
        (*acc)[1] += alo.y * bv;
        (*acc)[2] += alo.z * bv;
        (*acc)[3] += alo.w * bv;
        (*acc)[4] += ahi.x * bv;
        (*acc)[5] += ahi.y * bv;
        (*acc)[6] += ahi.z * bv;
        (*acc)[7] += ahi.w * bv;
    }
}

// Output tiles of an m x n output.
fn tiles_of(m: u32, n: u32) -> u32 {
    return ((m + BM - 1u) / BM) * ((n + BN - 1u) / BN);
}

// (tile, split) of this workgroup of an m x n output; split >= SPLITS for
// the folded grid's surplus.
fn tile_split(wid: vec3<u32>, nwg: vec3<u32>, m: u32, n: u32) -> vec2<u32> {
    let t = tile_index(wid, nwg);
    let tiles = tiles_of(m, n);
    return vec2<u32>(t % tiles, t / tiles);
}

// (n0, m0) of this workgroup's tile of an m x n output; m0 = m for the
// folded grid's surplus.
fn tile_origin(wid: vec3<u32>, nwg: vec3<u32>, m: u32, n: u32) -> vec2<u32> {
    let ts = tile_split(wid, nwg, m, n);
    if (ts.y >= SPLITS) {
        return vec2<u32>(0u, m);
    }
    let tiles_n = (n + BN - 1u) / BN;
    return vec2<u32>((ts.x % tiles_n) * BN, (ts.x / tiles_n) * BM);
}

// The K rounds [x, y) split `split` runs of a K loop of `rounds` rounds
// (all of them without splits).
fn split_range(rounds: u32, split: u32) -> vec2<u32> {
    let per = (rounds + SPLITS - 1u) / SPLITS;
    let first = min(split * per, rounds);
    return vec2<u32>(first, min(first + per, rounds));
}

// First word of the partials in `splitk`.
fn split_base(tiles: u32) -> u32 {
    return (tiles + 3u) & ~3u;
}

// Word of element (ty*TM, tx*TN) of block `blk` (of `blocks`) of split
// `split` of tile `tile`.
fn split_word(tiles: u32, tile: u32, split: u32, blk: u32, blocks: u32, tx: u32, ty: u32) -> u32 {
    return split_base(tiles) + ((tile * SPLITS + split) * blocks + blk) * BM * BN
        + ty * TM * BN + tx * TN;
}

// Store this invocation's 8x4 block of sums at word w0.
fn split_store(w0: u32, acc: array<vec4<f32>, 8u>) {
    for (var i = 0u; i < TM; i++) {
        for (var j = 0u; j < TN; j++) {
            atomicStore(&splitk[w0 + i * BN + j], bitcast<u32>(acc[i][j]));
        }
    }
}

// This invocation's 8x4 block of block `blk`, summed over every split in
// split order.
fn split_sum(tiles: u32, tile: u32, blk: u32, blocks: u32, tx: u32, ty: u32) -> array<vec4<f32>, 8u> {
    var acc: array<vec4<f32>, 8u>;
    for (var s = 0u; s < SPLITS; s++) {
        let w0 = split_word(tiles, tile, s, blk, blocks, tx, ty);
        for (var i = 0u; i < TM; i++) {
            for (var j = 0u; j < TN; j++) {
                acc[i][j] += bitcast<f32>(atomicLoad(&splitk[w0 + i * BN + j]));
            }
        }
    }
    return acc;
}

// Every invocation, after this workgroup's partials are stored: count the
// workgroup in at its tile's counter. True (uniformly) in the tile's last
// workgroup, which has then reset the counter and may read every split's
// partials (see the header for the ordering).
fn split_arrive(tile: u32, lin: u32) -> bool {
    storageBarrier();
    if (lin == 0u) {
        let before = atomicAdd(&splitk[tile], 1u);
        let last = before == SPLITS - 1u;
        if (last) {
            atomicStore(&splitk[tile], 0u);
        }
        split_flag = select(0u, 1u, last);
    }
    let last = workgroupUniformLoad(&split_flag) == 1u;
    storageBarrier();
    return last;
}

// The cross-workgroup reduction of a kernel with one block of sums (every
// invocation calls it after reduce_k_groups; uniform control flow): false
// in a workgroup that is not its tile's last (it returns then); in the
// last, k-group 0's acc becomes the sum over all splits.
fn split_k_finish(
    m: u32,
    n: u32,
    ts: vec2<u32>,
    g: u32,
    tx: u32,
    ty: u32,
    lin: u32,
    acc: ptr<function, array<vec4<f32>, 8u>>,
) -> bool {
    if (SPLITS == 1u) {
        return true;
    }
    let tiles = tiles_of(m, n);
    if (g == 0u) {
        split_store(split_word(tiles, ts.x, ts.y, 0u, 1u, tx, ty), *acc);
    }
    if (!split_arrive(ts.x, lin)) {
        return false;
    }
    if (g == 0u) {
        *acc = split_sum(tiles, ts.x, 0u, 1u, tx, ty);
    }
    return true;
}

// The split-K reduction: k-groups 1.. store their partial sums, k-group 0
// adds them (in k-group order) to its own. Called by every invocation of
// the workgroup after the K loop's last barrier (uniform control flow).
fn reduce_k_groups(g: u32, tx: u32, ty: u32, acc: ptr<function, array<vec4<f32>, 8u>>) {
    if (SK == 1u) {
        return;
    }
    let per_group = BM * BN / 4u;
    if (g > 0u) {
        for (var i = 0u; i < TM; i++) {
            tile_mem[(g - 1u) * per_group + (ty * TM + i) * (BN / 4u) + tx] = (*acc)[i];
        }
    }
    workgroupBarrier();
    if (g == 0u) {
        for (var h = 1u; h < SK; h++) {
            for (var i = 0u; i < TM; i++) {
                (*acc)[i] += tile_mem[(h - 1u) * per_group + (ty * TM + i) * (BN / 4u) + tx];
            }
        }
    }
}

// k-group 0 writes this invocation's 8x4 block of the m x n output through
// the kernel's `finish`.
fn epilogue(g: u32, m0: u32, n0: u32, tx: u32, ty: u32, acc: array<vec4<f32>, 8u>, m: u32, n: u32) {
    if (g != 0u) {
        return;
    }
    for (var i = 0u; i < TM; i++) {
        let row = m0 + ty * TM + i;
        if (CHECK_BOUNDS && row >= m) {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let col = n0 + tx * TN + j;
            if (CHECK_BOUNDS && col >= n) {
                break;
            }
            finish(row, col, acc[i][j]);
        }
    }
}
