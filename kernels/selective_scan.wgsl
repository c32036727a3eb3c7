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
// Layout: one invocation per (channel, state); a workgroup holds
// CPW = WG / N_STATE channels. Each invocation carries its state in a
// register through the sequence. Time runs in chunks of TCH steps:
//   1. the workgroup stages the chunk's dr, B and C rows, then computes
//      Δ = softplus(dt_proj(dr)) and Δ·u once per (step, channel) — not once
//      per state — into workgroup memory;
//   2. each invocation runs the TCH recurrence steps from workgroup memory
//      (no global-memory latency on the sequential path) and writes s·C;
//   3. the workgroup reduces over n for each (step, channel) and writes the
//      gated output.
// Four barriers per chunk, none per step.

struct Params {
    len: u32,
    d_inner: u32,
    n_state: u32,
    dt_rank: u32,
    ld_xz: u32,
    ld_dbc: u32,
    l_rev: u32,
    rev: u32,
}

override WG: u32 = 64u;
override N_STATE: u32 = 16u;
override DT_RANK: u32 = 16u;
override TCH: u32 = 16u;
override CPW: u32 = WG / N_STATE;

@group(0) @binding(0) var<uniform> p: Params;
// in_proj output [L, 2*d_inner]: xi then the gate g.
@group(0) @binding(1) var<storage, read> xz: array<f32>;
// conv1d + SiLU output [L, d_inner].
@group(0) @binding(2) var<storage, read> u: array<f32>;
// dt_proj.weight [d_inner, R] in the stored dtype `wt`.
@group(0) @binding(3) var<storage, read> dtw: array<wt>;
// x_proj output [L, R + 2N]: dr, B, C.
@group(0) @binding(4) var<storage, read> dbc: array<f32>;
// [A_log (d_inner*N) | D (d_inner) | dt_proj.bias (d_inner)].
@group(0) @binding(5) var<storage, read> ad: array<f32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

var<workgroup> part: array<f32, TCH * WG>;
var<workgroup> s_delta: array<f32, TCH * CPW>;
var<workgroup> s_du: array<f32, TCH * CPW>;
var<workgroup> s_b: array<f32, TCH * N_STATE>;
var<workgroup> s_c: array<f32, TCH * N_STATE>;
var<workgroup> s_dr: array<f32, TCH * DT_RANK>;

fn phys(t: u32) -> u32 {
    if (p.rev != 0u && t < p.l_rev) {
        return p.l_rev - 1u - t;
    }
    return t;
}

fn softplus(v: f32) -> f32 {
    if (v > 20.0) {
        return v;
    }
    return log(1.0 + exp(v));
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let c0 = (wid.x + wid.y * nwg.x) * CPW;
    let cl = lid / N_STATE;
    let c = c0 + cl;
    let n = lid % N_STATE;
    let valid = c < p.d_inner && lid < CPW * N_STATE;
    var a = 0.0;
    if (valid) {
        a = -exp(ad[c * N_STATE + n]);
    }
    var s = 0.0;
    for (var t0 = 0u; t0 < p.len; t0 += TCH) {
        let steps = min(TCH, p.len - t0);
        // 1. Stage the chunk's inputs: dr, B, C rows, then Δ and Δ·u.
        for (var q = lid; q < steps * N_STATE; q += WG) {
            let r = phys(t0 + q / N_STATE);
            let k = q % N_STATE;
            s_b[q] = dbc[r * p.ld_dbc + DT_RANK + k];
            s_c[q] = dbc[r * p.ld_dbc + DT_RANK + N_STATE + k];
        }
        for (var q = lid; q < steps * DT_RANK; q += WG) {
            s_dr[q] = dbc[phys(t0 + q / DT_RANK) * p.ld_dbc + q % DT_RANK];
        }
        workgroupBarrier();
        for (var q = lid; q < steps * CPW; q += WG) {
            let tt = q / CPW;
            let ch = c0 + q % CPW;
            var delta = 0.0;
            var du = 0.0;
            if (ch < p.d_inner) {
                var v = ad[p.d_inner * (N_STATE + 1u) + ch];
                for (var k = 0u; k < DT_RANK; k++) {
                    v += s_dr[tt * DT_RANK + k] * f32(dtw[ch * DT_RANK + k]);
                }
                delta = softplus(v);
                du = delta * u[phys(t0 + tt) * p.d_inner + ch];
            }
            s_delta[q] = delta;
            s_du[q] = du;
        }
        workgroupBarrier();
        // 2. The recurrence, from workgroup memory.
        for (var tt = 0u; tt < steps; tt++) {
            var v = 0.0;
            if (valid) {
                let i = tt * CPW + cl;
                s = exp(s_delta[i] * a) * s + s_du[i] * s_b[tt * N_STATE + n];
                v = s * s_c[tt * N_STATE + n];
            }
            part[tt * WG + lid] = v;
        }
        workgroupBarrier();
        // 3. Reduce over n, D skip, gate.
        for (var q = lid; q < steps * CPW; q += WG) {
            let tt = q / CPW;
            let cq = q % CPW;
            let ch = c0 + cq;
            if (ch < p.d_inner) {
                var y = 0.0;
                for (var k = 0u; k < N_STATE; k++) {
                    y += part[tt * WG + cq * N_STATE + k];
                }
                let r = phys(t0 + tt);
                y += ad[p.d_inner * N_STATE + ch] * u[r * p.d_inner + ch];
                let g = xz[r * p.ld_xz + p.d_inner + ch];
                out[r * p.d_inner + ch] = y * (g / (1.0 + exp(-g)));
            }
        }
        workgroupBarrier();
    }
}
