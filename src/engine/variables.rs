//! The variables of a stage (latent W+ and noise maps, or the maps themselves) as one flat
//! vector, so Adam and checkpoints see a single buffer while graphs see named tensors.

use anyhow::Context;
use ndarray::{Array4, ArrayD, IxDyn};

use crate::runtime::{Input, Outputs};

#[derive(Debug, Clone, PartialEq)]
pub struct Variables {
    pub names: Vec<String>,
    pub shapes: Vec<Vec<usize>>,
    offsets: Vec<usize>,
    pub data: Vec<f32>,
}

impl Variables {
    pub fn new(parts: Vec<(String, Vec<usize>, Vec<f32>)>) -> Variables {
        let mut v = Variables {
            names: vec![],
            shapes: vec![],
            offsets: vec![],
            data: vec![],
        };
        for (name, shape, data) in parts {
            assert_eq!(
                shape.iter().product::<usize>(),
                data.len(),
                "variable {name}"
            );
            v.offsets.push(v.data.len());
            v.names.push(name);
            v.shapes.push(shape);
            v.data.extend(data);
        }
        v
    }

    /// The maps themselves as the one variable (per-pixel stages).
    pub fn maps(maps: Array4<f32>) -> Variables {
        let shape = maps.shape().to_vec();
        Variables::new(vec![(
            "maps".into(),
            shape,
            maps.into_raw_vec_and_offset().0,
        )])
    }

    /// Whether these are the maps themselves rather than a latent.
    pub fn is_maps(&self) -> bool {
        self.names.len() == 1 && self.names[0] == "maps"
    }

    /// The `maps` variable as a maps tensor.
    pub fn to_maps(&self) -> anyhow::Result<Array4<f32>> {
        let data = self
            .part_by_name("maps")
            .context("no maps variable")?
            .to_vec();
        let s = &self.shapes[0];
        Ok(ArrayD::from_shape_vec(IxDyn(s), data)?.into_dimensionality()?)
    }

    pub fn part(&self, i: usize) -> &[f32] {
        let end = self.offsets.get(i + 1).copied().unwrap_or(self.data.len());
        &self.data[self.offsets[i]..end]
    }

    pub fn part_by_name(&self, name: &str) -> Option<&[f32]> {
        self.names
            .iter()
            .position(|n| n == name)
            .map(|i| self.part(i))
    }

    /// Graph inputs for every variable.
    pub fn inputs(&self) -> anyhow::Result<Vec<(&str, Input<'_>)>> {
        (0..self.names.len())
            .map(|i| {
                Ok((
                    self.names[i].as_str(),
                    Input::f32(self.part(i), &self.shapes[i])?,
                ))
            })
            .collect()
    }

    /// `grad_<name>` of every variable from a step's outputs, concatenated in variable order.
    pub fn gradient(&self, outputs: &mut Outputs) -> anyhow::Result<Vec<f32>> {
        let mut g = Vec::with_capacity(self.data.len());
        for (i, name) in self.names.iter().enumerate() {
            let a = outputs
                .take(&format!("grad_{name}"))
                .with_context(|| format!("gradient of {name}"))?;
            anyhow::ensure!(
                a.len() == self.part(i).len(),
                "gradient of {name} has {} values, expected {}",
                a.len(),
                self.part(i).len()
            );
            g.extend(a.iter().copied());
        }
        // A non-finite gradient would poison Adam's moments for good; zero it and let the loss say so.
        for x in g.iter_mut() {
            if !x.is_finite() {
                *x = 0.0;
            }
        }
        Ok(g)
    }
}
