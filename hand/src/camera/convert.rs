//! Camera buffers to the model's RGB8 frame: YUYV (YUY2, 4:2:2, BT.601
//! limited range, as UVC cameras send it) and MJPEG (each buffer one JPEG
//! image), then resized bilinearly to the model size.

use std::path::Path;

use autograsp_loaders::RgbFrame;

use super::CameraError;

/// Largest camera frame side accepted.
pub const MAX_CAMERA_SIDE: usize = 8192;

/// `(width, height)` checked: both 1 to [`MAX_CAMERA_SIDE`].
fn check_size(width: usize, height: usize) -> Result<(), CameraError> {
    if width == 0 || height == 0 || width > MAX_CAMERA_SIDE || height > MAX_CAMERA_SIDE {
        return Err(CameraError::Buffer(format!(
            "frame {width}×{height}: sides must be 1 to {MAX_CAMERA_SIDE}"
        )));
    }
    Ok(())
}

/// One BT.601 limited-range YCbCr sample to RGB8.
fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let c = (f32::from(y) - 16.0) * 1.164_383;
    let d = f32::from(cb) - 128.0;
    let e = f32::from(cr) - 128.0;
    let px = |v: f32| v.round().clamp(0.0, 255.0) as u8;
    [
        px(c + 1.596_027 * e),
        px(c - 0.391_762 * d - 0.812_968 * e),
        px(c + 2.017_232 * d),
    ]
}

/// A YUYV buffer (`Y0 U Y1 V` per pixel pair, rows `stride` bytes apart,
/// `stride ≥ 2·width`) of an even `width` to RGB8.
pub fn yuyv_to_rgb(
    buf: &[u8],
    width: usize,
    height: usize,
    stride: usize,
) -> Result<RgbFrame, CameraError> {
    check_size(width, height)?;
    if !width.is_multiple_of(2) {
        return Err(CameraError::Buffer(format!("YUYV width {width} is odd")));
    }
    let row = width * 2;
    let stride = if stride == 0 { row } else { stride };
    let needed = stride
        .checked_mul(height - 1)
        .and_then(|v| v.checked_add(row))
        .filter(|_| stride >= row)
        .ok_or_else(|| CameraError::Buffer(format!("YUYV stride {stride} for width {width}")))?;
    if buf.len() < needed {
        return Err(CameraError::Buffer(format!(
            "YUYV buffer of {} bytes, {width}×{height} needs {needed}",
            buf.len()
        )));
    }
    let mut data = vec![0u8; width * height * 3];
    for y in 0..height {
        let src = &buf[y * stride..y * stride + row];
        let dst = &mut data[y * width * 3..(y + 1) * width * 3];
        for (quad, out) in src.chunks_exact(4).zip(dst.chunks_exact_mut(6)) {
            let (y0, u, y1, v) = (quad[0], quad[1], quad[2], quad[3]);
            out[..3].copy_from_slice(&ycbcr_to_rgb(y0, u, v));
            out[3..].copy_from_slice(&ycbcr_to_rgb(y1, u, v));
        }
    }
    Ok(RgbFrame {
        width,
        height,
        data,
    })
}

/// An MJPEG buffer (one JPEG image; `bytes_used` of it filled) to RGB8,
/// with the loaders' limits on the decoded size checked from the header
/// first. `device` names the camera in errors.
pub fn mjpeg_to_rgb(device: &Path, buf: &[u8]) -> Result<RgbFrame, CameraError> {
    if buf.len() < 4 || buf[..3] != [0xff, 0xd8, 0xff] {
        return Err(CameraError::Buffer(
            "MJPEG buffer is not a JPEG image".into(),
        ));
    }
    let frame = autograsp_loaders::frame::decode_frame(device, buf)
        .map_err(|e| CameraError::Buffer(format!("MJPEG frame: {e}")))?;
    check_size(frame.width, frame.height)?;
    Ok(frame)
}

