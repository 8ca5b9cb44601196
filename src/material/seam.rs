//! Seam metrics: how visible the wrap-around boundary of a map is, judged against the map's own
//! pixel boundaries (`seam_ratio`, `seam_z`, `seam_excess`).

use ndarray::Array4;
use rustfft::num_complex::Complex64;
use rustfft::FftPlanner;

/// In a step profile that repeats (a grid of tiles, courses of bricks) the wrap is judged against
/// the boundaries at its place in each repeat. A profile repeats m times when the autocorrelation
/// of its local maxima at the lag n / m is at least this; a map that tiles repeats a whole number
/// of times, so only lags n / m are tried.
const PERIODIC_AUTOCORRELATION: f64 = 0.7;
const MIN_PERIOD_PX: usize = 8;
/// Four peers at least, for a spread worth dividing by.
const MIN_REPEATS: usize = 5;

/// How visible the wrap-around seam of an image is: the mean absolute difference across the seam
/// (last column vs first column, last row vs first row) divided by the mean absolute difference
/// between neighbouring interior columns and rows, over all channels.
///
/// About 1 for a tileable image (crossing the seam is like crossing any other pixel boundary),
/// clearly above 1 when there is a seam. Images smaller than 2x2 give 1.
pub fn seam_ratio(img: &Array4<f32>) -> f32 {
    let (n, c, h, w) = img.dim();
    if h < 2 || w < 2 {
        return 1.0;
    }
    let (mut seam, mut seam_n, mut inner, mut inner_n) = (0.0f64, 0u64, 0.0f64, 0u64);
    for b in 0..n {
        for ch in 0..c {
            let p = img.slice(ndarray::s![b, ch, .., ..]);
            for y in 0..h {
                for x in 0..w - 1 {
                    inner += (p[[y, x + 1]] - p[[y, x]]).abs() as f64;
                }
                seam += (p[[y, 0]] - p[[y, w - 1]]).abs() as f64;
                inner_n += (w - 1) as u64;
                seam_n += 1;
            }
            for x in 0..w {
                for y in 0..h - 1 {
                    inner += (p[[y + 1, x]] - p[[y, x]]).abs() as f64;
                }
                seam += (p[[0, x]] - p[[h - 1, x]]).abs() as f64;
                inner_n += (h - 1) as u64;
                seam_n += 1;
            }
        }
    }
    // The epsilon makes a constant image (no differences anywhere) count as seamless.
    const EPS: f64 = 1e-6;
    ((seam / seam_n.max(1) as f64 + EPS) / (inner / inner_n.max(1) as f64 + EPS)) as f32
}

/// How unusual the wrap-around seam is among the image's pixel boundaries: for each axis, the
/// mean absolute difference across every boundary between neighbouring columns (rows), and the
/// z-score of the wrap-around one among the interior ones; the larger of the two axes.
///
/// Where the profile of those differences repeats m times across the image (`repeats`: a grid of
/// tiles, courses of bricks), the wrap is scored against the boundaries at its place in each repeat
/// instead, each boundary taken as the largest of itself and its two neighbours (a line can fall
/// between pixels). A grout line on the border is then one grout line among the others, and a
/// wrap that cuts a tile short, or jumps, still stands out. A tileable image gives |z| below about
/// 3, a seam gives much more.
pub fn seam_z(img: &Array4<f32>) -> f32 {
    let Some((cols, rows)) = boundary_steps(img) else {
        return 0.0;
    };
    axis_seam_z(&cols).max(axis_seam_z(&rows)) as f32
}

/// `seam_z` along one axis; `steps[n - 1]` is the wrap.
fn axis_seam_z(steps: &[f64]) -> f64 {
    let n = steps.len();
    let local = local_max(steps);
    let (peers, seam): (Vec<f64>, f64) = match repeats(&local) {
        None => (steps[..n - 1].to_vec(), steps[n - 1]),
        Some(m) => {
            let at = |j: usize| {
                let p = n as f64 - 0.5 - j as f64 * n as f64 / m as f64;
                local[(p.floor() as i64).rem_euclid(n as i64) as usize]
            };
            ((1..m).map(at).collect(), local[n - 1])
        }
    };
    let mean = peers.iter().sum::<f64>() / peers.len() as f64;
    let var = peers.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (peers.len() - 1) as f64;
    // The epsilon makes a constant image count as seamless.
    (seam - mean) / (var.sqrt() + 1e-9 * (1.0 + mean))
}

/// Each step the largest of itself and its two neighbours, circularly.
fn local_max(steps: &[f64]) -> Vec<f64> {
    let n = steps.len();
    (0..n)
        .map(|i| steps[(i + n - 1) % n].max(steps[i]).max(steps[(i + 1) % n]))
        .collect()
}

