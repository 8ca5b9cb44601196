//! The style side of a transfer: target features per slot, rule regions, and each step's
//! directions, sample indices and sorted target projections (all outside the gradient graph).

use ndarray::linalg::general_mat_mul;
use ndarray::{ArrayView2, ArrayViewMut2, Axis};

use rand::Rng;

use super::sampling;
use crate::job::spec::LossKind;
use crate::runtime::{Bundle, Input, Outputs, SlotInfo};

/// One target's features at one slot, `[C, h*w]` row-major.
pub struct SlotFeatures {
    pub channels: usize,
    pub positions: usize,
    pub data: Vec<f32>,
}

/// One transfer rule, resolved to regions at every slot.
pub struct RuleRegions {
    pub target: usize,
    /// Per slot: material positions and target positions; `None` when either is empty after
    /// erosion (the rule then contributes nothing at that slot).
    pub regions: Vec<Option<(Vec<i64>, Vec<i64>)>>,
}

impl SlotFeatures {
    /// One target's features per slot, from a `style_features` run.
    pub fn from_outputs(
        out: &mut Outputs,
        slots: &[SlotInfo],
    ) -> anyhow::Result<Vec<SlotFeatures>> {
        slots
            .iter()
            .map(|s| {
                let a = out.take(&format!("style_{}", s.index))?;
                Ok(SlotFeatures {
                    channels: s.channels,
                    positions: s.height * s.width,
                    data: a.into_raw_vec_and_offset().0,
                })
            })
            .collect()
    }
}

impl RuleRegions {
    /// The rule of a job without rules: the whole material takes the look of all of `target`.
    pub fn whole(target: usize, slots: &[SlotInfo]) -> RuleRegions {
        RuleRegions {
            target,
            regions: slots
                .iter()
                .map(|s| {
                    let all: Vec<i64> = (0..(s.height * s.width) as i64).collect();
                    Some((all.clone(), all))
                })
                .collect(),
        }
    }
}

pub struct StyleProblem {
    pub slots: Vec<SlotInfo>,
    /// `targets[i][k]`: target i at slot k.
    pub targets: Vec<Vec<SlotFeatures>>,
    pub rules: Vec<RuleRegions>,
    /// Rules the graph takes (unused ones are padded with weight 0).
    pub graph_rules: usize,
    /// Sliced Wasserstein wants sorted target projections; Cramér merges and sorts itself.
    pub sort_targets: bool,
}

/// The origin of the wrapped view that a per-pixel step renders its style loss from: the view's
/// pixel (y, x) is the material's ((y + rows) mod R, (x + cols) mod R).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WrapShift {
    pub rows: usize,
    pub cols: usize,
    pub resolution: usize,
}

impl WrapShift {
    /// Uniform over the multiples of `multiple` below `resolution`, from the step's own stream.
    pub fn draw(
        seed: u64,
        stage: u64,
        iteration: u64,
        resolution: usize,
        multiple: usize,
    ) -> WrapShift {
        let mut rng = sampling::rng(seed, stage * 64 + 63, iteration);
        let multiple = multiple.max(1);
        let cells = (resolution / multiple).max(1);
        let mut pick = || rng.random_range(0..cells) * multiple;
        WrapShift {
            rows: pick(),
            cols: pick(),
            resolution,
        }
    }

    /// The graph input `shift`.
    pub fn input(&self) -> [i64; 2] {
        [self.rows as i64, self.cols as i64]
    }

    /// A material position of an `h x w` slot -> the same point's position in the view. Exact
    /// when the shift is a multiple of the slot's cell (`resolution / h`).
    pub fn to_view(&self, q: i64, h: usize, w: usize) -> i64 {
        let (fy, fx) = ((self.resolution / h).max(1), (self.resolution / w).max(1));
        let (dy, dx) = ((self.rows / fy) % h, (self.cols / fx) % w);
        let (y, x) = (q as usize / w, q as usize % w);
        (((y + h - dy) % h) * w + (x + w - dx) % w) as i64
    }
}

