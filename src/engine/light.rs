//! The light a job renders with, as the five inputs every render and loss graph takes.

use crate::job::spec::{Light, LightKind};
use crate::material;
use crate::runtime::Input;

#[derive(Clone)]
pub struct LightInputs {
    pub pos: [f32; 3],
    pub cam: [f32; 3],
    pub power: [f32; 3],
    pub size: [f32; 1],
    pub kind: [f32; 1],
}

impl LightInputs {
    pub fn from_spec(l: &Light) -> LightInputs {
        LightInputs {
            pos: l.position,
            cam: l.camera,
            power: l.power,
            size: [l.size],
            kind: [if l.kind == LightKind::Dir { 1.0 } else { 0.0 }],
        }
    }

    /// The same light for the CPU renderer (`material::render`).
    pub fn cpu(&self) -> material::render::Light {
        material::render::Light {
            position: self.pos,
            camera: self.cam,
            power: self.power,
            size: self.size[0],
            directional: self.kind[0] > 0.5,
        }
    }

    pub fn inputs(&self) -> Vec<(&'static str, Input<'_>)> {
        vec![
            ("light_pos", Input::f32(&self.pos, &[3]).unwrap()),
            ("camera_pos", Input::f32(&self.cam, &[3]).unwrap()),
            ("light_power", Input::f32(&self.power, &[3]).unwrap()),
            ("plane_size", Input::f32(&self.size, &[1]).unwrap()),
            ("light_kind", Input::f32(&self.kind, &[1]).unwrap()),
        ]
    }
}
