//! How a result compares with its photos and its input, measured as the Python evaluation
//! (`mattransfer.evaluation.quality`) measures it, so that a backend can flag a weak result without looking
//! at it: the texture distance of a rendering to a photo (sliced Wasserstein between the patches
//! of each level of a Laplacian pyramid), the structure kept (correlation of the input's and the
//! output's low-passed layout), and the colour-match baseline both are compared with.
//!
//! The patches and directions are drawn from a counter-based generator (the splitmix64 output
//! function of a stream and an index) that the Python measure implements too, and the filters
//! are scipy's (a Gaussian truncated at 4 sigma; `reflect` and `wrap` edges), so both give the
//! same numbers on the same images.

use ndarray::{Array2, Array4};
use rustfft::num_complex::Complex64;
use rustfft::FftPlanner;

/// Levels of the Laplacian pyramid (band-pass images; the low-pass residual comes after them).
const LEVELS: usize = 4;
/// Patches drawn per image and level at most.
const PATCHES: usize = 4096;
/// Random directions of the sliced Wasserstein distance.
const DIRECTIONS: usize = 128;
/// Quantiles compared along each direction.
const QUANTILES: usize = 256;

/// The `index`-th draw of `stream`: splitmix64's output function of `(stream << 32) | index`.
pub fn draw(stream: u64, index: u64) -> u64 {
    let mut z = ((stream << 32) | (index & 0xffff_ffff)).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A uniform number in [0, 1) from the top 53 bits of a draw.
fn uniform(stream: u64, index: u64) -> f64 {
    (draw(stream, index) >> 11) as f64 / (1u64 << 53) as f64
}

/// A standard normal number from draws `2 i` and `2 i + 1` (Box-Muller).
fn normal(stream: u64, i: u64) -> f64 {
    let (u1, u2) = (uniform(stream, 2 * i), uniform(stream, 2 * i + 1));
    (-2.0 * (1.0 - u1).ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// The stream of one draw's purpose: patches of the image (0) or of the photo (1), or the
/// directions (2), at pyramid level `level`, for comparison `seed`.
fn stream(seed: u64, level: usize, what: u64) -> u64 {
    seed * 64 + level as u64 * 4 + what
}

/// A float plane, row-major.
#[derive(Debug, Clone)]
struct Plane {
    h: usize,
    w: usize,
    data: Vec<f64>,
}

impl Plane {
    fn at(&self, y: usize, x: usize) -> f64 {
        self.data[y * self.w + x]
    }

    fn std(&self) -> f64 {
        let n = self.data.len().max(1) as f64;
        let mean = self.data.iter().sum::<f64>() / n;
        (self
            .data
            .iter()
            .map(|v| (v - mean) * (v - mean))
            .sum::<f64>()
            / n)
            .sqrt()
    }
}

/// scipy's Gaussian kernel: radius `int(4 sigma + 0.5)`, normalised.
fn gaussian_kernel(sigma: f64) -> Vec<f64> {
    let r = (4.0 * sigma + 0.5) as i64;
    let k: Vec<f64> = (-r..=r)
        .map(|x| (-0.5 * (x * x) as f64 / (sigma * sigma)).exp())
        .collect();
    let sum: f64 = k.iter().sum();
    k.into_iter().map(|v| v / sum).collect()
}

/// scipy's `reflect` edge: (d c b a | a b c d | d c b a).
fn reflect(i: i64, n: usize) -> usize {
    let n = n as i64;
    let m = i.rem_euclid(2 * n);
    (if m >= n { 2 * n - 1 - m } else { m }) as usize
}

/// A Gaussian blur of sigma 1 with reflected edges, rows then columns (the pyramid's).
fn blur_reflect(p: &Plane) -> Plane {
    let k = gaussian_kernel(1.0);
    let r = (k.len() / 2) as i64;
    let pass = |src: &[f64], h: usize, w: usize, along_rows: bool| {
        let mut out = vec![0.0; h * w];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for (t, kv) in k.iter().enumerate() {
                    let o = t as i64 - r;
                    acc += kv
                        * if along_rows {
                            src[reflect(y as i64 + o, h) * w + x]
                        } else {
                            src[y * w + reflect(x as i64 + o, w)]
                        };
                }
                out[y * w + x] = acc;
            }
        }
        out
    };
    // scipy filters axis 0 first, then axis 1.
    let first = pass(&p.data, p.h, p.w, true);
    Plane {
        h: p.h,
        w: p.w,
        data: pass(&first, p.h, p.w, false),
    }
}

/// The kernel folded onto a circle of `n` taps (scipy's `wrap` edge, also for a kernel longer
/// than the plane), centred on tap 0.
fn folded_kernel(sigma: f64, n: usize) -> Vec<f64> {
    let k = gaussian_kernel(sigma);
    let r = (k.len() / 2) as i64;
    let mut f = vec![0.0; n];
    for (t, kv) in k.iter().enumerate() {
        f[(t as i64 - r).rem_euclid(n as i64) as usize] += kv;
    }
    f
}

/// A Gaussian blur with wrapped edges (the structure's low pass), by FFT along each axis.
fn blur_wrap(p: &Plane, sigma: f64) -> Plane {
    let mut planner = FftPlanner::<f64>::new();
    let mut data: Vec<Complex64> = p.data.iter().map(|&v| Complex64::new(v, 0.0)).collect();
    let mut along =
        |data: &mut Vec<Complex64>, n: usize, count: usize, stride: usize, step: usize| {
            let fwd = planner.plan_fft_forward(n);
            let inv = planner.plan_fft_inverse(n);
            let mut kernel: Vec<Complex64> = folded_kernel(sigma, n)
                .into_iter()
                .map(|v| Complex64::new(v, 0.0))
                .collect();
            fwd.process(&mut kernel);
            let mut line = vec![Complex64::new(0.0, 0.0); n];
            for i in 0..count {
                for (j, v) in line.iter_mut().enumerate() {
                    *v = data[i * stride + j * step];
                }
                fwd.process(&mut line);
                for (v, k) in line.iter_mut().zip(&kernel) {
                    *v *= k;
                }
                inv.process(&mut line);
                for (j, v) in line.iter().enumerate() {
                    data[i * stride + j * step] = v / n as f64;
                }
            }
        };
    along(&mut data, p.h, p.w, 1, p.w); // columns: axis 0
    along(&mut data, p.w, p.h, p.w, 1); // rows: axis 1
    Plane {
        h: p.h,
        w: p.w,
        data: data.into_iter().map(|c| c.re).collect(),
    }
}

/// The three channels of a `[1, 3, H, W]` image as planes.
fn planes_of(img: &Array4<f32>) -> Vec<Plane> {
    let (_, c, h, w) = img.dim();
    (0..c)
        .map(|ch| Plane {
            h,
            w,
            data: img
                .slice(ndarray::s![0, ch, .., ..])
                .iter()
                .map(|&v| v as f64)
                .collect(),
        })
        .collect()
}

/// A Laplacian pyramid: `LEVELS` band-pass images, then the low-pass residual.
fn pyramid(img: Vec<Plane>) -> Vec<Vec<Plane>> {
    let mut out = Vec::with_capacity(LEVELS + 1);
    let mut cur = img;
    for _ in 0..LEVELS {
        let low: Vec<Plane> = cur.iter().map(blur_reflect).collect();
        let band = cur
            .iter()
            .zip(&low)
            .map(|(c, l)| Plane {
                h: c.h,
                w: c.w,
                data: c.data.iter().zip(&l.data).map(|(a, b)| a - b).collect(),
            })
            .collect();
        out.push(band);
        cur = low
            .iter()
            .map(|l| {
                let (h, w) = (l.h.div_ceil(2), l.w.div_ceil(2));
                let mut data = Vec::with_capacity(h * w);
                for y in 0..h {
                    for x in 0..w {
                        data.push(l.at(2 * y, 2 * x));
                    }
                }
                Plane { h, w, data }
            })
            .collect();
    }
    out.push(cur);
    out
}

/// Up to `PATCHES` k x k patches `[n, C k k]` (offset-major, channel-minor) of `band`, centred
/// on pixels where `mask` (of the full image, `scale` times the band's side) is true: the
/// candidates with the smallest draws of `stream`.
fn patches(
    band: &[Plane],
    mask: &[bool],
    mask_w: usize,
    scale: usize,
    k: usize,
    stream: u64,
) -> Array2<f64> {
    let (h, w) = (band[0].h, band[0].w);
    let r = k / 2;
    let mut candidates = Vec::new();
    if h > 2 * r && w > 2 * r {
        for y in r..h - r {
            for x in r..w - r {
                if mask[y * scale * mask_w + x * scale] {
                    candidates.push((y, x));
                }
            }
        }
    }
    let mut keyed: Vec<(u64, usize)> = (0..candidates.len())
        .map(|j| (draw(stream, j as u64), j))
        .collect();
    let m = PATCHES.min(keyed.len());
    if m < keyed.len() {
        keyed.select_nth_unstable(m);
        keyed.truncate(m);
    }
    keyed.sort_unstable();
    let dim = band.len() * k * k;
    let mut out = Array2::<f64>::zeros((m, dim));
    for (row, &(_, j)) in keyed.iter().enumerate() {
        let (y, x) = candidates[j];
        let mut d = 0;
        for dy in 0..k {
            for dx in 0..k {
                for p in band {
                    out[[row, d]] = p.at(y + dy - r, x + dx - r);
                    d += 1;
                }
            }
        }
    }
    out
}

/// numpy's default (`linear`) quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let h = q * (sorted.len() - 1) as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The mean over `DIRECTIONS` random unit directions of the L1 distance between the quantiles of
/// the two sets projected on them.
fn sliced_wasserstein(a: &Array2<f64>, b: &Array2<f64>, stream: u64) -> f64 {
    let dim = a.ncols();
    let mut d = Array2::<f64>::from_shape_fn((dim, DIRECTIONS), |(i, j)| {
        normal(stream, (i * DIRECTIONS + j) as u64)
    });
    for mut col in d.columns_mut() {
        let norm = col.iter().map(|v| v * v).sum::<f64>().sqrt();
        col.mapv_inplace(|v| v / norm);
    }
    let (pa, pb) = (a.dot(&d), b.dot(&d));
    let mut total = 0.0;
    for j in 0..DIRECTIONS {
        let mut ca: Vec<f64> = pa.column(j).to_vec();
        let mut cb: Vec<f64> = pb.column(j).to_vec();
        ca.sort_unstable_by(f64::total_cmp);
        cb.sort_unstable_by(f64::total_cmp);
        for k in 0..QUANTILES {
            let q = (k as f64 + 0.5) / QUANTILES as f64;
            total += (quantile(&ca, q) - quantile(&cb, q)).abs();
        }
    }
    total / (DIRECTIONS * QUANTILES) as f64
}

/// How far the texture of `img` within `img_mask` is from that of `photo` within `photo_mask`
/// (both `[1, 3, R, R]` in [0, 1], masks row-major R x R): the sliced Wasserstein distance
/// between 5 x 5 patches of each pyramid level (3 x 3 on the residual), x100, averaged over the
/// levels with enough patches. The same `seed` draws the same patches and directions for every
/// image compared with one photo.
pub fn texture_distance(
    img: &Array4<f32>,
    photo: &Array4<f32>,
    img_mask: &[bool],
    photo_mask: &[bool],
    seed: u64,
) -> f64 {
    let side = img.dim().3;
    assert_eq!(
        photo.dim().3,
        side,
        "the photo is measured at the image's size"
    );
    let (bands_a, bands_b) = (pyramid(planes_of(img)), pyramid(planes_of(photo)));
    let (mut total, mut levels) = (0.0, 0);
    for (i, (a, b)) in bands_a.iter().zip(&bands_b).enumerate() {
        let scale = side / a[0].w;
        let k = if i == bands_a.len() - 1 { 3 } else { 5 };
        let pa = patches(a, img_mask, side, scale, k, stream(seed, i, 0));
        let pb = patches(b, photo_mask, side, scale, k, stream(seed, i, 1));
        if pa.nrows() < 16 || pb.nrows() < 16 {
            continue;
        }
        total += sliced_wasserstein(&pa, &pb, stream(seed, i, 2));
        levels += 1;
    }
    100.0 * total / levels.max(1) as f64
}

/// How much of the input's layout the output keeps.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Structure {
    /// Correlation of the low-passed input and output, per channel (`albedo` luminance,
    /// `normal_x`, `normal_y`); a channel flat in the input is left out.
    pub channels: Vec<(String, f64)>,
    /// Channels whose low pass holds only the residue of the grain (no layout at this scale).
    pub no_layout: Vec<String>,
    /// The mean over the channels with a layout; `None` when there are none.
    pub mean: Option<f64>,
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt()
}

