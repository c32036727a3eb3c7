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
// (8*WG_Y) x (4*WG_X) outputs per workgroup, 8x4 per invocation, BK-deep
// K tiles, K split over SK k-groups inside the workgroup or over SPLITS
// workgroups of the dispatch (the last of a tile reduces, with the fused
// downsample's sums as a second block). `conv_vec4` needs
// Cin % BK == 0 (a K tile then lies in one input pixel: vec4 loads, no
// index arithmetic per element); `conv_scalar` takes any Cin; `conv_rgb8`
// is `conv_scalar` on an RGB8 frame (Cin == 3, bytes packed four to a
// little-endian u32) with the ImageNet normalisation of
// `image_norm.wgsl` fused into its A-load (the stem, one launch instead of
// two; the zero padding stays zero, as after the separate normalisation).
//
// Max pool folded into the reads (the discrete plan's layer1.0, so the
// pool needs no launch of its own): with POOL_A (`conv_vec4`) x is the map
// *before* a max pool (pool_h x pool_w x Cin) and the convolution's input
// (h x w) is its pooled map, each A value the max over its pool window as
// it loads; with POOL_RES (HAS_RES) the residual is likewise the pooled
// map of `res` (pool_h x pool_w x Cout), each value the max over its
// window in the epilogue. The window is pool_k x pool_k, stride
// pool_stride, padding pool_pad whose cells never win, as in
// `maxpool.wgsl` (`engine/src/ops/maxpool.rs`).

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
    // HAS_DS: the residual block's input (ds_h x ds_w x ds_cin) and the
    // downsample's stride (a 1x1 convolution, no padding).
    ds_h: u32,
    ds_w: u32,
    ds_cin: u32,
    ds_stride: u32,
    // POOL_A / POOL_RES: the map before the pool and the pool's window.
    pool_h: u32,
    pool_w: u32,
    pool_k: u32,
    pool_stride: u32,
    pool_pad: u32,
}

// Invocations per workgroup along N and M (see common/tile.wgsl).
override WG_X: u32 = 16u;
override WG_Y: u32 = 4u;
// k-groups splitting K inside the workgroup (split-K).
override SK: u32 = 1u;
// Bounds checks on M, N and K (spatial padding is always checked).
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
// `conv_vec4` (and its fused downsample) fetches round r+1's A and B into
// registers while round r accumulates (see common/tile.wgsl; the discrete
// plan).
override PREFETCH: bool = false;
override HAS_RES: bool = false;
// The residual is the block's downsample, computed here (`conv_vec4`).
override HAS_DS: bool = false;
override RELU: bool = true;
// The input (`conv_vec4`) and the residual read through a max pool (see
// the header).
override POOL_A: bool = false;
override POOL_RES: bool = false;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> xu: array<u32>;
@group(0) @binding(2) var<storage, read> w: array<wt>;
@group(0) @binding(2) var<storage, read> w4: array<vec4<wt>>;
// scale[0..Cout] then bias[Cout..2*Cout] (HAS_DS: then the downsample's
// scale and bias).
@group(0) @binding(3) var<storage, read> sb: array<f32>;
@group(0) @binding(4) var<storage, read> res: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;
// HAS_DS: the block's input and the downsample's [Cout, ds_cin] weight
// (the host binds placeholders otherwise).
@group(0) @binding(6) var<storage, read> ds_x4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> ds_w4: array<vec4<wt>>;
// SPLITS > 1: the per-tile counters and partials (see common/tile.wgsl).
@group(0) @binding(8) var<storage, read_write> splitk: array<atomic<u32>>;

// HAS_DS: this invocation's 8x4 block of the downsample's sums (rows and
// columns of a block are row % 8, col % 4: tiles start at multiples of 16).
var<private> ds_acc: array<vec4<f32>, 8u>;

