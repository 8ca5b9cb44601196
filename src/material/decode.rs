//! Decoding of uploaded images (PNG, JPEG, BMP, OpenEXR) into f32 pixels, with size limits checked before any pixel is decoded.

use std::fmt;
use std::io::Cursor;
use std::panic::{catch_unwind, AssertUnwindSafe};

use image::metadata::Orientation;
use image::{DynamicImage, ImageDecoder, ImageError, ImageFormat, ImageReader, Limits};

use super::error::MaterialError;

/// Size limits applied to every upload. Checked against the dimensions the file *declares*, before
/// any pixel memory is allocated, so a tiny file claiming a huge size (a decompression bomb) is
/// rejected cheaply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Largest width * height accepted.
    pub max_pixels: u64,
    /// Largest width or height accepted.
    pub max_dimension: u32,
    /// The largest side anything uses the image at (the engine's largest resolution). Larger
    /// images are reduced by a whole factor while decoding, straight from the file's 8/16-bit
    /// samples, to the smallest size whose longer side is still at least this: the full image
    /// never exists as f32. `None` keeps every image at full size.
    pub working_side: Option<u32>,
}

impl Default for DecodeLimits {
    /// 16 Mi pixels (a 4096x4096 map, a 12 MP photo) and 8192 pixels per side.
    fn default() -> Self {
        DecodeLimits {
            max_pixels: 16 * 1024 * 1024,
            max_dimension: 8192,
            working_side: None,
        }
    }
}

/// How a reduced image keeps its samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// The mean of each block (photos and maps).
    Area,
    /// One pixel of each block (label masks: a mean would invent labels).
    Nearest,
}

/// A decoded image: interleaved f32 samples, row-major, `channels` per pixel.
///
/// Integer formats are scaled to [0, 1] (8-bit by 255, 16-bit by 65535) and keep their file
/// encoding (usually sRGB for colour, "as stored" for data maps). EXR samples are kept as stored
/// (scene-linear, possibly outside [0, 1]); `linear` is true for them.
#[derive(Clone, PartialEq)]
pub struct RawImage {
    pub width: u32,
    pub height: u32,
    /// 1 = gray, 2 = gray + alpha, 3 = RGB, 4 = RGBA.
    pub channels: u8,
    pub data: Vec<f32>,
    /// True when the samples are linear floats (OpenEXR), false for integer files.
    pub linear: bool,
    /// Bits per sample in the file: 8 or 16 for integer files, 16 (half) or 32 for EXR.
    pub bit_depth: u8,
}

impl RawImage {
    /// Number of pixels (width * height).
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Sample `c` of pixel (x, y). Panics when out of range, like slice indexing.
    pub fn get(&self, x: u32, y: u32, c: u8) -> f32 {
        let idx =
            (y as usize * self.width as usize + x as usize) * self.channels as usize + c as usize;
        self.data[idx]
    }

    /// Channel `c` as a separate row-major plane.
    pub fn plane(&self, c: u8) -> Vec<f32> {
        let n = self.channels as usize;
        self.data
            .iter()
            .skip(c as usize)
            .step_by(n)
            .copied()
            .collect()
    }

    /// True when the image has an alpha channel (gray-alpha or RGBA).
    pub fn has_alpha(&self) -> bool {
        self.channels == 2 || self.channels == 4
    }

    /// Number of colour channels, alpha excluded (1 or 3).
    pub fn color_channels(&self) -> u8 {
        if self.channels >= 3 {
            3
        } else {
            1
        }
    }
}

// The pixel data can be tens of millions of samples: keep it out of debug output and logs.
impl fmt::Debug for RawImage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RawImage")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("channels", &self.channels)
            .field("linear", &self.linear)
            .field("bit_depth", &self.bit_depth)
            .field("samples", &self.data.len())
            .finish()
    }
}

/// The formats `decode` accepts, recognised from the first bytes of the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SniffedFormat {
    Png,
    Jpeg,
    Bmp,
    Exr,
}

impl SniffedFormat {
    /// A short lowercase name ("png", "jpeg", "bmp", "exr").
    pub fn as_str(self) -> &'static str {
        match self {
            SniffedFormat::Png => "png",
            SniffedFormat::Jpeg => "jpeg",
            SniffedFormat::Bmp => "bmp",
            SniffedFormat::Exr => "exr",
        }
    }
}

/// Recognise the format from the magic bytes. File names and content types sent by clients are
/// not trusted; only the content decides.
pub fn sniff(bytes: &[u8]) -> Option<SniffedFormat> {
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(SniffedFormat::Png)
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(SniffedFormat::Jpeg)
    } else if bytes.starts_with(b"BM") && bytes.len() >= 14 {
        Some(SniffedFormat::Bmp)
    } else if bytes.starts_with(&[0x76, 0x2F, 0x31, 0x01]) {
        Some(SniffedFormat::Exr)
    } else {
        None
    }
}

/// Common image formats we recognise but do not decode, so the message can say what to do.
fn known_unsupported(bytes: &[u8]) -> Option<&'static str> {
    if bytes.starts_with(b"GIF87a") || bytes.starts_with(b"GIF89a") {
        Some("GIF")
    } else if bytes.starts_with(b"II*\0") || bytes.starts_with(b"MM\0*") {
        Some("TIFF")
    } else if bytes.len() >= 12 && &bytes[0..4] == b"RIFF" && &bytes[8..12] == b"WEBP" {
        Some("WebP")
    } else if bytes.starts_with(b"#?RADIANCE") || bytes.starts_with(b"#?RGBE") {
        Some("Radiance HDR")
    } else if bytes.starts_with(b"8BPS") {
        Some("Photoshop PSD")
    } else if bytes.starts_with(b"DDS ") {
        Some("DDS")
    } else if bytes.starts_with(b"qoif") {
        Some("QOI")
    } else if bytes.len() >= 12 && &bytes[4..8] == b"ftyp" {
        Some("HEIF/AVIF")
    } else {
        None
    }
}

/// Decode an uploaded image. `field` names the upload in error messages.
///
/// The format is sniffed from the bytes; the declared dimensions are checked against `limits`
/// before pixels are decoded. Corrupt, truncated or hostile input gives an error, never a panic
/// (a panic inside a third-party decoder is caught and reported as `invalid_image`).
pub fn decode(bytes: &[u8], field: &str, limits: &DecodeLimits) -> Result<RawImage, MaterialError> {
    decode_as(bytes, field, limits, Sampling::Area)
}

