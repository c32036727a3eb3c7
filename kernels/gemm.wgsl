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
// - `gemm_vec4`: tiled, register-blocked (8x4 outputs per invocation), vec4
//   loads of A and W along K. Needs K, lda and a_off to be multiples of 4.
//   With PREFETCH the next K tile's loads are in flight while the current
//   one accumulates (common/tile.wgsl).
// - `gemm_scalar`: the same tiling with scalar loads (any K / lda).
// - `matvec`: one row of A (M == 1): a group of MV_T invocations per output
//   reduces a coalesced dot product in workgroup memory.
//
// The tiling (`common/tile.wgsl`, appended by the host) is shared with
// conv2d.wgsl; with SK > 1 a workgroup splits K over SK groups of
// invocations and reduces them itself (one launch, no partials buffer);
// with SPLITS > 1 the K of each tile is split over SPLITS workgroups of the
// dispatch, the last of which reduces (see common/tile.wgsl).
//
// Fused A prologues (`gemm_vec4` only), replacing the launch that produced
// A (each applied to an A element as it is loaded, so A is never written):
// - NORM_A: A = two_norm(X): row r of X (A's binding) normalised with its
//   own mean and biased variance (Welford over the row, computed per tile
//   before the K loop, see `norm_rows`) and gain/bias set 0 of `aux` when
//   r < norm_split, set 1 otherwise (`aux` = [g0 | b0 | g1 | b1], K values
//   each): in_proj's A-load doing the Mamba layer's (two-)norm
//   (`engine/src/ops/layer_norm.rs`).
// - CONV_A: A = silu(conv1d(X)): the causal depthwise conv of
//   `conv1d.wgsl` over logical time, X = in_proj's output (row stride lda),
//   `aux` = [weight^T (conv_k*K, tap-major) | bias (K)], physical row r
//   holding logical token phys(r) (the index map is an involution); the
//   workgroups of the first column tile also store A to `side4` (the
//   scan's u): x_proj's A-load doing conv1d + SiLU
//   (`engine/src/ops/conv1d.rs`).
//
// Fused token assembly (TOKENS, the tiled entry points; the discrete plan's
// image_proj): A is the feature map (M = Hf*Wf cells), and the epilogue
// writes row m (cell m) to token row p+1+s of C (s its place in the
// central-aware scan order), adding pos_embed; the workgroups past the
// GEMM's tiles (and splits) compute token rows 0..=p (latent_proj,
// proprio_proj, pos_embed; `common/token_rows.wgsl`), one value per
// invocation. `aux4` then holds the token constants and `tok_in` the
// step's inputs: image_proj and `tokens.wgsl` in one launch
// (`engine/src/ops/tokens.rs`).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    lda: u32,
    ldc: u32,
    a_off: u32,
    c_off: u32,
    // NORM_A: rows before norm_split use gain/bias set 0; the epsilon.
    norm_split: u32,
    norm_eps: f32,
    // CONV_A: conv taps, and the index map (see conv1d.wgsl).
    conv_k: u32,
    l_rev: u32,
    rev: u32,
    // TOKENS: latent size Z, proprio width J+F, proprio history p.
    tok_latent: u32,
    tok_proprio: u32,
    tok_history: u32,
    _pad0: u32,
}

// Invocations per workgroup along N and M (see common/tile.wgsl).
override WG_X: u32 = 16u;
override WG_Y: u32 = 4u;
// k-groups splitting K inside the workgroup (split-K).
override SK: u32 = 1u;
override CHECK_BOUNDS: bool = true;
// K-tile depth (a multiple of 4, at most 64).
override BK: u32 = 32u;
override BM: u32 = 8u * WG_Y;
override BN: u32 = 4u * WG_X;
// Workgroup memory in vec4s (the host sizes it, see common/tile.wgsl; the
// default is the portable 16 KiB, which the default 32x64 tile fits).
override TILE_MEM: u32 = 1024u;
// Workgroups splitting each tile's K (1: none).
override SPLITS: u32 = 1u;
// `gemm_vec4` fetches round r+1's A and B into registers while round r
// accumulates (see common/tile.wgsl; the discrete plan).
override PREFETCH: bool = false;
override HAS_BIAS: bool = true;
// Add the previous contents of C (in-place residual `x += f(x)`).
override ACCUMULATE: bool = false;
// Fused A prologues (see the header).
override NORM_A: bool = false;
// NORM_A's row statistics in two passes (the sum, then the centred squares;
// the discrete plan) rather than Welford's chain of one division per
// element.
override NORM_TWO_PASS: bool = false;
override CONV_A: bool = false;
// Token assembly in the epilogue and the extra workgroups (see the header).
override TOKENS: bool = false;
// Invocations cooperating on one output in `matvec`.
override MV_T: u32 = 32u;
override MV_WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<wt>;
@group(0) @binding(2) var<storage, read> w4: array<vec4<wt>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// C.
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
// The prologue's parameters (NORM_A, CONV_A; unread otherwise).
@group(0) @binding(5) var<storage, read> aux4: array<vec4<f32>>;
// CONV_A's copy of A (the host binds C here otherwise; unwritten).
@group(0) @binding(6) var<storage, read_write> side4: array<vec4<f32>>;
// SPLITS > 1: the per-tile counters and partials (see common/tile.wgsl).
@group(0) @binding(7) var<storage, read_write> splitk: array<atomic<u32>>;
// TOKENS: the step's inputs, z then the proprio history (a placeholder
// otherwise).
@group(0) @binding(8) var<storage, read> tok_in: array<f32>;

