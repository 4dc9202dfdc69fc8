//! sensor_msgs Image / CompressedImage -> `image::RgbImage`, with a clear error for every
//! way a message can be malformed. The encodings cameras publish (RGB/BGR with or without
//! alpha, mono, packed 4:2:2 YUV, 8-bit Bayer) are converted as cv_bridge converts them.

mod bayer;
mod yuv;

use std::io::Cursor;

use image::{ImageFormat, ImageReader, RgbImage};
use thiserror::Error;

use crate::msgs::{CompressedImage, Image};

#[derive(Debug, Error, PartialEq)]
pub enum DecodeError {
    #[error("zero-sized image ({width}x{height})")]
    ZeroSize { width: u32, height: u32 },
    #[error("image {width}x{height} exceeds max_image_pixels {max}")]
    TooLarge { width: u32, height: u32, max: u64 },
    #[error(
        "unsupported encoding {0:?} (expected rgb8, bgr8, rgba8, bgra8, mono8, uyvy, yuyv, \
         yuv422, yuv422_yuy2 or bayer_{{rggb,bggr,gbrg,grbg}}8)"
    )]
    UnknownEncoding(String),
    #[error(
        "encoding {0:?} has 16 bits a channel, which the policy cannot use: publish 8-bit \
         colour (rgb8 or bgr8; image_proc's debayer/rectify nodes and cv_bridge convert to it)"
    )]
    SixteenBit(String),
    #[error("{encoding} frames need {rule}, got {width}x{height}")]
    BadShape {
        encoding: String,
        rule: &'static str,
        width: u32,
        height: u32,
    },
    #[error("step {step} is less than width {width} x {channels} bytes per pixel")]
    StepTooSmall {
        step: u32,
        width: u32,
        channels: u32,
    },
    #[error("image data has {len} bytes, less than step {step} x height {height}")]
    DataTooShort { len: usize, step: u32, height: u32 },
    #[error("unsupported compressed format {0:?} (expected jpeg or png)")]
    UnknownFormat(String),
    #[error("corrupt {format} data: {reason}")]
    Corrupt {
        format: &'static str,
        reason: String,
    },
}

fn check_size(width: u32, height: u32, max_pixels: u64) -> Result<(), DecodeError> {
    if width == 0 || height == 0 {
        return Err(DecodeError::ZeroSize { width, height });
    }
    if width as u64 * height as u64 > max_pixels {
        return Err(DecodeError::TooLarge {
            width,
            height,
            max: max_pixels,
        });
    }
    Ok(())
}

/// How a raw encoding lays out its bytes.
enum Layout {
    /// Whole pixels of `channels` bytes, R, G and B at `order`.
    Pixels { channels: u32, order: [usize; 3] },
    /// Two pixels in four bytes.
    Yuv422(yuv::Packing),
    /// One byte a pixel, one colour a site.
    Bayer(bayer::Pattern),
}

impl Layout {
    fn of(encoding: &str) -> Result<Self, DecodeError> {
        use bayer::Pattern;
        use yuv::Packing;
        Ok(match encoding {
            "rgb8" => Layout::Pixels {
                channels: 3,
                order: [0, 1, 2],
            },
            "bgr8" => Layout::Pixels {
                channels: 3,
                order: [2, 1, 0],
            },
            "rgba8" => Layout::Pixels {
                channels: 4,
                order: [0, 1, 2],
            },
            "bgra8" => Layout::Pixels {
                channels: 4,
                order: [2, 1, 0],
            },
            "mono8" | "8UC1" => Layout::Pixels {
                channels: 1,
                order: [0, 0, 0],
            },
            "uyvy" | "yuv422" => Layout::Yuv422(Packing::Uyvy),
            "yuyv" | "yuv422_yuy2" => Layout::Yuv422(Packing::Yuyv),
            "bayer_rggb8" => Layout::Bayer(Pattern::Rggb),
            "bayer_bggr8" => Layout::Bayer(Pattern::Bggr),
            "bayer_gbrg8" => Layout::Bayer(Pattern::Gbrg),
            "bayer_grbg8" => Layout::Bayer(Pattern::Grbg),
            "rgb16" | "bgr16" | "rgba16" | "bgra16" | "mono16" | "16UC1" | "16SC1"
            | "bayer_rggb16" | "bayer_bggr16" | "bayer_gbrg16" | "bayer_grbg16" => {
                return Err(DecodeError::SixteenBit(encoding.to_string()))
            }
            other => return Err(DecodeError::UnknownEncoding(other.to_string())),
        })
    }

