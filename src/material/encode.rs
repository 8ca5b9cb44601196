//! Encoding of maps tensors and images to PNG (8/16-bit) and OpenEXR files, and their 2x2 tiling.

use std::io::Cursor;
use std::str::FromStr;

use image::{ImageBuffer, ImageFormat, Luma, Rgb};
use ndarray::Array4;
use serde::{Deserialize, Serialize};

use super::convert::{decode_gamma, normal_z, NormalConvention};
use super::error::MaterialError;

/// File format of the output maps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapFormat {
    /// 8-bit PNG ("albedo.png"): what most tools expect.
    #[default]
    Png8,
    /// 16-bit PNG ("albedo_16.png"): no banding in smooth normals and roughness.
    Png16,
    /// 32-bit float OpenEXR ("albedo.exr"), linear values (albedo linearised, normals raw).
    Exr,
}

impl MapFormat {
    /// "png8", "png16" or "exr", as in the API and serde.
    pub fn as_str(self) -> &'static str {
        match self {
            MapFormat::Png8 => "png8",
            MapFormat::Png16 => "png16",
            MapFormat::Exr => "exr",
        }
    }

    /// The output file name of `map` ("albedo", "normal", ...) in this format. The 16-bit PNG
    /// carries a suffix so both PNG flavours can sit side by side in one folder or archive.
    pub fn file_name(self, map: &str) -> String {
        match self {
            MapFormat::Png8 => format!("{map}.png"),
            MapFormat::Png16 => format!("{map}_16.png"),
            MapFormat::Exr => format!("{map}.exr"),
        }
    }

    /// MIME type of the files.
    pub fn content_type(self) -> &'static str {
        match self {
            MapFormat::Png8 | MapFormat::Png16 => "image/png",
            MapFormat::Exr => "image/x-exr",
        }
    }
}

impl FromStr for MapFormat {
    type Err = String;
    /// Case-insensitive "png8" / "png16" / "exr".
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "png8" => Ok(MapFormat::Png8),
            "png16" => Ok(MapFormat::Png16),
            "exr" => Ok(MapFormat::Exr),
            other => Err(format!(
                "unknown map format `{other}`; use `png8`, `png16` or `exr`"
            )),
        }
    }
}

impl std::fmt::Display for MapFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The maps in output order, with their file base names.
pub const MAP_NAMES: [&str; 4] = ["albedo", "normal", "roughness", "specular"];

/// Row-major planes of one map in file values, with the number of planes (1 or 3).
struct MapPlanes {
    name: &'static str,
    planes: Vec<Vec<f32>>,
}

/// The four maps of a maps tensor as file-value planes for `format`.
///
/// PNG: albedo sRGB, normal (n+1)/2, roughness and specular as stored, all in [0, 1].
/// EXR: albedo linear (`albedo^2.2`, what the renderer uses), normal raw components in [-1, 1],
/// roughness and specular linear as they are.
fn map_planes(
    maps: &Array4<f32>,
    convention: NormalConvention,
    format: MapFormat,
) -> Vec<MapPlanes> {
    let (_, _, h, w) = maps.dim();
    let n = h * w;
    let std = maps.as_standard_layout();
    let src = std.as_slice().expect("standard layout is contiguous");
    let ch = |c: usize| &src[c * n..(c + 1) * n];
    let file = |v: f32| ((v + 1.0) * 0.5).clamp(0.0, 1.0);
    let exr = format == MapFormat::Exr;

    let albedo: Vec<Vec<f32>> = (0..3)
        .map(|c| {
            ch(c)
                .iter()
                .map(|&v| if exr { decode_gamma(file(v)) } else { file(v) })
                .collect()
        })
        .collect();

    let sy = match convention {
        NormalConvention::OpenGl => 1.0,
        NormalConvention::DirectX => -1.0,
    };
    let (mut nx, mut ny, mut nz) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
    for i in 0..n {
        let (mut x, mut y) = (ch(3)[i], ch(4)[i]);
        if !x.is_finite() || !y.is_finite() {
            (x, y) = (0.0, 0.0);
        }
        // The generator may step slightly outside the unit disk: project back so z exists.
        let len2 = x * x + y * y;
        if len2 > 1.0 {
            let len = len2.sqrt();
            x /= len;
            y /= len;
        }
        let z = normal_z(x, y);
        let y = sy * y;
        if exr {
            (nx[i], ny[i], nz[i]) = (x, y, z);
        } else {
            (nx[i], ny[i], nz[i]) = ((x + 1.0) * 0.5, (y + 1.0) * 0.5, (z + 1.0) * 0.5);
        }
    }

    let roughness: Vec<f32> = ch(5).iter().map(|&v| file(v)).collect();
    let specular: Vec<Vec<f32>> = (6..9)
        .map(|c| ch(c).iter().map(|&v| file(v)).collect())
        .collect();

    vec![
        MapPlanes {
            name: "albedo",
            planes: albedo,
        },
        MapPlanes {
            name: "normal",
            planes: vec![nx, ny, nz],
        },
        MapPlanes {
            name: "roughness",
            planes: vec![roughness],
        },
        MapPlanes {
            name: "specular",
            planes: specular,
        },
    ]
}

