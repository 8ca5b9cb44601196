//! Conversions from decoded images to the model's tensors: Lanczos3 resampling, the 9-channel map layout, normal conventions, circular upsampling.

use std::str::FromStr;

use ndarray::Array4;
use serde::{Deserialize, Serialize};

use super::decode::RawImage;
use super::error::MaterialError;

/// Roughness used when no roughness map is given (file value, before 2v-1).
pub const DEFAULT_ROUGHNESS: f32 = 0.5;
/// Specular (F0) used when no specular map is given (file value, before 2v-1).
pub const DEFAULT_SPECULAR: f32 = 0.04;
/// The renderer decodes albedo as `albedo^2.2`, so linear (EXR) colour is encoded with 1/2.2 to
/// land on the same values; the full sRGB curve would disagree with the renderer in the darks.
pub const GAMMA: f32 = 2.2;

/// Which way the green channel of a normal map points. The tensors are always OpenGL (+Y up);
/// DirectX files have their green channel inverted on read and on write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormalConvention {
    /// +Y up (Blender, Substance "OpenGL", the tensors).
    #[default]
    OpenGl,
    /// +Y down (Unreal, Substance "DirectX").
    DirectX,
}

impl NormalConvention {
    /// "opengl" or "directx", as in the API and serde.
    pub fn as_str(self) -> &'static str {
        match self {
            NormalConvention::OpenGl => "opengl",
            NormalConvention::DirectX => "directx",
        }
    }

    /// Sign applied to the green (y) component when converting between file and tensor.
    fn y_sign(self) -> f32 {
        match self {
            NormalConvention::OpenGl => 1.0,
            NormalConvention::DirectX => -1.0,
        }
    }
}

impl FromStr for NormalConvention {
    type Err = String;
    /// Case-insensitive "opengl" / "directx".
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "opengl" => Ok(NormalConvention::OpenGl),
            "directx" => Ok(NormalConvention::DirectX),
            other => Err(format!(
                "unknown normal convention `{other}`; use `opengl` or `directx`"
            )),
        }
    }
}

impl std::fmt::Display for NormalConvention {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The material maps of one job, any of them optional (missing ones take the defaults).
#[derive(Debug, Clone, Copy, Default)]
pub struct MapInputs<'a> {
    pub albedo: Option<&'a RawImage>,
    pub normal: Option<&'a RawImage>,
    pub roughness: Option<&'a RawImage>,
    pub specular: Option<&'a RawImage>,
}

/// What happens beyond the image border while resampling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Edge {
    /// The image repeats: right for tileable material maps, whose seams must stay invisible.
    Wrap,
    /// The border pixel repeats: right for photos, whose opposite edges are unrelated.
    Clamp,
}

fn lanczos3(x: f64) -> f64 {
    if x == 0.0 {
        return 1.0;
    }
    if x.abs() >= 3.0 {
        return 0.0;
    }
    let px = std::f64::consts::PI * x;
    3.0 * px.sin() * (px / 3.0).sin() / (px * px)
}

/// Per output sample: (input index, weight) pairs, weights summing to 1.
fn lanczos_taps(n_in: usize, n_out: usize, edge: Edge) -> Vec<Vec<(usize, f32)>> {
    let scale = n_in as f64 / n_out as f64;
    // When shrinking, the kernel is stretched by the scale so it also low-passes (anti-aliasing);
    // when enlarging it keeps its natural width.
    let fscale = scale.max(1.0);
    let support = 3.0 * fscale;
    let map = |j: i64| -> usize {
        match edge {
            Edge::Wrap => j.rem_euclid(n_in as i64) as usize,
            Edge::Clamp => j.clamp(0, n_in as i64 - 1) as usize,
        }
    };
    (0..n_out)
        .map(|i| {
            // Pixel j covers [j, j+1): its centre is j + 0.5, pixel centres align on both grids.
            let center = (i as f64 + 0.5) * scale;
            let lo = (center - support - 0.5).floor() as i64;
            let hi = (center + support - 0.5).ceil() as i64;
            let mut taps: Vec<(usize, f64)> = Vec::with_capacity((hi - lo + 1).max(1) as usize);
            for j in lo..=hi {
                let w = lanczos3((j as f64 + 0.5 - center) / fscale);
                if w != 0.0 {
                    taps.push((map(j), w));
                }
            }
            let sum: f64 = taps.iter().map(|t| t.1).sum();
            if sum.abs() < 1e-12 {
                // Cannot happen for Lanczos3 with these supports; nearest neighbour as a safe net.
                return vec![(map(center.floor() as i64), 1.0)];
            }
            taps.into_iter()
                .map(|(j, w)| (j, (w / sum) as f32))
                .collect()
        })
        .collect()
}

/// Lanczos3 resampling of one row-major plane from `w`x`h` to `out_w`x`out_h` (separable, valid
/// for both shrinking and enlarging, any aspect ratio). Ringing can overshoot the input range:
/// callers clamp where the range matters.
pub fn resize_plane(
    src: &[f32],
    w: usize,
    h: usize,
    out_w: usize,
    out_h: usize,
    edge: Edge,
) -> Vec<f32> {
    assert_eq!(src.len(), w * h, "plane size does not match its dimensions");
    assert!(
        w > 0 && h > 0 && out_w > 0 && out_h > 0,
        "empty planes cannot be resized"
    );
    if w == out_w && h == out_h {
        return src.to_vec();
    }
    let tx = lanczos_taps(w, out_w, edge);
    let ty = lanczos_taps(h, out_h, edge);
    let avg =
        |t: &Vec<Vec<(usize, f32)>>| t.iter().map(|v| v.len()).sum::<usize>() / t.len().max(1);
    let (kx, ky) = (avg(&tx), avg(&ty));
    // Do the pass that shrinks the data most first: the second pass then runs on less data.
    let cost_x_first = h * out_w * kx + out_w * out_h * ky;
    let cost_y_first = w * out_h * ky + out_w * out_h * kx;
    if cost_x_first <= cost_y_first {
        let tmp = pass_x(src, w, h, &tx, out_w);
        pass_y(&tmp, out_w, &ty, out_h)
    } else {
        let tmp = pass_y(src, w, &ty, out_h);
        pass_x(&tmp, w, out_h, &tx, out_w)
    }
}