/// `decode`, reducing an image larger than `limits.working_side` with `sampling`.
pub fn decode_as(
    bytes: &[u8],
    field: &str,
    limits: &DecodeLimits,
    sampling: Sampling,
) -> Result<RawImage, MaterialError> {
    if bytes.is_empty() {
        return Err(MaterialError::corrupt(field, "the file is empty"));
    }
    let format = match sniff(bytes) {
        Some(f) => f,
        None => {
            return Err(match known_unsupported(bytes) {
                Some(name) => MaterialError::unsupported(
                    field,
                    format!("{name} images are not supported; convert it to PNG (8 or 16 bit), JPEG, BMP or OpenEXR"),
                ),
                None => MaterialError::UnknownFormat { field: field.to_string() },
            })
        }
    };
    // Decoders are third-party code fed with untrusted bytes: a panic there must become an error
    // for this upload, not take a worker thread down.
    if format == SniffedFormat::Jpeg && !jpeg_is_complete(bytes) {
        // The JPEG decoder fills a missing end with grey and reports success.
        return Err(MaterialError::corrupt(
            field,
            "the JPEG file is truncated (it does not end with the end-of-image marker)",
        ));
    }
    if format == SniffedFormat::Jpeg && !jpeg_data_covers_frame(bytes) {
        // The decoder fills the missing blocks with grey too, at the cost of the declared size.
        return Err(MaterialError::corrupt(
            field,
            "the JPEG file holds too little image data for the size its header declares",
        ));
    }
    match catch_unwind(AssertUnwindSafe(|| match format {
        SniffedFormat::Exr => decode_exr(bytes, field, limits)
            .map(|img| reduce_f32(img, limits.working_side, sampling)),
        SniffedFormat::Png => decode_with_image(bytes, ImageFormat::Png, field, limits, sampling),
        SniffedFormat::Jpeg => decode_with_image(bytes, ImageFormat::Jpeg, field, limits, sampling),
        SniffedFormat::Bmp => decode_with_image(bytes, ImageFormat::Bmp, field, limits, sampling),
    })) {
        Ok(result) => result,
        Err(_) => Err(MaterialError::corrupt(
            field,
            "the decoder failed on malformed data",
        )),
    }
}

/// Whether a JPEG ends with its end-of-image marker (trailing zero padding allowed).
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let end = bytes.iter().rposition(|b| *b != 0).map_or(0, |i| i + 1);
    end >= 4 && bytes[..end].ends_with(&[0xFF, 0xD9])
}

/// Whether a JPEG's entropy-coded data can hold the frame its header declares. Every 8x8 block of
/// every component needs at least one bit in some scan (its DC code; baseline and progressive
/// alike), so the scans' bytes are at least the first component's block count / 8. A file below
/// that was cut or forged and would decode to grey at its declared size. A file whose markers do
/// not parse is left to the decoder.
fn jpeg_data_covers_frame(bytes: &[u8]) -> bool {
    let (mut blocks, mut scan_bytes, mut i) = (None::<u64>, 0u64, 2usize);
    while i + 4 <= bytes.len() {
        if bytes[i] != 0xFF {
            return true;
        }
        let marker = bytes[i + 1];
        if marker == 0xFF {
            i += 1; // fill byte
            continue;
        }
        if marker == 0xD9 {
            break;
        }
        if matches!(marker, 0x01 | 0xD0..=0xD7) {
            i += 2; // markers without a length
            continue;
        }
        let len = u16::from_be_bytes([bytes[i + 2], bytes[i + 3]]) as usize;
        if len < 2 {
            return true; // a length that does not count itself: for the decoder to refuse
        }
        let segment = bytes.get(i + 4..i + 2 + len).unwrap_or(&bytes[i + 4..]);
        let is_frame = matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC);
        if is_frame && segment.len() >= 9 {
            let h = u16::from_be_bytes([segment[1], segment[2]]) as u64;
            let w = u16::from_be_bytes([segment[3], segment[4]]) as u64;
            let (hmax, vmax) = segment[6..].chunks(3).take(segment[5] as usize).fold(
                (1u64, 1u64),
                |(hm, vm), c| {
                    let f = c.get(1).copied().unwrap_or(0x11);
                    (hm.max((f >> 4) as u64), vm.max((f & 15) as u64))
                },
            );
            let f = segment[7];
            let (h1, v1) = (((f >> 4) as u64).max(1), ((f & 15) as u64).max(1));
            // The first component's blocks: its share of the frame, in 8x8 blocks.
            blocks = Some((w * h1).div_ceil(8 * hmax) * (h * v1).div_ceil(8 * vmax));
        }
        i += 2 + len;
        if marker == 0xDA {
            // Entropy-coded data runs to the next marker other than a stuffed 0xFF00 or a restart.
            let start = i;
            while i + 1 < bytes.len()
                && !(bytes[i] == 0xFF
                    && bytes[i + 1] != 0
                    && !(0xD0..=0xD7).contains(&bytes[i + 1]))
            {
                i += 1;
            }
            scan_bytes += (i - start) as u64;
        }
    }
    blocks.is_none_or(|b| scan_bytes * 8 >= b)
}

/// Bytes the file's samples take once decoded at full size (as 8/16-bit integers or 16/32-bit
/// floats), read from its header only. For a per-request budget, before anything is decoded.
/// Returns (width, height, bytes) of the first layer.
pub fn declared_bytes(
    bytes: &[u8],
    field: &str,
    limits: &DecodeLimits,
) -> Result<(u64, u64, u64), MaterialError> {
    let format = match sniff(bytes) {
        Some(f) => f,
        // `decode` gives the precise error.
        None => return Ok((0, 0, 0)),
    };
    let image_format = match format {
        SniffedFormat::Png => ImageFormat::Png,
        SniffedFormat::Jpeg => ImageFormat::Jpeg,
        SniffedFormat::Bmp => ImageFormat::Bmp,
        SniffedFormat::Exr => {
            let meta = exr::meta::MetaData::read_from_buffered(Cursor::new(bytes), false)
                .map_err(|e| MaterialError::corrupt(field, e))?;
            let mut total: u64 = 0;
            let first = meta
                .headers
                .first()
                .map_or((0, 0), |h| (h.layer_size.0 as u64, h.layer_size.1 as u64));
            for h in meta.headers.iter() {
                check_limits(field, h.layer_size.0 as u64, h.layer_size.1 as u64, limits)?;
                let samples = (h.layer_size.0 as u64 * h.layer_size.1 as u64)
                    .saturating_mul(h.channels.list.len() as u64);
                total = total.saturating_add(samples.saturating_mul(4));
            }
            return Ok((first.0, first.1, total));
        }
    };
    let decoder = catch_unwind(AssertUnwindSafe(|| {
        ImageReader::with_format(Cursor::new(bytes), image_format).into_decoder()
    }))
    .map_err(|_| MaterialError::corrupt(field, "the decoder failed on malformed data"))?
    .map_err(|e| map_image_error(field, e, None))?;
    let (w, h) = decoder.dimensions();
    check_limits(field, w as u64, h as u64, limits)?;
    Ok((w as u64, h as u64, decoder.total_bytes()))
}

