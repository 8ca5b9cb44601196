//! What a job does to its inputs before optimising: input maps made periodic, a photo's own
//! lighting replaced by the renderer's, and the albedo's colours moved to the photo's (CIELab).

use ndarray::Array4;
use rustfft::num_complex::Complex32;
use rustfft::FftPlanner;

use super::convert::{decode_gamma, encode_gamma};

// -- periodic component ------------------------------------------------------------------------

/// The periodic component (Moisan 2011, "Periodic plus smooth image decomposition") of every
/// channel of `[1, C, H, W]`: the image minus the smooth image whose Laplacian cancels the jumps
/// between opposite borders. It tiles without a seam and keeps every detail; only a smooth,
/// low-frequency ramp (what made the borders differ) is taken out.
pub fn periodic_component(t: &Array4<f32>) -> Array4<f32> {
    let (n, c, h, w) = t.dim();
    let mut out = t.as_standard_layout().to_owned();
    if h < 2 || w < 2 {
        return out;
    }
    let mut planner = FftPlanner::<f32>::new();
    let (row_fft, row_ifft) = (planner.plan_fft_forward(w), planner.plan_fft_inverse(w));
    let (col_fft, col_ifft) = (planner.plan_fft_forward(h), planner.plan_fft_inverse(h));
    let denom: Vec<f32> = (0..h * w)
        .map(|i| {
            let (q, r) = ((i / w) as f32, (i % w) as f32);
            2.0 * (std::f32::consts::TAU * q / h as f32).cos()
                + 2.0 * (std::f32::consts::TAU * r / w as f32).cos()
                - 4.0
        })
        .collect();
    let data = out.as_slice_mut().expect("standard layout");
    for plane in data.chunks_exact_mut(h * w).take(n * c) {
        // Boundary image: the jump across each border, put on both sides of it.
        let mut v = vec![Complex32::new(0.0, 0.0); h * w];
        for x in 0..w {
            let d = plane[(h - 1) * w + x] - plane[x];
            v[x].re += d;
            v[(h - 1) * w + x].re -= d;
        }
        for y in 0..h {
            let d = plane[y * w + w - 1] - plane[y * w];
            v[y * w].re += d;
            v[y * w + w - 1].re -= d;
        }
        fft2(&mut v, w, h, &*row_fft, &*col_fft);
        v[0] = Complex32::new(0.0, 0.0); // the smooth part has zero mean
        for (z, d) in v.iter_mut().zip(&denom).skip(1) {
            *z /= *d;
        }
        fft2(&mut v, w, h, &*row_ifft, &*col_ifft);
        let scale = 1.0 / (h * w) as f32;
        for (p, s) in plane.iter_mut().zip(&v) {
            *p -= s.re * scale;
        }
    }
    out
}

pub(super) fn fft2(
    v: &mut [Complex32],
    w: usize,
    h: usize,
    rows: &dyn rustfft::Fft<f32>,
    cols: &dyn rustfft::Fft<f32>,
) {
    for row in v.chunks_exact_mut(w) {
        rows.process(row);
    }
    let mut col = vec![Complex32::new(0.0, 0.0); h];
    for x in 0..w {
        for y in 0..h {
            col[y] = v[y * w + x];
        }
        cols.process(&mut col);
        for y in 0..h {
            v[y * w + x] = col[y];
        }
    }
}

// -- the photo's lighting ----------------------------------------------------------------------

/// Relative luminance of linear RGB.
fn luminance(r: f32, g: f32, b: f32) -> f32 {
    0.2126 * r + 0.7152 * g + 0.0722 * b
}

/// Least-squares fit of a quadratic in (x, y) to `values` on an `res` x `res` grid; returns the
/// fitted surface. A flash photo's falloff (bright centre, dark corners) is smooth at the scale
/// of the whole photo, so a quadratic takes it and leaves the material's own structure.
fn quadratic_fit(values: &[f32], res: usize) -> Vec<f32> {
    let basis = |i: usize| {
        let x = ((i % res) as f64 + 0.5) / res as f64 - 0.5;
        let y = ((i / res) as f64 + 0.5) / res as f64 - 0.5;
        [1.0, x, y, x * x, x * y, y * y]
    };
    let mut ata = [[0.0f64; 6]; 6];
    let mut atb = [0.0f64; 6];
    for (i, &v) in values.iter().enumerate() {
        let b = basis(i);
        for r in 0..6 {
            atb[r] += b[r] * v as f64;
            for c in 0..6 {
                ata[r][c] += b[r] * b[c];
            }
        }
    }
    let coef = solve6(ata, atb);
    (0..values.len())
        .map(|i| basis(i).iter().zip(&coef).map(|(b, c)| b * c).sum::<f64>() as f32)
        .collect()
}

