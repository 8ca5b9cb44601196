//! From the working resolution to the output resolution: the optimised maps enlarged, with the
//! input's own detail above the working resolution's band put back.
//!
//! The optimisation never sees the band above its working resolution: the result's band there is
//! the input's. Each map is `up(result) + s * (input - up(down(input)))`, the albedo's detail as
//! luminance only (the same for red, green and blue), so it brings no colour of the input's with
//! it. `s` is 1 unless the photo shows that band and shows it weaker than the input's rendering
//! does (`detail_strength`): the photo's look then sets how strong the grain is. Every
//! resampling is Lanczos3 around the torus: a result that tiles still tiles. The measured
//! alternatives (a local gain between input and result, a guided filter, the albedo's detail as
//! a ratio) kept less of the input's grain or came less close to the photo (docs/method.md).

use ndarray::Array4;

use rustfft::num_complex::Complex32;
use rustfft::FftPlanner;

use super::appearance::fft2;
use super::convert::{resize_plane, Edge};

/// Luminance weights of the sRGB-encoded albedo (Rec. 709).
const LUMA: [f32; 3] = [0.2126, 0.7152, 0.0722];

/// `result` `[1, 9, w, w]` at the working resolution carried to the side of `input`
/// `[1, 9, N, N]` (the input maps at the output resolution, prepared as the optimisation's input
/// was), the input's detail scaled by `strength`; values stay in [-1, 1] and normals inside the
/// unit disk. `N < w` is a plain Lanczos reduction of the result.
pub fn carry_to_input(result: &Array4<f32>, input: &Array4<f32>, strength: f32) -> Array4<f32> {
    let (_, c, w, _) = result.dim();
    let n = input.dim().2;
    assert_eq!(c, 9, "a maps tensor has 9 channels");
    assert_eq!(input.dim().1, 9, "a maps tensor has 9 channels");
    if n <= w {
        return super::convert::resize_maps(result, n);
    }
    let result = result.as_standard_layout();
    let input = input.as_standard_layout();
    let (r, f) = (
        result.as_slice().expect("standard layout"),
        input.as_slice().expect("standard layout"),
    );
    let (wp, np) = (w * w, n * n);
    let up = |p: &[f32]| resize_plane(p, w, w, n, n, Edge::Wrap);
    // The part of each input plane that the working resolution holds, at full size.
    let low = |p: &[f32]| up(&resize_plane(p, n, n, w, w, Edge::Wrap));

    // Planes are independent: one thread per plane, at most as many at once as there are cores.
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .clamp(1, 9);
    let mut planes: Vec<Vec<f32>> = vec![Vec::new(); 9];
    let mut lows: Vec<Vec<f32>> = vec![Vec::new(); 3];
    let jobs: Vec<usize> = (0..9).collect();
    for batch in jobs.chunks(threads) {
        std::thread::scope(|s| {
            let handles: Vec<_> = batch
                .iter()
                .map(|&ch| {
                    let (rp, fp) = (&r[ch * wp..(ch + 1) * wp], &f[ch * np..(ch + 1) * np]);
                    s.spawn(move || {
                        let l = low(fp);
                        let mut out = up(rp);
                        if ch >= 3 {
                            for ((o, &fi), &li) in out.iter_mut().zip(fp).zip(&l) {
                                *o += strength * (fi - li);
                            }
                            (ch, out, None)
                        } else {
                            (ch, out, Some(l))
                        }
                    })
                })
                .collect();
            for h in handles {
                let (ch, out, l) = h.join().expect("a resampling thread panicked");
                planes[ch] = out;
                if let Some(l) = l {
                    lows[ch] = l;
                }
            }
        });
    }

    // Albedo: the luminance of the input's detail, added to each channel alike.
    for i in 0..np {
        let d: f32 = (0..3).map(|c| LUMA[c] * (f[c * np + i] - lows[c][i])).sum();
        for p in planes.iter_mut().take(3) {
            p[i] += strength * d;
        }
    }

    let mut data = Vec::with_capacity(9 * np);
    for p in &planes {
        data.extend(p.iter().map(|v| v.clamp(-1.0, 1.0)));
    }
    let mut out = Array4::from_shape_vec((1, 9, n, n), data).expect("shape matches the data");
    super::convert::renormalize_normals(&mut out);
    out
}

