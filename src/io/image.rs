//! Image files: sniffing and decoding PNG (8/16-bit grey, grey+alpha, RGB, RGBA), 32-bit float TIFF
//! and PFM, and encoding PNG (the disparity artifact). Pixel counts are checked from the header before
//! any pixel buffer is allocated.

use std::io::{Cursor, Write};

use crate::cloud::image::{Image, Pixels};

/// An image file format the service reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Tiff,
    Pfm,
}

impl ImageFormat {
    pub fn as_str(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Tiff => "tiff",
            ImageFormat::Pfm => "pfm",
        }
    }

    pub fn media_type(self) -> &'static str {
        match self {
            ImageFormat::Png => "image/png",
            ImageFormat::Tiff => "image/tiff",
            ImageFormat::Pfm => "application/x-pfm",
        }
    }
}

/// Why an image could not be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    /// Not a format we read, or a variant of one we do not (palette TIFF, 64-bit float...).
    #[error("{0}")]
    Unsupported(String),
    /// A known format, but broken.
    #[error("{0}")]
    Malformed(String),
    /// More pixels than allowed.
    #[error("{0}")]
    TooLarge(String),
}

/// The formats `sniff` recognises, for error messages.
pub const SUPPORTED: &str =
    "PNG (8/16-bit grey, grey+alpha, RGB, RGBA), TIFF (8/16-bit or 32-bit float greyscale), PFM";

/// Guesses the format from the first bytes.
pub fn sniff(head: &[u8]) -> Option<ImageFormat> {
    if head.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(ImageFormat::Png)
    } else if head.starts_with(b"II*\0") || head.starts_with(b"MM\0*") {
        Some(ImageFormat::Tiff)
    } else if (head.starts_with(b"Pf") || head.starts_with(b"PF"))
        && head.get(2).is_some_and(u8::is_ascii_whitespace)
    {
        Some(ImageFormat::Pfm)
    } else {
        None
    }
}

/// Deflate's largest expansion (zlib's technical details: 1032:1).
const DEFLATE_MAX_RATIO: u64 = 1032;

/// A bound on the expansion of every TIFF compression the decoder reads: Deflate 1032:1, LZW with
/// 12-bit codes about 1400:1, PackBits 64:1.
const TIFF_MAX_RATIO: u64 = 4096;

/// Refuses an image whose header claims more pixel data than its `body` bytes can hold, even at
/// the compression's largest ratio: the decoders allocate the whole pixel buffer from the header
/// before reading any data, so a 74-byte PNG could otherwise take 1.5 GB (found with the fuzzers'
/// allocation limit; docs/fuzzing.md).
fn check_data(what: &str, need: u64, body: usize, ratio: u64) -> Result<(), ImageError> {
    let most = (body as u64).saturating_mul(ratio);
    if need > most {
        return Err(ImageError::Malformed(format!(
            "the {what} header claims {need} bytes of pixel data, more than its {body} bytes can hold (at most {most})"
        )));
    }
    Ok(())
}

fn check_pixels(width: u64, height: u64, max_pixels: u64) -> Result<(), ImageError> {
    if width == 0 || height == 0 {
        return Err(ImageError::Malformed(format!(
            "the image is {width}×{height}; both sides must be at least 1"
        )));
    }
    let n = width.saturating_mul(height);
    if n > max_pixels {
        return Err(ImageError::TooLarge(format!(
            "the image has {n} pixels ({width}×{height}), over the limit of {max_pixels}"
        )));
    }
    Ok(())
}

/// Decodes a whole image held in memory.
pub fn decode(bytes: &[u8], max_pixels: u64) -> Result<(ImageFormat, Image), ImageError> {
    let format = sniff(bytes).ok_or_else(|| {
        ImageError::Unsupported(format!(
            "the body is not a recognised image format; supported: {SUPPORTED}"
        ))
    })?;
    let img = match format {
        ImageFormat::Png => decode_png(bytes, max_pixels)?,
        ImageFormat::Tiff => decode_tiff(bytes, max_pixels)?,
        ImageFormat::Pfm => decode_pfm(bytes, max_pixels)?,
    };
    Ok((format, img))
}

