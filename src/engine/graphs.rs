//! The bundle's graphs as one worker uses them: a session per graph, opened on first use and
//! kept for the worker's life, and the forward graphs every stage needs (render, generate).

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::Context;
use ndarray::{Array4, ArrayD};

use super::light::LightInputs;
use super::variables::Variables;
use crate::runtime::{Bundle, GraphSession, Input, Outputs, SessionTuning};

pub struct Graphs {
    pub bundle: Arc<Bundle>,
    tuning: SessionTuning,
    sessions: HashMap<String, GraphSession>,
}

/// A maps or image tensor as a graph input.
pub fn view4(a: &Array4<f32>) -> Input<'_> {
    Input::F32(a.view().into_dyn())
}

/// A graph output that is a maps or image tensor.
pub fn to4(a: ArrayD<f32>) -> anyhow::Result<Array4<f32>> {
    a.into_dimensionality().context("expected a 4-D tensor")
}

impl Graphs {
    /// No session is opened yet.
    pub fn new(bundle: Arc<Bundle>, tuning: SessionTuning) -> Graphs {
        Graphs {
            bundle,
            tuning,
            sessions: HashMap::new(),
        }
    }

    /// The session of graph `name`, taken out of the cache (give it back with `checkin`), so a
    /// stage can hold its own graph's session while it runs others.
    pub fn checkout(&mut self, name: &str) -> anyhow::Result<GraphSession> {
        match self.sessions.remove(name) {
            Some(s) => Ok(s),
            None => GraphSession::open_tuned(&self.bundle, name, &self.tuning),
        }
    }

    pub fn checkin(&mut self, s: GraphSession) {
        self.sessions.insert(s.name.clone(), s);
    }

    /// Run graph `name` once.
    pub fn forward(&mut self, name: &str, inputs: &[(&str, Input<'_>)]) -> anyhow::Result<Outputs> {
        let mut s = self.checkout(name)?;
        let out = s.run(inputs);
        self.checkin(s);
        out
    }

    /// The rendering of `maps` under `light`, at the maps' resolution.
    pub fn render(
        &mut self,
        maps: &Array4<f32>,
        light: &LightInputs,
    ) -> anyhow::Result<Array4<f32>> {
        let res = maps.shape()[3];
        let mut inputs = vec![("maps", view4(maps))];
        inputs.extend(light.inputs());
        to4(self
            .forward(&format!("render_{res}"), &inputs)?
            .take("image")?)
    }

    /// The generator's maps for a latent.
    pub fn generate(&mut self, latent: &Variables) -> anyhow::Result<Array4<f32>> {
        to4(self.forward("generator", &latent.inputs()?)?.take("maps")?)
    }
}