/// How many times a step profile repeats across the image, from its `local_max` profile: the m
/// whose lag n / m has the highest autocorrelation, then the largest multiple of it that scores
/// nearly as high (a period's multiples score alike). The autocorrelation comes from the power
/// spectrum, so the lag may fall between pixels (ten tiles across 256 px are 25.6 px apart).
/// `None` when no lag reaches `PERIODIC_AUTOCORRELATION`.
fn repeats(local: &[f64]) -> Option<usize> {
    let n = local.len();
    if n / MIN_PERIOD_PX < MIN_REPEATS {
        return None;
    }
    let mean = local.iter().sum::<f64>() / n as f64;
    let mut spectrum: Vec<Complex64> = local
        .iter()
        .map(|v| Complex64::new(v - mean, 0.0))
        .collect();
    FftPlanner::<f64>::new()
        .plan_fft_forward(n)
        .process(&mut spectrum);
    // One-sided power spectrum: every bin but DC and Nyquist stands for two.
    let power: Vec<f64> = (0..=n / 2)
        .map(|k| {
            let twice = k != 0 && 2 * k != n;
            spectrum[k].norm_sqr() * if twice { 2.0 } else { 1.0 }
        })
        .collect();
    let total: f64 = power[1..].iter().sum();
    if total <= 0.0 {
        return None;
    }
    let autocorrelation = |m: usize| {
        power
            .iter()
            .enumerate()
            .skip(1)
            .map(|(k, p)| p * (std::f64::consts::TAU * k as f64 / m as f64).cos())
            .sum::<f64>()
            / total
    };
    let scores: Vec<(usize, f64)> = (MIN_REPEATS..=n / MIN_PERIOD_PX)
        .map(|m| (m, autocorrelation(m)))
        .collect();
    let &(best, top) = scores.iter().max_by(|a, b| a.1.total_cmp(&b.1))?;
    if top < PERIODIC_AUTOCORRELATION {
        return None;
    }
    scores
        .iter()
        .filter(|&&(m, s)| m % best == 0 && s >= 0.9 * top)
        .map(|&(m, _)| m)
        .max()
}

/// The wrap-around step over the largest step between neighbouring interior columns (rows), the
/// larger of the two axes. Above 1 the seam is a jump like none inside the map; at most 1 it is no
/// stronger than the map's own lines (a grout line that happens to lie on the border).
pub fn seam_excess(img: &Array4<f32>) -> f32 {
    let Some((cols, rows)) = boundary_steps(img) else {
        return 0.0;
    };
    let excess = |d: &[f64]| {
        let (inner, seam) = d.split_at(d.len() - 1);
        let largest = inner.iter().copied().fold(0.0, f64::max);
        (seam[0] + 1e-9) / (largest + 1e-9)
    };
    excess(&cols).max(excess(&rows)) as f32
}

