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
        LabelMap {
            width: img.width,
            height: img.height,
            labels,
        }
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
            return LabelMap {
                width,
                height,
                labels: vec![0; ow * oh],
            };
        }
        let map = |i: usize, n_in: usize, n_out: usize| {
            (((2 * i + 1) * n_in) / (2 * n_out)).min(n_in - 1)
        };
        let xs: Vec<usize> = (0..ow).map(|x| map(x, iw, ow)).collect();
        let mut labels = Vec::with_capacity(ow * oh);
        for y in 0..oh {
            let row = &self.labels[map(y, ih, oh) * iw..][..iw];
            labels.extend(xs.iter().map(|&x| row[x]));
        }
        LabelMap {
            width,
            height,
            labels,
        }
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
            for (x, d) in dst.iter_mut().enumerate() {
                let lo = x.saturating_sub(before);
                let hi = (x + after).min(w - 1);
                *d = src[lo..=hi].iter().all(|&b| b);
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

#[cfg(test)]
mod tests {
    use super::*;

    fn map(w: u32, h: u32, f: impl Fn(u32, u32) -> u8) -> LabelMap {
        let labels = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| f(x, y))
            .collect();
        LabelMap {
            width: w,
            height: h,
            labels,
        }
    }

    fn img(channels: u8, data: Vec<f32>, bit_depth: u8) -> RawImage {
        let n = data.len() as u32 / channels as u32;
        RawImage {
            width: n,
            height: 1,
            channels,
            data,
            linear: false,
            bit_depth,
        }
    }

    #[test]
    fn labels_from_images() {
        let g8 = img(1, vec![0.0, 1.0, 128.0 / 255.0], 8);
        assert_eq!(LabelMap::from_image(&g8).labels, vec![0, 255, 128]);
        let g16 = img(
            1,
            vec![65535.0 / 65535.0, 32768.0 / 65535.0, 100.0 / 65535.0],
            16,
        );
        assert_eq!(LabelMap::from_image(&g16).labels, vec![255, 128, 0]);
        let ga = img(2, vec![0.5, 0.0, 1.0, 1.0], 8);
        assert_eq!(
            LabelMap::from_image(&ga).labels,
            vec![128, 255],
            "alpha ignored"
        );
        let rgb = img(
            3,
            vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.2, 0.2, 0.2],
            8,
        );
        assert_eq!(
            LabelMap::from_image(&rgb).labels,
            vec![76, 150, 29, 51],
            "PIL luminance; gray exact"
        );
        let rgba = img(4, vec![1.0, 1.0, 1.0, 0.0], 8);
        assert_eq!(LabelMap::from_image(&rgba).labels, vec![255]);
    }

    #[test]
    fn distinct() {
        let m = map(4, 4, |x, _| if x < 2 { 0 } else { 255 });
        assert_eq!(
            m.distinct_labels().into_iter().collect::<Vec<_>>(),
            vec![0, 255]
        );
    }

    #[test]
    fn nearest_resize() {
        let m = map(2, 2, |x, y| (y * 2 + x) as u8);
        let up = m.resize_nearest(4, 4);
        assert_eq!(
            up.labels,
            vec![0, 0, 1, 1, 0, 0, 1, 1, 2, 2, 3, 3, 2, 2, 3, 3]
        );
        let m = map(4, 4, |x, y| (y * 4 + x) as u8);
        let down = m.resize_nearest(2, 2);
        assert_eq!(down.labels, vec![5, 7, 13, 15], "pixel centres");
        let odd = m.resize_nearest(3, 1);
        assert_eq!((odd.width, odd.height, odd.labels.len()), (3, 1, 3));
        assert_eq!(m.resize_nearest(4, 4), m);
        // Labels never blend: only existing values appear.
        let big = map(17, 9, |x, y| if (x + y) % 3 == 0 { 7 } else { 200 }).resize_nearest(31, 5);
        assert!(big
            .distinct_labels()
            .is_subset(&[7u8, 200].into_iter().collect()));
    }

    fn count(mask: &[bool]) -> usize {
        mask.iter().filter(|&&b| b).count()
    }

    #[test]
    fn erosion() {
        // A 10x10 square in the middle of 20x20.
        let m = map(20, 20, |x, y| {
            if (5..15).contains(&x) && (5..15).contains(&y) {
                1
            } else {
                0
            }
        });
        assert_eq!(count(&m.erode(1, 1)), 100);
        assert_eq!(count(&m.erode(1, 0)), 100);
        assert_eq!(count(&m.erode(1, 3)), 64);
        assert_eq!(count(&m.erode(1, 5)), 36);
        assert_eq!(count(&m.erode(1, 11)), 0);
        let e = m.erode(1, 3);
        assert!(e[6 * 20 + 6] && !e[5 * 20 + 5]);
        // Even kernels reach one pixel further up/left: 4 → 7x7 remains.
        assert_eq!(count(&m.erode(1, 4)), 49);
        // Clamped border: a label covering everything survives any kernel, a half-image region
        // only erodes from its inner boundary.
        let all = map(8, 8, |_, _| 3);
        assert_eq!(count(&all.erode(3, 7)), 64);
        let left = map(10, 6, |x, _| if x < 5 { 1 } else { 2 });
        let e = left.erode(1, 3);
        assert_eq!(count(&e), 4 * 6);
        assert!(e[0] && e[3] && !e[4]);
        assert_eq!(count(&left.erode(9, 3)), 0, "absent label");
    }

    #[test]
    fn region_indices_are_row_major_after_resize_and_erosion() {
        let m = map(8, 8, |x, y| if x >= 4 && y >= 4 { 9 } else { 0 });
        let idx = m.region_indices(9, 4, 4, 1);
        assert_eq!(idx, vec![10, 11, 14, 15]);
        let idx = m.region_indices(9, 8, 8, 3);
        // Clamped border: the bottom-right 4x4 keeps the 3x3 away from its inner edges.
        assert_eq!(idx, vec![45, 46, 47, 53, 54, 55, 61, 62, 63]);
        assert_eq!(m.region_indices(9, 2, 2, 1), vec![3]);
        assert!(
            m.region_indices(9, 2, 2, 3).is_empty(),
            "one pixel does not survive a 3x3 erosion"
        );
        assert!(m.region_indices(9, 8, 8, 9).is_empty());
        let all = m.region_indices(0, 8, 8, 1).len() + m.region_indices(9, 8, 8, 1).len();
        assert_eq!(all, 64);
    }

    #[test]
    fn kernel_scales_with_resolution() {
        assert_eq!(erosion_kernel(512), 5);
        assert_eq!(erosion_kernel(256), 3);
        assert_eq!(erosion_kernel(128), 1);
        assert_eq!(erosion_kernel(64), 1);
        assert_eq!(erosion_kernel(1024), 11);
        assert_eq!(erosion_kernel(2048), 21);
        assert_eq!(erosion_kernel(0), 1);
        for r in 1..5000 {
            assert!(erosion_kernel(r) % 2 == 1);
        }
    }
}
