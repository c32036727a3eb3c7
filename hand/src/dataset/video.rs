//! One episode's wrist-camera video: RGB8 frames encoded to H.264 by
//! OpenH264 (built from its bundled source) and muxed into an MP4 file by
//! the `mp4` crate, frame `i` at `i / fps` seconds exactly (track
//! timescale `512 × fps`, every sample 512 ticks, no edit list, no
//! B-frames, so presentation time = decode time).

use std::io::{BufWriter, Write};

use mp4::{AvcConfig, MediaConfig, Mp4Config, Mp4Sample, Mp4Writer, TrackConfig, TrackType};
use openh264::OpenH264API;
use openh264::encoder::{
    BitRate, Encoder, EncoderConfig, FrameRate, FrameType, IntraFramePeriod, QpRange,
    RateControlMode, VuiConfig,
};
use openh264::formats::{RgbSliceU8, YUVBuffer};

/// Track ticks per frame: the timescale is `fps × TICKS_PER_FRAME`.
pub const TICKS_PER_FRAME: u32 = 512;
/// Movie (not track) timescale: milliseconds.
const MOVIE_TIMESCALE: u32 = 1000;
/// Target bit rate per pixel per second (about 3.5 Mbit/s at 320×240×30):
/// high enough that the decoded frames stay close to what was recorded.
const BITS_PER_PIXEL_SECOND: u64 = 1536;

/// Why a video could not be written.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// OpenH264 failed.
    #[error("H.264 encoder: {0}")]
    Encoder(String),
    /// The encoder returned no picture for a frame (a skipped frame would
    /// break the frame-per-step timeline).
    #[error("H.264 encoder skipped frame {0}")]
    Skipped(u64),
    /// The first frame had no SPS/PPS.
    #[error("H.264 stream of the first frame has no SPS and PPS")]
    NoParameterSets,
    /// The MP4 muxer failed.
    #[error("MP4 muxer: {0}")]
    Mux(String),
    /// Writing the file failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// Splits an Annex B byte stream into NAL units (start codes removed,
/// trailing zero bytes dropped).
pub fn annexb_nal_units(stream: &[u8]) -> Vec<&[u8]> {
    let mut starts = Vec::new();
    let mut i = 0;
    while i + 3 <= stream.len() {
        if stream[i] == 0 && stream[i + 1] == 0 && stream[i + 2] == 1 {
            starts.push(i + 3);
            i += 3;
        } else {
            i += 1;
        }
    }
    let mut out = Vec::with_capacity(starts.len());
    for (k, &s) in starts.iter().enumerate() {
        let mut end = starts.get(k + 1).map_or(stream.len(), |&n| n - 3);
        while end > s && stream[end - 1] == 0 {
            end -= 1;
        }
        if end > s {
            out.push(&stream[s..end]);
        }
    }
    out
}

/// The NAL unit type (low 5 bits of its first byte).
fn nal_type(nal: &[u8]) -> u8 {
    nal.first().map_or(0, |b| b & 0x1f)
}

/// An MP4 file being written, one H.264 sample per frame.
pub struct VideoWriter<W: Write + std::io::Seek> {
    encoder: Encoder,
    mux: Option<Mp4Writer<BufWriter<W>>>,
    pending: Option<BufWriter<W>>,
    yuv: YUVBuffer,
    width: usize,
    height: usize,
    fps: u32,
    frames: u64,
}

