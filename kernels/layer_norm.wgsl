// LayerNorm and two-norm, mirroring `engine/src/ops/layer_norm.rs`: one
// kernel, two parameter sets chosen by token range. Row r of `[rows, d]`
// uses set 0 (gain, bias) when r < split and set 1 otherwise, so a plain
// LayerNorm is split == rows and the decoder's two-norm is split == L1.
//
// One workgroup per row: Welford row statistics (`common/welford.wgsl`,
// appended by the host), then the biased variance normalises the row.
// The rows are read in place order: flips never move tokens, and a norm is
// per-token, so no index map is needed here.

struct Params {
    rows: u32,
    d: u32,
    split: u32,
    eps: f32,
}

// Invocations per row; a power of two.
override WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
// [gain0 | bias0 | gain1 | bias1], d values each.
@group(0) @binding(2) var<storage, read> gb: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    let stats = row_stats(base, p.d, p.eps, lid);
    let mu = stats.x;
    let rstd = stats.y;
    let pset = select(2u * p.d, 0u, row < p.split);
    for (var j = lid; j < p.d; j += WG) {
        out[base + j] = (x[base + j] - mu) * rstd * gb[pset + j] + gb[pset + p.d + j];
    }
}