// A-load items per invocation in `load_a_vec4` (BM*BK/4 over WG_X*WG_Y
// invocations: 8*BK/BN, at most 8 as the host keeps it).
const MAX_A: u32 = 8u;
// NORM_A: mean and 1/std of the row of each of this invocation's A items.
var<private> a_mu: array<f32, MAX_A>;
var<private> a_rstd: array<f32, MAX_A>;

var<workgroup> red: array<f32, MV_WG>;

// TOKENS: the token constants (common/token_rows.wgsl) in aux4, and the
// inputs.
fn tok_const(i: u32) -> f32 {
    return aux4[i / 4u][i % 4u];
}

fn tok_input(i: u32) -> f32 {
    return tok_in[i];
}

// TOKENS: first constant of pos_embed (C's width is the token width).
fn tok_pos_first() -> u32 {
    return tok_pos(p.n, p.tok_latent, p.tok_proprio);
}

// TOKENS: workgroup `e` past the GEMM's computes values e*inv.. of token
// rows 0..=p (one per invocation, `lin` its index).
fn token_rows(e: u32, lin: u32) {
    let d = p.n;
    let i = e * (WG_X * WG_Y * SK) + lin;
    if (i >= (p.tok_history + 1u) * d) {
        return;
    }
    let t = i / d;
    let j = i % d;
    let v = token_row_value(t, j, d, p.tok_latent, p.tok_proprio);
    out[p.c_off + t * p.ldc + j] = v + tok_const(tok_pos_first() + i);
}

// TOKENS: whether this workgroup is past the GEMM's tiles and splits, and
// if so its token rows done (uniform: it depends on the workgroup id only).
fn token_workgroup(wid: vec3<u32>, nwg: vec3<u32>, lin: u32) -> bool {
    let gemm = tiles_of(p.m, p.n) * SPLITS;
    let t = tile_index(wid, nwg);
    if (!TOKENS || t < gemm) {
        return false;
    }
    token_rows(t - gemm, lin);
    return true;
}

// C[row, col] = v (+ bias) (+ C's previous contents); TOKENS: at the token
// row of cell `row`, plus pos_embed.
fn finish(row: u32, col: u32, acc: f32) {
    var v = acc;
    if (HAS_BIAS) {
        v += bias[col];
    }
    var o = p.c_off + row * p.ldc + col;
    if (TOKENS) {
        let pos = tok_pos_first();
        let l1 = p.tok_history + 1u + p.m;
        let t = u32(tok_const(pos + l1 * p.n + row));
        v += tok_const(pos + t * p.n + col);
        o = p.c_off + t * p.ldc + col;
    }
    if (ACCUMULATE) {
        v += out[o];
    }
    out[o] = v;
}

// NORM_A: the row statistics of the tile's BM rows, each row split over
// nall/BM invocations: Welford's per invocation, merged in workgroup memory
// (Chan et al.), or with NORM_TWO_PASS the row's sum, then the sum of
// squares about its mean, each a plain sum of vec4s (no division per
// element, independent adds) merged in workgroup memory; then copied to
// registers for the rows this invocation loads. Every invocation calls it
// (barriers); it leaves tile_mem free.
fn norm_rows(m0: u32, lin: u32) {
    let nall = WG_X * WG_Y * SK;
    let per_row = nall / BM;
    let r = lin / per_row;
    let q = lin % per_row;
    let row = m0 + r;
    if (NORM_TWO_PASS) {
        norm_rows_two_pass(lin, nall, per_row, r, q, row);
    } else {
        norm_rows_welford(lin, nall, per_row, r, q, row);
    }
    let nthreads = WG_X * WG_Y;
    let lid = lin % nthreads;
    for (var j = 0u; j < MAX_A; j++) {
        let rr = min(vec_item(lid + j * nthreads).x, BM - 1u);
        let st = tile_mem[nall + rr];
        a_mu[j] = st.x;
        a_rstd[j] = st.y;
    }
    workgroupBarrier();
}