/// The albedo luminance and the normal's x and y of `[1, 9, R, R]` maps in [-1, 1].
fn layout_channels(maps: &Array4<f32>) -> [(String, Plane); 3] {
    let (h, w) = (maps.dim().2, maps.dim().3);
    let plane = |f: &dyn Fn(usize, usize) -> f64| Plane {
        h,
        w,
        data: (0..h * w).map(|i| f(i / w, i % w)).collect(),
    };
    let lum = |y: usize, x: usize| {
        let c = |ch: usize| (maps[[0, ch, y, x]] as f64 + 1.0) / 2.0;
        0.2126 * c(0) + 0.7152 * c(1) + 0.0722 * c(2)
    };
    [
        ("albedo".into(), plane(&lum)),
        ("normal_x".into(), plane(&|y, x| maps[[0, 3, y, x]] as f64)),
        ("normal_y".into(), plane(&|y, x| maps[[0, 4, y, x]] as f64)),
    ]
}

/// Correlation of the low-passed albedo luminance and normal x, y of `input` and `output`
/// (maps `[1, 9, R, R]`): the layout (a brick and its joints) at a Gaussian of R / 64, not the
/// grain inside. A channel has no layout at this scale when its low-passed spread is no larger
/// than what white noise of the same spread keeps through the low pass.
pub fn structure(input: &Array4<f32>, output: &Array4<f32>) -> Structure {
    let side = input.dim().3;
    let sigma = side as f64 / 64.0;
    // The low pass's gain on white noise: the root of the sum of its squared (folded) taps.
    let noise_gain = folded_kernel(sigma, side)
        .iter()
        .map(|v| v * v)
        .sum::<f64>();
    let (mut channels, mut no_layout) = (Vec::new(), Vec::new());
    for ((name, a), (_, b)) in layout_channels(input)
        .into_iter()
        .zip(layout_channels(output))
    {
        let (la, lb) = (blur_wrap(&a, sigma), blur_wrap(&b, sigma));
        let spread = la.std();
        if spread < 1e-3 {
            continue;
        }
        let r = if lb.std() > 1e-6 {
            pearson(&la.data, &lb.data)
        } else {
            0.0
        };
        if spread <= a.std() * noise_gain {
            no_layout.push(name.clone());
        }
        channels.push((name, r));
    }
    let kept: Vec<f64> = channels
        .iter()
        .filter(|(n, _)| !no_layout.contains(n))
        .map(|(_, r)| *r)
        .collect();
    let mean = (!kept.is_empty()).then(|| kept.iter().sum::<f64>() / kept.len() as f64);
    Structure {
        channels,
        no_layout,
        mean,
    }
}

