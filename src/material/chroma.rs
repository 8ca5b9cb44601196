//! The albedo's colour apart from its brightness: per-pixel optimisation may change an albedo's
//! luminance at every pixel but its chroma below a box's scale only as much as the photo itself
//! varies in colour at that scale (`limit_chroma_change`), so the fine style scales cannot paint
//! coloured speckle a photo does not have (green and purple pixels where a material has no
//! albedo, fringes along mortar lines), and a photo of many-coloured grass blades keeps them.

/// Luminance weights of the albedo's encoded values (Rec. 709).
const LUMA: [f32; 3] = [0.2126, 0.7152, 0.0722];

/// The chroma of three albedo planes (each `plane` values): each channel minus the luminance.
pub fn chroma(albedo: &[f32], plane: usize) -> Vec<f32> {
    let mut out = albedo[..3 * plane].to_vec();
    for i in 0..plane {
        let y: f32 = (0..3).map(|c| LUMA[c] * albedo[c * plane + i]).sum();
        for c in 0..3 {
            out[c * plane + i] -= y;
        }
    }
    out
}

/// The radius in pixels of the box whose side is `scale` of an `n` px map (0 = per pixel): the
/// same scale at 64 and at 256 px.
pub fn radius_for(scale: f32, n: usize) -> usize {
    ((scale * n as f32 - 1.0) / 2.0).round().max(0.0) as usize
}

/// Mean over a `(2r+1)^2` box around each pixel of an `n` x `n` plane, wrapping around (the
/// maps are tiles), by running sums.
fn box_blur_wrapped(p: &mut [f32], n: usize, r: usize) {
    let k = 2 * r + 1;
    let mut line = vec![0f32; n];
    let blur_line = |src: &[f32], dst: &mut [f32]| {
        let mut sum: f32 = (0..k).map(|j| src[(j + n - r % n) % n]).sum();
        for (i, d) in dst.iter_mut().enumerate() {
            *d = sum / k as f32;
            sum += src[(i + r + 1) % n] - src[(i + n - r % n) % n];
        }
    };
    for row in p.chunks_exact_mut(n) {
        blur_line(row, &mut line);
        row.copy_from_slice(&line);
    }
    let mut col = vec![0f32; n];
    for x in 0..n {
        for y in 0..n {
            col[y] = p[y * n + x];
        }
        blur_line(&col, &mut line);
        for y in 0..n {
            p[y * n + x] = line[y];
        }
    }
}

/// The spread (root mean square over the three planes) of the part of `chroma` finer than
/// `(2 radius + 1)^2` boxes: how much a colour varies from pixel to pixel.
pub fn fine_spread(chroma: &[f32], n: usize, radius: usize) -> f32 {
    let plane = n * n;
    let mut sum = 0.0f64;
    for p in chroma.chunks_exact(plane).take(3) {
        let mut smooth = p.to_vec();
        box_blur_wrapped(&mut smooth, n, radius);
        sum += p
            .iter()
            .zip(&smooth)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum::<f64>();
    }
    (sum / (3 * plane) as f64).sqrt() as f32
}

