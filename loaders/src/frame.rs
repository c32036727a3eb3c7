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
    let truncated = |at: usize| {
        Some(format!(
            "truncated JPEG: no end-of-image marker (FF D9); the data ends at byte {at}"
        ))
    };
    let mut pos = 2usize; // after SOI
    loop {
        // A marker: 0xFF, optional 0xFF fill bytes, then the code.
        if bytes.get(pos) != Some(&0xFF) {
            return match bytes.get(pos) {
                None => truncated(bytes.len()),
                Some(b) => Some(format!(
                    "corrupt JPEG: expected a marker at byte {pos}, found {b:#04x}"
                )),
            };
        }
        while bytes.get(pos) == Some(&0xFF) {
            pos += 1;
        }
        let Some(&code) = bytes.get(pos) else {
            return truncated(bytes.len());
        };
        pos += 1;
        match code {
            0xD9 => return None,
            // Standalone markers: TEM, RSTn.
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let Some(len) = bytes.get(pos..pos + 2) else {
            return truncated(bytes.len());
        };
        let len = u16::from_be_bytes([len[0], len[1]]) as usize;
        if len < 2 {
            return Some(format!("corrupt JPEG: segment length {len} at byte {pos}"));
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
    let img = decoder.decode().map_err(|e| err(one_line(&e)))?;
    Ok(RgbFrame::from_image(img.to_rgb8()))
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