/// scikit-image's sRGB to XYZ matrix (its `xyz_from_rgb`), so the baseline is the Python one.
const XYZ_FROM_RGB: [[f64; 3]; 3] = [
    [0.412453, 0.357580, 0.180423],
    [0.212671, 0.715160, 0.072169],
    [0.019334, 0.119193, 0.950227],
];
const WHITE_D65: [f64; 3] = [0.95047, 1.0, 1.08883];

fn inverse3(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    let c = |r: usize, k: usize| {
        let (r1, r2) = ((r + 1) % 3, (r + 2) % 3);
        let (k1, k2) = ((k + 1) % 3, (k + 2) % 3);
        m[r1][k1] * m[r2][k2] - m[r1][k2] * m[r2][k1]
    };
    let mut inv = [[0.0; 3]; 3];
    for (i, row) in inv.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = c(j, i) / det;
        }
    }
    inv
}

/// sRGB [0, 1] to CIELab (D65), the sRGB transfer curve: scikit-image's `rgb2lab`.
fn rgb2lab(rgb: [f64; 3]) -> [f64; 3] {
    let lin = rgb.map(|v| {
        if v > 0.04045 {
            ((v + 0.055) / 1.055).powf(2.4)
        } else {
            v / 12.92
        }
    });
    let f = |t: f64| {
        if t > 0.008856 {
            t.cbrt()
        } else {
            7.787 * t + 16.0 / 116.0
        }
    };
    let xyz =
        [0, 1, 2].map(|r| (0..3).map(|k| XYZ_FROM_RGB[r][k] * lin[k]).sum::<f64>() / WHITE_D65[r]);
    let (fx, fy, fz) = (f(xyz[0]), f(xyz[1]), f(xyz[2]));
    [116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)]
}