/// Gaussian elimination with partial pivoting (the normal equations are well conditioned: the
/// basis is centred on the grid).
fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> [f64; 6] {
    for col in 0..6 {
        let piv = (col..6)
            .max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))
            .unwrap_or(col);
        a.swap(col, piv);
        b.swap(col, piv);
        let d = a[col][col];
        if d.abs() < 1e-12 {
            continue;
        }
        let pivot = a[col];
        for r in col + 1..6 {
            let f = a[r][col] / d;
            for (x, p) in a[r][col..].iter_mut().zip(&pivot[col..]) {
                *x -= f * p;
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = [0.0f64; 6];
    for r in (0..6).rev() {
        let s: f64 = (r + 1..6).map(|c| a[r][c] * x[c]).sum();
        x[r] = if a[r][r].abs() < 1e-12 {
            0.0
        } else {
            (b[r] - s) / a[r][r]
        };
    }
    x
}

/// The photo `[1, 3, R, R]` (sRGB in [0, 1]) lit as the renderer lights the material: its own
/// large-scale lighting (a quadratic fitted to its log luminance) divided out, and the falloff of
/// `flat_render` (the renderer's image of a uniform material under the job's light) put in, with
/// the photo's mean brightness kept. The style loss then compares like with like, and the
/// per-pixel paths have no lighting gradient to paint into the albedo or the normals.
pub fn relight_photo(photo: &Array4<f32>, flat_render: &Array4<f32>) -> Array4<f32> {
    let res = photo.dim().3;
    assert_eq!(photo.dim(), (1, 3, res, res), "photo must be [1, 3, R, R]");
    assert_eq!(
        flat_render.dim(),
        photo.dim(),
        "flat rendering must match the photo"
    );
    let lin = |a: &Array4<f32>, c: usize, i: usize| {
        decode_gamma(a[[0, c, i / res, i % res]].clamp(0.0, 1.0))
    };
    let n = res * res;
    let eps = 1e-4f32;
    let log_photo: Vec<f32> = (0..n)
        .map(|i| (luminance(lin(photo, 0, i), lin(photo, 1, i), lin(photo, 2, i)) + eps).ln())
        .collect();
    let own = quadratic_fit(&log_photo, res);
    let own_mean = own.iter().sum::<f32>() / n as f32;
    let render_lum: Vec<f32> = (0..n)
        .map(|i| {
            luminance(
                lin(flat_render, 0, i),
                lin(flat_render, 1, i),
                lin(flat_render, 2, i),
            ) + eps
        })
        .collect();
    let render_mean = render_lum.iter().sum::<f32>() / n as f32;
    let mut out = Array4::<f32>::zeros((1, 3, res, res));
    for i in 0..n {
        let gain = (own_mean - own[i]).exp() * render_lum[i] / render_mean;
        for c in 0..3 {
            out[[0, c, i / res, i % res]] = encode_gamma((lin(photo, c, i) * gain).clamp(0.0, 1.0));
        }
    }
    out
}

// -- colour ------------------------------------------------------------------------------------

const WHITE_D65: [f32; 3] = [0.950_47, 1.0, 1.088_83];

fn lab_f(t: f32) -> f32 {
    const D: f32 = 6.0 / 29.0;
    if t > D * D * D {
        t.cbrt()
    } else {
        t / (3.0 * D * D) + 4.0 / 29.0
    }
}

fn lab_f_inv(t: f32) -> f32 {
    const D: f32 = 6.0 / 29.0;
    if t > D {
        t * t * t
    } else {
        3.0 * D * D * (t - 4.0 / 29.0)
    }
}

/// sRGB-encoded [0, 1] to CIELab (D65).
pub fn srgb_to_lab(rgb: [f32; 3]) -> [f32; 3] {
    let [r, g, b] = rgb.map(|v| decode_gamma(v.clamp(0.0, 1.0)));
    let x = (0.412_456_4 * r + 0.357_576_1 * g + 0.180_437_5 * b) / WHITE_D65[0];
    let y = (0.212_672_9 * r + 0.715_152_2 * g + 0.072_175 * b) / WHITE_D65[1];
    let z = (0.019_333_9 * r + 0.119_192 * g + 0.950_304_1 * b) / WHITE_D65[2];
    let (fx, fy, fz) = (lab_f(x), lab_f(y), lab_f(z));
    [116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)]
}

