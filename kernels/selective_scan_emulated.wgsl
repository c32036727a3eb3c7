// The selective scan of selective_scan_subgroup.wgsl with its subgroup
// shuffles emulated through workgroup memory: the same butterfly
// (common/scan_lanes.wgsl) at any LANES up to 32 on any device, so that the
// 16- and 32-lane widths NVIDIA's subgroups get are tested where the
// device's subgroups are narrower (lavapipe's 8). A test kernel: slower
// than both real variants (two barriers per shuffle), never planned by
// ScanPlan::choose. Invocation g = local_invocation_index; channel slot
// g / LANES takes lanes g % LANES, as in the subgroup variant.

// One value per invocation for the exchange of a shuffle.
var<workgroup> xch: array<f32, WG>;

// The value of x at invocation g ^ m (every invocation calls it: uniform
// control flow, as subgroupShuffleXor in the subgroup variant).
fn lane_shuffle_xor(x: f32, m: u32, g: u32) -> f32 {
    xch[g] = x;
    workgroupBarrier();
    let y = xch[g ^ m];
    workgroupBarrier();
    return y;
}

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let c0 = (wid.x + wid.y * nwg.x) * CPW;
    scan_lanes(lid, c0, lid);
}