/// CIELab (D65) to sRGB [0, 1], clipped: scikit-image's `lab2rgb`.
fn lab2rgb(lab: [f64; 3], rgb_from_xyz: &[[f64; 3]; 3]) -> [f64; 3] {
    let y = (lab[0] + 16.0) / 116.0;
    let fxyz = [lab[1] / 500.0 + y, y, (y - lab[2] / 200.0).max(0.0)];
    let xyz = [0, 1, 2].map(|c| {
        let t = fxyz[c];
        let v = if t > 0.2068966 {
            t * t * t
        } else {
            (t - 16.0 / 116.0) / 7.787
        };
        v * WHITE_D65[c]
    });
    [0, 1, 2].map(|r| {
        let v: f64 = (0..3).map(|k| rgb_from_xyz[r][k] * xyz[k]).sum();
        let v = if v > 0.0031308 {
            1.055 * v.powf(1.0 / 2.4) - 0.055
        } else {
            12.92 * v
        };
        v.clamp(0.0, 1.0)
    })
}

/// The baseline a result should beat: each rule's material region (`regions[i].0`) with its
/// albedo's CIELab mean and standard deviation moved to those of its photo region (photo
/// `regions[i].1`, pixels `regions[i].2`), all channels, from the input's own colours.
pub fn colour_match(maps: &Array4<f32>, photos: &[Array4<f32>], regions: &[Region]) -> Array4<f32> {
    let (h, w) = (maps.dim().2, maps.dim().3);
    let rgb_from_xyz = inverse3(&XYZ_FROM_RGB);
    let lab: Vec<[f64; 3]> = (0..h * w)
        .map(|i| rgb2lab([0, 1, 2].map(|c| ((maps[[0, c, i / w, i % w]] + 1.0) * 0.5) as f64)))
        .collect();
    let stats = |px: &mut dyn Iterator<Item = [f64; 3]>| {
        let (mut sum, mut sq, mut n) = ([0.0f64; 3], [0.0f64; 3], 0usize);
        for p in px {
            for c in 0..3 {
                sum[c] += p[c];
                sq[c] += p[c] * p[c];
            }
            n += 1;
        }
        let nf = n.max(1) as f64;
        let mean = sum.map(|s| s / nf);
        let std = [0, 1, 2].map(|c| (sq[c] / nf - mean[c] * mean[c]).max(0.0).sqrt());
        (n, mean, std)
    };
    let mut out = maps.clone();
    for reg in regions {
        let photo = &photos[reg.target];
        let (pw, pix) = (photo.dim().3, &reg.photo);
        let (nt, tmean, tstd) = stats(
            &mut (0..pix.len())
                .filter(|&i| pix[i])
                .map(|i| rgb2lab([0, 1, 2].map(|c| photo[[0, c, i / pw, i % pw]] as f64))),
        );
        let (ns, smean, sstd) = stats(&mut (0..h * w).filter(|&i| reg.material[i]).map(|i| lab[i]));
        if nt == 0 || ns == 0 {
            continue;
        }
        for i in (0..h * w).filter(|&i| reg.material[i]) {
            let moved = [0, 1, 2].map(|c| {
                let gain = if sstd[c] > 1e-3 {
                    tstd[c] / sstd[c].max(1e-3)
                } else {
                    1.0
                };
                (lab[i][c] - smean[c]) * gain + tmean[c]
            });
            let rgb = lab2rgb(moved, &rgb_from_xyz);
            for c in 0..3 {
                out[[0, c, i / w, i % w]] = (rgb[c] * 2.0 - 1.0) as f32;
            }
        }
    }
    out
}

