//! The generator's latent as stage variables: W+ and the noise maps, in the bundle's shapes.

use super::sampling;
use super::variables::Variables;
use crate::runtime::Bundle;

/// The random stream of the initial noise maps (apart from every stage's streams).
const NOISE_INIT_STREAM: u64 = 99;

fn dims(shape: &[i64]) -> Vec<usize> {
    shape.iter().map(|&d| d as usize).collect()
}

fn numel(shape: &[i64]) -> usize {
    shape.iter().product::<i64>() as usize
}

/// Where the projection starts: the bundle's mean W+ and standard normal noise from `seed`.
pub fn initial(bundle: &Bundle, seed: u64) -> anyhow::Result<Variables> {
    let lat = &bundle.info.latent;
    let mut parts = vec![(
        lat.w_plus.name.clone(),
        dims(&lat.w_plus.shape),
        bundle.latent_init()?,
    )];
    let mut rng = sampling::rng(seed, NOISE_INIT_STREAM, 0);
    for n in &lat.noise {
        parts.push((
            n.name.clone(),
            dims(&n.shape),
            sampling::normal_vec(&mut rng, numel(&n.shape)),
        ));
    }
    Ok(Variables::new(parts))
}

/// A latent with the bundle's shapes and zero values, to be filled from a checkpoint.
pub fn shell(bundle: &Bundle) -> Variables {
    let lat = &bundle.info.latent;
    let mut parts = vec![(
        lat.w_plus.name.clone(),
        dims(&lat.w_plus.shape),
        vec![0.0; numel(&lat.w_plus.shape)],
    )];
    for n in &lat.noise {
        parts.push((n.name.clone(), dims(&n.shape), vec![0.0; numel(&n.shape)]));
    }
    Variables::new(parts)
}
