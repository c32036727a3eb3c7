// Selective scan of the Mamba layer with everything around it fused,
// mirroring `engine/src/ops/selective_scan.rs` and `gate.rs`:
//
//     Δ[t,c]   = softplus(dr[t,:] · dt_proj.w[c,:] + dt_proj.b[c])   (dt_proj fused)
//     A[c,n]   = -exp(A_log[c,n])
//     s[t,c,n] = exp(Δ·A) · s[t-1,c,n] + Δ · B[t,n] · u[t,c]
//     y[t,c]   = Σ_n s[t,c,n] · C[t,n] + D[c] · u[t,c]
//     out[t,c] = y[t,c] · silu(g[t,c])
//
// over logical time t, where logical t lives at physical row `phys(t)` (the
// flips as an index map, see conv1d.wgsl); out is written at that row.
//
// This file reduces Σ_n over the LANES invocations of a channel with a tree
// in workgroup memory: the variant for devices without subgroup operations
// (selective_scan_subgroup.wgsl is the other). The layout, the staging and
// the phases are in common/scan.wgsl, which
// comes before this file in the module. Per chunk: stage,
// barrier, Δ, barrier, recurrence (each invocation stores its partial sum
// per token), barrier, log2(LANES) tree levels with a barrier each,
// epilogue, barrier. XW >= WG here: a token's row holds every partial.

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let c0 = (wid.x + wid.y * nwg.x) * CPW;
    let cl = lid / LANES;
    let j = lid % LANES;
    var a2 = load_a(c0 + cl, j);
    var s: array<f32, MAX_KPL>;
    for (var t0 = 0u; t0 < p.len; t0 += TCH) {
        let steps = min(TCH, p.len - t0);
        stage(lid, t0, steps);
        workgroupBarrier();
        deltas(lid, c0, t0, steps);
        workgroupBarrier();
        for (var tt = 0u; tt < steps; tt++) {
            s_x[tt * XW + lid] = step(tt, cl, j, &s, &a2);
        }
        workgroupBarrier();
        // Tree over the LANES partials of each (token, channel): at level m
        // entry jj < m adds entry jj + m; the adds of a level are spread
        // evenly over the workgroup.
        for (var m = LANES / 2u; m > 0u; m >>= 1u) {
            let sh = countTrailingZeros(m);
            for (var q = lid; q < steps * CPW * m; q += WG) {
                let jj = q & (m - 1u);
                let rest = q >> sh;
                let i = (rest / CPW) * XW + (rest % CPW) * LANES + jj;
                s_x[i] += s_x[i + m];
            }
            workgroupBarrier();
        }
        epilogue(lid, c0, t0, steps, LANES);
        workgroupBarrier();
    }
}