fn decode_png(bytes: &[u8], max_pixels: u64) -> Result<Image, ImageError> {
    let bad = |e: png::DecodingError| ImageError::Malformed(format!("invalid PNG: {e}"));
    let mut dec = png::Decoder::new_with_limits(
        Cursor::new(bytes),
        png::Limits {
            bytes: usize::try_from(max_pixels.saturating_mul(8)).unwrap_or(usize::MAX),
        },
    );
    let (w, h, raw) = {
        let info = dec.read_header_info().map_err(bad)?;
        let (w, h) = (info.width as u64, info.height as u64);
        // Filtered rows before interlacing's extra filter bytes: a lower bound of the zlib data.
        (w, h, (info.raw_row_length() as u64).saturating_mul(h))
    };
    check_pixels(w, h, max_pixels)?;
    check_data("PNG", raw, bytes.len(), DEFLATE_MAX_RATIO)?;
    // Palette and sub-byte grey become 8-bit; 16-bit samples stay 16-bit.
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(bad)?;
    let (color, depth) = reader.output_color_type();
    let channels = match color {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(ImageError::Unsupported(
                "indexed PNG could not be expanded".into(),
            ));
        }
    };
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| ImageError::TooLarge("the PNG is too large to decode".into()))?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(bad)?;
    buf.truncate(frame.buffer_size());
    let (width, height) = (frame.width as usize, frame.height as usize);
    let pixels = match depth {
        png::BitDepth::Sixteen => Pixels::U16(
            buf.chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect(),
        ),
        _ => Pixels::U8(buf),
    };
    finish(width, height, channels, pixels)
}

fn finish(
    width: usize,
    height: usize,
    channels: usize,
    pixels: Pixels,
) -> Result<Image, ImageError> {
    let img = Image {
        width,
        height,
        channels,
        pixels,
    };
    if img.sample_count() != width * height * channels {
        return Err(ImageError::Malformed(format!(
            "the image data holds {} samples, {width}×{height}×{channels} expected",
            img.sample_count()
        )));
    }
    Ok(img)
}

fn decode_tiff(bytes: &[u8], max_pixels: u64) -> Result<Image, ImageError> {
    use tiff::decoder::{Decoder, DecodingResult, Limits};
    let bad = |e: tiff::TiffError| match e {
        tiff::TiffError::UnsupportedError(u) => {
            ImageError::Unsupported(format!("unsupported TIFF: {u}; supported: {SUPPORTED}"))
        }
        tiff::TiffError::LimitsExceeded => {
            ImageError::TooLarge("the TIFF exceeds the decoding limits".into())
        }
        other => ImageError::Malformed(format!("invalid TIFF: {other}")),
    };
    let mut dec = Decoder::new(Cursor::new(bytes)).map_err(bad)?;
    let (w, h) = dec.dimensions().map_err(bad)?;
    check_pixels(w as u64, h as u64, max_pixels)?;
    let mut limits = Limits::default();
    limits.decoding_buffer_size =
        usize::try_from(max_pixels.saturating_mul(4)).unwrap_or(usize::MAX);
    let mut dec = dec.with_limits(limits);
    match dec.colortype().map_err(bad)? {
        tiff::ColorType::Gray(bits @ (8 | 16 | 32)) => {
            let compression = dec
                .find_tag_unsigned::<u16>(tiff::tags::Tag::Compression)
                .map_err(bad)?;
            let ratio = if compression.unwrap_or(1) == 1 {
                1
            } else {
                TIFF_MAX_RATIO
            };
            let need = (w as u64 * h as u64).saturating_mul(bits as u64 / 8);
            check_data("TIFF", need, bytes.len(), ratio)?;
        }
        other => {
            return Err(ImageError::Unsupported(format!(
                "TIFF colour type {other:?} is not supported; supported: {SUPPORTED}"
            )));
        }
    }
    let pixels = match dec.read_image().map_err(bad)? {
        DecodingResult::U8(v) => Pixels::U8(v),
        DecodingResult::U16(v) => Pixels::U16(v),
        DecodingResult::F32(v) => Pixels::F32(v),
        _ => {
            return Err(ImageError::Unsupported(format!(
                "this TIFF sample type is not supported; supported: {SUPPORTED}"
            )));
        }
    };
    finish(w as usize, h as usize, 1, pixels)
}

