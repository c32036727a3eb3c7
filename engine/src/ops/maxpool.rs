//! Step 2's pooling: 3×3 max-pool, stride 2, padding 1 (ResNet's stem), HWC.

/// Pool `input` (`h×w×c`) into `out`; padding never wins the max (it is
/// -∞, as in PyTorch). Returns `(oh, ow)`.
pub fn maxpool_3x3_s2(
    input: &[f32],
    h: usize,
    w: usize,
    c: usize,
    out: &mut [f32],
) -> (usize, usize) {
    let (oh, ow) = (
        super::conv2d::conv_out_size(h, 3, 2, 1),
        super::conv2d::conv_out_size(w, 3, 2, 1),
    );
    assert_eq!(input.len(), h * w * c, "maxpool: input is not {h}×{w}×{c}");
    let out = &mut out[..oh * ow * c];
    out.fill(f32::NEG_INFINITY);
    for oy in 0..oh {
        for ox in 0..ow {
            let dst = &mut out[(oy * ow + ox) * c..(oy * ow + ox + 1) * c];
            for ky in 0..3 {
                let iy = (2 * oy + ky) as isize - 1;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                for kx in 0..3 {
                    let ix = (2 * ox + kx) as isize - 1;
                    if ix < 0 || ix >= w as isize {
                        continue;
                    }
                    let src = &input[(iy as usize * w + ix as usize) * c..][..c];
                    dst.iter_mut().zip(src).for_each(|(d, s)| *d = d.max(*s));
                }
            }
        }
    }
    (oh, ow)
}