/// The inputs of one step for every slot.
pub struct StyleStep {
    pub names: Vec<[String; 4]>,
    pub dirs: Vec<Vec<f32>>,
    pub mat_idx: Vec<Vec<i64>>,
    pub tgt_proj: Vec<Vec<f32>>,
    pub rule_w: Vec<Vec<f32>>,
    pub shapes: Vec<[Vec<usize>; 4]>,
}

impl StyleStep {
    pub fn inputs(&self) -> anyhow::Result<Vec<(&str, Input<'_>)>> {
        let mut v = Vec::with_capacity(self.dirs.len() * 4);
        for k in 0..self.dirs.len() {
            let [n0, n1, n2, n3] = &self.names[k];
            let [s0, s1, s2, s3] = &self.shapes[k];
            v.push((n0.as_str(), Input::f32(&self.dirs[k], s0)?));
            v.push((n1.as_str(), Input::i64(&self.mat_idx[k], s1)?));
            v.push((n2.as_str(), Input::f32(&self.tgt_proj[k], s2)?));
            v.push((n3.as_str(), Input::f32(&self.rule_w[k], s3)?));
        }
        Ok(v)
    }
}

impl StyleProblem {
    /// The problem as `graph` takes it: the rules padded to the graph's, the target projections
    /// sorted for the sliced Wasserstein loss (Cramér merges and sorts itself).
    pub fn for_graph(
        self,
        bundle: &Bundle,
        graph: &str,
        loss: LossKind,
    ) -> anyhow::Result<StyleProblem> {
        Ok(StyleProblem {
            graph_rules: bundle.graph(graph)?.max_rules.unwrap_or(1),
            sort_targets: loss == LossKind::Wasserstein,
            ..self
        })
    }

    /// Draw this step's directions and samples from (seed, stage, iteration) and project the
    /// targets. The same three numbers always give the same step.
    pub fn step(&self, seed: u64, stage: u64, iteration: u64) -> StyleStep {
        self.step_in_view(seed, stage, iteration, None)
    }

    /// `step`, with the material sample indices given as positions in the `shift`ed view of a
    /// per-pixel graph.
    pub fn step_in_view(
        &self,
        seed: u64,
        stage: u64,
        iteration: u64,
        shift: Option<WrapShift>,
    ) -> StyleStep {
        let r = self.graph_rules;
        let mut out = StyleStep {
            names: vec![],
            dirs: vec![],
            mat_idx: vec![],
            tgt_proj: vec![],
            rule_w: vec![],
            shapes: vec![],
        };
        for (k, slot) in self.slots.iter().enumerate() {
            let c = slot.channels;
            let n = slot.samples;
            let mut rng = sampling::rng(seed, stage * 64 + k as u64, iteration);
            let dirs = sampling::directions(&mut rng, c);
            let mut mat_idx = vec![0i64; r * n];
            let mut tgt_proj = vec![0f32; r * c * n];
            let mut rule_w = vec![0f32; r];
            let dirs_view = ArrayView2::from_shape((c, c), &dirs).expect("square directions");
            for (ri, rule) in self.rules.iter().enumerate() {
                let Some((mat_region, tgt_region)) = &rule.regions[k] else {
                    continue;
                };
                let feats = &self.targets[rule.target][k];
                let dst_idx = &mut mat_idx[ri * n..(ri + 1) * n];
                dst_idx.copy_from_slice(&sampling::resample(&mut rng, mat_region, n));
                if let Some(view) = shift {
                    for q in dst_idx.iter_mut() {
                        *q = view.to_view(*q, slot.height, slot.width);
                    }
                }
                let tgt_idx = sampling::resample(&mut rng, tgt_region, n);
                let f = ArrayView2::from_shape((feats.channels, feats.positions), &feats.data)
                    .expect("target features");
                let dst = &mut tgt_proj[ri * c * n..(ri + 1) * c * n];
                // Project the sampled target positions, [C, C]^T x [C, n], straight into the
                // input buffer. A region that is the whole map in order needs no gather.
                let whole = tgt_idx.len() == feats.positions
                    && tgt_idx.iter().enumerate().all(|(i, &v)| v == i as i64);
                {
                    let mut out =
                        ArrayViewMut2::from_shape((c, n), &mut *dst).expect("projection rows");
                    if whole {
                        general_mat_mul(1.0, &dirs_view.t(), &f, 0.0, &mut out);
                    } else {
                        let gathered = f.select(
                            Axis(1),
                            &tgt_idx.iter().map(|&i| i as usize).collect::<Vec<_>>(),
                        );
                        general_mat_mul(1.0, &dirs_view.t(), &gathered, 0.0, &mut out);
                    }
                }
                if self.sort_targets {
                    let mut scratch = Vec::new();
                    for row in dst.chunks_exact_mut(n) {
                        sort_f32(row, &mut scratch);
                    }
                }
                rule_w[ri] = 1.0;
            }
            out.names.push([
                format!("dirs_{k}"),
                format!("mat_idx_{k}"),
                format!("tgt_proj_{k}"),
                format!("rule_weight_{k}"),
            ]);
            out.shapes
                .push([vec![c, c], vec![r, n], vec![r, c, n], vec![r]]);
            out.dirs.push(dirs);
            out.mat_idx.push(mat_idx);
            out.tgt_proj.push(tgt_proj);
            out.rule_w.push(rule_w);
        }
        out
    }
}