    /// Bytes in one row of `width` pixels, before any padding.
    fn row_bytes(&self, width: u32) -> (u64, u32) {
        let channels = match self {
            Layout::Pixels { channels, .. } => *channels,
            Layout::Yuv422(_) => 2,
            Layout::Bayer(_) => 1,
        };
        (width as u64 * channels as u64, channels)
    }

    /// Refuses the sizes a layout cannot hold.
    fn check_shape(&self, encoding: &str, width: u32, height: u32) -> Result<(), DecodeError> {
        let rule = match self {
            Layout::Yuv422(_) if !width.is_multiple_of(2) => "an even width",
            Layout::Bayer(_) if width < 3 || height < 3 => "at least 3x3 pixels",
            _ => return Ok(()),
        };
        Err(DecodeError::BadShape {
            encoding: encoding.to_string(),
            rule,
            width,
            height,
        })
    }
}

/// A camera frame as it came off the wire, still encoded: decoded where the step runs (the
/// planner's thread), never in a DDS callback.
pub enum EncodedFrame {
    Raw(Image),
    Compressed(CompressedImage),
}

impl EncodedFrame {
    pub fn header(&self) -> &crate::msgs::Header {
        match self {
            Self::Raw(m) => &m.header,
            Self::Compressed(m) => &m.header,
        }
    }

    pub fn decode(&self, max_pixels: u64) -> Result<RgbImage, DecodeError> {
        match self {
            Self::Raw(m) => decode_image(m, max_pixels),
            Self::Compressed(m) => decode_compressed(m, max_pixels),
        }
    }
}

/// Decodes a raw image; rows may be padded (`step` > width x bytes per pixel).
pub fn decode_image(msg: &Image, max_pixels: u64) -> Result<RgbImage, DecodeError> {
    let (width, height) = (msg.width, msg.height);
    check_size(width, height, max_pixels)?;
    let layout = Layout::of(&msg.encoding)?;
    layout.check_shape(&msg.encoding, width, height)?;
    let (row_bytes, channels) = layout.row_bytes(width);
    if (msg.step as u64) < row_bytes {
        return Err(DecodeError::StepTooSmall {
            step: msg.step,
            width,
            channels,
        });
    }
    if (msg.data.len() as u64) < msg.step as u64 * height as u64 {
        return Err(DecodeError::DataTooShort {
            len: msg.data.len(),
            step: msg.step,
            height,
        });
    }
    let (step, row_bytes) = (msg.step as usize, row_bytes as usize);
    let rows = msg.data.chunks_exact(step).take(height as usize);
    let out = match layout {
        Layout::Pixels { channels, order } => {
            let mut out = Vec::with_capacity(width as usize * height as usize * 3);
            let c = channels as usize;
            for row in rows {
                let row = &row[..row_bytes];
                if order == [0, 1, 2] && c == 3 {
                    out.extend_from_slice(row);
                } else {
                    for px in row.chunks_exact(c) {
                        out.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
                    }
                }
            }
            out
        }
        Layout::Yuv422(packing) => {
            let mut out = Vec::with_capacity(width as usize * height as usize * 3);
            for row in rows {
                yuv::convert_row(&row[..row_bytes], packing, &mut out);
            }
            out
        }
        Layout::Bayer(pattern) => {
            bayer::demosaic(&msg.data, width as usize, height as usize, step, pattern)
        }
    };
    // The buffer holds exactly width x height x 3 bytes by construction.
    RgbImage::from_raw(width, height, out).ok_or(DecodeError::DataTooShort {
        len: msg.data.len(),
        step: msg.step,
        height,
    })
}

/// The compressed format named by a CompressedImage `format` field: "jpeg", "png", or
/// image_transport's "bgr8; jpeg compressed bgr8" style.
fn compressed_format(format: &str) -> Result<(ImageFormat, &'static str), DecodeError> {
    let lower = format.to_ascii_lowercase();
    let name = lower.rsplit(';').next().unwrap_or("").trim();
    let kind = name.split_whitespace().next().unwrap_or("");
    match kind {
        "jpeg" | "jpg" => Ok((ImageFormat::Jpeg, "jpeg")),
        "png" => Ok((ImageFormat::Png, "png")),
        _ => Err(DecodeError::UnknownFormat(format.to_string())),
    }
}

