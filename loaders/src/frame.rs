//! Camera frames: PNG or JPEG decoded to RGB8 and resized (bilinear) to the
//! model's input size. ImageNet normalisation is the model's first step and
//! lives with the engine's ops.

use std::path::Path;

use image::RgbImage;
use image::imageops::FilterType;

use crate::bounded::read_bounded;
use crate::error::LoadError;

/// An RGB8 frame, row-major `H×W×3`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbFrame {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `height*width*3` bytes, row-major, RGB interleaved.
    pub data: Vec<u8>,
}

impl RgbFrame {
    /// Wrap an RGB8 image.
    pub fn from_image(img: RgbImage) -> Self {
        Self {
            width: img.width() as usize,
            height: img.height() as usize,
            data: img.into_raw(),
        }
    }

    /// This frame at `width×height`: unchanged when it already is that size,
    /// otherwise resized with a bilinear (triangle) filter.
    pub fn resized(self, width: usize, height: usize) -> Self {
        if self.width == width && self.height == height {
            return self;
        }
        let img = RgbImage::from_raw(self.width as u32, self.height as u32, self.data)
            .expect("RgbFrame invariant: data is height*width*3 bytes");
        Self::from_image(image::imageops::resize(
            &img,
            width as u32,
            height as u32,
            FilterType::Triangle,
        ))
    }
}

/// Largest image file read, in bytes (64 MiB).
pub const MAX_FRAME_FILE_BYTES: u64 = 64 << 20;
/// Largest decoded image side (rows or columns), checked from the header
/// before decoding.
pub const MAX_FRAME_SIDE: u32 = 8192;
/// Largest decoded pixel count (32 Mi pixels, e.g. 8192×4096; 96 MiB as
/// RGB8), checked from the header before decoding.
pub const MAX_FRAME_PIXELS: u64 = 32 << 20;

/// The image formats a frame may be in, told apart by their first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFormat {
    /// PNG (`89 50 4E 47 0D 0A 1A 0A`).
    Png,
    /// JPEG (`FF D8 FF`).
    Jpeg,
}

impl FrameFormat {
    /// The format of `bytes` from their magic number, whatever the file is
    /// called; `None` for anything that is neither PNG nor JPEG.
    pub fn detect(bytes: &[u8]) -> Option<Self> {
        if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Some(FrameFormat::Png)
        } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Some(FrameFormat::Jpeg)
        } else {
            None
        }
    }

    fn image_format(self) -> image::ImageFormat {
        match self {
            FrameFormat::Png => image::ImageFormat::Png,
            FrameFormat::Jpeg => image::ImageFormat::Jpeg,
        }
    }
}

/// Why a PNG's chunk sequence is incomplete, if it is: every chunk must lie
/// within the data and the sequence must reach `IEND`.
fn png_truncation(bytes: &[u8]) -> Option<String> {
    let mut pos = 8usize;
    loop {
        let Some(header) = bytes.get(pos..pos + 8) else {
            return Some(format!(
                "truncated PNG: the data ends at byte {} before the IEND chunk",
                bytes.len()
            ));
        };
        let len = u32::from_be_bytes([header[0], header[1], header[2], header[3]]) as usize;
        let kind = &header[4..8];
        // Chunk: length, type, data, CRC.
        let end = pos.saturating_add(12).saturating_add(len);
        if end > bytes.len() {
            return Some(format!(
                "truncated PNG: chunk {:?} at byte {pos} needs {len} bytes of data, the file ends at byte {}",
                String::from_utf8_lossy(kind),
                bytes.len()
            ));
        }
        if kind == b"IEND" {
            return None;
        }
        pos = end;
    }
}

/// Why a JPEG's marker sequence is incomplete, if it is: it is walked
/// segment by segment (the entropy-coded data after each start-of-scan up to
/// the next marker) and must reach the end-of-image marker `FF D9`. An
/// embedded thumbnail's `FF D9` sits inside an APP segment and does not
/// count.
fn jpeg_truncation(bytes: &[u8]) -> Option<String> {
    jpeg_end(bytes).err()
}

