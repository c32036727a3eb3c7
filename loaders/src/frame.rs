//! Camera frames: PNG or JPEG decoded to RGB8 and resized (bilinear) to the
//! model's input size. ImageNet normalisation is the model's first step and
//! lives with the engine's ops.

use std::path::Path;

use image::RgbImage;
use image::imageops::FilterType;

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

/// Decode a PNG or JPEG file and bring it to `width×height` RGB8.
pub fn load_frame(
    path: impl AsRef<Path>,
    width: usize,
    height: usize,
) -> Result<RgbFrame, LoadError> {
    let path = path.as_ref();
    let img = image::open(path).map_err(|e| LoadError::Image {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(RgbFrame::from_image(img.to_rgb8()).resized(width, height))
}
