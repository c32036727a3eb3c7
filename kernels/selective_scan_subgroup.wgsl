// The selective scan (see selective_scan.wgsl for what it computes) with
// the reduction over the state done by subgroup operations: the variant
// for devices with `Features::SUBGROUP`. Layout, staging and phases are in
// common/scan.wgsl, the butterfly over the state in common/scan_lanes.wgsl,
// which come before this file in the module.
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

fn lane_shuffle_xor(x: f32, m: u32, g: u32) -> f32 {
    return subgroupShuffleXor(x, m);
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
    scan_lanes(lid, c0, sg_id * sg_size + sg_lane);
}
