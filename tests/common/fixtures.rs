//! Test inputs made on the fly: small PNG/JPEG images, label masks, broken and hostile files, multipart bodies.

use std::io::Cursor;

use image::{DynamicImage, ImageBuffer, ImageFormat, Luma, Rgb};

fn encode(img: DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, format).expect("encode");
    out.into_inner()
}

/// Any image as a PNG file.
pub fn png_of(img: impl Into<DynamicImage>) -> Vec<u8> {
    encode(img.into(), ImageFormat::Png)
}

/// An 8-bit RGB PNG with a smooth pattern.
pub fn png_rgb(w: u32, h: u32) -> Vec<u8> {
    let img = ImageBuffer::from_fn(w, h, |x, y| {
        Rgb([(x * 255 / w.max(1)) as u8, (y * 255 / h.max(1)) as u8, 128])
    });
    encode(DynamicImage::ImageRgb8(img), ImageFormat::Png)
}

/// An 8-bit RGB PNG of pseudo-random noise: incompressible, so its size is about 3 w h bytes.
pub fn png_noise(w: u32, h: u32) -> Vec<u8> {
    let mut state = 0x2545_f491u32;
    let img = ImageBuffer::from_fn(w, h, |_, _| {
        let mut px = [0u8; 3];
        for c in &mut px {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            *c = (state >> 24) as u8;
        }
        Rgb(px)
    });
    encode(DynamicImage::ImageRgb8(img), ImageFormat::Png)
}

/// A JPEG photo-like target.
pub fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = ImageBuffer::from_fn(w, h, |x, y| {
        Rgb([
            ((x + y) % 256) as u8,
            (x * 3 % 256) as u8,
            (y * 5 % 256) as u8,
        ])
    });
    encode(DynamicImage::ImageRgb8(img), ImageFormat::Jpeg)
}

/// A gray label mask: left half `a`, right half `b`.
pub fn mask(w: u32, h: u32, a: u8, b: u8) -> Vec<u8> {
    let img = ImageBuffer::from_fn(w, h, |x, _| Luma([if x < w / 2 { a } else { b }]));
    encode(DynamicImage::ImageLuma8(img), ImageFormat::Png)
}

/// A valid PNG cut in half.
pub fn truncated_png() -> Vec<u8> {
    let mut b = png_rgb(64, 64);
    b.truncate(b.len() / 2);
    b
}

/// A PNG signature followed by garbage.
pub fn corrupt_png() -> Vec<u8> {
    let mut b = b"\x89PNG\r\n\x1a\n".to_vec();
    b.extend((0..200u32).map(|i| (i * 7 % 251) as u8));
    b
}

/// Bytes no image decoder knows.
pub fn not_an_image() -> Vec<u8> {
    b"this is a text file, not an image\n".to_vec()
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &byte in data {
        crc ^= byte as u32;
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

/// A tiny, well-formed PNG header declaring `w` x `h` pixels (a decompression bomb's calling
/// card): valid signature and IHDR with correct CRC, one small IDAT, IEND.
pub fn png_declaring(w: u32, h: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]); // 8-bit RGB
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    chunk(&mut out, b"IEND", &[]);
    out
}

/// A multipart/form-data body, built by hand so tests control every byte.
#[derive(Default)]
pub struct Form {
    boundary: String,
    body: Vec<u8>,
}

impl Form {
    pub fn new() -> Form {
        Form {
            boundary: "----mt-test-boundary-7d3f".into(),
            body: Vec::new(),
        }
    }

    pub fn text(mut self, name: &str, value: &str) -> Form {
        self.body.extend(
            format!(
                "--{}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n",
                self.boundary
            )
            .as_bytes(),
        );
        self.body.extend(value.as_bytes());
        self.body.extend(b"\r\n");
        self
    }

    pub fn file(mut self, name: &str, filename: &str, bytes: &[u8]) -> Form {
        self.body.extend(
            format!(
                "--{}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{filename}\"\r\nContent-Type: application/octet-stream\r\n\r\n",
                self.boundary
            )
            .as_bytes(),
        );
        self.body.extend(bytes);
        self.body.extend(b"\r\n");
        self
    }

    pub fn content_type(&self) -> String {
        format!("multipart/form-data; boundary={}", self.boundary)
    }

    /// The finished body (with the closing boundary).
    pub fn finish(mut self) -> (String, Vec<u8>) {
        self.body
            .extend(format!("--{}--\r\n", self.boundary).as_bytes());
        (self.content_type(), self.body)
    }

    /// The body without its closing boundary: a truncated upload.
    pub fn unfinished(self) -> (String, Vec<u8>) {
        (self.content_type(), self.body)
    }
}

/// A minimal valid submission: one small target and an albedo, with `spec`.
pub fn simple_form(spec: &str) -> Form {
    Form::new()
        .text("spec", spec)
        .file("albedo", "albedo.png", &png_rgb(16, 16))
        .file("target", "t.jpg", &jpeg(16, 16))
}

/// A small complete JPEG whose frame header claims `w` x `h` (a header bomb: a few hundred
/// bytes that would decode to w*h pixels).
pub fn jpeg_declaring(w: u16, h: u16) -> Vec<u8> {
    let mut out = jpeg(16, 16);
    let sof = out
        .windows(2)
        .position(|m| m[0] == 0xFF && (m[1] == 0xC0 || m[1] == 0xC2))
        .expect("a frame header");
    // FF C0, length (2), precision (1), height (2), width (2).
    out[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    out[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    out
}

/// A JPEG cut off in its scan data.
pub fn truncated_jpeg() -> Vec<u8> {
    let full = jpeg(64, 64);
    full[..full.len() * 2 / 3].to_vec()
}
