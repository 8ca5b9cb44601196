//! The fuzz targets' checks (`fuzz/src/lib.rs`) on the stable toolchain: every file of the
//! committed corpus (`fuzz/seeds/<target>`: seeds and the inputs that once crashed), then a
//! bounded run of seeded random mutations of them. `cargo fuzz` explores far more (docs/testing.md);
//! this keeps what it found fixed. `MT_FUZZ_SEED=<n>` repeats a run of the mutations.

#[path = "../fuzz/src/lib.rs"]
#[allow(dead_code)]
mod checks;
use crate::common;

use std::path::{Path, PathBuf};
use std::sync::Once;

/// Mutations per corpus file and target; a few seconds in a debug build.
const MUTATIONS_PER_FILE: usize = 250;

fn init() {
    static ONCE: Once = Once::new();
    ONCE.call_once(checks::init);
}

fn seeds_dir(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/seeds")
        .join(target)
}

fn corpus(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = seeds_dir(target);
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            (name, std::fs::read(&p).unwrap())
        })
        .collect();
    files.sort();
    assert!(files.len() >= 10, "{} holds too few seeds", dir.display());
    files
}

/// xorshift64*: reproducible from the printed seed, no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn run_seed(target: &str) -> u64 {
    let seed = std::env::var("MT_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        });
    println!("{target}: mutation seed {seed} (MT_FUZZ_SEED={seed} repeats it)");
    seed
}

/// One random edit in the style of libFuzzer's mutators: bits, bytes, interesting values,
/// inserted tokens, removed, repeated or spliced ranges.
fn mutate(rng: &mut Rng, input: &[u8], others: &[(String, Vec<u8>)], tokens: &[&[u8]]) -> Vec<u8> {
    let mut out = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        let len = out.len();
        match rng.below(8) {
            0 if len > 0 => {
                let i = rng.below(len);
                out[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                out[i] = [0x00, 0xff, 0x7f, 0x80, 0x01, b'9'][rng.below(6)];
            }
            2 if len >= 4 => {
                // A 32-bit field (sizes, lengths, offsets) set to an extreme.
                let i = rng.below(len - 3);
                let v: u32 = [0, 1, 0xffff_ffff, 0x7fff_ffff, 0x8000_0000, 65536][rng.below(6)];
                out[i..i + 4].copy_from_slice(&v.to_be_bytes());
            }
            3 => {
                let t = tokens[rng.below(tokens.len())];
                let i = rng.below(len + 1);
                out.splice(i..i, t.iter().copied());
            }
            4 if len > 1 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(64)).min(len);
                out.drain(a..b);
            }
            5 if len > 1 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(64)).min(len);
                let chunk = out[a..b].to_vec();
                let i = rng.below(len + 1);
                out.splice(i..i, chunk);
            }
            6 if len > 0 => out.truncate(rng.below(len)),
            _ => {
                let other = &others[rng.below(others.len())].1;
                if !other.is_empty() {
                    let cut = rng.below(len + 1);
                    let from = rng.below(other.len());
                    out.truncate(cut);
                    out.extend_from_slice(&other[from..]);
                }
            }
        }
    }
    out
}

fn replay(target: &str, check: fn(&[u8]), tokens: &[&[u8]]) {
    init();
    let files = corpus(target);
    for (name, bytes) in &files {
        let r = std::panic::catch_unwind(|| check(bytes));
        assert!(r.is_ok(), "{target}: corpus file {name} fails the checks");
    }
    let seed = run_seed(target);
    let mut rng = Rng(seed | 1);
    let mut n = 0;
    for (name, bytes) in &files {
        for _ in 0..MUTATIONS_PER_FILE {
            let input = mutate(&mut rng, bytes, &files, tokens);
            n += 1;
            if std::panic::catch_unwind(|| check(&input)).is_err() {
                let path = std::env::temp_dir().join(format!("mt-fuzz-{target}-{seed}-{n}"));
                std::fs::write(&path, &input).unwrap();
                panic!(
                    "{target}: a mutation of {name} fails the checks (seed {seed}); input saved \
                     to {} (add it to fuzz/seeds/{target} once fixed)",
                    path.display()
                );
            }
        }
    }
    println!(
        "{target}: {} corpus files, {n} mutations, all pass",
        files.len()
    );
}

