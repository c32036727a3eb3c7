// Max pooling over HWC activations, mirroring `engine/src/ops/maxpool.rs`
// (ResNet's 3x3, stride 2, padding 1: padded cells never win, as in PyTorch).
// One invocation per output element; workgroups numbered linearly so the
// host can fold large grids onto 2-D.

struct Params {
    h: u32,
    w: u32,
    c: u32,
    ho: u32,
    wo: u32,
    kernel: u32,
    stride: u32,
    pad: u32,
}

override WG: u32 = 256u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn main(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * WG + lid;
    if (i >= p.ho * p.wo * p.c) {
        return;
    }
    let ch = i % p.c;
    let pix = i / p.c;
    let oy = pix / p.wo;
    let ox = pix % p.wo;
    var m = -3.4028235e38;
    for (var ky = 0u; ky < p.kernel; ky++) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad);
        if (iy < 0 || iy >= i32(p.h)) {
            continue;
        }
        for (var kx = 0u; kx < p.kernel; kx++) {
            let ix = i32(ox * p.stride + kx) - i32(p.pad);
            if (ix < 0 || ix >= i32(p.w)) {
                continue;
            }
            m = max(m, x[(u32(iy) * p.w + u32(ix)) * p.c + ch]);
        }
    }
    out[i] = m;
}