fn pass_x(src: &[f32], w: usize, h: usize, taps: &[Vec<(usize, f32)>], out_w: usize) -> Vec<f32> {
    if taps.len() == w
        && w == out_w
        && taps
            .iter()
            .enumerate()
            .all(|(i, t)| t.len() == 1 && t[0].0 == i)
    {
        return src.to_vec();
    }
    let mut out = vec![0.0f32; out_w * h];
    for (row, out_row) in src.chunks_exact(w).zip(out.chunks_exact_mut(out_w)) {
        for (o, t) in out_row.iter_mut().zip(taps) {
            *o = t.iter().map(|&(j, wt)| row[j] * wt).sum();
        }
    }
    out
}

fn pass_y(src: &[f32], w: usize, taps: &[Vec<(usize, f32)>], out_h: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; w * out_h];
    for (out_row, t) in out.chunks_exact_mut(w).zip(taps) {
        for &(j, wt) in t {
            let row = &src[j * w..(j + 1) * w];
            for (o, &v) in out_row.iter_mut().zip(row) {
                *o += v * wt;
            }
        }
    }
    debug_assert_eq!(out.len(), w * out_h);
    out
}

/// Linear to gamma-2.2 encoded, clamped to [0, 1].
pub fn encode_gamma(v: f32) -> f32 {
    v.max(0.0).powf(1.0 / GAMMA).min(1.0)
}

/// Gamma-2.2 encoded to linear (inputs below 0 give 0).
pub fn decode_gamma(v: f32) -> f32 {
    v.max(0.0).powf(GAMMA)
}

/// z of a unit normal from x and y (0 where x^2 + y^2 >= 1).
pub fn normal_z(x: f32, y: f32) -> f32 {
    (1.0 - x * x - y * y).max(0.0).sqrt()
}

/// Colour planes of an image in file encoding: gray is repeated to RGB, alpha dropped, linear
/// (EXR) colour gamma-encoded when `encode_linear` is set; everything clamped to [0, 1].
fn rgb_planes(img: &RawImage, encode_linear: bool) -> [Vec<f32>; 3] {
    let conv = |v: f32| {
        if img.linear && encode_linear {
            encode_gamma(v)
        } else {
            v.clamp(0.0, 1.0)
        }
    };
    if img.channels >= 3 {
        let mut planes = [Vec::new(), Vec::new(), Vec::new()];
        for (c, p) in planes.iter_mut().enumerate() {
            *p = img.plane(c as u8).into_iter().map(conv).collect();
        }
        planes
    } else {
        let g: Vec<f32> = img.plane(0).into_iter().map(conv).collect();
        [g.clone(), g.clone(), g]
    }
}

/// Resize three planes, sharing the work when they are identical (gray input).
fn resize3(planes: [Vec<f32>; 3], w: usize, h: usize, res: usize, edge: Edge) -> [Vec<f32>; 3] {
    if planes[0] == planes[1] && planes[1] == planes[2] {
        let p = resize_plane(&planes[0], w, h, res, res, edge);
        [p.clone(), p.clone(), p]
    } else {
        planes.map(|p| resize_plane(&p, w, h, res, res, edge))
    }
}

/// Check what `maps_tensor` cannot handle sensibly, so the API can reject it with a clear message.
/// Today: a normal map must have colour channels (x, y, z in R, G, B).
pub fn validate_inputs(inputs: &MapInputs) -> Result<(), MaterialError> {
    if let Some(n) = inputs.normal {
        if n.channels < 3 {
            return Err(MaterialError::unsupported(
                "normal",
                "the normal map is grayscale; a tangent-space normal map stores x, y, z in its R, G, B channels",
            ));
        }
    }
    Ok(())
}

/// Unit normals (x, y, z planes, OpenGL convention) read from a normal map file.
///
/// Integer files store (n+1)/2, EXR files the raw components. A z <= 0 is impossible for a
/// tangent-space normal (two-channel maps store 0 there): z is then rebuilt from x and y.
fn normal_planes(img: &RawImage, convention: NormalConvention) -> [Vec<f32>; 3] {
    let n = img.pixel_count();
    let (mut xs, mut ys, mut zs) = (vec![0.0f32; n], vec![0.0f32; n], vec![1.0f32; n]);
    if img.channels < 3 {
        // Rejected by validate_inputs; a flat normal is the harmless fallback.
        return [xs, ys, zs];
    }
    let ch = img.channels as usize;
    let sy = convention.y_sign();
    for (i, px) in img.data.chunks_exact(ch).enumerate() {
        let dec = |v: f32| if img.linear { v } else { 2.0 * v - 1.0 };
        let (x, y, mut z) = (
            dec(px[0]).clamp(-1.0, 1.0),
            sy * dec(px[1]).clamp(-1.0, 1.0),
            dec(px[2]).clamp(-1.0, 1.0),
        );
        if z <= 0.0 {
            z = normal_z(x, y);
        }
        let (x, y, z) = normalize3(x, y, z);
        xs[i] = x;
        ys[i] = y;
        zs[i] = z;
    }
    [xs, ys, zs]
}