/// One transfer rule for the measures: where on the material (row-major, the maps' side),
/// which photo, where on the photo (row-major, the photo's side).
#[derive(Debug, Clone)]
pub struct Region {
    pub material: Vec<bool>,
    pub target: usize,
    pub photo: Vec<bool>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_splitmix64() {
        // splitmix64 seeded with 0 gives 0xe220a8397b1dcdaf first: its state after one step is
        // the golden increment, which is what `draw(0, 0)` mixes.
        assert_eq!(draw(0, 0), 0xe220_a839_7b1d_cdaf);
        assert_ne!(draw(1, 0), draw(0, 1));
        let u: Vec<f64> = (0..1000).map(|i| uniform(3, i)).collect();
        assert!(u.iter().all(|v| (0.0..1.0).contains(v)));
        let mean = u.iter().sum::<f64>() / 1000.0;
        assert!((mean - 0.5).abs() < 0.05, "{mean}");
        // The Python measure's tests pin the same numbers.
        for (i, want) in [-1.4718913, 0.44339889, 0.27837241].into_iter().enumerate() {
            assert!((normal(5, i as u64) - want).abs() < 1e-7, "{i}");
        }
    }

    #[test]
    fn reflect_and_fold_follow_scipy() {
        assert_eq!(
            (-3..7).map(|i| reflect(i, 3)).collect::<Vec<_>>(),
            [2, 1, 0, 0, 1, 2, 2, 1, 0, 0]
        );
        let k = gaussian_kernel(1.0);
        assert_eq!(k.len(), 9);
        assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        // A kernel longer than the circle folds onto it and still sums to one.
        let f = folded_kernel(3.0, 8);
        assert!((f.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((f[1] - f[7]).abs() < 1e-12, "symmetric about tap 0");
    }

    #[test]
    fn a_texture_is_nearer_to_itself_than_to_another() {
        let res = 64;
        let noise = |seed: u64, amp: f32| {
            Array4::from_shape_fn((1, 3, res, res), |(_, c, y, x)| {
                0.5 + amp * (uniform(seed, (c * res * res + y * res + x) as u64) as f32 - 0.5)
            })
        };
        let all = vec![true; res * res];
        let (a, b, smooth) = (noise(1, 0.6), noise(2, 0.6), noise(3, 0.05));
        let same = texture_distance(&a, &b, &all, &all, 0);
        let other = texture_distance(&smooth, &b, &all, &all, 0);
        assert!(same < other / 3.0, "{same} vs {other}");
        assert_eq!(
            same,
            texture_distance(&a, &b, &all, &all, 0),
            "deterministic"
        );
    }

    #[test]
    fn structure_sees_a_kept_and_a_lost_layout() {
        let res = 64;
        let maps = |f: &dyn Fn(usize, usize) -> f32| {
            Array4::from_shape_fn((1, 9, res, res), |(_, c, y, x)| match c {
                0..=2 => f(y, x),
                _ => 0.0,
            })
        };
        let stripes = maps(&|_, x| if (x / 16) % 2 == 0 { 0.6 } else { -0.6 });
        let shifted = maps(&|_, x| if ((x + 16) / 16) % 2 == 0 { 0.6 } else { -0.6 });
        let kept = structure(&stripes, &stripes);
        assert_eq!(kept.channels, vec![("albedo".to_string(), 1.0)]);
        assert_eq!(kept.mean, Some(1.0));
        let lost = structure(&stripes, &shifted);
        assert!(lost.mean.unwrap() < -0.9, "{lost:?}");
    }
}