fn check_shape(
    t: &Array4<f32>,
    channels: usize,
    what: &str,
) -> Result<(usize, usize), MaterialError> {
    let (n, c, h, w) = t.dim();
    if n != 1 || c != channels || h == 0 || w == 0 {
        return Err(MaterialError::encode(
            what,
            format!("expected a tensor of shape [1, {channels}, H, W], got [{n}, {c}, {h}, {w}]"),
        ));
    }
    if h > u32::MAX as usize || w > u32::MAX as usize {
        return Err(MaterialError::encode(what, "the image is too large"));
    }
    Ok((h, w))
}

/// Encode the four maps of a maps tensor `[1, 9, H, W]` as files, in the order albedo, normal,
/// roughness, specular: `(file name, bytes)`, names from `MapFormat::file_name`.
///
/// The normal is written as RGB with z reconstructed, in the requested `convention` (DirectX:
/// green inverted); roughness is a single gray channel (EXR channel "Y"), the others RGB.
pub fn encode_maps(
    maps: &Array4<f32>,
    convention: NormalConvention,
    format: MapFormat,
) -> Result<Vec<(String, Vec<u8>)>, MaterialError> {
    let (h, w) = check_shape(maps, 9, "the material maps")?;
    map_planes(maps, convention, format)
        .into_iter()
        .map(|m| {
            let bytes = match format {
                MapFormat::Png8 => write_png(&m.planes, w, h, false, m.name)?,
                MapFormat::Png16 => write_png(&m.planes, w, h, true, m.name)?,
                MapFormat::Exr => write_exr(&m.planes, w, h, m.name)?,
            };
            Ok((format.file_name(m.name), bytes))
        })
        .collect()
}