// NORM_TWO_PASS: row r's mean and 1/std into tile_mem[nall + r].
fn norm_rows_two_pass(lin: u32, nall: u32, per_row: u32, r: u32, q: u32, row: u32) {
    let base = (p.a_off + min(row, p.m - 1u) * p.lda) / 4u;
    let live = row < p.m;
    var s4 = vec4<f32>(0.0);
    if (live) {
        for (var j = q; j < p.k / 4u; j += per_row) {
            s4 += a4[base + j];
        }
    }
    tile_mem[lin] = vec4<f32>(s4.x + s4.y + s4.z + s4.w, 0.0, 0.0, 0.0);
    workgroupBarrier();
    var sum = 0.0;
    for (var h = 0u; h < per_row; h++) {
        sum += tile_mem[r * per_row + h].x;
    }
    let mean = sum / f32(p.k);
    workgroupBarrier();
    var c4 = vec4<f32>(0.0);
    if (live) {
        for (var j = q; j < p.k / 4u; j += per_row) {
            let d = a4[base + j] - vec4<f32>(mean);
            c4 += d * d;
        }
    }
    tile_mem[lin] = vec4<f32>(c4.x + c4.y + c4.z + c4.w, 0.0, 0.0, 0.0);
    workgroupBarrier();
    if (q == 0u) {
        var m2 = 0.0;
        for (var h = 0u; h < per_row; h++) {
            m2 += tile_mem[lin + h].x;
        }
        tile_mem[nall + r] = vec4<f32>(mean, inverseSqrt(m2 / f32(p.k) + p.norm_eps), 0.0, 0.0);
    }
    workgroupBarrier();
}

// Welford: row r's mean and 1/std into tile_mem[nall + r].
fn norm_rows_welford(lin: u32, nall: u32, per_row: u32, r: u32, q: u32, row: u32) {
    var n = 0.0;
    var mean = 0.0;
    var m2 = 0.0;
    if (row < p.m) {
        // vec4 loads only (an entry point may use one view of a binding)
        let base = (p.a_off + row * p.lda) / 4u;
        for (var j = q; j < p.k / 4u; j += per_row) {
            let v4 = a4[base + j];
            for (var c = 0u; c < 4u; c++) {
                let v = v4[c];
                n += 1.0;
                let delta = v - mean;
                mean += delta / n;
                m2 += delta * (v - mean);
            }
        }
    }
    tile_mem[lin] = vec4<f32>(n, mean, m2, 0.0);
    workgroupBarrier();
    if (q == 0u) {
        var s = tile_mem[lin];
        for (var h = 1u; h < per_row; h++) {
            let o = tile_mem[lin + h];
            let nab = s.x + o.x;
            if (o.x > 0.0) {
                let delta = o.y - s.y;
                s.y = s.y + delta * (o.x / nab);
                s.z = s.z + o.z + delta * delta * (s.x * o.x / nab);
                s.x = nab;
            }
        }
        tile_mem[nall + r] = vec4<f32>(s.y, inverseSqrt(s.z / f32(p.k) + p.norm_eps), 0.0, 0.0);
    }
    workgroupBarrier();
}

fn conv_phys(t: u32) -> u32 {
    if (p.rev != 0u && t < p.l_rev) {
        return p.l_rev - 1u - t;
    }
    return t;
}

// CONV_A: silu(conv1d(X)) at physical row `row`, channels kk..kk+3.
fn conv_a4(row: u32, kk: u32) -> vec4<f32> {
    let t = conv_phys(row);
    var acc = aux4[(p.k * p.conv_k + kk) / 4u];
    for (var j = 0u; j < p.conv_k; j++) {
        if (t + j + 1u >= p.conv_k) {
            let src = conv_phys(t + j + 1u - p.conv_k);
            let xv = a4[(p.a_off + src * p.lda + kk) / 4u];
            acc += aux4[(j * p.k + kk) / 4u] * xv;
        }
    }
    return acc / (vec4<f32>(1.0) + exp(-acc));
}

// The A value of load item j (`vec_item` it) of the K tile at k0, through
// the fused prologue (zero out of bounds).
fn a_value4(j: u32, it: vec2<u32>, m0: u32, n0: u32, k0: u32) -> vec4<f32> {
    let row = m0 + it.x;
    let kk = k0 + it.y * 4u;
    var v = vec4<f32>(0.0);
    if (!CHECK_BOUNDS || (row < p.m && kk < p.k)) {
        if (CONV_A) {
            v = conv_a4(row, kk);
            if (n0 == 0u) {
                side4[(row * p.k + kk) / 4u] = v;
            }
        } else {
            v = a4[(p.a_off + row * p.lda + kk) / 4u];
        }
        if (NORM_A) {
            let ps = select(2u * p.k, 0u, row < p.norm_split);
            v = (v - a_mu[j]) * a_rstd[j] * aux4[(ps + kk) / 4u] + aux4[(ps + p.k + kk) / 4u];
        }
    }
    return v;
}