/// The band above a working resolution `w` of a row-major `n` x `n` plane, as its spectrum:
/// the frequencies a `w` x `w` grid cannot hold (more than `w / 2` cycles across the map along
/// either axis), every other one zeroed. The measure of what detail there is above the working
/// resolution, kept apart from the resampling `carry_to_input` uses so the method does not grade
/// itself; `mattransfer.evaluation.quality.detail_band` is the same band.
fn band_spectrum(plane: &[f32], n: usize, w: usize) -> Vec<Complex32> {
    let mut planner = FftPlanner::<f32>::new();
    let fft = planner.plan_fft_forward(n);
    let mut v: Vec<Complex32> = plane.iter().map(|&x| Complex32::new(x, 0.0)).collect();
    fft2(&mut v, n, n, &*fft, &*fft);
    let freq = |k: usize| if k <= n / 2 { k } else { n - k };
    for (i, z) in v.iter_mut().enumerate() {
        if freq(i / n) <= w / 2 && freq(i % n) <= w / 2 {
            *z = Complex32::new(0.0, 0.0);
        }
    }
    v
}

/// Energy of a band spectrum and its cross term with another (Parseval: the band itself is never
/// built).
fn band_dot(a: &[Complex32], b: &[Complex32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x.re as f64) * (y.re as f64) + (x.im as f64) * (y.im as f64))
        .sum()
}

/// Standard deviation of the band above `w` (`band_spectrum`) over every plane of `img`.
pub fn band_spread(img: &Array4<f32>, w: usize) -> f32 {
    let (_, _, n, _) = img.dim();
    let src = img.as_standard_layout();
    let planes: Vec<&[f32]> = src
        .as_slice()
        .expect("standard layout")
        .chunks_exact(n * n)
        .collect();
    let energy: f64 = planes
        .iter()
        .map(|p| {
            let z = band_spectrum(p, n, w);
            band_dot(&z, &z)
        })
        .sum();
    // Parseval: sum of squares = energy / (n * n); the band has zero mean.
    let values = (planes.len() * n * n).max(1) as f64;
    (energy / (n * n) as f64 / values).sqrt() as f32
}

/// How strongly the input's detail above the working resolution `w` is put back: the photo's
/// spread in that band over the spread of the input's rendering, both at the side `photo.dim().2`
/// (at most 1: the photo never adds grain the input does not have). 1 when the photo is no
/// larger than the working resolution, so shows nothing of the band.
pub fn detail_strength(photo: &Array4<f32>, input_rendering: &Array4<f32>, w: usize) -> f32 {
    if photo.dim().2 <= w {
        return 1.0;
    }
    let (p, i) = (band_spread(photo, w), band_spread(input_rendering, w));
    if i <= 1e-6 {
        return 1.0;
    }
    (p / i).clamp(0.0, 1.0)
}