/// Interleave 1 or 3 planes of [0, 1] values and write a PNG (8- or 16-bit).
fn write_png(
    planes: &[Vec<f32>],
    w: usize,
    h: usize,
    sixteen: bool,
    what: &str,
) -> Result<Vec<u8>, MaterialError> {
    let n = w * h;
    let c = planes.len();
    let mut out = Cursor::new(Vec::new());
    let err = |e: image::ImageError| MaterialError::encode(what, e);
    let (w32, h32) = (w as u32, h as u32);
    if sixteen {
        let mut raw = Vec::with_capacity(n * c);
        for i in 0..n {
            for p in planes {
                raw.push((p[i].clamp(0.0, 1.0) * 65535.0).round() as u16);
            }
        }
        match c {
            1 => ImageBuffer::<Luma<u16>, _>::from_raw(w32, h32, raw)
                .map(|b| b.write_to(&mut out, ImageFormat::Png)),
            3 => ImageBuffer::<Rgb<u16>, _>::from_raw(w32, h32, raw)
                .map(|b| b.write_to(&mut out, ImageFormat::Png)),
            _ => None,
        }
    } else {
        let mut raw = Vec::with_capacity(n * c);
        for i in 0..n {
            for p in planes {
                raw.push((p[i].clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
        match c {
            1 => ImageBuffer::<Luma<u8>, _>::from_raw(w32, h32, raw)
                .map(|b| b.write_to(&mut out, ImageFormat::Png)),
            3 => ImageBuffer::<Rgb<u8>, _>::from_raw(w32, h32, raw)
                .map(|b| b.write_to(&mut out, ImageFormat::Png)),
            _ => None,
        }
    }
    .ok_or_else(|| MaterialError::encode(what, "internal error: bad plane count"))?
    .map_err(err)?;
    Ok(out.into_inner())
}

/// Write 1 (channel "Y") or 3 (channels "R", "G", "B") planes as a 32-bit float, ZIP-compressed
/// (lossless) OpenEXR.
fn write_exr(
    planes: &[Vec<f32>],
    w: usize,
    h: usize,
    what: &str,
) -> Result<Vec<u8>, MaterialError> {
    use exr::prelude::*;
    let names: &[&str] = match planes.len() {
        1 => &["Y"],
        3 => &["R", "G", "B"],
        _ => {
            return Err(MaterialError::encode(
                what,
                "internal error: bad plane count",
            ))
        }
    };
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = names
        .iter()
        .zip(planes)
        .map(|(name, p)| AnyChannel::new(*name, FlatSamples::F32(p.clone())))
        .collect();
    let layer = Layer::new(
        (w, h),
        LayerAttributes::default(),
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(list),
    );
    let mut out = Cursor::new(Vec::new());
    Image::from_layer(layer)
        .write()
        .non_parallel()
        .to_buffered(&mut out)
        .map_err(|e| MaterialError::encode(what, e))?;
    Ok(out.into_inner())
}

/// An image tensor `[1, 3, H, W]` in [0, 1] as an 8-bit RGB PNG (values clamped and rounded).
pub fn try_encode_rgb_png8(img: &Array4<f32>) -> Result<Vec<u8>, MaterialError> {
    let (h, w) = check_shape(img, 3, "the image")?;
    let std = img.as_standard_layout();
    let src = std.as_slice().expect("standard layout is contiguous");
    let planes: Vec<Vec<f32>> = src.chunks_exact(h * w).map(|p| p.to_vec()).collect();
    write_png(&planes, w, h, false, "the image")
}

/// An image tensor `[1, 3, H, W]` in [0, 1] as an 8-bit RGB PNG (values clamped and rounded).
///
/// # Panics
/// When the tensor is not `[1, 3, H, W]` with H, W > 0 (a programming error; encoding into memory
/// cannot otherwise fail). Use `try_encode_rgb_png8` to get an error instead.
pub fn encode_rgb_png8(img: &Array4<f32>) -> Vec<u8> {
    try_encode_rgb_png8(img).unwrap_or_else(|e| panic!("encode_rgb_png8: {e}"))
}

/// Repeat `[N, C, H, W]` 2x2 into `[N, C, 2H, 2W]`: the usual way to look at seams.
pub fn tile2x2(img: &Array4<f32>) -> Array4<f32> {
    let (n, c, h, w) = img.dim();
    Array4::from_shape_fn((n, c, 2 * h, 2 * w), |(b, ch, y, x)| {
        img[[b, ch, y % h, x % w]]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::material::convert::{maps_tensor, MapInputs};
    use crate::material::decode::{decode, DecodeLimits, RawImage};

    /// A smooth maps tensor covering the value range, normals well inside the unit disk.
    fn sample_maps(r: usize) -> Array4<f32> {
        Array4::from_shape_fn((1, 9, r, r), |(_, c, y, x)| {
            let (u, v) = (x as f32 / r as f32, y as f32 / r as f32);
            let t = ((c as f32 + 1.0) * 1.7 * u + 2.3 * v + c as f32).sin();
            match c {
                3 => 0.6 * t,
                4 => 0.6 * (3.1 * u - 1.3 * v + 0.4).cos(),
                _ => 0.95 * t,
            }
        })
    }

    fn decode_all(files: &[(String, Vec<u8>)]) -> Vec<RawImage> {
        files
            .iter()
            .map(|(n, b)| decode(b, n, &DecodeLimits::default()).unwrap())
            .collect()
    }

    fn reread(files: &[(String, Vec<u8>)], r: usize, conv: NormalConvention) -> Array4<f32> {
        let imgs = decode_all(files);
        let inputs = MapInputs {
            albedo: Some(&imgs[0]),
            normal: Some(&imgs[1]),
            roughness: Some(&imgs[2]),
            specular: Some(&imgs[3]),
        };
        maps_tensor(&inputs, r, conv)
    }

    fn max_err(a: &Array4<f32>, b: &Array4<f32>) -> f32 {
        a.iter()
            .zip(b.iter())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn file_names_and_layout() {
        let m = sample_maps(8);
        for (fmt, names) in [
            (
                MapFormat::Png8,
                ["albedo.png", "normal.png", "roughness.png", "specular.png"],
            ),
            (
                MapFormat::Png16,
                [
                    "albedo_16.png",
                    "normal_16.png",
                    "roughness_16.png",
                    "specular_16.png",
                ],
            ),
            (
                MapFormat::Exr,
                ["albedo.exr", "normal.exr", "roughness.exr", "specular.exr"],
            ),
        ] {
            let files = encode_maps(&m, NormalConvention::OpenGl, fmt).unwrap();
            let got: Vec<&str> = files.iter().map(|f| f.0.as_str()).collect();
            assert_eq!(got, names);
            let imgs = decode_all(&files);
            let channels: Vec<u8> = imgs.iter().map(|i| i.channels).collect();
            assert_eq!(
                channels,
                [3, 3, 1, 3],
                "{fmt:?}: roughness gray, others RGB"
            );
            let depth: Vec<u8> = imgs.iter().map(|i| i.bit_depth).collect();
            let want = match fmt {
                MapFormat::Png8 => 8,
                MapFormat::Png16 => 16,
                MapFormat::Exr => 32,
            };
            assert!(depth.iter().all(|&d| d == want), "{fmt:?}: {depth:?}");
        }
    }

    #[test]
    fn round_trips_for_each_format() {
        let r = 16;
        let m = sample_maps(r);
        for (fmt, tol) in [
            (MapFormat::Png8, 0.012f32),
            (MapFormat::Png16, 1e-4),
            (MapFormat::Exr, 2e-5),
        ] {
            for conv in [NormalConvention::OpenGl, NormalConvention::DirectX] {
                let files = encode_maps(&m, conv, fmt).unwrap();
                let back = reread(&files, r, conv);
                let e = max_err(&m, &back);
                assert!(e < tol, "{fmt:?} {conv:?}: max error {e}");
            }
        }
        // 16-bit really keeps more than 8 bits: its error is far below 8-bit quantisation.
        let e16 = max_err(
            &m,
            &reread(
                &encode_maps(&m, NormalConvention::OpenGl, MapFormat::Png16).unwrap(),
                r,
                NormalConvention::OpenGl,
            ),
        );
        let e8 = max_err(
            &m,
            &reread(
                &encode_maps(&m, NormalConvention::OpenGl, MapFormat::Png8).unwrap(),
                r,
                NormalConvention::OpenGl,
            ),
        );
        assert!(e16 < 1.0 / 1000.0 && e8 > 10.0 * e16, "e16 {e16}, e8 {e8}");
    }

    #[test]
    fn file_values_per_format() {
        let mut m = Array4::<f32>::zeros((1, 9, 1, 1));
        m[[0, 4, 0, 0]] = 0.6; // normal y up
        let files = encode_maps(&m, NormalConvention::OpenGl, MapFormat::Exr).unwrap();
        let imgs = decode_all(&files);
        assert!(
            (imgs[0].data[0] - 0.5f32.powf(2.2)).abs() < 1e-6,
            "EXR albedo is linear"
        );
        assert!(
            (imgs[1].data[1] - 0.6).abs() < 1e-6 && (imgs[1].data[2] - 0.8).abs() < 1e-6,
            "EXR normal raw, z rebuilt"
        );
        assert_eq!(imgs[2].data[0], 0.5, "EXR roughness as is");
        let gl = decode_all(&encode_maps(&m, NormalConvention::OpenGl, MapFormat::Png16).unwrap());
        let dx = decode_all(&encode_maps(&m, NormalConvention::DirectX, MapFormat::Png16).unwrap());
        assert!((gl[1].data[1] - 0.8).abs() < 1e-4, "(n+1)/2");
        assert!((dx[1].data[1] - 0.2).abs() < 1e-4, "DirectX inverts green");
        assert!((gl[1].data[2] - 0.9).abs() < 1e-4);
        // Out-of-disk normals from the generator are projected back.
        m[[0, 3, 0, 0]] = 0.9;
        m[[0, 4, 0, 0]] = 0.9;
        let e = decode_all(&encode_maps(&m, NormalConvention::OpenGl, MapFormat::Exr).unwrap());
        let n = &e[1].data;
        assert!(((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn bad_shapes_are_errors() {
        let bad = Array4::<f32>::zeros((1, 3, 4, 4));
        assert_eq!(
            encode_maps(&bad, NormalConvention::OpenGl, MapFormat::Png8)
                .unwrap_err()
                .code(),
            crate::error_code::ErrorCode::InternalError
        );
        assert!(try_encode_rgb_png8(&Array4::<f32>::zeros((1, 9, 4, 4))).is_err());
        assert!(try_encode_rgb_png8(&Array4::<f32>::zeros((1, 3, 0, 4))).is_err());
    }

    #[test]
    fn rgb_png8_round_trip() {
        let img = Array4::from_shape_fn((1, 3, 5, 9), |(_, c, y, x)| {
            ((c * 40 + y * 9 + x) % 256) as f32 / 255.0
        });
        let mut with_out_of_range = img.clone();
        with_out_of_range[[0, 0, 0, 0]] = 1.7;
        with_out_of_range[[0, 1, 0, 0]] = -0.2;
        let png = encode_rgb_png8(&with_out_of_range);
        let back = decode(&png, "preview", &DecodeLimits::default()).unwrap();
        assert_eq!((back.width, back.height, back.channels), (9, 5, 3));
        assert_eq!(back.get(0, 0, 0), 1.0);
        assert_eq!(back.get(0, 0, 1), 0.0);
        for y in 0..5u32 {
            for x in 1..9u32 {
                for c in 0..3u8 {
                    assert!(
                        (back.get(x, y, c) - img[[0, c as usize, y as usize, x as usize]]).abs()
                            < 1e-6
                    );
                }
            }
        }
    }

    #[test]
    fn tiling() {
        let img = Array4::from_shape_fn((1, 2, 3, 4), |(_, c, y, x)| (c * 100 + y * 10 + x) as f32);
        let t = tile2x2(&img);
        assert_eq!(t.dim(), (1, 2, 6, 8));
        assert_eq!(t[[0, 1, 4, 6]], img[[0, 1, 1, 2]]);
        assert_eq!(t[[0, 0, 2, 7]], img[[0, 0, 2, 3]]);
    }

    #[test]
    fn format_names() {
        assert_eq!(
            serde_json::to_string(&MapFormat::Png16).unwrap(),
            "\"png16\""
        );
        assert_eq!(
            serde_json::from_str::<MapFormat>("\"exr\"").unwrap(),
            MapFormat::Exr
        );
        assert_eq!(
            serde_json::from_str::<MapFormat>("\"png8\"").unwrap(),
            MapFormat::Png8
        );
        assert_eq!("PNG16".parse::<MapFormat>().unwrap(), MapFormat::Png16);
        assert!("tiff".parse::<MapFormat>().is_err());
        assert_eq!(MapFormat::Exr.content_type(), "image/x-exr");
    }
}