fn normalize3(x: f32, y: f32, z: f32) -> (f32, f32, f32) {
    let len = (x * x + y * y + z * z).sqrt();
    if len < 1e-6 || !len.is_finite() {
        (0.0, 0.0, 1.0)
    } else {
        (x / len, y / len, z / len)
    }
}

/// The maps tensor `[1, 9, res, res]` in [-1, 1] (ARCHITECTURE.md layout): albedo 0:3, normal
/// x, y 3:5, roughness 5, specular 6:9; missing maps take roughness 0.5, specular 0.04 and a flat
/// normal.
///
/// Non-square maps are resized to the square `res`x`res` (aspect ratio not kept: material maps
/// are textures mapped onto a unit square). Resampling is Lanczos3 with wrap-around edges, so a
/// tileable input stays tileable. Albedo keeps its file (sRGB) encoding; EXR albedo is linear and
/// is gamma-2.2 encoded first. Normals are resampled as 3-D vectors and renormalised.
/// Roughness is the mean of the colour channels; roughness and specular are linear values, taken
/// as stored. Use `validate_inputs` first to reject inputs this function would silently replace
/// (a grayscale normal map becomes flat).
pub fn maps_tensor(inputs: &MapInputs, res: usize, convention: NormalConvention) -> Array4<f32> {
    assert!(res > 0, "resolution must be positive");
    let plane = res * res;
    let mut data = vec![0.0f32; 9 * plane];
    // File value v in [0, 1] (clamped: Lanczos rings) to the tensor's 2v-1.
    fn put(data: &mut [f32], plane: usize, c: usize, p: &[f32]) {
        for (o, &v) in data[c * plane..(c + 1) * plane].iter_mut().zip(p) {
            *o = 2.0 * v.clamp(0.0, 1.0) - 1.0;
        }
    }

    match inputs.albedo {
        Some(img) => {
            let planes = resize3(
                rgb_planes(img, true),
                img.width as usize,
                img.height as usize,
                res,
                Edge::Wrap,
            );
            for (c, p) in planes.iter().enumerate() {
                put(&mut data, plane, c, p);
            }
        }
        None => {
            // No albedo: mid gray keeps the optimisation unbiased.
            for c in 0..3 {
                put(&mut data, plane, c, &vec![0.5; plane]);
            }
        }
    }

    // Without a normal map x = y = 0 (flat) is already there.
    if let Some(img) = inputs.normal {
        let (w, h) = (img.width as usize, img.height as usize);
        let [x, y, z] =
            normal_planes(img, convention).map(|p| resize_plane(&p, w, h, res, res, Edge::Wrap));
        for i in 0..plane {
            let (nx, ny, _) = normalize3(x[i], y[i], z[i].max(0.0));
            // Tensor values are n itself: the file's (n+1)/2 mapped by 2v-1.
            data[3 * plane + i] = nx;
            data[4 * plane + i] = ny;
        }
    }

    match inputs.roughness {
        Some(img) => {
            let planes = rgb_planes(img, false);
            let mean: Vec<f32> = if img.channels >= 3 {
                (0..planes[0].len())
                    .map(|i| (planes[0][i] + planes[1][i] + planes[2][i]) / 3.0)
                    .collect()
            } else {
                planes[0].clone()
            };
            put(
                &mut data,
                plane,
                5,
                &resize_plane(
                    &mean,
                    img.width as usize,
                    img.height as usize,
                    res,
                    res,
                    Edge::Wrap,
                ),
            );
        }
        None => put(&mut data, plane, 5, &vec![DEFAULT_ROUGHNESS; plane]),
    }

    match inputs.specular {
        Some(img) => {
            let planes = resize3(
                rgb_planes(img, false),
                img.width as usize,
                img.height as usize,
                res,
                Edge::Wrap,
            );
            for (c, p) in planes.iter().enumerate() {
                put(&mut data, plane, 6 + c, p);
            }
        }
        None => {
            for c in 6..9 {
                put(&mut data, plane, c, &vec![DEFAULT_SPECULAR; plane]);
            }
        }
    }

    Array4::from_shape_vec((1, 9, res, res), data).expect("shape matches the data length")
}

/// A photo (target, or any image) as `[1, 3, res, res]` in [0, 1], sRGB-encoded.
///
/// Non-square photos are resized to the square (aspect ratio not kept; crop beforehand to avoid
/// distortion). Gray becomes RGB, alpha is dropped, EXR (linear) is gamma-2.2 encoded and clamped.
/// Lanczos3 with clamped edges: a photo is not tileable.
pub fn image_tensor(img: &RawImage, res: usize) -> Array4<f32> {
    assert!(res > 0, "resolution must be positive");
    let planes = resize3(
        rgb_planes(img, true),
        img.width as usize,
        img.height as usize,
        res,
        Edge::Clamp,
    );
    let mut data = Vec::with_capacity(3 * res * res);
    for p in &planes {
        data.extend(p.iter().map(|v| v.clamp(0.0, 1.0)));
    }
    Array4::from_shape_vec((1, 3, res, res), data).expect("shape matches the data length")
}