/// Summed absolute steps across each column boundary x | x+1 and row boundary, the last of each
/// the wrap-around one; `None` below 3x3.
fn boundary_steps(img: &Array4<f32>) -> Option<(Vec<f64>, Vec<f64>)> {
    let (n, c, h, w) = img.dim();
    if h < 3 || w < 3 {
        return None;
    }
    let mut cols = vec![0f64; w];
    let mut rows = vec![0f64; h];
    for b in 0..n {
        for ch in 0..c {
            let p = img.slice(ndarray::s![b, ch, .., ..]);
            for y in 0..h {
                for x in 0..w {
                    cols[x] += (p[[y, (x + 1) % w]] - p[[y, x]]).abs() as f64;
                    rows[y] += (p[[(y + 1) % h, x]] - p[[y, x]]).abs() as f64;
                }
            }
        }
    }
    Some((cols, rows))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::material::decode::{decode, DecodeLimits};
    use crate::material::encode::tile2x2;

    #[test]
    fn seam_excess_tells_a_jump_from_a_line_on_the_border() {
        let n = 64;
        // A ramp jumps back at the wrap: a step like none inside.
        let ramp = Array4::from_shape_fn((1, 1, n, n), |(_, _, _, x)| x as f32 / n as f32);
        assert!(seam_excess(&ramp) > 10.0, "{}", seam_excess(&ramp));
        // Lines every 32 px, one of them on the border: the wrap is one line among others. Two
        // repeats are too few to judge the wrap against, so seam z flags it; the excess does not.
        let grid = Array4::from_shape_fn((1, 1, n, n), |(_, _, y, x)| {
            if x % 32 == 0 || y % 32 == 0 {
                1.0
            } else {
                0.2
            }
        });
        assert!(seam_z(&grid) >= 3.0, "z flags it: {}", seam_z(&grid));
        assert!(seam_excess(&grid) <= 1.0, "{}", seam_excess(&grid));
    }
    #[test]
    fn seam_ratio_tells_tileable_from_not() {
        let n = 64;
        let tex = crate::material::convert::tests::tileable_texture(n, n);
        let tileable = Array4::from_shape_vec((1, 1, n, n), tex).unwrap();
        let r = seam_ratio(&tileable);
        assert!((0.8..1.25).contains(&r), "tileable: {r}");
        // The 2x2 tiling of a tileable image is as seamless, and its inner seams are invisible.
        let rt = seam_ratio(&tile2x2(&tileable));
        assert!((0.8..1.25).contains(&rt), "tiled: {rt}");
        // A ramp jumps at the seam.
        let ramp =
            Array4::from_shape_fn((1, 3, n, n), |(_, _, y, x)| (x + y) as f32 / (2 * n) as f32);
        assert!(seam_ratio(&ramp) > 10.0);
        // A constant image has no seam.
        assert!((seam_ratio(&Array4::from_elem((1, 3, 8, 8), 0.4)) - 1.0).abs() < 1e-6);
        assert_eq!(seam_ratio(&Array4::from_elem((1, 1, 1, 8), 0.4)), 1.0);
    }

    #[test]
    fn seam_z_ignores_structure_on_the_border_but_sees_a_seam() {
        let n = 64;
        let tex = crate::material::convert::tests::tileable_texture(n, n);
        let tileable = Array4::from_shape_vec((1, 1, n, n), tex).unwrap();
        assert!(
            seam_z(&tileable).abs() < 3.0,
            "tileable: {}",
            seam_z(&tileable)
        );
        // Periodic stripes with an edge exactly on the border: a high ratio, an ordinary z.
        let stripes = Array4::from_shape_fn((1, 1, n, n), |(_, _, y, x)| {
            ((x / 4) % 2) as f32 + 0.01 * ((y * 7 + x * 3) % 5) as f32
        });
        assert!(seam_ratio(&stripes) > 3.0);
        assert!(seam_z(&stripes) < 3.0, "stripes: {}", seam_z(&stripes));
        // A ramp jumps at the seam.
        let ramp =
            Array4::from_shape_fn((1, 3, n, n), |(_, _, y, x)| (x + y) as f32 / (2 * n) as f32);
        assert!(seam_z(&ramp) > 10.0);
        assert_eq!(seam_z(&Array4::from_elem((1, 3, 8, 8), 0.4)), 0.0);
    }

    #[test]
    fn seam_ratio_of_real_photos() {
        // Crops of real photos (CC0, scikit-image) are not tileable.
        for (name, bytes) in [
            (
                "gravel",
                &include_bytes!("../../tests/fixtures/material/gravel_128.png")[..],
            ),
            (
                "brick",
                &include_bytes!("../../tests/fixtures/material/brick_128.png")[..],
            ),
        ] {
            let img = decode(bytes, name, &DecodeLimits::default()).unwrap();
            let t = crate::material::convert::image_tensor(&img, 128);
            let r = seam_ratio(&t);
            assert!(r > 1.3, "{name}: {r}");
            assert!(seam_z(&t) > 3.0, "{name}: z {}", seam_z(&t));
            // Mirrored 2x2, the image becomes tileable: the seam joins identical pixels.
            let m = Array4::from_shape_fn((1, 3, 256, 256), |(_, c, y, x)| {
                let (yy, xx) = (
                    if y < 128 { y } else { 255 - y },
                    if x < 128 { x } else { 255 - x },
                );
                t[[0, c, yy, xx]]
            });
            assert!(seam_ratio(&m) < 1.0, "{name} mirrored: {}", seam_ratio(&m));
        }
    }

    #[test]
    fn seam_z_judges_a_grid_against_its_own_lines() {
        // Ten tiles across 256 px (25.6 px apart), a grout edge on the border, as in a tile scan.
        let (n, period) = (256usize, 25.6f64);
        let mut noise = 0x2545_f491u32;
        let mut next = move || {
            noise ^= noise << 13;
            noise ^= noise >> 17;
            noise ^= noise << 5;
            noise as f32 / u32::MAX as f32 - 0.5
        };
        let grout = |v: usize| (v as f64) % period < 3.0;
        let grid = Array4::from_shape_fn((1, 1, n, n), |(_, _, y, x)| {
            (if grout(y) || grout(x) { 0.2 } else { 0.8 }) + 0.1 * next()
        });
        let (cols, _) = boundary_steps(&grid).unwrap();
        assert_eq!(repeats(&local_max(&cols)), Some(10));
        // Among all boundaries a grout edge is an outlier, also on the border ...
        let all = {
            let inner = &cols[..n - 1];
            let mean = inner.iter().sum::<f64>() / (n - 1) as f64;
            let sd =
                (inner.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 2) as f64).sqrt();
            (cols[n - 1] - mean) / sd
        };
        assert!(all > 3.0, "{all}");
        // ... among the grid's own lines it is an ordinary one.
        assert!(seam_z(&grid).abs() < 3.0, "{}", seam_z(&grid));
        // Cut through a tile (8.5 tiles across): the wrap meets tile with grout.
        let cut = grid.slice(ndarray::s![.., .., ..218, ..218]).to_owned();
        assert!(seam_z(&cut) > 3.0, "cut: {}", seam_z(&cut));
        // Under a brightness ramp the wrap's grout edge also jumps by the ramp's height.
        let ramped = Array4::from_shape_fn((1, 1, n, n), |(b, c, y, x)| {
            grid[[b, c, y, x]] + 0.3 * x as f32 / n as f32
        });
        assert!(seam_z(&ramped) > 3.0, "ramped: {}", seam_z(&ramped));
    }
}
