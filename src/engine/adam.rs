//! Adam over a flat parameter vector, with its state serialisable for checkpoints.
//!
//! Two forms: per-element second moments (torch.optim.Adam, for latents), and one second moment
//! shared by all elements (for maps optimised per pixel). Per-element Adam moves every pixel by
//! about the learning rate each step however little the loss depends on it, so pixels with weak,
//! noisy gradients random-walk into speckle and coloured blots; with the moment shared, a pixel
//! moves in proportion to its gradient.

use serde::{Deserialize, Serialize};

use super::variables::Variables;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub step: u32,
    #[serde(skip)]
    pub m: Vec<f32>,
    #[serde(skip)]
    pub v: Vec<f32>,
}

impl Adam {
    pub fn new(n: usize, lr: f32, beta1: f32, beta2: f32) -> Adam {
        Adam {
            lr,
            beta1,
            beta2,
            eps: 1e-8,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// Adam whose second moment is the mean square of the whole gradient (`v` has one element).
    pub fn shared(n: usize, lr: f32, beta1: f32, beta2: f32) -> Adam {
        Adam {
            v: vec![0.0; 1],
            ..Adam::new(n, lr, beta1, beta2)
        }
    }

    /// The Adam of a stage: maps optimised per pixel share one second moment (see the module
    /// comment); latents do not.
    pub fn for_variables(vars: &Variables, lr: f32, betas: [f32; 2]) -> Adam {
        if vars.is_maps() {
            Adam::shared(vars.data.len(), lr, betas[0], betas[1])
        } else {
            Adam::new(vars.data.len(), lr, betas[0], betas[1])
        }
    }

    pub fn is_shared(&self) -> bool {
        self.v.len() == 1 && self.m.len() != 1
    }

    /// One update, as torch.optim.Adam (bias-corrected, no weight decay).
    pub fn update(&mut self, params: &mut [f32], grad: &[f32]) {
        assert_eq!(params.len(), grad.len());
        assert_eq!(params.len(), self.m.len());
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        let step_size = self.lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        if self.is_shared() {
            let mean_sq = grad.iter().map(|&g| (g as f64) * (g as f64)).sum::<f64>()
                / grad.len().max(1) as f64;
            self.v[0] = self.beta2 * self.v[0] + (1.0 - self.beta2) * mean_sq as f32;
            let denom = self.v[0].sqrt() / bc2_sqrt + self.eps;
            for i in 0..params.len() {
                self.m[i] = self.beta1 * self.m[i] + (1.0 - self.beta1) * grad[i];
                params[i] -= step_size * self.m[i] / denom;
            }
            return;
        }
        for i in 0..params.len() {
            let g = grad[i];
            self.m[i] = self.beta1 * self.m[i] + (1.0 - self.beta1) * g;
            self.v[i] = self.beta2 * self.v[i] + (1.0 - self.beta2) * g * g;
            let denom = self.v[i].sqrt() / bc2_sqrt + self.eps;
            params[i] -= step_size * self.m[i] / denom;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimises_a_quadratic() {
        let mut x = vec![3.0f32, -2.0];
        let mut adam = Adam::new(2, 0.1, 0.9, 0.999);
        for _ in 0..500 {
            let g: Vec<f32> = x.iter().map(|v| 2.0 * v).collect();
            adam.update(&mut x, &g);
        }
        assert!(x.iter().all(|v| v.abs() < 1e-2), "{x:?}");
    }

    #[test]
    fn shared_moment_moves_each_element_in_proportion_to_its_gradient() {
        let mut x = vec![0.0f32; 4];
        let mut adam = Adam::shared(4, 0.1, 0.9, 0.999);
        let g = [1.0, 0.01, -2.0, 0.0];
        adam.update(&mut x, &g);
        // First step: lr * g / rms(g).
        let rms = (g.iter().map(|v| v * v).sum::<f32>() / 4.0).sqrt();
        for (xi, gi) in x.iter().zip(g) {
            assert!((xi + 0.1 * gi / rms).abs() < 1e-5, "{x:?}");
        }
        assert!(
            x[1].abs() < 1e-3,
            "a weak gradient barely moves its element: {x:?}"
        );
        let mut per_element = vec![0.0f32; 4];
        Adam::new(4, 0.1, 0.9, 0.999).update(&mut per_element, &g);
        assert!(
            (per_element[1] + 0.1).abs() < 1e-5,
            "per-element Adam moves it by lr"
        );
    }

    #[test]
    fn first_step_moves_by_lr() {
        // Bias correction makes the first step exactly lr * sign(g).
        let mut x = vec![0.0f32];
        let mut adam = Adam::new(1, 0.05, 0.9, 0.999);
        adam.update(&mut x, &[123.0]);
        assert!((x[0] + 0.05).abs() < 1e-6);
    }
}