/// Lanczos3 resize of every channel of a `[1, C, H, W]` tensor to `[1, C, out_h, out_w]`.
/// No clamping and no normal handling: see `resize_maps` for a maps tensor.
pub fn resize_tensor(t: &Array4<f32>, out_h: usize, out_w: usize, edge: Edge) -> Array4<f32> {
    let (n, c, h, w) = t.dim();
    let src = t.as_standard_layout();
    let src = src.as_slice().expect("standard layout is contiguous");
    let mut data = Vec::with_capacity(n * c * out_h * out_w);
    for p in src.chunks_exact(h * w) {
        data.extend(resize_plane(p, w, h, out_w, out_h, edge));
    }
    Array4::from_shape_vec((n, c, out_h, out_w), data).expect("shape matches the data length")
}

/// Lanczos3 resize of a maps tensor `[1, 9, R, R]` to `[1, 9, res, res]` with wrap-around edges
/// (tileability kept), values clamped to [-1, 1] and normals resampled as unit vectors.
pub fn resize_maps(maps: &Array4<f32>, res: usize) -> Array4<f32> {
    with_normal_z(maps, |t| resize_tensor(t, res, res, Edge::Wrap))
}

/// Bilinear 2x upsampling with wrap-around, `[1, C, H, W]` to `[1, C, 2H, 2W]`: the output of a
/// tileable input is tileable. For a maps tensor (C = 9) the normals are interpolated as 3-D unit
/// vectors and renormalised, and values stay in [-1, 1].
pub fn upsample2x_circular(maps: &Array4<f32>) -> Array4<f32> {
    if maps.dim().1 == 9 {
        with_normal_z(maps, upsample2x_plain)
    } else {
        upsample2x_plain(maps)
    }
}

/// Per output index of a 2x upsampling: the two input indices and the weight of the first.
/// Output centre o maps to input position o/2 - 0.25 (pixel centres aligned).
fn upsample_taps(n: usize) -> Vec<(usize, usize, f32)> {
    (0..2 * n)
        .map(|o| {
            let k = o / 2;
            if o % 2 == 0 {
                ((k + n - 1) % n, k, 0.25)
            } else {
                (k, (k + 1) % n, 0.75)
            }
        })
        .collect()
}

fn upsample2x_plain(t: &Array4<f32>) -> Array4<f32> {
    let (n, c, h, w) = t.dim();
    let src = t.as_standard_layout();
    let src = src.as_slice().expect("standard layout is contiguous");
    let (tx, ty) = (upsample_taps(w), upsample_taps(h));
    let (ow, oh) = (2 * w, 2 * h);
    let mut data = vec![0.0f32; n * c * oh * ow];
    // Separable: every input row is widened once, then output rows blend two widened rows.
    let mut wide = vec![0.0f32; h * ow];
    for (p, out) in src.chunks_exact(h * w).zip(data.chunks_exact_mut(oh * ow)) {
        for (row, wrow) in p.chunks_exact(w).zip(wide.chunks_exact_mut(ow)) {
            for (o, &(x0, x1, wx)) in wrow.iter_mut().zip(&tx) {
                *o = row[x0] * wx + row[x1] * (1.0 - wx);
            }
        }
        for (orow, &(y0, y1, wy)) in out.chunks_exact_mut(ow).zip(&ty) {
            let (a, b) = (&wide[y0 * ow..(y0 + 1) * ow], &wide[y1 * ow..(y1 + 1) * ow]);
            for ((o, &va), &vb) in orow.iter_mut().zip(a).zip(b) {
                *o = va * wy + vb * (1.0 - wy);
            }
        }
    }
    Array4::from_shape_vec((n, c, oh, ow), data).expect("shape matches the data length")
}

/// Apply a per-channel resampling `f` to a maps tensor with the normals handled as vectors:
/// z is rebuilt, x, y, z are resampled together and renormalised, and everything is clamped.
fn with_normal_z(maps: &Array4<f32>, f: impl Fn(&Array4<f32>) -> Array4<f32>) -> Array4<f32> {
    let (n, c, h, w) = maps.dim();
    assert_eq!(c, 9, "a maps tensor has 9 channels");
    let plane = h * w;
    let src = maps.as_standard_layout();
    let src = src.as_slice().expect("standard layout is contiguous");
    // A 10th channel carries z so that one resampling call treats x, y and z alike.
    let mut ext = Vec::with_capacity(n * 10 * plane);
    for b in src.chunks_exact(9 * plane) {
        ext.extend_from_slice(b);
        let (x, y) = (&b[3 * plane..4 * plane], &b[4 * plane..5 * plane]);
        ext.extend(x.iter().zip(y).map(|(&x, &y)| normal_z(x, y)));
    }
    let ext = Array4::from_shape_vec((n, 10, h, w), ext).expect("shape matches the data length");
    let r = f(&ext);
    let (_, _, oh, ow) = r.dim();
    let oplane = oh * ow;
    let r = r.as_standard_layout();
    let r = r.as_slice().expect("standard layout is contiguous");
    let mut out = Vec::with_capacity(n * 9 * oplane);
    for b in r.chunks_exact(10 * oplane) {
        let start = out.len();
        out.extend(b[..9 * oplane].iter().map(|v| v.clamp(-1.0, 1.0)));
        let o = &mut out[start..];
        for i in 0..oplane {
            let (nx, ny, _) = normalize3(
                b[3 * oplane + i],
                b[4 * oplane + i],
                b[9 * oplane + i].max(0.0),
            );
            o[3 * oplane + i] = nx;
            o[4 * oplane + i] = ny;
        }
    }
    Array4::from_shape_vec((n, 9, oh, ow), out).expect("shape matches the data length")
}