const SPEC_TOKENS: &[&[u8]] = &[
    b"{",
    b"}",
    b"[",
    b"]",
    b":",
    b",",
    b"\"",
    b"null",
    b"true",
    b"-0",
    b"1e39",
    b"-1e39",
    b"1e400",
    b"9007199254740992",
    b"18446744073709551616",
    b"4294967296",
    b"0.0",
    b"NaN",
    b"\"seed\":",
    b"\"transfer\":",
    b"\"refine\":",
    b"\"light\":",
    b"\"power\":",
    b"\"rules\":",
    b"\"labels\":",
    b"\"weights\":",
    b"\"style_layers\":",
    b"\"num_targets\":",
    b"\"lr\":",
    b"\"iterations\":",
    b"\"outputs\":{\"formats\":[]}",
    b"\"kind\":\"dir\"",
    b"\\u0000",
    b"\xff",
];

const IMAGE_TOKENS: &[&[u8]] = &[
    b"\x89PNG\r\n\x1a\n",
    b"IHDR",
    b"IDAT",
    b"IEND",
    b"eXIf",
    b"\xff\xd8\xff",
    b"\xff\xd9",
    b"\xff\xc0",
    b"\xff\xc2",
    b"\xff\xda",
    b"\xff\xe1Exif\0\0",
    b"BM",
    b"v/1\x01",
    b"channels\0chlist\0",
    b"dataWindow\0box2i\0",
    b"compression\0",
    b"\0\0\0\0",
    b"\xff\xff\xff\xff",
];

#[test]
fn spec_parser_corpus_and_mutations() {
    replay("spec", checks::spec, SPEC_TOKENS);
}

#[test]
fn image_decoder_corpus_and_mutations() {
    replay("image", checks::image, IMAGE_TOKENS);
}

/// The checks have teeth: what a broken parser or decoder would hand on fails them.
#[test]
fn the_checks_fail_on_what_a_broken_service_would_do() {
    use material_transfer::api::ApiError;
    use material_transfer::job::spec::{self, InputSummary};
    init();
    let fails = |f: &dyn Fn()| std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).is_err();
    // An untrusted input answered with a 5xx.
    assert!(fails(&|| checks::check_api_error(
        ApiError::Internal("x".into()),
        "test"
    )));
    // A decoded image that skipped the limits or holds a sample out of range.
    let img = |width, height, v: f32| material_transfer::material::RawImage {
        width,
        height,
        channels: 1,
        data: vec![v; (width * height) as usize],
        linear: false,
        bit_depth: 8,
    };
    checks::check_image(&img(4, 4, 0.5));
    assert!(fails(&|| checks::check_image(&img(4096, 1, 0.5))));
    assert!(fails(&|| checks::check_image(&img(4, 4, f32::NAN))));
    assert!(fails(&|| checks::check_image(&img(4, 4, 1.5))));
    // A resolved spec the store could not read back, or with a value out of range.
    let inputs = InputSummary {
        num_targets: 1,
        ..Default::default()
    };
    let good = spec::resolve(
        &spec::parse(b"{}").unwrap(),
        checks::defaults(),
        &inputs,
        || 1,
    )
    .unwrap();
    checks::check_resolved(&good);
    let mut bad = good.clone();
    bad.light.size = f32::INFINITY;
    assert!(fails(&|| checks::check_resolved(&bad)));
    let mut bad = good;
    bad.transfer.lr = 0.0;
    assert!(fails(&|| checks::check_resolved(&bad)));
}