/// Keeps the change of the albedo's chroma from `from_chroma` (`chroma` of the maps a stage is
/// held to) within what the photo allows: the change averaged over `(2 radius + 1)^2` boxes
/// (wrapping around) stays, its finer part is scaled down to a spread of at most `allowed`
/// (`fine_spread` of the photo). The luminance of every pixel stays as it is. `albedo` is the
/// three albedo planes of an `n` x `n` map in [-1, 1], clamped back into it. `radius` 0 leaves it
/// as it is.
pub fn limit_chroma_change(
    albedo: &mut [f32],
    from_chroma: &[f32],
    n: usize,
    radius: usize,
    allowed: f32,
) {
    if radius == 0 {
        return;
    }
    let plane = n * n;
    let now = chroma(albedo, plane);
    let change: Vec<f32> = now.iter().zip(from_chroma).map(|(a, b)| a - b).collect();
    let mut smooth = change.clone();
    for p in smooth.chunks_exact_mut(plane) {
        box_blur_wrapped(p, n, radius);
    }
    let fine = {
        let sum: f64 = change
            .iter()
            .zip(&smooth)
            .map(|(c, s)| ((c - s) as f64).powi(2))
            .sum();
        (sum / (3 * plane) as f64).sqrt() as f32
    };
    let keep = if fine > allowed { allowed / fine } else { 1.0 };
    for j in 0..3 * plane {
        let d = smooth[j] + keep * (change[j] - smooth[j]);
        // Luminance plus the limited chroma: albedo - chroma is the luminance.
        albedo[j] = (albedo[j] - now[j] + from_chroma[j] + d).clamp(-1.0, 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn luminance_stays_per_pixel_and_the_chroma_change_is_smoothed() {
        let n = 16;
        let plane = n * n;
        let start = vec![0.0f32; 3 * plane];
        // A single green pixel of speckle and a brightness step, on grey.
        let mut albedo = vec![0.0f32; 3 * plane];
        albedo[plane + 5 * n + 5] = 0.4;
        for i in 0..n {
            for c in 0..3 {
                albedo[c * plane + i * n + 12] += 0.3;
            }
        }
        let luma =
            |a: &[f32], i: usize| -> f32 { (0..3).map(|c| LUMA[c] * a[c * plane + i]).sum() };
        let before: Vec<f32> = (0..plane).map(|i| luma(&albedo, i)).collect();
        limit_chroma_change(&mut albedo, &chroma(&start, plane), n, 2, 0.0);
        for (i, b) in before.iter().enumerate() {
            assert!(
                (luma(&albedo, i) - b).abs() < 1e-5,
                "luminance moved at {i}"
            );
        }
        // The speck's green is spread over 5x5 pixels: 1/25 of it left in the middle.
        let g = chroma(&albedo, plane)[plane + 5 * n + 5];
        let speck = 0.4 * (1.0 - LUMA[1]);
        assert!((g - speck / 25.0).abs() < 1e-4, "{g}");
        // The grey step has no chroma, so nothing of it spreads.
        assert!(chroma(&albedo, plane)[12].abs() < 1e-5);
    }

    #[test]
    fn a_photo_with_fine_colour_allows_as_much() {
        let n = 16;
        let plane = n * n;
        let from = vec![0.0f32; 3 * plane];
        // Fine colour everywhere: a checker of red and green around grey.
        let mut albedo = vec![0.0f32; 3 * plane];
        for i in 0..plane {
            let s = if (i / n + i % n) % 2 == 0 { 0.2 } else { -0.2 };
            albedo[i] += s;
            albedo[plane + i] -= s;
        }
        let spread = fine_spread(&chroma(&albedo, plane), n, 2);
        let mut kept = albedo.clone();
        limit_chroma_change(&mut kept, &from, n, 2, spread * 1.01);
        assert!(
            kept.iter().zip(&albedo).all(|(a, b)| (a - b).abs() < 1e-5),
            "within the photo's spread: kept"
        );
        let mut halved = albedo.clone();
        limit_chroma_change(&mut halved, &from, n, 2, spread * 0.5);
        let got = fine_spread(&chroma(&halved, plane), n, 2);
        // About half: a 5x5 box mean of a checker is a faint checker too, which stays.
        assert!(
            (got - spread * 0.5).abs() < spread * 0.06,
            "{got} against {}",
            spread * 0.5
        );
    }

    #[test]
    fn the_blur_wraps_around() {
        let n = 8;
        let mut p = vec![0.0f32; n * n];
        p[0] = 9.0;
        box_blur_wrapped(&mut p, n, 1);
        for (y, x) in [(0, 0), (7, 7), (1, 7), (7, 1), (0, 1)] {
            assert!(
                (p[y * n + x] - 1.0).abs() < 1e-6,
                "({y}, {x}) = {}",
                p[y * n + x]
            );
        }
        assert_eq!(p[2 * n + 2], 0.0);
    }
}