/// Keep the normal channels (3:5) of a maps tensor inside the unit disk, so that
/// z = sqrt(1 - x^2 - y^2) exists: an (x, y) outside is scaled back onto the circle (z = 0).
pub fn renormalize_normals(maps: &mut Array4<f32>) {
    let (n, c, h, w) = maps.dim();
    assert!(c >= 5, "a maps tensor has the normal in channels 3 and 4");
    for b in 0..n {
        for y in 0..h {
            for x in 0..w {
                let (nx, ny) = (maps[[b, 3, y, x]], maps[[b, 4, y, x]]);
                let len2 = nx * nx + ny * ny;
                if len2 > 1.0 {
                    let len = len2.sqrt();
                    maps[[b, 3, y, x]] = nx / len;
                    maps[[b, 4, y, x]] = ny / len;
                } else if !len2.is_finite() {
                    maps[[b, 3, y, x]] = 0.0;
                    maps[[b, 4, y, x]] = 0.0;
                }
            }
        }
    }
}

/// The largest tilt `|(n_x, n_y)|` of a maps tensor's normals.
pub fn steepest_tilt(maps: &Array4<f32>) -> f32 {
    let nx = maps.slice(ndarray::s![.., 3, .., ..]);
    let ny = maps.slice(ndarray::s![.., 4, .., ..]);
    nx.iter()
        .zip(ny.iter())
        .map(|(x, y)| (x * x + y * y).sqrt())
        .filter(|t| t.is_finite())
        .fold(0.0, f32::max)
}

