//! The bundle's renderer (`models/mattransfer/bundle/render.py`: GGX / Cook-Torrance, a point or a
//! directional light, sRGB out) on the CPU, at any resolution: the render graphs are built for
//! the working resolutions only, and the step that makes full resolution looks at renderings
//! larger than those.

use ndarray::Array4;

const EPS: f32 = 1e-6;

/// A light and camera as the render graphs take them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Point light position, or the direction towards a directional light.
    pub position: [f32; 3],
    pub camera: [f32; 3],
    pub power: [f32; 3],
    /// World size of the material plane.
    pub size: f32,
    pub directional: bool,
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize(v: [f32; 3]) -> [f32; 3] {
    let l = (dot(v, v) + EPS).sqrt();
    [v[0] / l, v[1] / l, v[2] / l]
}

/// Render `[1, 9, R, R]` maps in [-1, 1] under `light`: an sRGB image `[1, 3, R, R]` in [0, 1].
pub fn render(maps: &Array4<f32>, light: &Light) -> Array4<f32> {
    let res = maps.dim().2;
    let mut out = Array4::<f32>::zeros((1, 3, res, res));
    let kind = if light.directional { 1.0 } else { 0.0 };
    for y in 0..res {
        for x in 0..res {
            let c = |i: usize| (i as f32 + 0.5) / res as f32 - 0.5;
            let p = [c(x) * light.size, -c(y) * light.size, 0.0];
            let m = |ch: usize| maps[[0, ch, y, x]];
            let lp = light.position;
            let d = [lp[0] - p[0], lp[1] - p[1], lp[2] - p[2]];
            let to_light = [
                (1.0 - kind) * d[0] + kind * lp[0],
                (1.0 - kind) * d[1] + kind * lp[1],
                (1.0 - kind) * d[2] + kind * lp[2],
            ];
            let dist2 = (1.0 - kind) * dot(d, d) + kind;
            let l = normalize(to_light);
            let cam = light.camera;
            let v = normalize([cam[0] - p[0], cam[1] - p[1], cam[2] - p[2]]);
            let h = normalize([l[0] + v[0], l[1] + v[1], l[2] + v[2]]);
            let (nx, ny) = (m(3), m(4));
            let nz = (1.0 - nx * nx - ny * ny).max(EPS).sqrt();
            let len = (nx * nx + ny * ny + nz * nz).sqrt();
            let n = [nx / len, ny / len, nz / len];
            let n_l = dot(n, l).max(EPS);
            let n_v = dot(n, v).max(EPS);
            let n_h = dot(n, h).max(EPS);
            let v_h = dot(v, h).max(EPS);
            let rough = (m(5) + 1.0) * 0.5;
            let alpha = rough * rough;
            let a2 = alpha * alpha;
            let dd = n_h * n_h * (a2 - 1.0) + 1.0;
            let distribution = a2 / (std::f32::consts::PI * dd * dd);
            let k = alpha * 0.5;
            let g = (n_l / (n_l * (1.0 - k) + k)) * (n_v / (n_v * (1.0 - k) + k));
            let schlick = 2f32.powf((-5.55473 * v_h - 6.98316) * v_h);
            for ch in 0..3 {
                let albedo = ((m(ch) + 1.0) * 0.5).max(EPS);
                let f0 = (m(6 + ch) + 1.0) * 0.5;
                let fresnel = f0 + (1.0 - f0) * schlick;
                let specular = distribution * fresnel * g / (4.0 * n_l * n_v);
                let diffuse = albedo.powf(2.2) / std::f32::consts::PI * (1.0 - f0);
                let radiance = (diffuse + specular) * n_l / dist2 * light.power[ch];
                out[[0, ch, y, x]] = radiance.clamp(EPS, 1.0).powf(1.0 / 2.2);
            }
        }
    }
    out
}