// Input offset of A[m, kk] (ci of a group of four for the vec4 path), or
// 0xffffffff where it falls into the zero padding or out of range.
fn a_offset(m: u32, kk: u32) -> u32 {
    if (CHECK_BOUNDS && (m >= p.m || kk >= p.kdim)) {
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

// The first input row (column) of pool window `o` along a side of `n`
// cells, and the window's end, both clipped to the side (the padding never
// wins, so it is skipped).
fn pool_span(o: u32, n: u32) -> vec2<u32> {
    let first = i32(o * p.pool_stride) - i32(p.pool_pad);
    let lo = u32(max(first, 0));
    let hi = u32(clamp(first + i32(p.pool_k), 0, i32(n)));
    return vec2<u32>(lo, hi);
}

// POOL_A: the pooled input at pixel (py, px), channels 4*c4.. : the max of
// x over the pixel's pool window.
fn pooled_x4(py: u32, px: u32, c4: u32) -> vec4<f32> {
    let ys = pool_span(py, p.pool_h);
    let xs = pool_span(px, p.pool_w);
    var v = vec4<f32>(-3.4028235e38);
    for (var iy = ys.x; iy < ys.y; iy++) {
        for (var ix = xs.x; ix < xs.y; ix++) {
            v = max(v, x4[(iy * p.pool_w + ix) * (p.cin / 4u) + c4]);
        }
    }
    return v;
}

// POOL_RES: the pooled residual of output row `row`, channel `col`.
fn pooled_res(row: u32, col: u32) -> f32 {
    let ys = pool_span(row / p.wo, p.pool_h);
    let xs = pool_span(row % p.wo, p.pool_w);
    var v = -3.4028235e38;
    for (var iy = ys.x; iy < ys.y; iy++) {
        for (var ix = xs.x; ix < xs.y; ix++) {
            v = max(v, res[(iy * p.pool_w + ix) * p.cout + col]);
        }
    }
    return v;
}

// out[row, col] = BN(acc) (+ residual) (ReLU).
fn finish(row: u32, col: u32, acc: f32) {
    let o = row * p.cout + col;
    var v = acc * sb[col] + sb[p.cout + col];
    if (HAS_RES) {
        if (POOL_RES) {
            v += pooled_res(row, col);
        } else {
            v += res[o];
        }
    }
    if (HAS_DS) {
        v += ds_acc[row % TM][col % TN] * sb[2u * p.cout + col] + sb[3u * p.cout + col];
    }
    if (RELU) {
        v = max(v, 0.0);
    }
    out[o] = v;
}

// Most loads of a tile stay within one input pixel when Cin is a multiple
// of BK: a K tile is then (ky, kx, channel chunk), decoded once per tile,
// with each invocation's tile rows decoded once up front (8*BK/BN items
// per invocation, at most 8 as the host keeps it).
const MAX_ITEMS: u32 = 8u;

// conv_vec4's A value at input pixel (iy, ix), channels ci0 + 4*kq.. (zero
// in the padding or where the row is not `on`; POOL_A: of the pooled map).
fn conv_value4(on: bool, iy: i32, ix: i32, ci0: u32, kq: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    if (on && iy >= 0 && ix >= 0 && iy < i32(p.h) && ix < i32(p.w)) {
        if (POOL_A) {
            v = pooled_x4(u32(iy), u32(ix), ci0 / 4u + kq);
        } else {
            v = x4[((u32(iy) * p.w + u32(ix)) * p.cin + ci0) / 4u + kq];
        }
    }
    return v;
}

// PREFETCH: conv_vec4's A tile at kbase into pf_a (the rows' input origins
// and liveness as decoded up front) and its B tile into pf_b.
fn conv_fetch4(
    kbase: u32,
    n0: u32,
    lid: u32,
    iy0: array<i32, MAX_ITEMS>,
    ix0: array<i32, MAX_ITEMS>,
    live: array<bool, MAX_ITEMS>,
) {
    let pix = kbase / p.cin;
    let ci0 = kbase % p.cin;
    let ky = i32(pix / p.kw);
    let kx = i32(pix % p.kw);
    for (var j = 0u; j < PF_A; j++) {
        let i = pf_item(j, lid);
        if (i >= BM * (BK / 4u)) {
            break;
        }
        pf_a[j] = conv_value4(live[j], iy0[j] + ky, ix0[j] + kx, ci0, vec_item(i).y);
    }
    fetch_b4(n0, p.cout, p.kdim, kbase, lid);
}

@compute @workgroup_size(WG_X, WG_Y, SK)
fn conv_vec4(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lin: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let ts = tile_split(wid, nwg, p.m, p.cout);
    let o = tile_origin(wid, nwg, p.m, p.cout);
    let n0 = o.x;
    let m0 = o.y;
    if (m0 >= p.m) {
        return;
    }
    let g = lid3.z;
    let lid = lid3.x + lid3.y * WG_X;
    let nthreads = WG_X * WG_Y;
    let kq_per_row = BK / 4u;
    // The A rows this invocation loads: input origin (iy0, ix0) of each.
    var iy0: array<i32, MAX_ITEMS>;
    var ix0: array<i32, MAX_ITEMS>;
    var live: array<bool, MAX_ITEMS>;
    for (var j = 0u; j < MAX_ITEMS; j++) {
        let i = lid + j * nthreads;
        let m = m0 + vec_item(i).x;
        live[j] = i < BM * kq_per_row && m < p.m;
        let oy = m / p.wo;
        let ox = m % p.wo;
        iy0[j] = i32(oy * p.stride) - i32(p.pad);
        ix0[j] = i32(ox * p.stride) - i32(p.pad);
    }
    var acc: array<vec4<f32>, 8u>;
    let kr = split_range(k_rounds(p.kdim), ts.y);
    if (PREFETCH) {
        // as gemm_vec4: round r+1's loads in flight during round r's products
        let first = (kr.x * SK + g) * BK;
        if (kr.x < kr.y && first < p.kdim) {
            conv_fetch4(first, n0, lid, iy0, ix0, live);
        }
        for (var rd = kr.x; rd < kr.y; rd++) {
            let kbase = (rd * SK + g) * BK;
            let tile_live = kbase < p.kdim;
            if (tile_live) {
                stash_a4(g, lid);
                stash_b4(g, lid);
            }
            workgroupBarrier();
            let k1 = kbase + SK * BK;
            if (rd + 1u < kr.y && k1 < p.kdim) {
                conv_fetch4(k1, n0, lid, iy0, ix0, live);
            }
            if (tile_live) {
                accumulate(g, lid3.x, lid3.y, &acc);
            }
            workgroupBarrier();
        }
    } else {
        for (var rd = kr.x; rd < kr.y; rd++) {
            let kbase = (rd * SK + g) * BK;
            let tile_live = kbase < p.kdim;
            if (tile_live) {
                let pix = kbase / p.cin;
                let ci0 = kbase % p.cin;
                let ky = pix / p.kw;
                let kx = pix % p.kw;
                for (var j = 0u; j < MAX_ITEMS; j++) {
                    let i = lid + j * nthreads;
                    if (i >= BM * kq_per_row) {
                        break;
                    }
                    let it = vec_item(i);
                    let v = conv_value4(live[j], iy0[j] + i32(ky), ix0[j] + i32(kx), ci0, it.y);
                    store_a4(g, it.x, it.y * 4u, v);
                }
                load_b_vec4(g, n0, p.cout, p.kdim, kbase, lid);
            }
            workgroupBarrier();
            if (tile_live) {
                accumulate(g, lid3.x, lid3.y, &acc);
            }
            workgroupBarrier();
        }
    }
    reduce_k_groups(g, lid3.x, lid3.y, &acc);
    if (HAS_DS) {
        workgroupBarrier(); // k-group 0 has read the partials
        downsample(g, m0, n0, lid3.x, lid3.y, lid, ts.y);
    }
    if (SPLITS > 1u) {
        // the sums and (HAS_DS) the downsample's, as two blocks
        let blocks = select(1u, 2u, HAS_DS);
        let tiles = tiles_of(p.m, p.cout);
        if (g == 0u) {
            split_store(split_word(tiles, ts.x, ts.y, 0u, blocks, lid3.x, lid3.y), acc);
            if (HAS_DS) {
                split_store(split_word(tiles, ts.x, ts.y, 1u, blocks, lid3.x, lid3.y), ds_acc);
            }
        }
        if (!split_arrive(ts.x, lin)) {
            return; // another workgroup of this tile finishes it (uniform)
        }
        if (g == 0u) {
            acc = split_sum(tiles, ts.x, 0u, blocks, lid3.x, lid3.y);
            if (HAS_DS) {
                ds_acc = split_sum(tiles, ts.x, 1u, blocks, lid3.x, lid3.y);
            }
        }
    }
    epilogue(g, m0, n0, lid3.x, lid3.y, acc, p.m, p.cout);
}

// HAS_DS: the downsample's A value of output row m, channels k0 + 4*kq..
// (zero past the rows).
fn ds_a_value4(m: u32, k0: u32, kq: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    if (m < p.m) {
        let iy = (m / p.wo) * p.ds_stride;
        let ix = (m % p.wo) * p.ds_stride;
        v = ds_x4[((iy * p.ds_w + ix) * p.ds_cin + k0) / 4u + kq];
    }
    return v;
}

// HAS_DS: the downsample's B value of output column col, channels
// k0 + 4*kq.. (zero past the columns).
fn ds_b_value4(col: u32, k0: u32, kq: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    if (col < p.cout) {
        v = vec4<f32>(ds_w4[(col * p.ds_cin + k0) / 4u + kq]);
    }
    return v;
}

// HAS_DS and PREFETCH: the downsample's A and B tiles at k0 into pf_a and
// pf_b.
fn ds_fetch4(m0: u32, n0: u32, k0: u32, lid: u32) {
    for (var j = 0u; j < PF_A; j++) {
        let i = pf_item(j, lid);
        if (i >= BM * (BK / 4u)) {
            break;
        }
        let it = vec_item(i);
        pf_a[j] = ds_a_value4(m0 + it.x, k0, it.y);
    }
    for (var j = 0u; j < PF_B; j++) {
        let i = pf_item(j, lid);
        if (i >= BN * (BK / 4u)) {
            break;
        }
        let it = vec_item(i);
        pf_b[j] = ds_b_value4(n0 + it.x, k0, it.y);
    }
}

// HAS_DS: ds_acc = the 1x1, stride ds_stride convolution of the block's
// input for this tile (the same k-group split and reduction as the main
// loop, and split `split`'s share of its rounds; every invocation calls
// it).
fn downsample(g: u32, m0: u32, n0: u32, tx: u32, ty: u32, lid: u32, split: u32) {
    let nthreads = WG_X * WG_Y;
    let kq_per_row = BK / 4u;
    var acc2: array<vec4<f32>, 8u>;
    let kr = split_range(k_rounds(p.ds_cin), split);
    if (PREFETCH) {
        let first = (kr.x * SK + g) * BK;
        if (kr.x < kr.y && first < p.ds_cin) {
            ds_fetch4(m0, n0, first, lid);
        }
        for (var rd = kr.x; rd < kr.y; rd++) {
            let k0 = (rd * SK + g) * BK;
            let tile_live = k0 < p.ds_cin;
            if (tile_live) {
                stash_a4(g, lid);
                stash_b4(g, lid);
            }
            workgroupBarrier();
            let k1 = k0 + SK * BK;
            if (rd + 1u < kr.y && k1 < p.ds_cin) {
                ds_fetch4(m0, n0, k1, lid);
            }
            if (tile_live) {
                accumulate(g, tx, ty, &acc2);
            }
            workgroupBarrier();
        }
    } else {
        for (var rd = kr.x; rd < kr.y; rd++) {
            let k0 = (rd * SK + g) * BK;
            let tile_live = k0 < p.ds_cin;
            if (tile_live) {
                for (var i = lid; i < BM * kq_per_row; i += nthreads) {
                    let it = vec_item(i);
                    store_a4(g, it.x, it.y * 4u, ds_a_value4(m0 + it.x, k0, it.y));
                }
                for (var i = lid; i < BN * kq_per_row; i += nthreads) {
                    let it = vec_item(i);
                    store_b4(g, it.x, it.y * 4u, ds_b_value4(n0 + it.x, k0, it.y));
                }
            }
            workgroupBarrier();
            if (tile_live) {
                accumulate(g, tx, ty, &acc2);
            }
            workgroupBarrier();
        }
    }
    reduce_k_groups(g, tx, ty, &acc2);
    ds_acc = acc2;
}

@compute @workgroup_size(WG_X, WG_Y, SK)
fn conv_scalar(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lin: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let ts = tile_split(wid, nwg, p.m, p.cout);
    let o = tile_origin(wid, nwg, p.m, p.cout);
    let n0 = o.x;
    let m0 = o.y;
    if (m0 >= p.m) {
        return;
    }
    let g = lid3.z;
    let lid = lid3.x + lid3.y * WG_X;
    let nthreads = WG_X * WG_Y;
    var acc: array<vec4<f32>, 8u>;
    let kr = split_range(k_rounds(p.kdim), ts.y);
    for (var rd = kr.x; rd < kr.y; rd++) {
        let k0 = (rd * SK + g) * BK;
        let tile_live = k0 < p.kdim;
        if (tile_live) {
            for (var i = lid; i < BM * BK; i += nthreads) {
                let it = scalar_item(i, BM);
                let r = it.x;
                let kk = it.y;
                let off = a_offset(m0 + r, k0 + kk);
                var v = 0.0;
                if (off != 0xffffffffu) {
                    v = x[off];
                }
                store_a(g, r, kk, v);
            }
            load_b_scalar(g, n0, p.cout, p.kdim, k0, lid);
        }
        workgroupBarrier();
        if (tile_live) {
            accumulate(g, lid3.x, lid3.y, &acc);
        }
        workgroupBarrier();
    }
    reduce_k_groups(g, lid3.x, lid3.y, &acc);
    if (!split_k_finish(p.m, p.cout, ts, g, lid3.x, lid3.y, lin, &acc)) {
        return; // another workgroup of this tile finishes it (uniform)
    }
    epilogue(g, m0, n0, lid3.x, lid3.y, acc, p.m, p.cout);
}

@compute @workgroup_size(WG_X, WG_Y, SK)
fn conv_rgb8(
    @builtin(local_invocation_id) lid3: vec3<u32>,
    @builtin(local_invocation_index) lin: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let ts = tile_split(wid, nwg, p.m, p.cout);
    let o = tile_origin(wid, nwg, p.m, p.cout);
    let n0 = o.x;
    let m0 = o.y;
    if (m0 >= p.m) {
        return;
    }
    let g = lid3.z;
    let lid = lid3.x + lid3.y * WG_X;
    let nthreads = WG_X * WG_Y;
    // The ImageNet statistics, function-local: as module-scope composite
    // constants they come after the override-sized tile_mem in naga 30's
    // arenas, which its override processing then rejects as a forward
    // dependency.
    const MEAN = vec3<f32>(0.485, 0.456, 0.406);
    const STD = vec3<f32>(0.229, 0.224, 0.225);
    var acc: array<vec4<f32>, 8u>;
    let kr = split_range(k_rounds(p.kdim), ts.y);
    for (var rd = kr.x; rd < kr.y; rd++) {
        let k0 = (rd * SK + g) * BK;
        let tile_live = k0 < p.kdim;
        if (tile_live) {
            for (var i = lid; i < BM * BK; i += nthreads) {
                let it = scalar_item(i, BM);
                let r = it.x;
                let kk = it.y;
                let off = a_offset(m0 + r, k0 + kk);
                var v = 0.0;
                if (off != 0xffffffffu) {
                    // the byte of channel off % 3, normalised
                    let byte = extractBits(xu[off / 4u], (off % 4u) * 8u, 8u);
                    let c = off % 3u;
                    v = (f32(byte) / 255.0 - MEAN[c]) / STD[c];
                }
                store_a(g, r, kk, v);
            }
            load_b_scalar(g, n0, p.cout, p.kdim, k0, lid);
        }
        workgroupBarrier();
        if (tile_live) {
            accumulate(g, lid3.x, lid3.y, &acc);
        }
        workgroupBarrier();
    }
    reduce_k_groups(g, lid3.x, lid3.y, &acc);
    if (!split_k_finish(p.m, p.cout, ts, g, lid3.x, lid3.y, lin, &acc)) {
        return; // another workgroup of this tile finishes it (uniform)
    }
    epilogue(g, m0, n0, lid3.x, lid3.y, acc, p.m, p.cout);
}