/// `frame` at the model's `width×height` (bilinear), unchanged when it
/// already is.
pub fn to_model_size(frame: RgbFrame, width: usize, height: usize) -> RgbFrame {
    frame.resized(width, height)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A YUYV buffer from RGB, the inverse transform (BT.601 limited).
    fn yuyv_of(rgb: &[[u8; 3]], width: usize, height: usize, pad: usize) -> Vec<u8> {
        let yuv = |p: [u8; 3]| {
            let (r, g, b) = (f32::from(p[0]), f32::from(p[1]), f32::from(p[2]));
            let y = 16.0 + 0.256_788 * r + 0.504_129 * g + 0.097_906 * b;
            let u = 128.0 - 0.148_223 * r - 0.290_993 * g + 0.439_216 * b;
            let v = 128.0 + 0.439_216 * r - 0.367_788 * g - 0.071_427 * b;
            (y.round() as u8, u.round() as u8, v.round() as u8)
        };
        let mut out = Vec::new();
        for yy in 0..height {
            for xx in (0..width).step_by(2) {
                let a = yuv(rgb[yy * width + xx]);
                let b = yuv(rgb[yy * width + xx + 1]);
                let u = ((u16::from(a.1) + u16::from(b.1)) / 2) as u8;
                let v = ((u16::from(a.2) + u16::from(b.2)) / 2) as u8;
                out.extend_from_slice(&[a.0, u, b.0, v]);
            }
            out.extend(std::iter::repeat_n(0xee, pad));
        }
        out
    }

    #[test]
    fn yuyv_round_trips_within_rounding() {
        let (w, h) = (4, 2);
        // Pairs share chroma, so each pair is one colour.
        let colours = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [128, 128, 128]];
        let rgb: Vec<[u8; 3]> = (0..w * h).map(|i| colours[(i / 2) % 4]).collect();
        for pad in [0, 8] {
            let buf = yuyv_of(&rgb, w, h, pad);
            let f = yuyv_to_rgb(&buf, w, h, w * 2 + pad).unwrap();
            assert_eq!((f.width, f.height), (w, h));
            for (i, want) in rgb.iter().enumerate() {
                for (c, w) in want.iter().enumerate() {
                    let got = f.data[i * 3 + c];
                    assert!(got.abs_diff(*w) <= 2, "pixel {i} channel {c}: {got} vs {w}");
                }
            }
        }
        // Black and white at the range ends.
        let f = yuyv_to_rgb(&[16, 128, 235, 128], 2, 1, 0).unwrap();
        assert_eq!(f.data, [0, 0, 0, 255, 255, 255]);
    }

    #[test]
    fn bad_yuyv_buffers_are_errors_not_panics() {
        assert!(yuyv_to_rgb(&[0; 7], 2, 2, 0).is_err(), "short");
        assert!(yuyv_to_rgb(&[0; 8], 3, 1, 0).is_err(), "odd width");
        assert!(yuyv_to_rgb(&[0; 8], 2, 2, 2).is_err(), "stride below a row");
        assert!(yuyv_to_rgb(&[0; 8], 0, 2, 0).is_err());
        assert!(yuyv_to_rgb(&[], usize::MAX / 2, 3, usize::MAX / 2).is_err());
    }

    #[test]
    fn mjpeg_decodes_and_resizes_to_the_model_size() {
        let img = image::RgbImage::from_fn(64, 48, |x, _| image::Rgb([(x * 4) as u8, 100, 200]));
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
            .encode_image(&img)
            .unwrap();
        let dev = Path::new("/dev/video9");
        let f = mjpeg_to_rgb(dev, &jpeg).unwrap();
        assert_eq!((f.width, f.height), (64, 48));
        let px = &f.data[(10 * 64 + 32) * 3..][..3];
        assert!(
            px[0].abs_diff(128) <= 6 && px[1].abs_diff(100) <= 6 && px[2].abs_diff(200) <= 6,
            "{px:?}"
        );
        let small = to_model_size(f, 32, 24);
        assert_eq!(
            (small.width, small.height, small.data.len()),
            (32, 24, 32 * 24 * 3)
        );
        assert!(
            mjpeg_to_rgb(dev, &jpeg[..jpeg.len() / 2]).is_err(),
            "truncated"
        );
        assert!(mjpeg_to_rgb(dev, b"not a jpeg").is_err());
        assert!(mjpeg_to_rgb(dev, &[]).is_err());
    }
}