/// PFM: `Pf` (grey) or `PF` (RGB), width, height, scale (negative = little-endian), one whitespace
/// byte, then f32 rows from the bottom up.
fn decode_pfm(bytes: &[u8], max_pixels: u64) -> Result<Image, ImageError> {
    let channels = if bytes.starts_with(b"PF") { 3 } else { 1 };
    let mut pos = 2;
    let mut token = || -> Result<String, ImageError> {
        while bytes.get(pos).is_some_and(u8::is_ascii_whitespace) {
            pos += 1;
        }
        let start = pos;
        while bytes.get(pos).is_some_and(|b| !b.is_ascii_whitespace()) {
            pos += 1;
        }
        if start == pos || pos - start > 32 {
            return Err(ImageError::Malformed(
                "invalid PFM header: expected width, height and scale".into(),
            ));
        }
        Ok(String::from_utf8_lossy(&bytes[start..pos]).into_owned())
    };
    let bad_header = |what: &str, t: &str| {
        ImageError::Malformed(format!("invalid PFM header: {what} `{t}` is not a number"))
    };
    let w = token()?;
    let h = token()?;
    let s = token()?;
    let width: u64 = w.parse().map_err(|_| bad_header("width", &w))?;
    let height: u64 = h.parse().map_err(|_| bad_header("height", &h))?;
    let scale: f64 = s.parse().map_err(|_| bad_header("scale", &s))?;
    if !scale.is_finite() || scale == 0.0 {
        return Err(ImageError::Malformed(format!(
            "invalid PFM header: scale {s} must be a non-zero number"
        )));
    }
    check_pixels(width, height, max_pixels)?;
    let data_start = pos + 1;
    let (width, height) = (width as usize, height as usize);
    let row = width * channels;
    let need = row * height * 4;
    let data = bytes.get(data_start..).unwrap_or_default();
    if data.len() < need {
        return Err(ImageError::Malformed(format!(
            "the PFM data is {} bytes, {need} expected for {width}×{height}×{channels} floats",
            data.len()
        )));
    }
    let little = scale < 0.0;
    let mut out = vec![0f32; row * height];
    for (y, dst) in out.chunks_exact_mut(row).enumerate() {
        let src = &data[(height - 1 - y) * row * 4..][..row * 4];
        for (d, c) in dst.iter_mut().zip(src.chunks_exact(4)) {
            let b = [c[0], c[1], c[2], c[3]];
            *d = if little {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
        }
    }
    finish(width, height, channels, Pixels::F32(out))
}

/// Encodes an 8- or 16-bit image as PNG (grey, grey+alpha, RGB or RGBA by its channel count).
pub fn encode_png(img: &Image, out: impl Write) -> std::io::Result<()> {
    let err = |e: png::EncodingError| std::io::Error::other(e.to_string());
    let mut enc = png::Encoder::new(out, img.width as u32, img.height as u32);
    enc.set_color(match img.channels {
        1 => png::ColorType::Grayscale,
        2 => png::ColorType::GrayscaleAlpha,
        3 => png::ColorType::Rgb,
        _ => png::ColorType::Rgba,
    });
    let data = match &img.pixels {
        Pixels::U8(v) => {
            enc.set_depth(png::BitDepth::Eight);
            v.clone()
        }
        Pixels::U16(v) => {
            enc.set_depth(png::BitDepth::Sixteen);
            v.iter().flat_map(|s| s.to_be_bytes()).collect()
        }
        Pixels::F32(_) => {
            return Err(std::io::Error::other(
                "a float image cannot be written as PNG",
            ));
        }
    };
    let mut w = enc.write_header().map_err(err)?;
    w.write_image_data(&data).map_err(err)?;
    w.finish().map_err(err)
}

/// Encodes a single-channel float image as little-endian PFM.
pub fn encode_pfm(img: &Image, mut out: impl Write) -> std::io::Result<()> {
    let tag = if img.channels == 3 { "PF" } else { "Pf" };
    write!(out, "{tag}\n{} {}\n-1.0\n", img.width, img.height)?;
    let row = img.width * img.channels;
    for y in (0..img.height).rev() {
        for i in 0..row {
            out.write_all(&img.sample(y * row + i).to_le_bytes())?;
        }
    }
    Ok(())
}
