//! The albedo's colour apart from its brightness: per-pixel optimisation may change an albedo's
//! luminance at every pixel but its chroma only as smoothly as `limit_chroma_change` allows, so
//! the fine style scales cannot paint coloured speckle (green and purple pixels where a material
//! has no albedo, fringes along mortar lines).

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

/// Keeps the change of the albedo's chroma from `from_chroma` (`chroma` of the maps a stage is
/// held to) smooth: the change is averaged over `(2 radius + 1)^2` boxes, wrapping around; the
/// luminance of every pixel stays as it is. `albedo` is the three albedo planes of an `n` x `n`
/// map in [-1, 1], clamped back into it. `radius` 0 leaves it as it is.
pub fn limit_chroma_change(albedo: &mut [f32], from_chroma: &[f32], n: usize, radius: usize) {
    if radius == 0 {
        return;
    }
    let plane = n * n;
    let now = chroma(albedo, plane);
    for c in 0..3 {
        let mut change: Vec<f32> = (0..plane)
            .map(|i| now[c * plane + i] - from_chroma[c * plane + i])
            .collect();
        box_blur_wrapped(&mut change, n, radius);
        for (i, d) in change.iter().enumerate() {
            let j = c * plane + i;
            // Luminance plus the smoothed chroma: albedo - chroma is the luminance.
            albedo[j] = (albedo[j] - now[j] + from_chroma[j] + d).clamp(-1.0, 1.0);
        }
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
        limit_chroma_change(&mut albedo, &chroma(&start, plane), n, 2);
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