/// How much of the input's detail above the working resolution `w` the output keeps: the mean
/// over albedo luminance, normal x and y and roughness of the correlation between the two maps'
/// bands above `w` (channels without detail in the input are left out; `None` when none has
/// any). 1 = all of it, in place; 0 = none (an enlargement of the working result).
pub fn detail_kept(input: &Array4<f32>, output: &Array4<f32>, w: usize) -> Option<f32> {
    let n = input.dim().2;
    let planes = |t: &Array4<f32>| -> [Vec<f32>; 4] {
        let t = t.as_standard_layout();
        let s = t.as_slice().expect("standard layout");
        let p = |c: usize| &s[c * n * n..(c + 1) * n * n];
        let lum = (0..n * n)
            .map(|i| (0..3).map(|c| LUMA[c] * p(c)[i] * 0.5).sum())
            .collect();
        [lum, p(3).to_vec(), p(4).to_vec(), p(5).to_vec()]
    };
    let (a, b) = (planes(input), planes(output));
    let kept: Vec<f32> = a
        .iter()
        .zip(&b)
        .filter_map(|(pa, pb)| {
            let (za, zb) = (band_spectrum(pa, n, w), band_spectrum(pb, n, w));
            let (ea, eb) = (band_dot(&za, &za), band_dot(&zb, &zb));
            // A channel whose band is below 1e-4 in spread has no detail to keep.
            let values = (n * n) as f64;
            if ea / values / values < 1e-8 {
                return None;
            }
            Some(if eb <= 0.0 {
                0.0
            } else {
                (band_dot(&za, &zb) / (ea * eb).sqrt()) as f32
            })
        })
        .collect();
    (!kept.is_empty()).then(|| kept.iter().sum::<f32>() / kept.len() as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::material::{seam_excess, seam_z};

    /// A periodic field of `n` px: a few low waves (the layout) plus, with `grain`, waves
    /// above the band of `n / 4` px (detail a working resolution of n / 4 cannot see).
    fn field(n: usize, phase: f32, grain: f32) -> Vec<f32> {
        let tau = std::f32::consts::TAU;
        (0..n * n)
            .map(|i| {
                let (y, x) = ((i / n) as f32 / n as f32, (i % n) as f32 / n as f32);
                let layout = 0.3 * (tau * (2.0 * x + phase)).sin() * (tau * 3.0 * y).cos();
                let fine = (n / 4) as f32 * 0.5 + 3.0;
                let g = (tau * fine * x + phase).sin() * (tau * (fine + 2.0) * y).cos()
                    + (tau * (fine + 5.0) * (x + y)).sin();
                layout + grain * 0.1 * g
            })
            .collect()
    }

    fn maps(n: usize, grain: f32) -> Array4<f32> {
        let mut data = Vec::with_capacity(9 * n * n);
        for c in 0..9 {
            let scale = if c == 3 || c == 4 { 0.5 } else { 1.0 };
            data.extend(field(n, c as f32 * 0.37, grain).iter().map(|v| v * scale));
        }
        Array4::from_shape_vec((1, 9, n, n), data).unwrap()
    }

    #[test]
    fn the_result_comes_back_at_the_inputs_size_in_range_and_tileable() {
        let (w, n) = (32, 128);
        let input = maps(n, 1.0);
        // The result: the input at the working resolution, its layout shifted in value.
        let result =
            crate::material::resize_maps(&input, w).mapv(|v| (v * 0.8 + 0.1).clamp(-1.0, 1.0));
        let out = carry_to_input(&result, &input, 1.0);
        assert_eq!(out.dim(), (1, 9, n, n));
        assert!(out.iter().all(|v| (-1.0..=1.0).contains(v)));
        for y in 0..n {
            for x in 0..n {
                let (nx, ny) = (out[[0, 3, y, x]], out[[0, 4, y, x]]);
                assert!(nx * nx + ny * ny <= 1.0 + 1e-5);
            }
        }
        assert!(seam_z(&out) < 3.0, "seam z {}", seam_z(&out));
        assert!(
            seam_excess(&out) <= 1.0,
            "seam excess {}",
            seam_excess(&out)
        );
    }

    #[test]
    fn the_inputs_detail_above_the_working_band_is_kept() {
        let (w, n) = (32, 128);
        let input = maps(n, 1.0);
        let result = crate::material::resize_maps(&input, w);
        let kept = detail_kept(&input, &carry_to_input(&result, &input, 1.0), w).unwrap();
        assert!(kept > 0.95, "detail kept {kept}");
        let plain = detail_kept(&input, &carry_to_input(&result, &input, 0.0), w).unwrap();
        assert!(plain < 0.5, "an enlargement alone keeps {plain}");
        // Without grain in the input there is no detail to keep or to measure.
        assert_eq!(
            detail_kept(&maps(n, 0.0), &maps(n, 0.0), w).map(|_| ()),
            None
        );
    }

    #[test]
    fn the_albedos_detail_brings_no_colour() {
        let (w, n) = (32, 128);
        let input = maps(n, 1.0);
        let grey = Array4::<f32>::zeros((1, 9, w, w));
        let out = carry_to_input(&grey, &input, 1.0);
        for y in (0..n).step_by(7) {
            for x in (0..n).step_by(5) {
                let (r, g, b) = (out[[0, 0, y, x]], out[[0, 1, y, x]], out[[0, 2, y, x]]);
                assert!((r - g).abs() < 1e-5 && (g - b).abs() < 1e-5, "{r} {g} {b}");
            }
        }
    }

    #[test]
    fn a_smaller_output_is_a_reduction() {
        let result = maps(64, 1.0);
        let out = carry_to_input(&result, &maps(32, 1.0), 1.0);
        assert_eq!(out.dim(), (1, 9, 32, 32));
    }

    #[test]
    fn the_photo_sets_the_strength_where_it_shows_the_band() {
        let tau = std::f32::consts::TAU;
        let image = |n: usize, grain: f32| {
            Array4::from_shape_fn((1, 3, n, n), |(_, _, y, x)| {
                0.5 + 0.2 * (tau * x as f32 / n as f32).sin()
                    + grain * (tau * (n as f32 * 0.4) * y as f32 / n as f32).sin()
            })
        };
        let rendering = image(128, 0.1);
        let s = detail_strength(&image(128, 0.05), &rendering, 32);
        assert!((s - 0.5).abs() < 0.02, "strength {s}");
        assert_eq!(detail_strength(&image(128, 0.3), &rendering, 32), 1.0);
        assert_eq!(detail_strength(&image(32, 0.0), &image(32, 0.1), 32), 1.0);
    }
}