// k-group g's A tile of K range k0..k0+BK (lid: index within the k-group),
// through the fused prologue.
fn load_a_vec4(g: u32, m0: u32, n0: u32, k0: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    for (var j = 0u; j < MAX_A; j++) {
        let i = lid + j * nthreads;
        if (i >= BM * (BK / 4u)) {
            break;
        }
        let it = vec_item(i);
        store_a4(g, it.x, it.y * 4u, a_value4(j, it, m0, n0, k0));
    }
}

// PREFETCH: `load_a_vec4` into pf_a instead of workgroup memory.
fn fetch_a4(m0: u32, n0: u32, k0: u32, lid: u32) {
    for (var j = 0u; j < PF_A; j++) {
        let i = pf_item(j, lid);
        if (i >= BM * (BK / 4u)) {
            break;
        }
        pf_a[j] = a_value4(j, vec_item(i), m0, n0, k0);
    }
}

fn load_a_scalar(g: u32, m0: u32, k0: u32, lid: u32) {
    let nthreads = WG_X * WG_Y;
    for (var i = lid; i < BM * BK; i += nthreads) {
        let it = scalar_item(i, BM);
        let r = it.x;
        let kk = it.y;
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
    @builtin(local_invocation_index) lin: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    if (token_workgroup(wid, nwg, lin)) {
        return; // TOKENS: a workgroup of token rows 0..=p (uniform)
    }
    let ts = tile_split(wid, nwg, p.m, p.n);
    let o = tile_origin(wid, nwg, p.m, p.n);
    if (o.y >= p.m) {
        return; // a whole padding workgroup of the folded grid (uniform)
    }
    let g = lid3.z;
    let lid = lid3.x + lid3.y * WG_X;
    if (NORM_A) {
        norm_rows(o.y, lin);
    }
    var acc: array<vec4<f32>, 8u>;
    let kr = split_range(k_rounds(p.k), ts.y);
    if (PREFETCH) {
        // round kr.x's tile into registers; then per round: registers to
        // workgroup memory, barrier, the next round's loads issued, this
        // round's products while they are in flight, barrier
        let first = (kr.x * SK + g) * BK;
        if (kr.x < kr.y && first < p.k) {
            fetch_a4(o.y, o.x, first, lid);
            fetch_b4(o.x, p.n, p.k, first, lid);
        }
        for (var r = kr.x; r < kr.y; r++) {
            let k0 = (r * SK + g) * BK;
            let live = k0 < p.k;
            if (live) {
                stash_a4(g, lid);
                stash_b4(g, lid);
            }
            workgroupBarrier();
            let k1 = k0 + SK * BK;
            if (r + 1u < kr.y && k1 < p.k) {
                fetch_a4(o.y, o.x, k1, lid);
                fetch_b4(o.x, p.n, p.k, k1, lid);
            }
            if (live) {
                accumulate(g, lid3.x, lid3.y, &acc);
            }
            workgroupBarrier();
        }
    } else {
        for (var r = kr.x; r < kr.y; r++) {
            let k0 = (r * SK + g) * BK;
            let live = k0 < p.k;
            if (live) {
                load_a_vec4(g, o.y, o.x, k0, lid);
                load_b_vec4(g, o.x, p.n, p.k, k0, lid);
            }
            workgroupBarrier();
            if (live) {
                accumulate(g, lid3.x, lid3.y, &acc);
            }
            workgroupBarrier();
        }
    }
    reduce_k_groups(g, lid3.x, lid3.y, &acc);
    if (!split_k_finish(p.m, p.n, ts, g, lid3.x, lid3.y, lin, &acc)) {
        return; // another workgroup of this tile finishes it (uniform)
    }
    epilogue(g, o.y, o.x, lid3.x, lid3.y, acc, p.m, p.n);
}

@compute @workgroup_size(WG_X, WG_Y, SK)
fn gemm_scalar(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lin: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    if (token_workgroup(wid, nwg, lin)) {
        return; // TOKENS: a workgroup of token rows 0..=p (uniform)
    }
    let ts = tile_split(wid, nwg, p.m, p.n);
    let o = tile_origin(wid, nwg, p.m, p.n);
    if (o.y >= p.m) {
        return; // a whole padding workgroup of the folded grid (uniform)
    }
    let g = lid3.z;
    let lid = lid3.x + lid3.y * WG_X;
    var acc: array<vec4<f32>, 8u>;
    let kr = split_range(k_rounds(p.k), ts.y);
    for (var r = kr.x; r < kr.y; r++) {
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
    if (!split_k_finish(p.m, p.n, ts, g, lid3.x, lid3.y, lin, &acc)) {
        return; // another workgroup of this tile finishes it (uniform)
    }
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
