// Action head, mirroring `engine/src/ops/head.rs`: for each of the k action
// tokens (rows first_row.. of the residual stream; conditional flips never
// move them),
//
//     a_norm = action_head(LayerNorm_head(x))     (J values)
//     a      = a_norm * action_std + action_mean
//
// One workgroup per action token: Welford LayerNorm (`common/welford.wgsl`),
// the normalised row kept in workgroup memory, then one reduced dot product
// per joint. Output: a_norm [k, J] then a [k, J].

struct Params {
    first_row: u32,
    d: u32,
    joints: u32,
    chunk: u32,
    eps: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Invocations per token; a power of two.
override WG: u32 = 64u;
// d (workgroup memory for the normalised row).
override D: u32 = 512u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
// head_norm gain [d] | bias [d] | action_head.weight [J, d] | bias [J] | action_mean [J] | action_std [J].
@group(0) @binding(2) var<storage, read> prm: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

var<workgroup> xs: array<f32, D>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let tok = wid.x + wid.y * nwg.x;
    if (tok >= p.chunk) {
        return;
    }
    let d = p.d;
    let base = (p.first_row + tok) * d;
    let stats = row_stats(base, d, p.eps, lid);
    let mu = stats.x;
    let rstd = stats.y;
    for (var j = lid; j < d; j += WG) {
        xs[j] = (x[base + j] - mu) * rstd * prm[j] + prm[d + j];
    }
    workgroupBarrier();
    let wo = 2u * d;
    let bo = wo + p.joints * d;
    for (var jt = 0u; jt < p.joints; jt++) {
        var s = 0.0;
        for (var j = lid; j < d; j += WG) {
            s += xs[j] * prm[wo + jt * d + j];
        }
        let total = workgroup_sum(s, lid);
        if (lid == 0u) {
            let a = total + prm[bo + jt];
            out[tok * p.joints + jt] = a;
            out[p.chunk * p.joints + tok * p.joints + jt] =
                a * prm[bo + 2u * p.joints + jt] + prm[bo + p.joints + jt];
        }
    }
}