/// Sort floats ascending in the order of `f32::total_cmp` (bit-identical to
/// `sort_unstable_by(f32::total_cmp)`): an LSD radix sort on order-preserving u32 keys, three
/// passes of 11 bits, for rows long enough to pay for it; `scratch` is reused between rows.
pub fn sort_f32(row: &mut [f32], scratch: &mut Vec<u32>) {
    let n = row.len();
    if n < 512 {
        row.sort_unstable_by(f32::total_cmp);
        return;
    }
    // total_cmp's key: flip every bit of negatives, only the sign bit of non-negatives.
    let key = |x: f32| {
        let b = x.to_bits();
        b ^ ((((b as i32) >> 31) as u32) | 0x8000_0000)
    };
    let unkey = |k: u32| {
        let b = if k & 0x8000_0000 != 0 {
            k ^ 0x8000_0000
        } else {
            !k
        };
        f32::from_bits(b)
    };
    let mut a: Vec<u32> = row.iter().map(|&x| key(x)).collect();
    scratch.clear();
    scratch.resize(n, 0);
    let mut b = std::mem::take(scratch);
    const BITS: u32 = 11;
    const BUCKETS: usize = 1 << BITS;
    let mut counts = [[0u32; BUCKETS]; 3];
    for &k in &a {
        for (p, c) in counts.iter_mut().enumerate() {
            c[((k >> (p as u32 * BITS)) as usize) & (BUCKETS - 1)] += 1;
        }
    }
    for (p, c) in counts.iter_mut().enumerate() {
        // A pass where every key falls in one bucket changes nothing.
        if c.iter().any(|&v| v as usize == n) {
            continue;
        }
        let mut sum = 0u32;
        for v in c.iter_mut() {
            let t = *v;
            *v = sum;
            sum += t;
        }
        let shift = p as u32 * BITS;
        for &k in &a {
            let d = ((k >> shift) as usize) & (BUCKETS - 1);
            b[c[d] as usize] = k;
            c[d] += 1;
        }
        std::mem::swap(&mut a, &mut b);
    }
    for (o, &k) in row.iter_mut().zip(&a) {
        *o = unkey(k);
    }
    *scratch = b;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slot(c: usize, hw: usize) -> SlotInfo {
        SlotInfo {
            index: 0,
            scale: 1,
            layer: "relu1_1".into(),
            channels: c,
            height: hw,
            width: hw,
            samples: hw * hw,
        }
    }

    #[test]
    fn step_is_deterministic_sorted_and_pads_rules() {
        let s = slot(3, 4);
        let data: Vec<f32> = (0..3 * 16).map(|i| ((i * 37) % 11) as f32).collect();
        let full: Vec<i64> = (0..16).collect();
        let p = StyleProblem {
            slots: vec![s],
            targets: vec![vec![SlotFeatures {
                channels: 3,
                positions: 16,
                data,
            }]],
            rules: vec![RuleRegions {
                target: 0,
                regions: vec![Some((full.clone(), vec![1, 2, 3]))],
            }],
            graph_rules: 2,
            sort_targets: true,
        };
        let a = p.step(5, 1, 9);
        let b = p.step(5, 1, 9);
        assert_eq!(a.tgt_proj, b.tgt_proj);
        assert_eq!(a.rule_w[0], vec![1.0, 0.0]);
        assert_eq!(&a.mat_idx[0][..16], &full[..]);
        for row in a.tgt_proj[0][..3 * 16].chunks(16) {
            assert!(row.windows(2).all(|w| w[0] <= w[1]));
        }
        assert!(a.tgt_proj[0][3 * 16..].iter().all(|&v| v == 0.0));
        assert_ne!(p.step(5, 1, 10).dirs, a.dirs);
    }

    #[test]
    fn wrap_shift_maps_material_positions_into_the_view() {
        // An 8x8 map viewed from origin (4, 6): material pixel (y, x) sits at (y - 4, x - 6) mod 8.
        let v = WrapShift {
            rows: 4,
            cols: 6,
            resolution: 8,
        };
        let material: Vec<usize> = (0..64).collect();
        let view: Vec<usize> = (0..64)
            .map(|p| material[((p / 8 + 4) % 8) * 8 + (p % 8 + 6) % 8])
            .collect();
        for q in 0..64i64 {
            assert_eq!(view[v.to_view(q, 8, 8) as usize], q as usize);
        }
        // At a 2x2 slot of the same map (cell 4), the shift is one cell down and one across.
        assert_eq!(v.to_view(0, 2, 2), 3);
        // Draws are multiples of the cell, reproducible, and not all the same.
        let draws: Vec<WrapShift> = (0..20).map(|i| WrapShift::draw(7, 2, i, 64, 8)).collect();
        assert!(draws
            .iter()
            .all(|d| d.rows % 8 == 0 && d.cols % 8 == 0 && d.rows < 64 && d.cols < 64));
        assert_eq!(draws[3], WrapShift::draw(7, 2, 3, 64, 8));
        assert!(draws.iter().any(|d| *d != draws[0]));
    }

    #[test]
    fn shifted_step_moves_only_the_material_indices() {
        let full: Vec<i64> = (0..16).collect();
        let p = StyleProblem {
            slots: vec![slot(2, 4)],
            targets: vec![vec![SlotFeatures {
                channels: 2,
                positions: 16,
                data: (0..32).map(|i| i as f32).collect(),
            }]],
            rules: vec![RuleRegions {
                target: 0,
                regions: vec![Some((vec![5, 6], full))],
            }],
            graph_rules: 1,
            sort_targets: true,
        };
        let view = WrapShift {
            rows: 4,
            cols: 0,
            resolution: 16,
        }; // one cell of the 4x4 slot
        let (a, b) = (p.step(1, 2, 3), p.step_in_view(1, 2, 3, Some(view)));
        assert_eq!(a.tgt_proj, b.tgt_proj);
        assert_eq!(a.dirs, b.dirs);
        let moved: Vec<i64> = a.mat_idx[0].iter().map(|&q| (q + 12) % 16).collect();
        assert_eq!(b.mat_idx[0], moved);
    }

    #[test]
    fn radix_sort_matches_total_cmp() {
        let mut rng = sampling::rng(1, 2, 3);
        let mut scratch = Vec::new();
        for n in [0usize, 1, 7, 511, 512, 4096, 16384] {
            let mut v: Vec<f32> = sampling::normal_vec(&mut rng, n)
                .into_iter()
                .map(|x| x * 1e3)
                .collect();
            if n > 10 {
                v[3] = -0.0;
                v[4] = 0.0;
                v[5] = f32::INFINITY;
                v[6] = f32::NEG_INFINITY;
                v[7] = v[8];
            }
            let mut want = v.clone();
            want.sort_unstable_by(f32::total_cmp);
            sort_f32(&mut v, &mut scratch);
            assert_eq!(
                v.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                "n = {n}"
            );
        }
    }
}