/// Walk a JPEG's markers as [`jpeg_truncation`] says; the byte offset of
/// its end-of-image marker (the `FF` that starts it), or why it has none.
fn jpeg_end(bytes: &[u8]) -> Result<usize, String> {
    let truncated = |at: usize| {
        Err(format!(
            "truncated JPEG: no end-of-image marker (FF D9); the data ends at byte {at}"
        ))
    };
    let mut pos = 2usize; // after SOI
    loop {
        // A marker: 0xFF, optional 0xFF fill bytes, then the code.
        if bytes.get(pos) != Some(&0xFF) {
            return match bytes.get(pos) {
                None => truncated(bytes.len()),
                Some(b) => Err(format!(
                    "corrupt JPEG: expected a marker at byte {pos}, found {b:#04x}"
                )),
            };
        }
        let marker_start = pos;
        while bytes.get(pos) == Some(&0xFF) {
            pos += 1;
        }
        let Some(&code) = bytes.get(pos) else {
            return truncated(bytes.len());
        };
        pos += 1;
        match code {
            0xD9 => return Ok(marker_start),
            // Standalone markers: TEM, RSTn.
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let Some(len) = bytes.get(pos..pos + 2) else {
            return truncated(bytes.len());
        };
        let len = u16::from_be_bytes([len[0], len[1]]) as usize;
        if len < 2 {
            return Err(format!("corrupt JPEG: segment length {len} at byte {pos}"));
        }
        pos += len;
        if pos > bytes.len() {
            return truncated(bytes.len());
        }
        if code == 0xDA {
            // Entropy-coded data: up to a marker other than a stuffed
            // 0xFF00 or a restart marker.
            loop {
                match (bytes.get(pos), bytes.get(pos + 1)) {
                    (None, _) | (Some(_), None) => return truncated(bytes.len()),
                    (Some(0xFF), Some(0x00 | 0xD0..=0xD7)) => pos += 2,
                    (Some(0xFF), Some(0xFF)) => pos += 1,
                    (Some(0xFF), Some(_)) => break,
                    _ => pos += 1,
                }
            }
        }
    }
}

/// A decoder's message on one line (some end theirs with a newline).
fn one_line(e: &image::ImageError) -> String {
    e.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

/// Decode PNG or JPEG `bytes` (the contents of `path`, which names it in
/// errors) to RGB8. The format comes from the content, not the name; the
/// header's dimensions are checked against [`MAX_FRAME_SIDE`] and
/// [`MAX_FRAME_PIXELS`] before anything is decoded; a truncated file is an
/// error, not a partly grey frame.
pub fn decode_frame(path: &Path, bytes: &[u8]) -> Result<RgbFrame, LoadError> {
    let err = |reason: String| LoadError::Image {
        path: path.to_path_buf(),
        reason,
    };
    let format = FrameFormat::detect(bytes).ok_or_else(|| {
        err("not a PNG or JPEG file (the content has neither magic number)".into())
    })?;
    let truncation = match format {
        FrameFormat::Png => png_truncation(bytes),
        FrameFormat::Jpeg => jpeg_truncation(bytes),
    };
    if let Some(reason) = truncation {
        return Err(err(reason));
    }
    if format == FrameFormat::Jpeg {
        return decode_jpeg(bytes).map_err(err);
    }

    let reader =
        || image::ImageReader::with_format(std::io::Cursor::new(bytes), format.image_format());
    // Only the header is read here.
    let (w, h) = reader().into_dimensions().map_err(|e| err(one_line(&e)))?;
    if w > MAX_FRAME_SIDE || h > MAX_FRAME_SIDE || u64::from(w) * u64::from(h) > MAX_FRAME_PIXELS {
        return Err(err(format!(
            "{w}×{h} pixels exceeds the frame limit ({MAX_FRAME_SIDE} per side, {MAX_FRAME_PIXELS} pixels); not decoded"
        )));
    }
    let mut decoder = reader();
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_FRAME_SIDE);
    limits.max_image_height = Some(MAX_FRAME_SIDE);
    // The RGB8 output plus the decoder's own buffers.
    limits.max_alloc = Some(MAX_FRAME_PIXELS * 8);
    decoder.limits(limits);
    let decoder = decoder.into_decoder().map_err(|e| err(one_line(&e)))?;
    decode_png_fallibly(decoder, w as usize, h as usize).map_err(err)
}

/// Reserves `n` bytes without aborting on failure: the sizes come from the
/// file, and a failed allocation must be an error, not an abort with the
/// hand closed.
fn reserve(n: u64, what: &str) -> Result<Vec<u8>, String> {
    let mut v = Vec::new();
    usize::try_from(n)
        .ok()
        .and_then(|n| v.try_reserve_exact(n).ok())
        .ok_or_else(|| format!("cannot allocate {n} bytes for the {what}; not decoded"))?;
    Ok(v)
}

/// Decodes a PNG into buffers reserved fallibly, then converts it to RGB8
/// (gray replicated, alpha dropped, 16-bit values rounded to 8, as
/// `image`'s `to_rgb8` does).
fn decode_png_fallibly(
    decoder: impl image::ImageDecoder,
    w: usize,
    h: usize,
) -> Result<RgbFrame, String> {
    use image::ColorType as C;
    let color = decoder.color_type();
    let total = decoder.total_bytes();
    let mut raw = reserve(total, "decoded frame")?;
    raw.resize(total as usize, 0);
    decoder.read_image(&mut raw).map_err(|e| one_line(&e))?;
    let pixels = w.checked_mul(h).ok_or("frame size overflows")?;
    let mut rgb = reserve(pixels as u64 * 3, "RGB frame")?;
    let u16_at = |i: usize| u16::from_ne_bytes([raw[2 * i], raw[2 * i + 1]]);
    let to8 = |v: u16| ((u32::from(v) + 128) / 257) as u8;
    let f32_at = |i: usize| {
        let v = f32::from_ne_bytes([raw[4 * i], raw[4 * i + 1], raw[4 * i + 2], raw[4 * i + 3]]);
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    let (channels, kind) = match color {
        C::L8 => (1, 8),
        C::La8 => (2, 8),
        C::Rgb8 => (3, 8),
        C::Rgba8 => (4, 8),
        C::L16 => (1, 16),
        C::La16 => (2, 16),
        C::Rgb16 => (3, 16),
        C::Rgba16 => (4, 16),
        C::Rgb32F => (3, 32),
        C::Rgba32F => (4, 32),
        other => return Err(format!("unsupported PNG colour type {other:?}")),
    };
    let needed = pixels
        .checked_mul(channels * kind / 8)
        .ok_or("frame size overflows")?;
    if raw.len() != needed {
        return Err(format!(
            "the decoder gave {} bytes, expected {needed}",
            raw.len()
        ));
    }
    for p in 0..pixels {
        let sample = |c: usize| {
            let i = p * channels + c;
            match kind {
                8 => raw[i],
                16 => to8(u16_at(i)),
                _ => f32_at(i),
            }
        };
        if channels < 3 {
            let g = sample(0);
            rgb.extend_from_slice(&[g, g, g]);
        } else {
            rgb.extend_from_slice(&[sample(0), sample(1), sample(2)]);
        }
    }
    Ok(RgbFrame {
        width: w,
        height: h,
        data: rgb,
    })
}

/// Stuffed `FF 00` pairs (8 one-bits each) put before a JPEG's
/// end-of-image marker by [`decode_jpeg`]: 512 bits, more than any run of
/// Huffman codes needs to reach an invalid all-ones code.
const JPEG_ONES_PAIRS: usize = 64;

/// Decode a JPEG to RGB8 with zune-jpeg (the decoder `image` wraps) in
/// strict mode; the header's size is checked against the frame limits
/// before anything is decoded.
///
/// A scan cut short is an error even with an end-of-image marker appended
/// (the decoder would read zeros after the marker and return a plausible
/// frame): the entropy-coded data is decoded with one-bits put before the
/// marker. A complete scan never reads them (a scan ends on its last MCU,
/// padded with one-bits anyway), so its pixels are unchanged; a cut one
/// reads them as Huffman codes and meets the all-ones code, which JPEG
/// never assigns, and strict mode makes that an error. A cut inside the
/// very last code's bits can still go unseen.
fn decode_jpeg(bytes: &[u8]) -> Result<RgbFrame, String> {
    let end = jpeg_end(bytes)?;
    let mut padded = Vec::new();
    padded
        .try_reserve_exact(bytes.len() + 2 * JPEG_ONES_PAIRS)
        .map_err(|_| "cannot allocate the JPEG's bytes".to_string())?;
    padded.extend_from_slice(&bytes[..end]);
    for _ in 0..JPEG_ONES_PAIRS {
        padded.extend_from_slice(&[0xFF, 0x00]);
    }
    padded.extend_from_slice(&bytes[end..]);
    let bytes = padded.as_slice();
    use zune_core::bytestream::ZCursor;
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .set_max_width(MAX_FRAME_SIDE as usize)
        .set_max_height(MAX_FRAME_SIDE as usize)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    let one_line = |e: zune_jpeg::errors::DecodeErrors| {
        e.to_string()
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
    };
    decoder.decode_headers().map_err(one_line)?;
    let (w, h) = decoder
        .dimensions()
        .ok_or_else(|| "JPEG header without dimensions".to_string())?;
    if w > MAX_FRAME_SIDE as usize
        || h > MAX_FRAME_SIDE as usize
        || (w as u64) * (h as u64) > MAX_FRAME_PIXELS
    {
        return Err(format!(
            "{w}×{h} pixels exceeds the frame limit ({MAX_FRAME_SIDE} per side, {MAX_FRAME_PIXELS} pixels); not decoded"
        ));
    }
    let data = decoder
        .decode()
        .map_err(|e| format!("corrupt or truncated JPEG: {}", one_line(e)))?;
    if decoder.output_colorspace() != Some(ColorSpace::RGB) || data.len() != w * h * 3 {
        return Err(format!(
            "JPEG decoded to {:?} with {} bytes, expected RGB with {}",
            decoder.output_colorspace(),
            data.len(),
            w * h * 3
        ));
    }
    Ok(RgbFrame {
        width: w,
        height: h,
        data,
    })
}

/// Read a PNG or JPEG file (at most [`MAX_FRAME_FILE_BYTES`]), decode it
/// with [`decode_frame`] and bring it to `width×height` RGB8.
pub fn load_frame(
    path: impl AsRef<Path>,
    width: usize,
    height: usize,
) -> Result<RgbFrame, LoadError> {
    let path = path.as_ref();
    let bytes = read_bounded(path, MAX_FRAME_FILE_BYTES, "image file")?;
    Ok(decode_frame(path, &bytes)?.resized(width, height))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut out),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        out
    }

    #[test]
    fn complete_files_pass_the_structure_checks() {
        assert_eq!(png_truncation(&png(9, 5)), None);
        assert_eq!(jpeg_truncation(&jpeg(40, 24)), None);
        let mut padded = jpeg(40, 24);
        padded.extend_from_slice(&[0, 0, 0]);
        assert_eq!(jpeg_truncation(&padded), None, "data after EOI is ignored");
    }

    /// A baseline JPEG cut in the middle of its scan, with an end-of-image
    /// marker appended so the marker walk passes, fails to decode.
    #[test]
    fn a_scan_cut_short_with_eoi_appended_is_an_error() {
        let j = jpeg(64, 48);
        assert!(decode_frame(Path::new("ok.jpg"), &j).is_ok());
        let sos = j.windows(2).rposition(|w| w == [0xFF, 0xDA]).unwrap();
        let mut cut = j[..sos + (j.len() - sos) / 2].to_vec();
        // Drop a trailing 0xFF (it would pair with the marker).
        while cut.last() == Some(&0xFF) {
            cut.pop();
        }
        cut.extend_from_slice(&[0xFF, 0xD9]);
        assert_eq!(jpeg_truncation(&cut), None, "the marker walk cannot tell");
        let err = decode_frame(Path::new("cut.jpg"), &cut)
            .unwrap_err()
            .to_string();
        assert!(err.contains("cut.jpg") && err.contains("JPEG"), "{err}");
    }

    /// Every cut of the scan with EOI appended is an error, but for cuts
    /// in its last bytes (the final codes, which the ones may complete).
    #[test]
    fn every_mid_scan_cut_with_eoi_appended_is_an_error() {
        let j = jpeg(64, 48);
        let sos = j.windows(2).rposition(|w| w == [0xFF, 0xDA]).unwrap();
        let sos_len = u16::from_be_bytes([j[sos + 2], j[sos + 3]]) as usize;
        let data = sos + 2 + sos_len;
        let eoi = j.len() - 2;
        let mut missed = Vec::new();
        for cut in data..eoi - 4 {
            let mut c = j[..cut].to_vec();
            while c.last() == Some(&0xFF) {
                c.pop();
            }
            c.extend_from_slice(&[0xFF, 0xD9]);
            if decode_frame(Path::new("c.jpg"), &c).is_ok() {
                missed.push(cut);
            }
        }
        assert!(
            missed.is_empty(),
            "cuts decoded as success: {missed:?} (scan {data}..{eoi})"
        );
    }

    /// The ones put before EOI change nothing in a complete JPEG: the
    /// pixels are those of the `image` crate's decoder.
    #[test]
    fn complete_jpegs_decode_as_before() {
        for (w, h) in [(64, 48), (17, 9), (1, 1)] {
            let j = jpeg(w, h);
            let want = image::load_from_memory_with_format(&j, image::ImageFormat::Jpeg)
                .unwrap()
                .to_rgb8()
                .into_raw();
            let got = decode_frame(Path::new("ok.jpg"), &j).unwrap();
            assert_eq!(got.data, want, "{w}×{h}");
        }
    }

    #[test]
    fn grey_jpeg_decodes_to_rgb() {
        let img = image::GrayImage::from_fn(16, 8, |x, _| image::Luma([x as u8 * 16]));
        let mut out = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut out),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        let f = decode_frame(Path::new("g.jpg"), &out).unwrap();
        assert_eq!((f.width, f.height, f.data.len()), (16, 8, 16 * 8 * 3));
        assert!(f.data.chunks(3).all(|p| p[0] == p[1] && p[1] == p[2]));
    }

    #[test]
    fn every_cut_is_detected() {
        let p = png(9, 5);
        for cut in 8..p.len() {
            assert!(png_truncation(&p[..cut]).is_some(), "PNG cut at {cut}");
        }
        let j = jpeg(40, 24);
        for cut in 2..j.len() {
            assert!(jpeg_truncation(&j[..cut]).is_some(), "JPEG cut at {cut}");
        }
    }
}