/// CIELab (D65) to sRGB-encoded [0, 1] (out-of-gamut colours clamped).
pub fn lab_to_srgb(lab: [f32; 3]) -> [f32; 3] {
    let fy = (lab[0] + 16.0) / 116.0;
    let x = lab_f_inv(fy + lab[1] / 500.0) * WHITE_D65[0];
    let y = lab_f_inv(fy) * WHITE_D65[1];
    let z = lab_f_inv(fy - lab[2] / 200.0) * WHITE_D65[2];
    let r = 3.240_454_2 * x - 1.537_138_5 * y - 0.498_531_4 * z;
    let g = -0.969_266 * x + 1.876_010_8 * y + 0.041_556 * z;
    let b = 0.055_643_4 * x - 0.204_025_9 * y + 1.057_225_2 * z;
    [r, g, b].map(|v| encode_gamma(v.clamp(0.0, 1.0)))
}

/// Mean and standard deviation of each Lab channel over `pixels`.
pub fn lab_stats(pixels: impl Iterator<Item = [f32; 3]>) -> ([f32; 3], [f32; 3]) {
    let mut sum = [0.0f64; 3];
    let mut sq = [0.0f64; 3];
    let mut n = 0usize;
    for p in pixels {
        let lab = srgb_to_lab(p);
        for c in 0..3 {
            sum[c] += lab[c] as f64;
            sq[c] += (lab[c] as f64) * (lab[c] as f64);
        }
        n += 1;
    }
    let n = n.max(1) as f64;
    let mean = sum.map(|s| s / n);
    let std = [0, 1, 2].map(|c| (sq[c] / n - mean[c] * mean[c]).max(0.0).sqrt() as f32);
    (mean.map(|m| m as f32), std)
}

/// Largest factor by which `match_albedo` stretches the albedo's a* and b* spread. An input's
/// faint chroma variations (JPEG noise, a tinted brick here and there) stretched to a colourful
/// photo's spread become purple and green blotches; the style loss adds the photo's colour
/// variety where the photo has it, so the start only takes its mean hue.
pub const MAX_CHROMA_GAIN: f32 = 1.0;

/// The albedo (channels 0..3 of a maps tensor in [-1, 1]) at the pixels where `region` is true
/// moved to the Lab mean and standard deviation `to` (what an artist's "match colour" does),
/// the chroma spread stretched by at most `MAX_CHROMA_GAIN`. A flat channel (std ~ 0) keeps its
/// spread and only moves its mean.
pub fn match_albedo(maps: &mut Array4<f32>, region: &[bool], to: ([f32; 3], [f32; 3])) {
    let (h, w) = (maps.dim().2, maps.dim().3);
    assert_eq!(region.len(), h * w, "region must cover the maps");
    let albedo =
        |m: &Array4<f32>, i: usize| [0, 1, 2].map(|c| (m[[0, c, i / w, i % w]] + 1.0) * 0.5);
    let from = lab_stats((0..h * w).filter(|&i| region[i]).map(|i| albedo(maps, i)));
    for i in (0..h * w).filter(|&i| region[i]) {
        let lab = srgb_to_lab(albedo(maps, i));
        let moved: [f32; 3] = [0, 1, 2].map(|c| {
            let gain = if from.1[c] > 1e-3 {
                to.1[c] / from.1[c]
            } else {
                1.0
            };
            let gain = if c == 0 {
                gain
            } else {
                gain.min(MAX_CHROMA_GAIN)
            };
            (lab[c] - from.0[c]) * gain + to.0[c]
        });
        let rgb = lab_to_srgb(moved);
        for c in 0..3 {
            maps[[0, c, i / w, i % w]] = rgb[c] * 2.0 - 1.0;
        }
    }
}

