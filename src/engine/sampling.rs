//! Randomness from the job seed: every (stage, iteration) has its own stream, so a resumed job
//! draws exactly what an uninterrupted one would.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// The stream for one purpose of one iteration of one stage.
pub fn rng(seed: u64, stage: u64, iteration: u64) -> ChaCha8Rng {
    // SplitMix-style mixing keeps nearby (stage, iteration) pairs far apart.
    let mut z = seed
        ^ stage.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ iteration.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 30)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ChaCha8Rng::seed_from_u64(z ^ (z >> 31))
}

pub fn normal_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect()
}

/// `dim` unit directions of dimension `dim`, as the columns of a row-major `[dim, dim]` matrix.
pub fn directions(rng: &mut ChaCha8Rng, dim: usize) -> Vec<f32> {
    let mut d = normal_vec(rng, dim * dim);
    for col in 0..dim {
        let norm = (0..dim)
            .map(|r| d[r * dim + col].powi(2))
            .sum::<f32>()
            .sqrt()
            .max(1e-12);
        for r in 0..dim {
            d[r * dim + col] /= norm;
        }
    }
    d
}

/// `n` samples of `region`: the region itself when it already has `n` positions (the whole map),
/// otherwise uniform with replacement.
pub fn resample(rng: &mut ChaCha8Rng, region: &[i64], n: usize) -> Vec<i64> {
    if region.len() == n {
        return region.to_vec();
    }
    (0..n)
        .map(|_| region[rng.random_range(0..region.len())])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a = normal_vec(&mut rng(7, 1, 3), 4);
        assert_eq!(a, normal_vec(&mut rng(7, 1, 3), 4));
        assert_ne!(a, normal_vec(&mut rng(7, 1, 4), 4));
        assert_ne!(a, normal_vec(&mut rng(7, 2, 3), 4));
    }

    #[test]
    fn directions_are_unit_columns() {
        let d = directions(&mut rng(1, 0, 0), 5);
        for c in 0..5 {
            let n: f32 = (0..5).map(|r| d[r * 5 + c].powi(2)).sum();
            assert!((n - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn resampling_keeps_full_regions_and_draws_from_the_region() {
        let full: Vec<i64> = (0..16).collect();
        assert_eq!(resample(&mut rng(0, 0, 0), &full, 16), full);
        let part = [3i64, 9, 11];
        let s = resample(&mut rng(0, 0, 0), &part, 16);
        assert_eq!(s.len(), 16);
        assert!(s.iter().all(|v| part.contains(v)));
    }
}
