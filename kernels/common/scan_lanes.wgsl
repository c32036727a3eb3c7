// kernels/common/scan_lanes.wgsl: the reduction over the state of
// selective_scan_subgroup.wgsl (shuffles in subgroups) and
// selective_scan_emulated.wgsl (the same butterfly with its shuffles
// through workgroup memory, so that its 16- and 32-lane widths run where
// the device's subgroups are narrower, e.g. lavapipe's 8). It follows
// common/scan.wgsl in the module; the entry file defines
// `fn lane_shuffle_xor(x: f32, m: u32, g: u32) -> f32`, the value of `x`
// at invocation g ^ m of the channel's lanes, and numbers the invocations
// g (see selective_scan_subgroup.wgsl for the layout).
//
// The sum over the state is reduced LANES tokens at a time: each
// invocation keeps its partial sums of LANES consecutive tokens in
// registers, then a transposing butterfly of lane_shuffle_xor (at mask
// m, the lane whose bit m is clear keeps the lower half of its tokens and
// sends the upper half, its partner the reverse) leaves lane j with the
// channel's total of token j: LANES - 1 shuffles for LANES tokens rather
// than log2(LANES) per token, and every lane stores one result. The
// partial sums of different tokens are independent, so the recurrence
// does not wait on the shuffles. Barriers per chunk: 4, independent of
// the chunk length and of N (plus two per shuffle when emulated).

const MAX_LANES: u32 = 32u;

// v[i] is this invocation's share of token i (i < LANES); returns the
// channel's total of token j, this invocation's lane (g its number).
fn transpose_reduce(v: ptr<function, array<f32, MAX_LANES>>, j: u32, g: u32) -> f32 {
    for (var m = LANES / 2u; m > 0u; m >>= 1u) {
        let upper = (j & m) != 0u;
        for (var i = 0u; i < m; i++) {
            let lo = (*v)[i];
            let hi = (*v)[i + m];
            (*v)[i] = select(lo, hi, upper) + lane_shuffle_xor(select(hi, lo, upper), m, g);
        }
    }
    return (*v)[0];
}

// The scan of the workgroup's channels from c0 by invocation g (lid: its
// local index): stage, Δ, the recurrence with the butterfly, epilogue.
fn scan_lanes(lid: u32, c0: u32, g: u32) {
    // g < WG by construction; the guard keeps every index in bounds.
    let cl = min(g / LANES, CPW - 1u);
    let j = g % LANES;
    var a2 = load_a(c0 + cl, j);
    var s: array<f32, MAX_KPL>;
    for (var t0 = 0u; t0 < p.len; t0 += TCH) {
        let steps = min(TCH, p.len - t0);
        stage(lid, t0, steps);
        workgroupBarrier();
        deltas(lid, c0, t0, steps);
        workgroupBarrier();
        for (var g0 = 0u; g0 < steps; g0 += LANES) {
            var v: array<f32, MAX_LANES>;
            for (var i = 0u; i < LANES; i++) {
                if (g0 + i < steps) {
                    v[i] = step(g0 + i, cl, j, &s, &a2);
                }
            }
            let y = transpose_reduce(&v, j, g);
            if (g < WG && g0 + j < steps) {
                s_x[(g0 + j) * XW + cl] = y;
            }
        }
        workgroupBarrier();
        epilogue(lid, c0, t0, steps, 1u);
        workgroupBarrier();
    }
}
