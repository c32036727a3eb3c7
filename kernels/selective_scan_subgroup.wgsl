// The selective scan (see selective_scan.wgsl for what it computes) with
// the reduction over the state done by subgroup operations: the variant
// for devices with `Features::SUBGROUP`. Layout, staging and phases are in
// common/scan.wgsl, which
// comes before this file in the module.
//
// (naga 30 rejects WGSL's `enable subgroups;` as not yet implemented; it
// accepts the subgroup builtins when the device has the feature, so the
// host builds this module only then.)
//
// Invocations are numbered in subgroup order, g = subgroup_id ·
// subgroup_size + subgroup_invocation_id, and channel slot g / LANES takes
// the LANES consecutive lanes g % LANES. The host keeps LANES at most the
// adapter's smallest subgroup size (and MAX_LANES) and WG a multiple of its
// largest, so a channel's lanes never straddle two subgroups whichever
// size the driver picks.
//
// The sum over the state is reduced LANES tokens at a time: each
// invocation keeps its partial sums of LANES consecutive tokens in
// registers, then a transposing butterfly of subgroupShuffleXor (at mask
// m, the lane whose bit m is clear keeps the lower half of its tokens and
// sends the upper half, its partner the reverse) leaves lane j with the
// channel's total of token j: LANES - 1 shuffles for LANES tokens rather
// than log2(LANES) per token, and every lane stores one result. The
// partial sums of different tokens are independent, so the recurrence
// does not wait on the shuffles. Barriers per chunk: 4, independent of
// the chunk length and of N.

const MAX_LANES: u32 = 32u;

// v[i] is this invocation's share of token i (i < LANES); returns the
// channel's total of token j, this invocation's lane.
fn transpose_reduce(v: ptr<function, array<f32, MAX_LANES>>, j: u32) -> f32 {
    for (var m = LANES / 2u; m > 0u; m >>= 1u) {
        let upper = (j & m) != 0u;
        for (var i = 0u; i < m; i++) {
            let lo = (*v)[i];
            let hi = (*v)[i + m];
            (*v)[i] = select(lo, hi, upper) + subgroupShuffleXor(select(hi, lo, upper), m);
        }
    }
    return (*v)[0];
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(subgroup_id) sg_id: u32,
    @builtin(subgroup_size) sg_size: u32,
    @builtin(subgroup_invocation_id) sg_lane: u32,
) {
    let c0 = (wid.x + wid.y * nwg.x) * CPW;
    let g = sg_id * sg_size + sg_lane;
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
            let y = transpose_reduce(&v, j);
            if (g < WG && g0 + j < steps) {
                s_x[(g0 + j) * XW + cl] = y;
            }
        }
        workgroupBarrier();
        epilogue(lid, c0, t0, steps, 1u);
        workgroupBarrier();
    }
}