/// Whether JPEG data ends with its EOI marker (FF D9), allowing a little padding after it
/// (some cameras pad frames). Inside the entropy-coded data an FF is always followed by 00
/// or a restart marker, so a cut-off frame has no EOI in its tail.
fn has_jpeg_end(data: &[u8]) -> bool {
    const PADDING: usize = 64;
    let tail = &data[data.len().saturating_sub(PADDING + 2)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

/// Decodes a jpeg or png CompressedImage; the size is checked before pixels are decoded.
pub fn decode_compressed(msg: &CompressedImage, max_pixels: u64) -> Result<RgbImage, DecodeError> {
    let (format, name) = compressed_format(&msg.format)?;
    let corrupt = |e: image::ImageError| DecodeError::Corrupt {
        format: name,
        reason: e.to_string(),
    };
    let reader = || ImageReader::with_format(Cursor::new(&msg.data[..]), format);
    let (width, height) = reader().into_dimensions().map_err(corrupt)?;
    check_size(width, height, max_pixels)?;
    if format == ImageFormat::Jpeg && !has_jpeg_end(&msg.data) {
        // The decoder would fill the rows that never came with grey.
        return Err(DecodeError::Corrupt {
            format: name,
            reason: "truncated: no end-of-image marker".into(),
        });
    }
    let mut reader = reader();
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    reader.limits(limits);
    Ok(reader.decode().map_err(corrupt)?.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MAX: u64 = 1 << 24;

    fn raw(width: u32, height: u32, encoding: &str, step: u32, data: Vec<u8>) -> Image {
        Image {
            width,
            height,
            encoding: encoding.into(),
            step,
            data,
            ..Default::default()
        }
    }

    /// A 3x2 test picture: pixel (x, y) has R = 10x + y, G = 100 + x, B = 200 + y.
    fn expected() -> RgbImage {
        RgbImage::from_fn(3, 2, |x, y| {
            image::Rgb([(10 * x + y) as u8, (100 + x) as u8, (200 + y) as u8])
        })
    }

    /// The picture in `channels`-byte pixels built by `px`, with `pad` bytes after each row.
    fn encode(channels: u32, pad: u32, px: impl Fn([u8; 3]) -> Vec<u8>) -> (u32, Vec<u8>) {
        let img = expected();
        let mut data = Vec::new();
        for y in 0..2 {
            for x in 0..3 {
                data.extend(px(img.get_pixel(x, y).0));
            }
            data.extend(std::iter::repeat_n(0xEE, pad as usize));
        }
        (3 * channels + pad, data)
    }

    #[test]
    fn color_encodings_with_row_padding() {
        type Pack = fn([u8; 3]) -> Vec<u8>;
        let cases: [(&str, u32, Pack); 4] = [
            ("rgb8", 3, |[r, g, b]| vec![r, g, b]),
            ("bgr8", 3, |[r, g, b]| vec![b, g, r]),
            ("rgba8", 4, |[r, g, b]| vec![r, g, b, 7]),
            ("bgra8", 4, |[r, g, b]| vec![b, g, r, 7]),
        ];
        for (encoding, channels, px) in cases {
            for pad in [0, 5] {
                let (step, data) = encode(channels, pad, px);
                let got = decode_image(&raw(3, 2, encoding, step, data), MAX).unwrap();
                assert_eq!(got, expected(), "{encoding} pad {pad}");
            }
        }
    }

    #[test]
    fn mono8_replicates_the_gray_level() {
        let data = vec![1, 2, 3, 0, 4, 5, 6, 0];
        let got = decode_image(&raw(3, 2, "mono8", 4, data), MAX).unwrap();
        assert_eq!(got.get_pixel(2, 1).0, [6, 6, 6]);
        assert_eq!(got.get_pixel(0, 0).0, [1, 1, 1]);
    }

    #[test]
    fn bad_raw_images_are_refused() {
        let short = raw(3, 2, "rgb8", 9, vec![0; 17]);
        assert_eq!(
            decode_image(&short, MAX),
            Err(DecodeError::DataTooShort {
                len: 17,
                step: 9,
                height: 2
            })
        );
        let narrow = raw(3, 2, "rgb8", 8, vec![0; 16]);
        assert!(matches!(
            decode_image(&narrow, MAX),
            Err(DecodeError::StepTooSmall { .. })
        ));
        let unknown = raw(3, 2, "nv12", 6, vec![0; 12]);
        assert!(decode_image(&unknown, MAX)
            .unwrap_err()
            .to_string()
            .starts_with("unsupported encoding \"nv12\" (expected rgb8, bgr8"));
        let depth = raw(3, 2, "16UC1", 6, vec![0; 12]);
        assert!(decode_image(&depth, MAX)
            .unwrap_err()
            .to_string()
            .contains("publish 8-bit colour (rgb8 or bgr8"));
        let odd = raw(3, 2, "yuv422_yuy2", 6, vec![0; 12]);
        assert!(matches!(
            decode_image(&odd, MAX),
            Err(DecodeError::BadShape {
                rule: "an even width",
                ..
            })
        ));
        let thin = raw(2, 2, "bayer_rggb8", 2, vec![0; 4]);
        assert!(matches!(
            decode_image(&thin, MAX),
            Err(DecodeError::BadShape { .. })
        ));
        let empty = raw(0, 2, "rgb8", 0, vec![]);
        assert_eq!(
            decode_image(&empty, MAX),
            Err(DecodeError::ZeroSize {
                width: 0,
                height: 2
            })
        );
        let big = raw(3840, 2160, "rgb8", 3840 * 3, vec![]);
        assert!(matches!(
            decode_image(&big, 1920 * 1080),
            Err(DecodeError::TooLarge { .. })
        ));
    }

    fn compressed(format: &str, img: &RgbImage, as_format: ImageFormat) -> CompressedImage {
        let mut data = Vec::new();
        img.write_to(&mut Cursor::new(&mut data), as_format)
            .unwrap();
        CompressedImage {
            format: format.into(),
            data,
            ..Default::default()
        }
    }

    #[test]
    fn png_round_trips_exactly() {
        let msg = compressed("png", &expected(), ImageFormat::Png);
        assert_eq!(decode_compressed(&msg, MAX).unwrap(), expected());
        let transport = compressed("rgb8; png compressed rgb8", &expected(), ImageFormat::Png);
        assert_eq!(decode_compressed(&transport, MAX).unwrap(), expected());
    }

    #[test]
    fn jpeg_decodes_close_to_the_source() {
        let flat = RgbImage::from_pixel(16, 16, image::Rgb([200, 40, 90]));
        let msg = compressed("jpeg", &flat, ImageFormat::Jpeg);
        let got = decode_compressed(&msg, MAX).unwrap();
        assert_eq!(got.dimensions(), (16, 16));
        for (a, b) in got.get_pixel(8, 8).0.iter().zip([200u8, 40, 90]) {
            assert!(a.abs_diff(b) <= 4, "{:?}", got.get_pixel(8, 8));
        }
    }

    #[test]
    fn truncated_compressed_images_are_refused() {
        // Noise, so that the entropy-coded data is long: a cut lands inside it.
        let noisy = RgbImage::from_fn(64, 64, |x, y| {
            image::Rgb([(x * 7) as u8, (y * 13) as u8, (x * y) as u8])
        });
        for (format, as_format) in [("jpeg", ImageFormat::Jpeg), ("png", ImageFormat::Png)] {
            let whole = compressed(format, &noisy, as_format);
            assert!(decode_compressed(&whole, MAX).is_ok(), "{format}");
            let mut padded = whole.clone();
            padded.data.extend([0; 16]);
            assert!(
                decode_compressed(&padded, MAX).is_ok(),
                "{format}: padding after the end"
            );
            for keep in [2, 3] {
                let mut cut = whole.clone();
                cut.data.truncate(whole.data.len() * keep / 4);
                match decode_compressed(&cut, MAX) {
                    Err(DecodeError::Corrupt { .. }) => {}
                    other => panic!(
                        "{format} cut to {keep}/4: {:?}",
                        other.map(|i| i.dimensions())
                    ),
                }
            }
        }
    }

    #[test]
    fn bad_compressed_images_are_refused() {
        let mut msg = compressed("jpeg", &RgbImage::new(16, 16), ImageFormat::Jpeg);
        msg.data.truncate(msg.data.len() / 3);
        msg.data[2..6].copy_from_slice(&[0, 0, 0, 0]);
        let err = decode_compressed(&msg, MAX).unwrap_err();
        assert!(
            matches!(err, DecodeError::Corrupt { format: "jpeg", .. }),
            "{err}"
        );
        let mut tiff = msg.clone();
        tiff.format = "tiff".into();
        assert_eq!(
            decode_compressed(&tiff, MAX),
            Err(DecodeError::UnknownFormat("tiff".into()))
        );
        let big = compressed("png", &RgbImage::new(400, 300), ImageFormat::Png);
        assert_eq!(
            decode_compressed(&big, 1000),
            Err(DecodeError::TooLarge {
                width: 400,
                height: 300,
                max: 1000
            })
        );
    }
}