impl<W: Write + std::io::Seek> VideoWriter<W> {
    /// A writer of `width×height` (both even) frames at `fps` into `out`.
    pub fn new(out: W, width: usize, height: usize, fps: u32) -> Result<Self, VideoError> {
        if width == 0
            || height == 0
            || !width.is_multiple_of(2)
            || !height.is_multiple_of(2)
            || width > 4096
            || height > 4096
        {
            return Err(VideoError::Encoder(format!(
                "frame {width}×{height}: H.264 4:2:0 needs even sides of at most 4096"
            )));
        }
        let bps = (width as u64 * height as u64 * u64::from(fps) * BITS_PER_PIXEL_SECOND / 30)
            .clamp(500_000, 40_000_000) as u32;
        let config = EncoderConfig::new()
            .skip_frames(false)
            .bitrate(BitRate::from_bps(bps))
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            // No rate control: a constant quantiser in this range, so no
            // frame is ever skipped and quality does not drift.
            .rate_control_mode(RateControlMode::Off)
            .qp(QpRange::new(12, 20))
            .intra_frame_period(IntraFramePeriod::from_num_frames(fps))
            .num_threads(1)
            .vui(VuiConfig::bt601());
        let encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
            .map_err(|e| VideoError::Encoder(e.to_string()))?;
        Ok(VideoWriter {
            encoder,
            mux: None,
            pending: Some(BufWriter::new(out)),
            yuv: YUVBuffer::new(width, height),
            width,
            height,
            fps,
            frames: 0,
        })
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Encodes and muxes one `width×height×3` RGB8 frame.
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        let expected = self.width * self.height * 3;
        if rgb.len() != expected {
            return Err(VideoError::Encoder(format!(
                "frame has {} bytes, expected {expected}",
                rgb.len()
            )));
        }
        self.yuv
            .read_rgb8(RgbSliceU8::new(rgb, (self.width, self.height)));
        let bitstream = self
            .encoder
            .encode(&self.yuv)
            .map_err(|e| VideoError::Encoder(e.to_string()))?;
        let frame_type = bitstream.frame_type();
        if matches!(frame_type, FrameType::Skip | FrameType::Invalid) {
            return Err(VideoError::Skipped(self.frames));
        }
        let annexb = bitstream.to_vec();
        let nals = annexb_nal_units(&annexb);
        if self.mux.is_none() {
            self.start_mux(&nals)?;
        }
        let mut sample = Vec::with_capacity(annexb.len() + 16);
        let mut sync = false;
        for nal in nals.iter().filter(|n| !matches!(nal_type(n), 7 | 8)) {
            sync |= nal_type(nal) == 5;
            let len = u32::try_from(nal.len())
                .map_err(|_| VideoError::Mux("NAL unit over 4 GiB".into()))?;
            sample.extend_from_slice(&len.to_be_bytes());
            sample.extend_from_slice(nal);
        }
        let mux = self.mux.as_mut().ok_or(VideoError::NoParameterSets)?;
        mux.write_sample(
            1,
            &Mp4Sample {
                start_time: self.frames * u64::from(TICKS_PER_FRAME),
                duration: TICKS_PER_FRAME,
                rendering_offset: 0,
                is_sync: sync,
                bytes: sample.into(),
            },
        )
        .map_err(|e| VideoError::Mux(e.to_string()))?;
        self.frames += 1;
        Ok(())
    }

    fn start_mux(&mut self, nals: &[&[u8]]) -> Result<(), VideoError> {
        let sps = nals.iter().find(|n| nal_type(n) == 7);
        let pps = nals.iter().find(|n| nal_type(n) == 8);
        let (Some(sps), Some(pps)) = (sps, pps) else {
            return Err(VideoError::NoParameterSets);
        };
        let out = self.pending.take().ok_or(VideoError::NoParameterSets)?;
        let mux_err = |e: mp4::Error| VideoError::Mux(e.to_string());
        let mut mux = Mp4Writer::write_start(
            out,
            &Mp4Config {
                major_brand: (*b"isom").into(),
                minor_version: 512,
                compatible_brands: vec![
                    (*b"isom").into(),
                    (*b"iso2").into(),
                    (*b"avc1").into(),
                    (*b"mp41").into(),
                ],
                timescale: MOVIE_TIMESCALE,
            },
        )
        .map_err(mux_err)?;
        mux.add_track(&TrackConfig {
            track_type: TrackType::Video,
            timescale: self.fps * TICKS_PER_FRAME,
            language: "und".into(),
            media_conf: MediaConfig::AvcConfig(AvcConfig {
                width: self.width as u16,
                height: self.height as u16,
                seq_param_set: sps.to_vec(),
                pic_param_set: pps.to_vec(),
            }),
        })
        .map_err(mux_err)?;
        self.mux = Some(mux);
        Ok(())
    }

    /// Writes the MP4 index and flushes; returns the output and the frame
    /// count. A video without frames is an error (no file is usable).
    pub fn finish(self) -> Result<(W, u64), VideoError> {
        let Some(mut mux) = self.mux else {
            return Err(VideoError::Mux("no frame was written".into()));
        };
        mux.write_end()
            .map_err(|e| VideoError::Mux(e.to_string()))?;
        let out = mux
            .into_writer()
            .into_inner()
            .map_err(|e| VideoError::Io(e.into_error()))?;
        Ok((out, self.frames))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nal_units_split_on_3_and_4_byte_start_codes() {
        let s = [
            0, 0, 0, 1, 0x67, 1, 2, 0, 0, 1, 0x68, 3, 0, 0, 0, 1, 0x65, 4, 0,
        ];
        let n = annexb_nal_units(&s);
        assert_eq!(n, vec![&[0x67, 1, 2][..], &[0x68, 3][..], &[0x65, 4][..]]);
        assert!(annexb_nal_units(&[0, 0, 1]).is_empty());
        assert!(annexb_nal_units(&[]).is_empty());
    }

    #[test]
    fn odd_sizes_are_refused() {
        let out = std::io::Cursor::new(Vec::new());
        assert!(VideoWriter::new(out, 31, 30, 30).is_err());
    }
}