/// The whole factor an image of `width` x `height` is reduced by for `working_side`.
fn reduction(width: u32, height: u32, working_side: Option<u32>) -> usize {
    match working_side {
        Some(side) if side > 0 => (width.max(height) / side).max(1) as usize,
        _ => 1,
    }
}

/// Interleaved samples of `w` x `h` pixels reduced by `k` in each direction, scaled by `scale`.
fn reduce_samples<T: Copy + Into<f32>>(
    raw: &[T],
    w: usize,
    h: usize,
    c: usize,
    k: usize,
    scale: f32,
    sampling: Sampling,
) -> (usize, usize, Vec<f32>) {
    let (ow, oh) = ((w / k).max(1), (h / k).max(1));
    let mut out = vec![0f32; ow * oh * c];
    match sampling {
        Sampling::Nearest => {
            for oy in 0..oh {
                let y = (oy * k + k / 2).min(h - 1);
                for ox in 0..ow {
                    let x = (ox * k + k / 2).min(w - 1);
                    for ch in 0..c {
                        out[(oy * ow + ox) * c + ch] = raw[(y * w + x) * c + ch].into() * scale;
                    }
                }
            }
        }
        Sampling::Area => {
            // Row by row into one accumulator row: memory stays at one output row.
            let mut acc = vec![0f32; ow * c];
            // A side shorter than k (a long, thin strip) is one block of that side's length.
            let (bw, bh) = (k.min(w), k.min(h));
            let norm = scale / (bw * bh) as f32;
            for oy in 0..oh {
                acc.iter_mut().for_each(|v| *v = 0.0);
                for y in oy * k..oy * k + bh {
                    let row = &raw[y * w * c..(y + 1) * w * c];
                    for ox in 0..ow {
                        for x in ox * k..ox * k + bw {
                            for ch in 0..c {
                                acc[ox * c + ch] += row[x * c + ch].into();
                            }
                        }
                    }
                }
                for (o, a) in out[oy * ow * c..(oy + 1) * ow * c].iter_mut().zip(&acc) {
                    *o = a * norm;
                }
            }
        }
    }
    (ow, oh, out)
}

/// An already decoded float image reduced for `working_side` (EXR files).
fn reduce_f32(img: RawImage, working_side: Option<u32>, sampling: Sampling) -> RawImage {
    let k = reduction(img.width, img.height, working_side);
    if k == 1 {
        return img;
    }
    let c = img.channels as usize;
    let (ow, oh, data) = reduce_samples(
        &img.data,
        img.width as usize,
        img.height as usize,
        c,
        k,
        1.0,
        sampling,
    );
    RawImage {
        width: ow as u32,
        height: oh as u32,
        data,
        ..img
    }
}

fn check_limits(
    field: &str,
    width: u64,
    height: u64,
    limits: &DecodeLimits,
) -> Result<(), MaterialError> {
    if width == 0 || height == 0 {
        return Err(MaterialError::corrupt(
            field,
            format!("the image declares a size of {width}x{height}"),
        ));
    }
    let max_dim = limits.max_dimension as u64;
    if width > max_dim || height > max_dim || width.saturating_mul(height) > limits.max_pixels {
        return Err(MaterialError::TooLarge {
            field: field.to_string(),
            width,
            height,
            limit: format!(
                "at most {} pixels per side and {} pixels in total",
                limits.max_dimension, limits.max_pixels
            ),
        });
    }
    Ok(())
}

fn map_image_error(field: &str, err: ImageError, size: Option<(u32, u32)>) -> MaterialError {
    match err {
        ImageError::Unsupported(e) => MaterialError::unsupported(
            field,
            format!("this variant of the format is not supported ({e}); re-save it as a plain 8- or 16-bit PNG"),
        ),
        ImageError::Limits(e) => {
            let (width, height) = size.unwrap_or((0, 0));
            MaterialError::TooLarge {
                field: field.to_string(),
                width: width as u64,
                height: height as u64,
                limit: format!("the decoder's memory limit: {e}"),
            }
        }
        other => MaterialError::corrupt(field, other),
    }
}