/// Lab statistics for an albedo whose rendering should show `photo`, given that the albedo
/// `albedo` (matched to `photo`) renders with `rendered`: the mean moves by what the rendering
/// misses, the spread scales by it (the gain kept within 0.5..2, so a rendering with almost no
/// spread cannot blow the albedo's up).
pub fn correct_for_shading(
    photo: ([f32; 3], [f32; 3]),
    rendered: ([f32; 3], [f32; 3]),
) -> ([f32; 3], [f32; 3]) {
    let mean = [0, 1, 2].map(|c| photo.0[c] + (photo.0[c] - rendered.0[c]));
    let std = [0, 1, 2].map(|c| {
        let gain = if rendered.1[c] > 1e-3 {
            (photo.1[c] / rendered.1[c]).clamp(0.5, 2.0)
        } else {
            1.0
        };
        photo.1[c] * gain
    });
    (mean, std)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shading_correction_moves_by_what_the_rendering_misses() {
        let photo = ([40.0, 5.0, 10.0], [8.0, 2.0, 3.0]);
        let rendered = ([50.0, 4.0, 10.0], [4.0, 0.0, 12.0]);
        let (mean, std) = correct_for_shading(photo, rendered);
        assert_eq!(mean, [30.0, 6.0, 10.0]);
        // twice the photo's spread where the rendering shows half; a flat channel keeps its
        // spread; the gain is kept at 0.5 when the rendering shows four times the photo's
        assert_eq!(std, [16.0, 2.0, 1.5]);
    }

    fn ramp(res: usize) -> Array4<f32> {
        Array4::from_shape_fn((1, 2, res, res), |(_, c, y, x)| {
            let v = (x as f32 / res as f32) * 0.8 + (y as f32 / res as f32) * 0.3;
            v + if c == 1 {
                ((x * 7 + y * 3) % 5) as f32 * 0.05
            } else {
                0.0
            }
        })
    }

    /// Largest jump across the wrap boundary divided by the largest jump inside.
    fn seam_excess(t: &Array4<f32>) -> f32 {
        let (_, c, h, w) = t.dim();
        let (mut wrap, mut inner) = (0.0f32, 0.0f32);
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    let d = (t[[0, ch, y, (x + 1) % w]] - t[[0, ch, y, x]]).abs();
                    if x == w - 1 {
                        wrap = wrap.max(d)
                    } else {
                        inner = inner.max(d)
                    }
                }
            }
        }
        wrap / inner.max(1e-6)
    }

    #[test]
    fn periodic_component_removes_the_seam_and_keeps_detail() {
        let t = ramp(32);
        assert!(seam_excess(&t) > 5.0);
        let p = periodic_component(&t);
        assert!(seam_excess(&p) < 1.5, "{}", seam_excess(&p));
        // The fine pattern that channel 1 has on top of channel 0's ramp (steps of 0.05) survives:
        // neighbouring pixels differ by what they did; only the smooth ramp went.
        for (y, x) in [(8, 9), (10, 20), (16, 16), (20, 5)] {
            // inside: the smooth part is largest at the borders
            let detail = |a: &Array4<f32>, x: usize| a[[0, 1, y, x]] - a[[0, 0, y, x]];
            let step = |a: &Array4<f32>| detail(a, x + 1) - detail(a, x);
            assert!(
                (step(&p) - step(&t)).abs() < 0.02,
                "{y},{x}: {} vs {}",
                step(&p),
                step(&t)
            );
        }
        // A map that already tiles changes little (the engine leaves such maps alone anyway).
        let q = periodic_component(&p);
        assert!(q.iter().zip(p.iter()).all(|(a, b)| (a - b).abs() < 0.05));
    }

    #[test]
    fn lab_round_trip_and_match() {
        for rgb in [[0.2, 0.5, 0.7], [0.9, 0.1, 0.3], [0.5, 0.5, 0.5]] {
            let back = lab_to_srgb(srgb_to_lab(rgb));
            assert!(
                rgb.iter().zip(back).all(|(a, b)| (a - b).abs() < 1e-3),
                "{rgb:?} -> {back:?}"
            );
        }
        let mut maps = Array4::from_shape_fn((1, 9, 8, 8), |(_, c, y, x)| {
            if c < 3 {
                -0.6 + 0.02 * (x + y) as f32
            } else {
                0.0
            }
        });
        let target = lab_stats([[0.8, 0.6, 0.4], [0.7, 0.5, 0.3]].into_iter());
        match_albedo(&mut maps, &[true; 64], target);
        let got =
            lab_stats((0..64).map(|i| [0, 1, 2].map(|c| (maps[[0, c, i / 8, i % 8]] + 1.0) * 0.5)));
        for c in 0..3 {
            assert!(
                (got.0[c] - target.0[c]).abs() < 0.5,
                "mean {c}: {:?} vs {:?}",
                got.0,
                target.0
            );
        }
        assert!(
            maps.iter().skip(3 * 64).all(|&v| v == 0.0),
            "only the albedo changes"
        );
    }

    #[test]
    fn match_albedo_does_not_stretch_faint_chroma() {
        // A grey albedo with faint tints, matched to a photo with a wide chroma spread: the
        // lightness spread follows the photo, the a*/b* spread stays the input's.
        let mut maps = Array4::from_shape_fn((1, 9, 8, 8), |(_, c, y, x)| match c {
            0 => -0.2 + 0.05 * x as f32,
            1 => -0.2 + 0.05 * x as f32 + 0.01 * ((x + y) % 2) as f32,
            2 => -0.2 + 0.05 * x as f32 - 0.01 * (y % 2) as f32,
            _ => 0.0,
        });
        let albedo = |m: &Array4<f32>| {
            lab_stats((0..64).map(|i| [0, 1, 2].map(|c| (m[[0, c, i / 8, i % 8]] + 1.0) * 0.5)))
        };
        let before = albedo(&maps);
        let to = ([55.0, 20.0, 10.0], [2.0 * before.1[0], 30.0, 30.0]);
        match_albedo(&mut maps, &[true; 64], to);
        let after = albedo(&maps);
        assert!((after.1[0] / before.1[0] - 2.0).abs() < 0.2, "{after:?}");
        for c in [1usize, 2] {
            assert!(
                after.1[c] <= before.1[c] * 1.2 + 0.5,
                "{before:?} -> {after:?}"
            );
            assert!((after.0[c] - to.0[c]).abs() < 2.0, "{after:?}");
        }
    }

    #[test]
    fn relighting_takes_out_a_flash_and_puts_in_the_renderers_falloff() {
        let res = 32;
        let falloff = |y: usize, x: usize, k: f32| {
            let (dx, dy) = (x as f32 / res as f32 - 0.5, y as f32 / res as f32 - 0.5);
            (-(dx * dx + dy * dy) * k).exp()
        };
        let texture = |y: usize, x: usize| 0.35 + 0.1 * (((x / 4 + y / 4) % 2) as f32);
        let photo = Array4::from_shape_fn((1, 3, res, res), |(_, _, y, x)| {
            encode_gamma(decode_gamma(texture(y, x)) * falloff(y, x, 6.0) * 1.5)
        });
        let flat = Array4::from_shape_fn((1, 3, res, res), |(_, _, y, x)| {
            encode_gamma(0.2 * falloff(y, x, 2.0))
        });
        let out = relight_photo(&photo, &flat);
        // The relit photo divided by the renderer's falloff is the texture up to one gain.
        let ratio = |y: usize, x: usize| {
            decode_gamma(out[[0, 0, y, x]]) / (decode_gamma(texture(y, x)) * falloff(y, x, 2.0))
        };
        let r0 = ratio(16, 16);
        for (y, x) in [(0, 0), (31, 31), (0, 31), (8, 20)] {
            assert!(
                (ratio(y, x) / r0 - 1.0).abs() < 0.08,
                "{y},{x}: {}",
                ratio(y, x) / r0
            );
        }
    }
}
