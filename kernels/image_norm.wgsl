// ImageNet normalisation of an RGB8 HWC frame, mirroring
// `engine/src/ops/image_norm.rs`: out[i] = (byte[i] / 255 - mean[c]) / std[c]
// with c = i % 3. The frame arrives as little-endian bytes packed four to a
// u32. One invocation per output value; workgroups numbered linearly.

struct Params {
    len: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

override WG: u32 = 256u;

const MEAN = vec3<f32>(0.485, 0.456, 0.406);
const STD = vec3<f32>(0.229, 0.224, 0.225);

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> frame: array<u32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    if (i >= p.len) {
        return;
    }
    let byte = extractBits(frame[i / 4u], (i % 4u) * 8u, 8u);
    let c = i % 3u;
    out[i] = (f32(byte) / 255.0 - MEAN[c]) / STD[c];
}
