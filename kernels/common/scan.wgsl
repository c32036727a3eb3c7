// kernels/common/scan.wgsl: the start of selective_scan.wgsl (reduction
// over the state in workgroup memory) and of selective_scan_subgroup.wgsl
// (reduction with subgroup operations), which follow it in one module.
//
// Layout: a workgroup scans CPW = WG / LANES channels. Each channel's state
// is split over LANES invocations (a power of two); invocation j of a
// channel holds the entries n = j, j + LANES, ... (KPL of them) in
// registers for the whole sequence, with A pre-scaled by log2(e) so that
// exp(Δ·A) = exp2(Δ·A·log2 e). Time runs in chunks of up to TCH tokens
// (the host sizes TCH so that the whole sequence is one chunk where the
// device's workgroup memory allows):
//   1. stage the chunk's B, C and dr rows in workgroup memory;
//   2. compute Δ = softplus(dr · dt_proj.w[c] + b[c]) and Δ·u once per
//      (token, channel), not once per state entry;
//   3. run the recurrence from workgroup memory, each invocation summing
//      s·C over its own entries; the entry file reduces over the LANES
//      invocations of a channel into y[t, c] at s_x[t * XW + RES * c];
//   4. add the D skip, apply the silu(g) gate and write out[t, c].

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

// Invocations per workgroup (a multiple of LANES).
override WG: u32 = 64u;
override N_STATE: u32 = 16u;
override DT_RANK: u32 = 16u;
// Invocations per channel: a power of two.
override LANES: u32 = 16u;
// Tokens staged per chunk.
override TCH: u32 = 16u;
// Row length of s_x: at least DT_RANK and the results per token.
override XW: u32 = 64u;
// State entries per invocation (at most MAX_KPL).
override KPL: u32 = (N_STATE + LANES - 1u) / LANES;
// Channels per workgroup.
override CPW: u32 = WG / LANES;

// (Every named override is declared before the workgroup arrays and
// functions, and this file comes first in the module: naga numbers the
// array sizes' anonymous overrides as it meets them, and its
// pipeline-constant pass fails on one numbered before a named override.)

// Most state entries one invocation holds (the register arrays' length;
// the host keeps KPL within it).
const MAX_KPL: u32 = 32u;
const LOG2E: f32 = 1.4426950408889634;
// dt_proj weights an invocation holds in registers at a time.
const MAX_R: u32 = 32u;

var<workgroup> s_b: array<f32, TCH * N_STATE>;
var<workgroup> s_c: array<f32, TCH * N_STATE>;
var<workgroup> s_delta: array<f32, TCH * CPW>;
var<workgroup> s_du: array<f32, TCH * CPW>;
// Per token: the dr row while Δ is computed (phase 2), then the per-channel
// results of the recurrence (phase 3); rows XW apart.
var<workgroup> s_x: array<f32, TCH * XW>;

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

// A·log2(e) for the entries of channel `c` that invocation `j` holds
// (zero for entries past N and channels past d_inner).
fn load_a(c: u32, j: u32) -> array<f32, MAX_KPL> {
    var a2: array<f32, MAX_KPL>;
    if (c < p.d_inner) {
        for (var k = 0u; k < KPL; k++) {
            let n = j + k * LANES;
            if (n < N_STATE) {
                a2[k] = -exp(ad[c * N_STATE + n]) * LOG2E;
            }
        }
    }
    return a2;
}

// Phase 1: B, C and dr of tokens t0 .. t0 + steps.
fn stage(lid: u32, t0: u32, steps: u32) {
    for (var q = lid; q < steps * N_STATE; q += WG) {
        let r = phys(t0 + q / N_STATE);
        let k = q % N_STATE;
        s_b[q] = dbc[r * p.ld_dbc + DT_RANK + k];
        s_c[q] = dbc[r * p.ld_dbc + DT_RANK + N_STATE + k];
    }
    for (var q = lid; q < steps * DT_RANK; q += WG) {
        let tt = q / DT_RANK;
        let k = q % DT_RANK;
        s_x[tt * XW + k] = dbc[phys(t0 + tt) * p.ld_dbc + k];
    }
}

// Phase 2: Δ and Δ·u once per (token, channel) of the workgroup. An
// invocation always serves the same channel slot (WG is a multiple of
// CPW), so it reads that channel's dt_proj row into registers once per
// block of MAX_R and reuses it for all its tokens, accumulating in s_delta.
fn deltas(lid: u32, c0: u32, t0: u32, steps: u32) {
    let ch = c0 + lid % CPW;
    let live = ch < p.d_inner;
    for (var k0 = 0u; k0 < DT_RANK; k0 += MAX_R) {
        var w: array<f32, MAX_R>;
        if (live) {
            for (var k = 0u; k < MAX_R; k++) {
                if (k0 + k < DT_RANK) {
                    w[k] = f32(dtw[ch * DT_RANK + k0 + k]);
                }
            }
        }
        for (var q = lid; q < steps * CPW; q += WG) {
            let row = (q / CPW) * XW + k0;
            var v = 0.0;
            if (k0 == 0u) {
                v = ad[p.d_inner * (N_STATE + 1u) + min(ch, p.d_inner - 1u)];
            } else {
                v = s_delta[q];
            }
            for (var k = 0u; k < MAX_R; k++) {
                if (k0 + k < DT_RANK) {
                    v += s_x[row + k] * w[k];
                }
            }
            s_delta[q] = v;
        }
    }
    for (var q = lid; q < steps * CPW; q += WG) {
        var delta = 0.0;
        var du = 0.0;
        if (live) {
            delta = softplus(s_delta[q]);
            du = delta * u[phys(t0 + q / CPW) * p.d_inner + ch];
        }
        s_delta[q] = delta;
        s_du[q] = du;
    }
}

// Phase 3, one token: advance the invocation's entries of channel slot
// `cl` by token `tt` of the chunk and return their Σ s·C.
fn step(
    tt: u32,
    cl: u32,
    j: u32,
    s: ptr<function, array<f32, MAX_KPL>>,
    a2: ptr<function, array<f32, MAX_KPL>>,
) -> f32 {
    let i = tt * CPW + cl;
    let dl = s_delta[i];
    let du = s_du[i];
    var v = 0.0;
    for (var k = 0u; k < KPL; k++) {
        let n = j + k * LANES;
        if (n < N_STATE) {
            let e = exp2(dl * (*a2)[k]);
            (*s)[k] = e * (*s)[k] + du * s_b[tt * N_STATE + n];
            v += (*s)[k] * s_c[tt * N_STATE + n];
        }
    }
    return v;
}

// Phase 4: y = result + D·u, gated by silu(g), written at the token's
// physical row; the result of slot c is at s_x[tt * XW + res * c].
fn epilogue(lid: u32, c0: u32, t0: u32, steps: u32, res: u32) {
    for (var q = lid; q < steps * CPW; q += WG) {
        let tt = q / CPW;
        let cq = q % CPW;
        let ch = c0 + cq;
        if (ch < p.d_inner) {
            let r = phys(t0 + tt);
            let y = s_x[tt * XW + res * cq] + ad[p.d_inner * N_STATE + ch] * u[r * p.d_inner + ch];
            let g = xz[r * p.ld_xz + p.d_inner + ch];
            out[r * p.d_inner + ch] = y * (g / (1.0 + exp(-g)));
        }
    }
}