fn decode_with_image(
    bytes: &[u8],
    format: ImageFormat,
    field: &str,
    limits: &DecodeLimits,
    sampling: Sampling,
) -> Result<RawImage, MaterialError> {
    // The decoder enforces the same bounds while decoding (second line of defence), and its
    // allocations are capped at what the largest accepted image needs (4 channels x 16 bit) plus
    // headroom for its own buffers.
    let mut decoder_limits = Limits::default();
    decoder_limits.max_alloc = Some(limits.max_pixels.saturating_mul(8).saturating_add(64 << 20));
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    reader.limits(decoder_limits.clone());
    // Creating the decoder reads the header only: nothing proportional to the image size is
    // allocated before the declared size has passed the limits. (The dimension limits are set
    // after our own check, so the error can say which size was declared.)
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| map_image_error(field, e, None))?;
    let (width, height) = decoder.dimensions();
    check_limits(field, width as u64, height as u64, limits)?;
    let size = Some((width, height));
    decoder_limits.max_image_width = Some(limits.max_dimension);
    decoder_limits.max_image_height = Some(limits.max_dimension);
    decoder
        .set_limits(decoder_limits.clone())
        .map_err(|e| map_image_error(field, e, size))?;
    decoder_limits
        .reserve(decoder.total_bytes())
        .map_err(|e| map_image_error(field, e, size))?;
    // Photos from phones are often stored sideways with an EXIF orientation tag; label masks
    // drawn on them follow the displayed orientation, so apply it. Unreadable metadata is not
    // worth rejecting the image for.
    let orientation = decoder.orientation().unwrap_or(Orientation::NoTransforms);
    let mut img =
        DynamicImage::from_decoder(decoder).map_err(|e| map_image_error(field, e, size))?;
    img.apply_orientation(orientation);
    let (width, height) = (img.width(), img.height());
    let k = reduction(width, height, limits.working_side);
    if k > 1 {
        return Ok(reduce_image(img, k, sampling));
    }

    fn scale8(raw: Vec<u8>) -> Vec<f32> {
        raw.into_iter().map(|v| v as f32 / 255.0).collect()
    }
    fn scale16(raw: Vec<u16>) -> Vec<f32> {
        raw.into_iter().map(|v| v as f32 / 65535.0).collect()
    }
    let (channels, bit_depth, linear, data) = match img {
        DynamicImage::ImageLuma8(b) => (1, 8, false, scale8(b.into_raw())),
        DynamicImage::ImageLumaA8(b) => (2, 8, false, scale8(b.into_raw())),
        DynamicImage::ImageRgb8(b) => (3, 8, false, scale8(b.into_raw())),
        DynamicImage::ImageRgba8(b) => (4, 8, false, scale8(b.into_raw())),
        DynamicImage::ImageLuma16(b) => (1, 16, false, scale16(b.into_raw())),
        DynamicImage::ImageLumaA16(b) => (2, 16, false, scale16(b.into_raw())),
        DynamicImage::ImageRgb16(b) => (3, 16, false, scale16(b.into_raw())),
        DynamicImage::ImageRgba16(b) => (4, 16, false, scale16(b.into_raw())),
        // Float buffers only come from float codecs (none enabled today): treat them as linear.
        DynamicImage::ImageRgb32F(b) => (3, 32, true, sanitize(b.into_raw())),
        DynamicImage::ImageRgba32F(b) => (4, 32, true, sanitize(b.into_raw())),
        other => (4, 32, true, sanitize(other.to_rgba32f().into_raw())),
    };
    Ok(RawImage {
        width,
        height,
        channels,
        data,
        linear,
        bit_depth,
    })
}

/// A decoded image reduced by `k` straight from its integer samples.
fn reduce_image(img: DynamicImage, k: usize, sampling: Sampling) -> RawImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (channels, bit_depth, linear, (ow, oh, data)) = match &img {
        DynamicImage::ImageLuma8(b) => (
            1,
            8,
            false,
            reduce_samples(b.as_raw().as_slice(), w, h, 1, k, 1.0 / 255.0, sampling),
        ),
        DynamicImage::ImageLumaA8(b) => (
            2,
            8,
            false,
            reduce_samples(b.as_raw().as_slice(), w, h, 2, k, 1.0 / 255.0, sampling),
        ),
        DynamicImage::ImageRgb8(b) => (
            3,
            8,
            false,
            reduce_samples(b.as_raw().as_slice(), w, h, 3, k, 1.0 / 255.0, sampling),
        ),
        DynamicImage::ImageRgba8(b) => (
            4,
            8,
            false,
            reduce_samples(b.as_raw().as_slice(), w, h, 4, k, 1.0 / 255.0, sampling),
        ),
        DynamicImage::ImageLuma16(b) => (
            1,
            16,
            false,
            reduce_samples(b.as_raw().as_slice(), w, h, 1, k, 1.0 / 65535.0, sampling),
        ),
        DynamicImage::ImageLumaA16(b) => (
            2,
            16,
            false,
            reduce_samples(b.as_raw().as_slice(), w, h, 2, k, 1.0 / 65535.0, sampling),
        ),
        DynamicImage::ImageRgb16(b) => (
            3,
            16,
            false,
            reduce_samples(b.as_raw().as_slice(), w, h, 3, k, 1.0 / 65535.0, sampling),
        ),
        DynamicImage::ImageRgba16(b) => (
            4,
            16,
            false,
            reduce_samples(b.as_raw().as_slice(), w, h, 4, k, 1.0 / 65535.0, sampling),
        ),
        other => {
            let f = other.to_rgba32f();
            let (ow, oh, d) = reduce_samples(f.as_raw().as_slice(), w, h, 4, k, 1.0, sampling);
            (4, 32, true, (ow, oh, sanitize(d)))
        }
    };
    RawImage {
        width: ow as u32,
        height: oh as u32,
        channels,
        data,
        linear,
        bit_depth,
    }
}

/// NaN would poison the optimisation and infinities overflow later arithmetic: NaN becomes 0 and
/// infinities the largest half-float value (EXR files are often half floats anyway).
fn sanitize(mut data: Vec<f32>) -> Vec<f32> {
    for v in &mut data {
        if v.is_nan() {
            *v = 0.0;
        } else if v.is_infinite() {
            *v = v.signum() * 65504.0;
        }
    }
    data
}