/// Pulls every normal whose tilt `|(n_x, n_y)|` exceeds `radius` back onto that circle.
///
/// A normal at the horizon renders black and, since the renderer clamps `n_z` there, gets no
/// gradient that could raise it again: without a limit a per-pixel stage leaves such pixels
/// behind as black dots.
pub fn limit_tilt(nx: &mut [f32], ny: &mut [f32], radius: f32) {
    for (x, y) in nx.iter_mut().zip(ny.iter_mut()) {
        let t = (*x * *x + *y * *y).sqrt();
        if t > radius {
            *x *= radius / t;
            *y *= radius / t;
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn tilt_is_limited_to_the_radius_and_keeps_its_direction() {
        let (mut nx, mut ny) = (vec![0.9, 0.1, -0.8], vec![0.9, 0.2, 0.0]);
        limit_tilt(&mut nx, &mut ny, 0.8);
        assert!(((nx[0] * nx[0] + ny[0] * ny[0]).sqrt() - 0.8).abs() < 1e-6);
        assert!((nx[0] - ny[0]).abs() < 1e-6, "direction kept");
        assert_eq!((nx[1], ny[1]), (0.1, 0.2), "inside the circle: unchanged");
        assert_eq!((nx[2], ny[2]), (-0.8, 0.0), "on the circle: unchanged");
        let mut maps = Array4::<f32>::zeros((1, 9, 2, 2));
        maps[[0, 3, 1, 0]] = 0.6;
        maps[[0, 4, 1, 0]] = -0.8;
        assert!((steepest_tilt(&maps) - 1.0).abs() < 1e-6);
    }
    use crate::material::seam::seam_ratio;

    fn raw(w: u32, h: u32, channels: u8, data: Vec<f32>) -> RawImage {
        assert_eq!(data.len(), (w * h) as usize * channels as usize);
        RawImage {
            width: w,
            height: h,
            channels,
            data,
            linear: false,
            bit_depth: 8,
        }
    }

    fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    /// sin waves with whole periods across the image, sampled at pixel centres: tileable and
    /// band-limited, so any resolution samples the same continuous signal.
    fn periodic(w: usize, h: usize) -> Vec<f32> {
        let tau = std::f32::consts::TAU;
        (0..w * h)
            .map(|i| {
                let (x, y) = (
                    ((i % w) as f32 + 0.5) / w as f32,
                    ((i / w) as f32 + 0.5) / h as f32,
                );
                0.5 + 0.25 * (tau * x).sin() + 0.2 * (tau * 2.0 * y + 1.0).cos()
            })
            .collect()
    }

    #[test]
    fn constant_stays_constant_any_size() {
        for edge in [Edge::Wrap, Edge::Clamp] {
            for &(w, h, ow, oh) in &[
                (64, 64, 16, 16),
                (16, 16, 64, 64),
                (37, 19, 24, 24),
                (1, 1, 5, 5),
                (3, 200, 7, 7),
                (512, 512, 7, 7),
            ] {
                let src = vec![0.3f32; w * h];
                let out = resize_plane(&src, w, h, ow, oh, edge);
                assert_eq!(out.len(), ow * oh);
                assert!(
                    out.iter().all(|v| (v - 0.3).abs() < 1e-5),
                    "{w}x{h} -> {ow}x{oh} {edge:?}"
                );
            }
        }
    }

    #[test]
    fn same_size_is_identity() {
        let src = periodic(13, 9);
        assert_eq!(resize_plane(&src, 13, 9, 13, 9, Edge::Wrap), src);
        // A size that changes in one axis only leaves the other axis untouched.
        let out = resize_plane(&src, 13, 9, 13, 18, Edge::Wrap);
        assert_eq!(out.len(), 13 * 18);
    }

    #[test]
    fn checkerboard_downscale_averages() {
        let (w, h) = (64, 64);
        let src: Vec<f32> = (0..w * h).map(|i| ((i % w + i / w) % 2) as f32).collect();
        for (ow, edge) in [
            (32, Edge::Wrap),
            (16, Edge::Wrap),
            (21, Edge::Wrap),
            (32, Edge::Clamp),
        ] {
            let out = resize_plane(&src, w, h, ow, ow, edge);
            let worst = out.iter().map(|v| (v - 0.5).abs()).fold(0.0, f32::max);
            // Anti-aliasing: the finest pattern must average out instead of aliasing to 0/1.
            let tol = if edge == Edge::Clamp { 0.06 } else { 0.03 };
            assert!(worst < tol, "{ow} {edge:?}: worst {worst}");
        }
    }

    #[test]
    fn smooth_signals_are_reproduced() {
        // Down and up: a band-limited periodic signal matches its analytic values at the new
        // pixel centres.
        for &(n, m) in &[(128usize, 32usize), (32, 96), (50, 75)] {
            let out = resize_plane(&periodic(n, n), n, n, m, m, Edge::Wrap);
            let expect = periodic(m, m);
            let d = max_abs_diff(&out, &expect);
            assert!(d < 0.01, "{n} -> {m}: {d}");
        }
        // Linear ramp with clamped edges: interior samples land on the ramp.
        let (w, ow) = (100usize, 50usize);
        let ramp: Vec<f32> = (0..w).map(|x| (x as f32 + 0.5) / w as f32).collect();
        let out = resize_plane(&ramp, w, 1, ow, 1, Edge::Clamp);
        for (i, v) in out.iter().enumerate().skip(4).take(ow - 8) {
            assert!((v - (i as f32 + 0.5) / ow as f32).abs() < 1e-3, "{i}: {v}");
        }
    }

    /// A tileable texture: many whole-period waves with scattered phases (a single low wave
    /// would make the seam metric depend on where its phase crosses the border).
    pub(crate) fn tileable_texture(w: usize, h: usize) -> Vec<f32> {
        let tau = std::f32::consts::TAU;
        let mut v = vec![0.5f32; w * h];
        for k in 1..=12usize {
            let (fx, fy) = ((k * 5) % 7 + 1, (k * 3) % 5);
            let phase = k as f32 * 2.399;
            let amp = 0.2 / k as f32 + 0.02;
            for (i, o) in v.iter_mut().enumerate() {
                let (x, y) = ((i % w) as f32 / w as f32, (i / w) as f32 / h as f32);
                *o += amp * (tau * (fx as f32 * x + fy as f32 * y) + phase).sin();
            }
        }
        v
    }

    #[test]
    fn wrap_keeps_tileability() {
        let src = tileable_texture(96, 96);
        let before = seam_ratio(&Array4::from_shape_vec((1, 1, 96, 96), src.clone()).unwrap());
        assert!(
            (0.8..1.25).contains(&before),
            "test texture is tileable: {before}"
        );
        for m in [40usize, 150] {
            let wrap =
                Array4::from_shape_vec((1, 1, m, m), resize_plane(&src, 96, 96, m, m, Edge::Wrap))
                    .unwrap();
            let r = seam_ratio(&wrap);
            assert!((0.8..1.25).contains(&r), "{m}: seam ratio {r}");
        }
    }

    #[test]
    fn default_maps() {
        let t = maps_tensor(&MapInputs::default(), 8, NormalConvention::OpenGl);
        assert_eq!(t.dim(), (1, 9, 8, 8));
        let at = |c: usize| t[[0, c, 3, 5]];
        assert_eq!((at(0), at(1), at(2)), (0.0, 0.0, 0.0));
        assert_eq!((at(3), at(4)), (0.0, 0.0), "flat normal");
        assert_eq!(at(5), 0.0, "roughness 0.5");
        for c in 6..9 {
            assert!((at(c) - (2.0 * 0.04 - 1.0)).abs() < 1e-6, "specular 0.04");
        }
    }

    #[test]
    fn albedo_gray_rgba_and_exr() {
        let gray = raw(4, 4, 1, vec![0.25; 16]);
        let t = maps_tensor(
            &MapInputs {
                albedo: Some(&gray),
                ..Default::default()
            },
            4,
            NormalConvention::OpenGl,
        );
        for c in 0..3 {
            assert!((t[[0, c, 1, 1]] + 0.5).abs() < 1e-6);
        }
        let rgba = raw(2, 2, 4, [0.2, 0.4, 0.6, 0.0].repeat(4));
        let t = maps_tensor(
            &MapInputs {
                albedo: Some(&rgba),
                ..Default::default()
            },
            2,
            NormalConvention::OpenGl,
        );
        let px: Vec<f32> = (0..3).map(|c| t[[0, c, 0, 0]]).collect();
        assert!(
            max_abs_diff(&px, &[-0.6, -0.2, 0.2]) < 1e-6,
            "alpha dropped, 2v-1: {px:?}"
        );
        let mut exr = raw(2, 2, 3, vec![0.5; 12]);
        exr.linear = true;
        let t = maps_tensor(
            &MapInputs {
                albedo: Some(&exr),
                ..Default::default()
            },
            2,
            NormalConvention::OpenGl,
        );
        let expect = 2.0 * 0.5f32.powf(1.0 / 2.2) - 1.0;
        assert!(
            (t[[0, 0, 0, 0]] - expect).abs() < 1e-5,
            "linear albedo gamma-encoded"
        );
        // Out-of-range linear values are clamped.
        exr.data = vec![7.0; 12];
        let t = maps_tensor(
            &MapInputs {
                albedo: Some(&exr),
                ..Default::default()
            },
            2,
            NormalConvention::OpenGl,
        );
        assert_eq!(t[[0, 1, 1, 1]], 1.0);
    }

    fn normal_file(x: f32, y: f32, z: f32) -> RawImage {
        raw(
            3,
            3,
            3,
            [(x + 1.0) / 2.0, (y + 1.0) / 2.0, (z + 1.0) / 2.0].repeat(9),
        )
    }

    #[test]
    fn normal_conventions() {
        let (x, y) = (0.3f32, 0.5f32);
        let z = normal_z(x, y);
        let img = normal_file(x, y, z);
        let gl = maps_tensor(
            &MapInputs {
                normal: Some(&img),
                ..Default::default()
            },
            3,
            NormalConvention::OpenGl,
        );
        let dx = maps_tensor(
            &MapInputs {
                normal: Some(&img),
                ..Default::default()
            },
            3,
            NormalConvention::DirectX,
        );
        assert!((gl[[0, 3, 1, 1]] - x).abs() < 1e-5 && (gl[[0, 4, 1, 1]] - y).abs() < 1e-5);
        assert!(
            (dx[[0, 3, 1, 1]] - x).abs() < 1e-5,
            "red is the same in both conventions"
        );
        assert!(
            (dx[[0, 4, 1, 1]] + y).abs() < 1e-5,
            "DirectX green is inverted"
        );
        // 16-bit RGBA normal: alpha ignored.
        let mut rgba = raw(
            1,
            1,
            4,
            vec![(x + 1.0) / 2.0, (y + 1.0) / 2.0, (z + 1.0) / 2.0, 0.0],
        );
        rgba.bit_depth = 16;
        let t = maps_tensor(
            &MapInputs {
                normal: Some(&rgba),
                ..Default::default()
            },
            1,
            NormalConvention::OpenGl,
        );
        assert!((t[[0, 3, 0, 0]] - x).abs() < 1e-5);
    }

    #[test]
    fn normals_are_renormalised() {
        // (0.6, 0, 0.6) is not unit: the unit vector is (0.7071, 0, 0.7071).
        let img = normal_file(0.6, 0.0, 0.6);
        let t = maps_tensor(
            &MapInputs {
                normal: Some(&img),
                ..Default::default()
            },
            6,
            NormalConvention::OpenGl,
        );
        assert!(
            (t[[0, 3, 2, 2]] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-4,
            "{}",
            t[[0, 3, 2, 2]]
        );
        // Two-channel style map with blue 0: z is rebuilt, x and y kept.
        let img = raw(1, 1, 3, vec![0.65, 0.5, 0.0]);
        let t = maps_tensor(
            &MapInputs {
                normal: Some(&img),
                ..Default::default()
            },
            1,
            NormalConvention::OpenGl,
        );
        assert!((t[[0, 3, 0, 0]] - 0.3).abs() < 1e-4);
        // EXR normals hold raw components.
        let mut exr = raw(2, 2, 3, [0.6, -0.0, 0.8].repeat(4));
        exr.linear = true;
        let t = maps_tensor(
            &MapInputs {
                normal: Some(&exr),
                ..Default::default()
            },
            2,
            NormalConvention::OpenGl,
        );
        assert!((t[[0, 3, 0, 0]] - 0.6).abs() < 1e-5 && t[[0, 4, 0, 0]].abs() < 1e-5);
        // After downscaling a map mixing two directions, x, y stay inside the unit disk.
        let data: Vec<f32> = (0..64 * 64)
            .flat_map(|i| {
                if (i % 64 + i / 64) % 2 == 0 {
                    [0.95, 0.5, 0.8]
                } else {
                    [0.05, 0.5, 0.8]
                }
            })
            .collect();
        let t = maps_tensor(
            &MapInputs {
                normal: Some(&raw(64, 64, 3, data)),
                ..Default::default()
            },
            16,
            NormalConvention::OpenGl,
        );
        for v in t.slice(ndarray::s![0, 3..5, .., ..]).iter() {
            assert!(v.abs() < 0.05, "opposite tilts average to flat: {v}");
        }
    }

    #[test]
    fn roughness_mean_and_specular_gray() {
        let r = raw(2, 2, 3, [0.2, 0.4, 0.6].repeat(4));
        let s = raw(2, 2, 1, vec![0.1; 4]);
        let t = maps_tensor(
            &MapInputs {
                roughness: Some(&r),
                specular: Some(&s),
                ..Default::default()
            },
            2,
            NormalConvention::OpenGl,
        );
        assert!((t[[0, 5, 0, 0]] - (2.0 * 0.4 - 1.0)).abs() < 1e-6);
        for c in 6..9 {
            assert!((t[[0, c, 1, 0]] - (2.0 * 0.1 - 1.0)).abs() < 1e-6);
        }
        // Linear EXR roughness is used as stored (no gamma): roughness is a linear quantity.
        let mut e = raw(1, 1, 1, vec![0.3]);
        e.linear = true;
        let t = maps_tensor(
            &MapInputs {
                roughness: Some(&e),
                ..Default::default()
            },
            1,
            NormalConvention::OpenGl,
        );
        assert!((t[[0, 5, 0, 0]] - (2.0 * 0.3 - 1.0)).abs() < 1e-6);
    }

    #[test]
    fn non_square_maps_become_square() {
        let img = raw(40, 10, 3, vec![0.5; 1200]);
        let t = maps_tensor(
            &MapInputs {
                albedo: Some(&img),
                roughness: Some(&img),
                ..Default::default()
            },
            16,
            NormalConvention::OpenGl,
        );
        assert_eq!(t.dim(), (1, 9, 16, 16));
        assert!(t.iter().all(|v| v.is_finite() && (-1.0..=1.0).contains(v)));
    }

    #[test]
    fn image_tensor_conversions() {
        let gray = raw(
            30,
            20,
            1,
            (0..600).map(|i| (i % 30) as f32 / 29.0).collect(),
        );
        let t = image_tensor(&gray, 24);
        assert_eq!(t.dim(), (1, 3, 24, 24));
        assert!(t.iter().all(|v| (0.0..=1.0).contains(v)));
        assert_eq!(t[[0, 0, 5, 7]], t[[0, 2, 5, 7]]);
        let mut lin = raw(2, 2, 4, [0.5, 2.0, -1.0, 1.0].repeat(4));
        lin.linear = true;
        let t = image_tensor(&lin, 2);
        assert!((t[[0, 0, 0, 0]] - 0.5f32.powf(1.0 / 2.2)).abs() < 1e-5);
        assert_eq!((t[[0, 1, 0, 0]], t[[0, 2, 0, 0]]), (1.0, 0.0));
    }

    #[test]
    fn circular_upsampling() {
        // Constant stays constant, a periodic signal stays tileable and smooth.
        let c = Array4::from_elem((1, 2, 5, 7), 0.25f32);
        let u = upsample2x_circular(&c);
        assert_eq!(u.dim(), (1, 2, 10, 14));
        assert!(u.iter().all(|v| (v - 0.25).abs() < 1e-6));
        let p = Array4::from_shape_vec((1, 1, 32, 32), periodic(32, 32)).unwrap();
        let u = upsample2x_circular(&p);
        let expect = periodic(64, 64);
        assert!(max_abs_diff(u.as_slice().unwrap(), &expect) < 0.01);
        let t = Array4::from_shape_vec((1, 1, 48, 48), tileable_texture(48, 48)).unwrap();
        let r = seam_ratio(&upsample2x_circular(&t));
        assert!((0.7..1.3).contains(&r), "{r}");
        // Wrap-around: output pixel 0 blends input pixel 0 with the last one.
        let mut s = Array4::<f32>::zeros((1, 1, 1, 4));
        s[[0, 0, 0, 3]] = 1.0;
        let u = upsample2x_circular(&s);
        assert!((u[[0, 0, 0, 0]] - 0.25).abs() < 1e-6 && (u[[0, 0, 0, 7]] - 0.75).abs() < 1e-6);
    }

    #[test]
    fn maps_upsampling_and_resizing_keep_normals_unit() {
        let mut m = Array4::<f32>::zeros((1, 9, 8, 8));
        for y in 0..8 {
            for x in 0..8 {
                // Alternating strong tilts: a plain average would shorten the vectors.
                let s = if (x + y) % 2 == 0 { 0.8 } else { -0.8 };
                m[[0, 3, y, x]] = s;
                m[[0, 4, y, x]] = 0.0;
                m[[0, 5, y, x]] = 0.9;
            }
        }
        for out in [
            upsample2x_circular(&m),
            resize_maps(&m, 4),
            resize_maps(&m, 13),
        ] {
            assert!(out
                .iter()
                .all(|v| v.is_finite() && (-1.0..=1.0).contains(v)));
            for (&x, &y) in out
                .slice(ndarray::s![0, 3, .., ..])
                .iter()
                .zip(out.slice(ndarray::s![0, 4, .., ..]).iter())
            {
                assert!(x * x + y * y <= 1.0 + 1e-5);
            }
        }
        let up = upsample2x_circular(&m);
        assert_eq!(up.dim(), (1, 9, 16, 16));
        assert!((up[[0, 5, 3, 3]] - 0.9).abs() < 1e-5);
    }

    #[test]
    fn renormalize_helper() {
        let mut m = Array4::<f32>::zeros((1, 9, 1, 2));
        m[[0, 3, 0, 0]] = 0.8;
        m[[0, 4, 0, 0]] = 0.8;
        m[[0, 3, 0, 1]] = 0.3;
        renormalize_normals(&mut m);
        let len = (m[[0, 3, 0, 0]].powi(2) + m[[0, 4, 0, 0]].powi(2)).sqrt();
        assert!((len - 1.0).abs() < 1e-5);
        assert_eq!(m[[0, 3, 0, 1]], 0.3, "inside the disk: untouched");
        assert_eq!(normal_z(0.0, 0.0), 1.0);
        assert_eq!(normal_z(1.0, 1.0), 0.0);
    }

    #[test]
    fn validation_rejects_gray_normals() {
        let g = raw(1, 1, 1, vec![0.5]);
        let err = validate_inputs(&MapInputs {
            normal: Some(&g),
            ..Default::default()
        })
        .unwrap_err();
        assert_eq!(err.code().as_str(), "unsupported_image");
        assert!(err.to_string().contains("normal"));
        assert!(validate_inputs(&MapInputs {
            albedo: Some(&g),
            roughness: Some(&g),
            ..Default::default()
        })
        .is_ok());
    }

    #[test]
    fn convention_names() {
        assert_eq!(
            serde_json::to_string(&NormalConvention::OpenGl).unwrap(),
            "\"opengl\""
        );
        assert_eq!(
            serde_json::to_string(&NormalConvention::DirectX).unwrap(),
            "\"directx\""
        );
        assert_eq!(
            serde_json::from_str::<NormalConvention>("\"directx\"").unwrap(),
            NormalConvention::DirectX
        );
        assert!(
            serde_json::from_str::<NormalConvention>("\"DirectX\"").is_err(),
            "serde is strict"
        );
        assert_eq!(
            "DirectX".parse::<NormalConvention>().unwrap(),
            NormalConvention::DirectX
        );
        assert!("gl".parse::<NormalConvention>().is_err());
        assert_eq!(NormalConvention::default(), NormalConvention::OpenGl);
    }
}
