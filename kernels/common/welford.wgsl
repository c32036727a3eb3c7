// Row statistics and workgroup sums shared by layer_norm.wgsl and
// head.wgsl.
//
// The including kernel declares `override WG: u32` (invocations per
// workgroup, a power of two) and the input `x: array<f32>`. Every
// invocation of the workgroup must call these functions (they hold
// barriers).

var<workgroup> w_n: array<f32, WG>;
var<workgroup> w_mean: array<f32, WG>;
var<workgroup> w_m2: array<f32, WG>;

// (mean, 1/sqrt(biased variance + eps)) of x[base .. base + d]: each
// invocation runs Welford over a strided slice of the row, then the partial
// (count, mean, M2) triples are merged pairwise in workgroup memory (Chan et
// al.).
fn row_stats(base: u32, d: u32, eps: f32, lid: u32) -> vec2<f32> {
    var n = 0.0;
    var mean = 0.0;
    var m2 = 0.0;
    for (var j = lid; j < d; j += WG) {
        let v = x[base + j];
        n += 1.0;
        let delta = v - mean;
        mean += delta / n;
        m2 += delta * (v - mean);
    }
    w_n[lid] = n;
    w_mean[lid] = mean;
    w_m2[lid] = m2;
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) {
            let na = w_n[lid];
            let nb = w_n[lid + stride];
            let nab = na + nb;
            if (nb > 0.0) {
                let delta = w_mean[lid + stride] - w_mean[lid];
                w_mean[lid] = w_mean[lid] + delta * (nb / nab);
                w_m2[lid] = w_m2[lid] + w_m2[lid + stride] + delta * delta * (na * nb / nab);
                w_n[lid] = nab;
            }
        }
        workgroupBarrier();
    }
    return vec2<f32>(w_mean[0], inverseSqrt(w_m2[0] / f32(d) + eps));
}

// The sum of every invocation's `v`, returned to all of them (reuses w_n,
// which `row_stats` leaves free).
fn workgroup_sum(v: f32, lid: u32) -> f32 {
    w_n[lid] = v;
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) {
            w_n[lid] += w_n[lid + stride];
        }
        workgroupBarrier();
    }
    let s = w_n[0];
    workgroupBarrier();
    return s;
}
