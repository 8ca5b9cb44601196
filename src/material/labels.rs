//! Label maps for spatial control: reading, nearest resizing, erosion and the region indices fed to the style graphs.

use std::collections::BTreeSet;

use super::decode::RawImage;

/// One 8-bit label per pixel, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelMap {
    pub width: u32,
    pub height: u32,
    pub labels: Vec<u8>,
}

impl LabelMap {
    /// Labels from an image: the gray value for gray (and gray-alpha) images, the luminance
    /// `(299 R + 587 G + 114 B) / 1000` for colour images (what PIL's `convert("L")`, used by the
    /// research code, gives). Values are scaled to 8 bits by rounding `v * 255`, so a 16-bit mask
    /// with 65535 gives label 255; alpha is ignored.
    pub fn from_image(img: &RawImage) -> LabelMap {
        let ch = img.channels.max(1) as usize;
        let to8 = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        let labels = img
            .data
            .chunks_exact(ch)
            .map(|px| {
                if ch >= 3 {
                    // Integer luminance on the 8-bit values, like PIL, so pure gray stays exact.
                    let (r, g, b) = (to8(px[0]) as u32, to8(px[1]) as u32, to8(px[2]) as u32);
                    ((r * 299 + g * 587 + b * 114 + 500) / 1000) as u8
                } else {
                    to8(px[0])
                }
            })
            .collect();
        LabelMap { width: img.width, height: img.height, labels }
    }

    /// The labels that occur.
    pub fn distinct_labels(&self) -> BTreeSet<u8> {
        let mut seen = [false; 256];
        for &l in &self.labels {
            seen[l as usize] = true;
        }
        (0..=255u8).filter(|&l| seen[l as usize]).collect()
    }

    /// Nearest-neighbour resize (labels must never blend). Output pixel centres are mapped onto
    /// the input grid: `src = floor((i + 0.5) * in / out)`.
    pub fn resize_nearest(&self, width: u32, height: u32) -> LabelMap {
        if width == self.width && height == self.height {
            return self.clone();
        }
        let (iw, ih) = (self.width as usize, self.height as usize);
        let (ow, oh) = (width as usize, height as usize);
        if iw == 0 || ih == 0 {
            return LabelMap { width, height, labels: vec![0; ow * oh] };
        }
        let map = |i: usize, n_in: usize, n_out: usize| (((2 * i + 1) * n_in) / (2 * n_out)).min(n_in - 1);
        let xs: Vec<usize> = (0..ow).map(|x| map(x, iw, ow)).collect();
        let mut labels = Vec::with_capacity(ow * oh);
        for y in 0..oh {
            let row = &self.labels[map(y, ih, oh) * iw..][..iw];
            labels.extend(xs.iter().map(|&x| row[x]));
        }
        LabelMap { width, height, labels }
    }

    /// The mask of `label` eroded with a `kernel` x `kernel` square: a pixel stays when every
    /// pixel of the window centred on it has the label (an even kernel reaches one pixel further
    /// up/left). Kernels 0 and 1 do not erode.
    ///
    /// Border: clamped (the border pixels repeat), so the image border does not erode a region.
    /// A label covering the whole image keeps the whole image, and a region touching the border
    /// of a photo keeps its border pixels; wrap-around would erode a photo's region because of
    /// unrelated pixels on the opposite side.
    pub fn erode(&self, label: u8, kernel: usize) -> Vec<bool> {
        let mask: Vec<bool> = self.labels.iter().map(|&l| l == label).collect();
        let (w, h) = (self.width as usize, self.height as usize);
        if kernel <= 1 || w == 0 || h == 0 {
            return mask;
        }
        let before = kernel / 2; // reach towards lower indices
        let after = kernel - 1 - before; // reach towards higher indices
        // A square erosion is separable: a row-wise minimum, then a column-wise minimum.
        let mut rows = vec![false; w * h];
        for y in 0..h {
            let src = &mask[y * w..(y + 1) * w];
            let dst = &mut rows[y * w..(y + 1) * w];
            for x in 0..w {
                let lo = x.saturating_sub(before);
                let hi = (x + after).min(w - 1);
                dst[x] = src[lo..=hi].iter().all(|&b| b);
            }
        }
        let mut out = vec![false; w * h];
        for y in 0..h {
            let lo = y.saturating_sub(before);
            let hi = (y + after).min(h - 1);
            for x in 0..w {
                out[y * w + x] = (lo..=hi).all(|yy| rows[yy * w + x]);
            }
        }
        out
    }

    /// Row-major flat indices (into `w * h`) of the pixels of `label` after nearest-resizing to
    /// `w` x `h` and eroding with `kernel`: the rule's region at one feature-map resolution, for
    /// `mat_idx_k` and the target's feature gather. Empty when erosion removes the region (that
    /// layer then contributes no loss for the rule).
    pub fn region_indices(&self, label: u8, w: u32, h: u32, kernel: usize) -> Vec<i64> {
        self.resize_nearest(w, h)
            .erode(label, kernel)
            .into_iter()
            .enumerate()
            .filter_map(|(i, keep)| keep.then_some(i as i64))
            .collect()
    }
}

/// Erosion kernel size for a feature map of `res` pixels: 5 at 512 (the research code), scaled
/// linearly with the resolution and rounded to the nearest odd size (an odd kernel is centred),
/// at least 1. 256 gives 3, 128 gives 1, 1024 gives 11.
pub fn erosion_kernel(res: usize) -> usize {
    let k = 5.0 * res as f64 / 512.0;
    let odd = 2.0 * ((k - 1.0) / 2.0).round() + 1.0;
    odd.max(1.0) as usize
}
