// Selective scan of the Mamba layer with everything around it fused,
// mirroring `engine/src/ops/selective_scan.rs` and `gate.rs`:
//
//     Δ[t,c]   = softplus(dt[t,c])            (dt = dr @ dt_proj.wᵀ + bias)
//     A[c,n]   = -exp(A_log[c,n])
//     s[t,c,n] = exp(Δ·A) · s[t-1,c,n] + Δ · B[t,n] · u[t,c]
//     y[t,c]   = Σ_n s[t,c,n] · C[t,n] + D[c] · u[t,c]
//     out[t,c] = y[t,c] · silu(g[t,c])
//
// over logical time t, where logical t lives at physical row `phys(t)` (the
// flips as an index map, see conv1d.wgsl); out is written at that row.
//
// Layout: one invocation per (channel, state); a workgroup holds WG / N
// channels (WG a multiple of N). Each invocation carries its state in a
// register through the sequence. Time runs in chunks of TCH steps: every
// invocation writes s·C for TCH steps into workgroup memory, then the
// workgroup reduces over n for each (step, channel) of the chunk and writes
// the gated output — two barriers per chunk, not per step.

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
override TCH: u32 = 16u;

@group(0) @binding(0) var<uniform> p: Params;
// in_proj output [L, 2*d_inner]: xi then the gate g.
@group(0) @binding(1) var<storage, read> xz: array<f32>;
// conv1d + SiLU output [L, d_inner].
@group(0) @binding(2) var<storage, read> u: array<f32>;
// Δ before softplus [L, d_inner].
@group(0) @binding(3) var<storage, read> dt: array<f32>;
// x_proj output [L, R + 2N]: dr, B, C.
@group(0) @binding(4) var<storage, read> dbc: array<f32>;
// [A_log (d_inner*N) | D (d_inner)].
@group(0) @binding(5) var<storage, read> ad: array<f32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

var<workgroup> part: array<f32, TCH * WG>;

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
    let n_state = p.n_state;
    let per_wg = WG / n_state;
    let c0 = (wid.x + wid.y * nwg.x) * per_wg;
    let c = c0 + lid / n_state;
    let n = lid % n_state;
    let valid = c < p.d_inner && lid < per_wg * n_state;
    var a = 0.0;
    if (valid) {
        a = -exp(ad[c * n_state + n]);
    }
    var s = 0.0;
    for (var t0 = 0u; t0 < p.len; t0 += TCH) {
        let steps = min(TCH, p.len - t0);
        for (var tt = 0u; tt < steps; tt++) {
            var v = 0.0;
            if (valid) {
                let r = phys(t0 + tt);
                let delta = softplus(dt[r * p.d_inner + c]);
                let uu = u[r * p.d_inner + c];
                let b = dbc[r * p.ld_dbc + p.dt_rank + n];
                let cc = dbc[r * p.ld_dbc + p.dt_rank + n_state + n];
                s = exp(delta * a) * s + delta * b * uu;
                v = s * cc;
            }
            part[tt * WG + lid] = v;
        }
        workgroupBarrier();
        for (var q = lid; q < steps * per_wg; q += WG) {
            let tt = q / per_wg;
            let cl = q % per_wg;
            let ch = c0 + cl;
            if (ch < p.d_inner) {
                var y = 0.0;
                for (var k = 0u; k < n_state; k++) {
                    y += part[tt * WG + cl * n_state + k];
                }
                let r = phys(t0 + tt);
                let uu = u[r * p.d_inner + ch];
                y += ad[p.d_inner * n_state + ch] * uu;
                let g = xz[r * p.ld_xz + p.d_inner + ch];
                out[r * p.d_inner + ch] = y * (g / (1.0 + exp(-g)));
            }
        }
        workgroupBarrier();
    }
}