/// Writes the image seeds from the fixture generators and the service's own encoders:
/// `cargo test --test integration -- --ignored write_image_seeds`.
#[test]
#[ignore]
fn write_image_seeds() {
    use common::fixtures as f;
    use image::{DynamicImage, ImageBuffer, ImageFormat, Luma, LumaA, Rgb, Rgba};
    use material_transfer::material::{self, MapFormat, NormalConvention};
    let dir = seeds_dir("image");
    std::fs::create_dir_all(&dir).unwrap();
    let enc = |img: DynamicImage, format: ImageFormat| {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, format).unwrap();
        out.into_inner()
    };
    let grad = |x: u32, y: u32| ((x * 37 + y * 11) % 256) as u8;
    let mut seeds: Vec<(&str, Vec<u8>)> = vec![
        ("rgb8.png", f::png_rgb(8, 8)),
        ("noise8.png", f::png_noise(6, 5)),
        ("mask.png", f::mask(8, 8, 0, 255)),
        ("one_pixel.png", f::png_rgb(1, 1)),
        // Longer side over twice the working side: reduced while decoding.
        ("wide.png", f::png_rgb(300, 2)),
        ("tall_mask.png", f::mask(2, 260, 3, 200)),
        ("photo.jpg", f::jpeg(16, 16)),
        ("bomb.png", f::png_declaring(100_000, 100_000)),
        ("bomb.jpg", f::jpeg_declaring(60_000, 60_000)),
        ("truncated.png", f::truncated_png()),
        ("truncated.jpg", f::truncated_jpeg()),
        ("corrupt.png", f::corrupt_png()),
        ("text.txt", f::not_an_image()),
    ];
    let gray_alpha = ImageBuffer::from_fn(5, 4, |x, y| LumaA([grad(x, y), 200]));
    seeds.push((
        "gray_alpha.png",
        enc(DynamicImage::ImageLumaA8(gray_alpha), ImageFormat::Png),
    ));
    let rgba = ImageBuffer::from_fn(4, 4, |x, y| Rgba([grad(x, y), 10, 200, grad(y, x)]));
    seeds.push((
        "rgba8.png",
        enc(DynamicImage::ImageRgba8(rgba), ImageFormat::Png),
    ));
    let rgb16 = ImageBuffer::from_fn(4, 3, |x, y| Rgb([x as u16 * 9000, y as u16 * 20000, 65535]));
    seeds.push((
        "rgb16.png",
        enc(DynamicImage::ImageRgb16(rgb16), ImageFormat::Png),
    ));
    let gray16 = ImageBuffer::from_fn(3, 3, |x, y| Luma([(x * 3 + y) as u16 * 7000]));
    seeds.push((
        "gray16.png",
        enc(DynamicImage::ImageLuma16(gray16), ImageFormat::Png),
    ));
    let gray = ImageBuffer::from_fn(8, 8, |x, y| Luma([grad(x, y)]));
    seeds.push((
        "gray.jpg",
        enc(DynamicImage::ImageLuma8(gray), ImageFormat::Jpeg),
    ));
    let bmp = ImageBuffer::from_fn(5, 3, |x, y| Rgb([grad(x, y), 0, 255]));
    seeds.push((
        "rgb.bmp",
        enc(DynamicImage::ImageRgb8(bmp), ImageFormat::Bmp),
    ));
    let bmp_a = ImageBuffer::from_fn(3, 2, |x, y| Rgba([grad(x, y), 1, 2, 128]));
    seeds.push((
        "rgba.bmp",
        enc(DynamicImage::ImageRgba8(bmp_a), ImageFormat::Bmp),
    ));
    // EXR, as the service writes it: RGB albedo and one-channel roughness, 32-bit floats.
    let img = material::decode(&f::png_rgb(6, 6), "albedo", &Default::default()).unwrap();
    let maps = material::maps_tensor(
        &material::MapInputs {
            albedo: Some(&img),
            ..Default::default()
        },
        6,
        NormalConvention::OpenGl,
    );
    let exr = material::encode_maps(&maps, NormalConvention::OpenGl, MapFormat::Exr).unwrap();
    let mut owned: Vec<(String, Vec<u8>)> =
        seeds.into_iter().map(|(n, b)| (n.to_string(), b)).collect();
    for (name, bytes) in exr {
        if name.starts_with("albedo") || name.starts_with("roughness") {
            owned.push((name, bytes));
        }
    }
    for (name, bytes) in owned {
        std::fs::write(dir.join(&name), bytes).unwrap();
    }
}