fn decode_exr(bytes: &[u8], field: &str, limits: &DecodeLimits) -> Result<RawImage, MaterialError> {
    use exr::prelude::*;

    // Headers only; every layer must fit the limits, and so must the sum of all samples (a file
    // may hold many layers or channels, all of which the reader would allocate).
    let meta = exr::meta::MetaData::read_from_buffered(Cursor::new(bytes), false)
        .map_err(|e| MaterialError::corrupt(field, e))?;
    if meta.headers.is_empty() {
        return Err(MaterialError::corrupt(field, "the EXR file has no layers"));
    }
    let mut total_samples: u64 = 0;
    for header in meta.headers.iter() {
        let size = header.layer_size;
        check_limits(field, size.0 as u64, size.1 as u64, limits)?;
        total_samples = total_samples.saturating_add(
            (size.0 as u64 * size.1 as u64).saturating_mul(header.channels.list.len() as u64),
        );
    }
    if total_samples > limits.max_pixels.saturating_mul(4) {
        let first = meta.headers[0].layer_size;
        return Err(MaterialError::TooLarge {
            field: field.to_string(),
            width: first.0 as u64,
            height: first.1 as u64,
            limit: format!(
                "at most {} samples over all layers and channels",
                limits.max_pixels.saturating_mul(4)
            ),
        });
    }
    if meta.headers.iter().all(|h| h.deep) {
        return Err(MaterialError::unsupported(
            field,
            "deep EXR images are not supported; flatten the image first",
        ));
    }

    // Sequential decoding: the service runs its own worker threads and ONNX Runtime pools, an
    // extra thread pool per upload would only compete with them.
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .non_parallel()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| MaterialError::corrupt(field, e))?;
    let layer = image.layer_data;
    let (w, h) = (layer.size.0, layer.size.1);
    check_limits(field, w as u64, h as u64, limits)?;
    let pixels = w * h;

    let list = &layer.channel_data.list;
    // Channel names may carry a layer prefix ("diffuse.R"); the part after the last dot decides.
    let find = |want: &str| {
        list.iter().find(|c| {
            let name = c.name.to_string();
            let base = name.rsplit('.').next().unwrap_or("");
            base.eq_ignore_ascii_case(want)
        })
    };
    let (r, g, b, a, y) = (find("R"), find("G"), find("B"), find("A"), find("Y"));
    let selected: Vec<Option<&AnyChannel<FlatSamples>>> = if r.is_some()
        || g.is_some()
        || b.is_some()
    {
        let mut v = vec![r, g, b];
        if a.is_some() {
            v.push(a);
        }
        v
    } else if let Some(y) = y {
        let mut v = vec![Some(y)];
        if a.is_some() {
            v.push(a);
        }
        v
    } else if list.len() == 1 {
        vec![Some(&list[0])]
    } else {
        let names: Vec<String> = list.iter().map(|c| c.name.to_string()).collect();
        return Err(MaterialError::unsupported(
            field,
            format!(
                "the EXR channels {names:?} are not understood; store the map as R, G, B (and A) or Y channels"
            ),
        ));
    };

    let channels = selected.len();
    let mut data = vec![0.0f32; pixels * channels];
    let mut all_half = true;
    for (ci, ch) in selected.iter().enumerate() {
        // A missing colour channel (e.g. a file with only R and G) stays 0.
        let Some(ch) = ch else { continue };
        if ch.sample_data.len() != pixels {
            return Err(MaterialError::corrupt(
                field,
                "an EXR channel has the wrong number of samples",
            ));
        }
        if !matches!(ch.sample_data, FlatSamples::F16(_)) {
            all_half = false;
        }
        for (i, v) in ch.sample_data.values_as_f32().enumerate() {
            data[i * channels + ci] = v;
        }
    }
    Ok(RawImage {
        width: w as u32,
        height: h as u32,
        channels: channels as u8,
        data: sanitize(data),
        linear: true,
        bit_depth: if all_half { 16 } else { 32 },
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use image::{ExtendedColorType, ImageEncoder};

    /// Encode raw samples with the `image` crate (8-bit: u8 samples, 16-bit: u16 samples).
    pub(crate) fn png8(w: u32, h: u32, color: ExtendedColorType, raw: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out)
            .write_image(raw, w, h, color)
            .unwrap();
        out
    }

    pub(crate) fn png16(w: u32, h: u32, color: ExtendedColorType, raw: &[u16]) -> Vec<u8> {
        // ImageEncoder takes 16-bit samples in native byte order.
        let bytes: Vec<u8> = raw.iter().flat_map(|v| v.to_ne_bytes()).collect();
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out)
            .write_image(&bytes, w, h, color)
            .unwrap();
        out
    }

    pub(crate) fn exr_file(
        w: usize,
        h: usize,
        channels: &[(&str, Vec<f32>)],
        half: bool,
    ) -> Vec<u8> {
        use exr::prelude::*;
        let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = channels
            .iter()
            .map(|(name, v)| {
                let samples = if half {
                    FlatSamples::F16(v.iter().map(|&x| f16::from_f32(x)).collect())
                } else {
                    FlatSamples::F32(v.clone())
                };
                AnyChannel::new(*name, samples)
            })
            .collect();
        let layer = Layer::new(
            (w, h),
            LayerAttributes::default(),
            Encoding::FAST_LOSSLESS,
            AnyChannels::sort(list),
        );
        let mut out = Cursor::new(Vec::new());
        Image::from_layer(layer)
            .write()
            .non_parallel()
            .to_buffered(&mut out)
            .unwrap();
        out.into_inner()
    }

    fn gradient8(w: u32, h: u32, c: usize) -> Vec<u8> {
        (0..(w * h) as usize * c)
            .map(|i| ((i * 7) % 256) as u8)
            .collect()
    }

    fn lim() -> DecodeLimits {
        DecodeLimits::default()
    }

    #[test]
    fn png8_all_color_types() {
        for (color, c) in [
            (ExtendedColorType::L8, 1u8),
            (ExtendedColorType::La8, 2),
            (ExtendedColorType::Rgb8, 3),
            (ExtendedColorType::Rgba8, 4),
        ] {
            let raw = gradient8(5, 3, c as usize);
            let img = decode(&png8(5, 3, color, &raw), "albedo", &lim()).unwrap();
            assert_eq!(
                (
                    img.width,
                    img.height,
                    img.channels,
                    img.bit_depth,
                    img.linear
                ),
                (5, 3, c, 8, false)
            );
            let expect: Vec<f32> = raw.iter().map(|&v| v as f32 / 255.0).collect();
            assert_eq!(img.data, expect, "{color:?}");
        }
    }

    #[test]
    fn png16_keeps_16_bit_precision() {
        for (color, c) in [
            (ExtendedColorType::L16, 1u8),
            (ExtendedColorType::La16, 2),
            (ExtendedColorType::Rgb16, 3),
            (ExtendedColorType::Rgba16, 4),
        ] {
            // Values 1 apart in 16 bits: indistinguishable after any 8-bit reduction.
            let raw: Vec<u16> = (0..4 * 2 * c as usize).map(|i| 30000 + i as u16).collect();
            let img = decode(&png16(4, 2, color, &raw), "normal", &lim()).unwrap();
            assert_eq!((img.channels, img.bit_depth), (c, 16));
            for (v, r) in img.data.iter().zip(&raw) {
                assert!(
                    (v * 65535.0 - *r as f32).abs() < 1e-2,
                    "{color:?}: {v} vs {r}"
                );
            }
            let distinct: std::collections::BTreeSet<u32> = img
                .data
                .iter()
                .map(|v| (v * 65535.0).round() as u32)
                .collect();
            assert_eq!(distinct.len(), raw.len());
        }
    }

    #[test]
    fn jpeg_and_bmp() {
        let raw = vec![200u8; 16 * 16 * 3];
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 95)
            .write_image(&raw, 16, 16, ExtendedColorType::Rgb8)
            .unwrap();
        let img = decode(&jpg, "target0", &lim()).unwrap();
        assert_eq!(
            (img.width, img.height, img.channels, img.bit_depth),
            (16, 16, 3, 8)
        );
        assert!(img.data.iter().all(|v| (v - 200.0 / 255.0).abs() < 0.02));

        let gray = vec![50u8; 8 * 8];
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new(&mut jpg)
            .write_image(&gray, 8, 8, ExtendedColorType::L8)
            .unwrap();
        let img = decode(&jpg, "target0", &lim()).unwrap();
        assert_eq!(img.channels, 1);

        let raw = gradient8(7, 5, 3); // odd width: BMP rows are padded
        let mut bmp = Vec::new();
        image::codecs::bmp::BmpEncoder::new(&mut bmp)
            .write_image(&raw, 7, 5, ExtendedColorType::Rgb8)
            .unwrap();
        let img = decode(&bmp, "roughness", &lim()).unwrap();
        assert_eq!((img.width, img.height, img.channels), (7, 5, 3));
        let expect: Vec<f32> = raw.iter().map(|&v| v as f32 / 255.0).collect();
        assert_eq!(img.data, expect);
    }

    #[test]
    fn jpeg_exif_orientation_is_applied() {
        // 4x2 image, left half dark, right half bright, tagged "rotate 90 degrees clockwise".
        let raw: Vec<u8> = (0..8)
            .flat_map(|i| if i % 4 < 2 { [0u8; 3] } else { [255u8; 3] })
            .collect();
        let mut exif = b"II*\0".to_vec();
        exif.extend(8u32.to_le_bytes());
        exif.extend(1u16.to_le_bytes());
        exif.extend(0x0112u16.to_le_bytes());
        exif.extend(3u16.to_le_bytes());
        exif.extend(1u32.to_le_bytes());
        exif.extend(6u16.to_le_bytes());
        exif.extend([0, 0, 0, 0, 0, 0]);
        let mut jpg = Vec::new();
        let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 100);
        enc.set_exif_metadata(exif).unwrap();
        enc.write_image(&raw, 4, 2, ExtendedColorType::Rgb8)
            .unwrap();
        let img = decode(&jpg, "target0", &lim()).unwrap();
        assert_eq!((img.width, img.height), (2, 4), "displayed orientation");
        // After a clockwise quarter turn the bright right half is at the bottom.
        assert!(img.get(0, 0, 0) < 0.3 && img.get(1, 3, 0) > 0.7);
    }

    #[test]
    fn exr_rgb_rgba_gray_and_layer_prefixes() {
        let (w, h) = (6, 4);
        let n = w * h;
        let r: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 0.5).collect();
        let g: Vec<f32> = (0..n).map(|i| 2.0 + i as f32).collect();
        let b: Vec<f32> = vec![0.25; n];
        let a: Vec<f32> = vec![1.0; n];
        let img = decode(
            &exr_file(
                w,
                h,
                &[("R", r.clone()), ("G", g.clone()), ("B", b.clone())],
                false,
            ),
            "albedo",
            &lim(),
        )
        .unwrap();
        assert_eq!(
            (
                img.width,
                img.height,
                img.channels,
                img.linear,
                img.bit_depth
            ),
            (6, 4, 3, true, 32)
        );
        for i in 0..n {
            assert_eq!(
                &img.data[i * 3..i * 3 + 3],
                &[r[i], g[i], b[i]],
                "values kept as stored, out of [0,1] too"
            );
        }
        let img = decode(
            &exr_file(
                w,
                h,
                &[
                    ("R", r.clone()),
                    ("G", g.clone()),
                    ("B", b.clone()),
                    ("A", a),
                ],
                true,
            ),
            "albedo",
            &lim(),
        )
        .unwrap();
        assert_eq!((img.channels, img.bit_depth), (4, 16));
        assert!((img.get(3, 1, 0) - r[9]).abs() < 1e-2);

        let img = decode(
            &exr_file(w, h, &[("Y", b.clone())], false),
            "roughness",
            &lim(),
        )
        .unwrap();
        assert_eq!(img.channels, 1);
        let img = decode(
            &exr_file(
                w,
                h,
                &[
                    ("diffuse.R", r.clone()),
                    ("diffuse.G", g),
                    ("diffuse.B", b.clone()),
                ],
                false,
            ),
            "albedo",
            &lim(),
        )
        .unwrap();
        assert_eq!(img.channels, 3);
        let img = decode(
            &exr_file(w, h, &[("height", b.clone())], false),
            "roughness",
            &lim(),
        )
        .unwrap();
        assert_eq!(img.channels, 1);
        let err = decode(
            &exr_file(w, h, &[("U", b.clone()), ("V", b)], false),
            "normal",
            &lim(),
        )
        .unwrap_err();
        assert_eq!(err.code().as_str(), "unsupported_image");
    }

    #[test]
    fn exr_nan_and_inf_are_sanitized() {
        let v = vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.5];
        let img = decode(&exr_file(2, 2, &[("Y", v)], false), "roughness", &lim()).unwrap();
        assert_eq!(img.data, vec![0.0, 65504.0, -65504.0, 0.5]);
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut crc = 0xFFFF_FFFFu32;
        for &b in data {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend((data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend(data);
        out.extend(&body);
        out.extend(crc32(&body).to_be_bytes());
    }

    /// A well-formed PNG header claiming `w` x `h` RGBA 8-bit, followed by a few bytes of data.
    fn png_claiming(w: u32, h: u32) -> Vec<u8> {
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend(w.to_be_bytes());
        ihdr.extend(h.to_be_bytes());
        ihdr.extend([8, 6, 0, 0, 0]);
        chunk(&mut out, b"IHDR", &ihdr);
        // zlib stream of a few zero bytes: far too little data, but a decoder would allocate first.
        chunk(
            &mut out,
            b"IDAT",
            &[0x78, 0x9c, 0x63, 0x60, 0x00, 0x00, 0x00, 0x02, 0x00, 0x01],
        );
        chunk(&mut out, b"IEND", &[]);
        out
    }

    #[test]
    fn png_bomb_is_rejected_before_decoding() {
        assert_eq!(crc32(b"IEND"), 0xAE42_6082);
        let bomb = png_claiming(100_000, 100_000);
        assert!(bomb.len() < 100);
        let err = decode(&bomb, "albedo", &lim()).unwrap_err();
        match &err {
            MaterialError::TooLarge {
                field,
                width,
                height,
                ..
            } => {
                assert_eq!(
                    (field.as_str(), *width, *height),
                    ("albedo", 100_000, 100_000)
                );
            }
            other => panic!("expected TooLarge, got {other:?}"),
        }
        assert_eq!(err.code().as_str(), "image_too_large");
        assert!(err.to_string().contains("albedo") && err.to_string().contains("100000x100000"));
        // Within the per-side limit but over the pixel budget.
        let err = decode(&png_claiming(16000, 16000), "albedo", &lim()).unwrap_err();
        assert_eq!(err.code().as_str(), "image_too_large");
    }

    #[test]
    fn bmp_bomb_is_rejected() {
        let raw = gradient8(2, 2, 3);
        let mut bmp = Vec::new();
        image::codecs::bmp::BmpEncoder::new(&mut bmp)
            .write_image(&raw, 2, 2, ExtendedColorType::Rgb8)
            .unwrap();
        // BITMAPINFOHEADER width and height at offsets 18 and 22.
        bmp[18..22].copy_from_slice(&60_000i32.to_le_bytes());
        bmp[22..26].copy_from_slice(&60_000i32.to_le_bytes());
        let err = decode(&bmp, "specular", &lim()).unwrap_err();
        assert_eq!(err.code().as_str(), "image_too_large", "{err}");
    }

    #[test]
    fn limits_apply_to_every_format() {
        let tight = DecodeLimits {
            max_pixels: 100,
            max_dimension: 50,
            working_side: None,
        };
        let png = png8(20, 20, ExtendedColorType::L8, &vec![0; 400]);
        assert_eq!(
            decode(&png, "a", &tight).unwrap_err().code().as_str(),
            "image_too_large"
        );
        let png = png8(60, 1, ExtendedColorType::L8, &[0; 60]);
        assert_eq!(
            decode(&png, "a", &tight).unwrap_err().code().as_str(),
            "image_too_large"
        );
        let exr = exr_file(20, 20, &[("Y", vec![0.0; 400])], false);
        assert_eq!(
            decode(&exr, "a", &tight).unwrap_err().code().as_str(),
            "image_too_large"
        );
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new(&mut jpg)
            .write_image(&vec![0; 400], 20, 20, ExtendedColorType::L8)
            .unwrap();
        assert_eq!(
            decode(&jpg, "a", &tight).unwrap_err().code().as_str(),
            "image_too_large"
        );
        // Exactly at the limit passes.
        let ok = DecodeLimits {
            max_pixels: 400,
            max_dimension: 20,
            working_side: None,
        };
        assert!(decode(&exr, "a", &ok).is_ok());
    }

    #[test]
    fn large_images_are_reduced_to_the_working_side_while_decoding() {
        let lim = DecodeLimits {
            working_side: Some(16),
            ..DecodeLimits::default()
        };
        // 70x40 by a factor 4 (70 / 16): 17x10, each pixel the mean of its 4x4 block.
        let raw: Vec<u8> = (0..70 * 40)
            .map(|i| if (i % 70) % 2 == 0 { 0 } else { 255 })
            .collect();
        let img = decode(&png8(70, 40, ExtendedColorType::L8, &raw), "albedo", &lim).unwrap();
        assert_eq!((img.width, img.height, img.channels), (17, 10, 1));
        assert!(
            img.data.iter().all(|v| (v - 0.5).abs() < 1e-6),
            "{:?}",
            &img.data[..4]
        );
        // Masks keep their labels.
        let m = decode_as(
            &png8(70, 40, ExtendedColorType::L8, &raw),
            "mask",
            &lim,
            Sampling::Nearest,
        )
        .unwrap();
        assert!(m.data.iter().all(|v| *v == 0.0 || *v == 1.0));
        // At most twice the working side: kept as it is.
        let img = decode(
            &png8(31, 8, ExtendedColorType::L8, &[9; 31 * 8]),
            "albedo",
            &lim,
        )
        .unwrap();
        assert_eq!((img.width, img.height), (31, 8));
        let exr = exr_file(64, 32, &[("Y", vec![0.25; 64 * 32])], false);
        let img = decode(&exr, "a", &lim).unwrap();
        assert_eq!((img.width, img.height), (16, 8));
        assert_eq!(
            declared_bytes(&png8(70, 40, ExtendedColorType::L8, &raw), "a", &lim).unwrap(),
            (70, 40, 2800)
        );
    }

    #[test]
    fn a_strip_thinner_than_the_reduction_factor_is_reduced_too() {
        let lim = DecodeLimits {
            working_side: Some(16),
            ..DecodeLimits::default()
        };
        // 2x260 by a factor 16: one column of 16, each the mean of a 2x16 block.
        let raw: Vec<u8> = (0..2 * 260)
            .map(|i| if i % 2 == 0 { 0 } else { 255 })
            .collect();
        for sampling in [Sampling::Area, Sampling::Nearest] {
            let img = decode_as(
                &png8(2, 260, ExtendedColorType::L8, &raw),
                "t",
                &lim,
                sampling,
            )
            .unwrap();
            assert_eq!((img.width, img.height), (1, 16));
            if sampling == Sampling::Area {
                assert!(
                    img.data.iter().all(|v| (v - 0.5).abs() < 1e-6),
                    "{:?}",
                    img.data
                );
            }
        }
    }

    #[test]
    fn truncated_jpegs_are_refused() {
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new(&mut jpg)
            .write_image(&gradient8(32, 32, 3), 32, 32, ExtendedColorType::Rgb8)
            .unwrap();
        assert!(decode(&jpg, "target0", &lim()).is_ok());
        let cut = &jpg[..jpg.len() * 2 / 3];
        let err = decode(cut, "target0", &lim()).unwrap_err();
        assert_eq!(err.code().as_str(), "invalid_image", "{err}");
        assert!(err.to_string().contains("truncated"), "{err}");
        let mut padded = jpg.clone();
        padded.extend_from_slice(&[0, 0, 0]);
        assert!(decode(&padded, "target0", &lim()).is_ok());
    }

    #[test]
    fn jpegs_with_too_little_data_for_their_declared_size_are_refused() {
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new(&mut jpg)
            .write_image(&gradient8(8, 8, 3), 8, 8, ExtendedColorType::Rgb8)
            .unwrap();
        assert!(jpeg_data_covers_frame(&jpg));
        let sof = jpg
            .windows(2)
            .position(|m| m == [0xFF, 0xC0])
            .expect("a frame header");
        jpg[sof + 5..sof + 9].copy_from_slice(&[0x10, 0x00, 0x10, 0x00]); // 4096x4096
        assert!(jpg.len() < 1000 && jpeg_is_complete(&jpg));
        let err = decode(&jpg, "target0", &lim()).unwrap_err();
        assert_eq!(err.code().as_str(), "invalid_image", "{err}");
        assert!(err.to_string().contains("too little image data"), "{err}");
        // A real JPEG of a flat colour, the least data per block an encoder writes, passes.
        let mut flat = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut flat, 10)
            .write_image(
                &vec![128u8; 512 * 512 * 3],
                512,
                512,
                ExtendedColorType::Rgb8,
            )
            .unwrap();
        assert!(jpeg_data_covers_frame(&flat), "{} bytes", flat.len());
        assert!(decode(&flat, "target0", &lim()).is_ok());
    }

    #[test]
    fn unknown_empty_and_unsupported_formats() {
        let err = decode(b"hello world, not an image", "albedo", &lim()).unwrap_err();
        assert_eq!(err.code().as_str(), "unknown_format");
        assert!(err.to_string().contains("`albedo`"));
        assert_eq!(
            decode(b"", "albedo", &lim()).unwrap_err().code().as_str(),
            "invalid_image"
        );
        let err = decode(b"GIF89a\x01\x00\x01\x00", "target0", &lim()).unwrap_err();
        assert_eq!(err.code().as_str(), "unsupported_image");
        assert!(err.to_string().contains("GIF") && err.to_string().contains("target0"));
        assert_eq!(
            decode(b"II*\0rest", "x", &lim())
                .unwrap_err()
                .code()
                .as_str(),
            "unsupported_image"
        );
    }

    /// Deterministic pseudo-random bytes (xorshift), no dependency needed.
    fn noise(seed: u64, n: usize) -> Vec<u8> {
        let mut s = seed | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 24) as u8
            })
            .collect()
    }

    fn sample_files() -> Vec<(&'static str, Vec<u8>)> {
        let raw16: Vec<u16> = (0..32 * 32 * 4).map(|i| (i * 37 % 65536) as u16).collect();
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new(&mut jpg)
            .write_image(&gradient8(32, 32, 3), 32, 32, ExtendedColorType::Rgb8)
            .unwrap();
        let mut bmp = Vec::new();
        image::codecs::bmp::BmpEncoder::new(&mut bmp)
            .write_image(&gradient8(32, 32, 3), 32, 32, ExtendedColorType::Rgb8)
            .unwrap();
        vec![
            (
                "png8",
                png8(32, 32, ExtendedColorType::Rgb8, &gradient8(32, 32, 3)),
            ),
            ("png16", png16(32, 32, ExtendedColorType::Rgba16, &raw16)),
            ("jpeg", jpg),
            ("bmp", bmp),
            (
                "exr",
                exr_file(
                    32,
                    32,
                    &[
                        ("R", vec![0.5; 1024]),
                        ("G", vec![0.1; 1024]),
                        ("B", vec![0.9; 1024]),
                    ],
                    true,
                ),
            ),
        ]
    }

    #[test]
    fn truncated_files_error_and_never_panic() {
        for (name, file) in sample_files() {
            assert!(
                decode(&file, "albedo", &lim()).is_ok(),
                "{name} decodes when complete"
            );
            // Every cut of the first 200 bytes (headers) and a spread over the rest: no panic.
            let cuts: Vec<usize> = (0..200.min(file.len()))
                .chain((200..file.len()).step_by(37))
                .collect();
            for cut in cuts {
                let _ = decode(&file[..cut], "albedo", &lim());
            }
            // Cut in the middle of the pixel data: an error (JPEG decoders may pad missing
            // scans with gray, so only the structured formats are held to an error here).
            let half = &file[..file.len() / 2];
            let r = decode(half, "albedo", &lim());
            if name != "jpeg" {
                let err = r.unwrap_err();
                assert!(
                    matches!(err.code().as_str(), "invalid_image"),
                    "{name}: {err}"
                );
                assert!(err.to_string().contains("albedo"));
            }
        }
    }

    #[test]
    fn random_bytes_behind_valid_magic_never_panic() {
        let magics: [&[u8]; 4] = [
            b"\x89PNG\r\n\x1a\n",
            &[0xFF, 0xD8, 0xFF, 0xE0],
            b"BM",
            &[0x76, 0x2F, 0x31, 0x01],
        ];
        for (k, magic) in magics.iter().enumerate() {
            for seed in 0..40u64 {
                let mut bytes = magic.to_vec();
                bytes.extend(noise(
                    seed * 31 + k as u64,
                    16 + (seed as usize * 97) % 3000,
                ));
                let _ = decode(&bytes, "albedo", &lim());
            }
        }
        // Flipped bytes inside valid files.
        for (_, file) in sample_files() {
            for seed in 0..30u64 {
                let mut f = file.clone();
                let r = noise(seed + 1000, 8);
                for j in 0..4 {
                    let pos = (r[j] as usize * 131 + r[j + 4] as usize * 7 + seed as usize * 13)
                        % f.len();
                    f[pos] ^= 0x5A;
                }
                let _ = decode(&f, "albedo", &lim());
            }
        }
    }

    #[test]
    fn sniffing() {
        assert_eq!(sniff(&png_claiming(1, 1)), Some(SniffedFormat::Png));
        assert_eq!(sniff(b"BM"), None, "too short for a BMP header");
        assert_eq!(
            sniff(&[0x76, 0x2F, 0x31, 0x01, 2]),
            Some(SniffedFormat::Exr)
        );
        assert_eq!(SniffedFormat::Jpeg.as_str(), "jpeg");
    }

    #[test]
    fn raw_image_helpers() {
        let img = RawImage {
            width: 2,
            height: 1,
            channels: 2,
            data: vec![0.1, 1.0, 0.3, 0.5],
            linear: false,
            bit_depth: 8,
        };
        assert_eq!(img.plane(0), vec![0.1, 0.3]);
        assert_eq!(img.plane(1), vec![1.0, 0.5]);
        assert!(img.has_alpha());
        assert_eq!(img.color_channels(), 1);
        assert_eq!(img.get(1, 0, 0), 0.3);
        assert!(
            !format!("{img:?}").contains("0.3"),
            "pixel data stays out of Debug"
        );
    }
}
