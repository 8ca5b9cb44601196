//! One real engine step, outside a job, for the benchmark (`benches/step.rs`, `make bench`).
//!
//! `StepBench` builds the inputs the engine builds for a job: the initial latent (the bundle's
//! mean W+ and noise from the seed), the light preset, the content target (`content_features`
//! of the input maps), the `StyleProblem` from real target features (`style_features` of a
//! target rendering), or the projection targets (`projection_features`); then each `step()` is
//! what `JobRun::optimise` does per iteration: the style inputs of this iteration, the graph
//! run, the gradient gather and the Adam update. The input maps and the target image come from
//! the bundle's own generator at other seeds, so no image files are needed.

use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use ndarray::{Array4, ArrayD};

use super::adam::Adam;
use super::job::{to4, view4, LightInputs};
use super::sampling;
use super::style::{RuleRegions, SlotFeatures, StyleProblem, StyleStep};
use super::variables::Variables;
use crate::runtime::{Bundle, GraphSession, Input, Outputs, SessionTuning};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepKind {
    Transfer,
    Projection,
}

impl StepKind {
    pub fn parse(s: &str) -> anyhow::Result<StepKind> {
        match s {
            "transfer" => Ok(StepKind::Transfer),
            "projection" => Ok(StepKind::Projection),
            _ => anyhow::bail!("unknown step kind {s:?} (transfer | projection)"),
        }
    }
    pub fn graph(self) -> &'static str {
        match self {
            StepKind::Transfer => "transfer_wasserstein_r1",
            StepKind::Projection => "projection",
        }
    }
}

/// Seconds spent in each part of one step.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepTiming {
    /// Directions, resampling, target projections and their sort (transfer only; 0 when the
    /// step's style inputs were prefetched while the previous graph run was in flight).
    pub style_s: f64,
    /// Input binding, the ORT run and output extraction.
    pub run_s: f64,
    /// Gradient gather and the Adam update.
    pub update_s: f64,
    pub total_s: f64,
    pub loss: f32,
}

struct TransferSide {
    content: ArrayD<f32>,
    style: StyleProblem,
    sw: [f32; 1],
    cw: [f32; 1],
    layer_w: Vec<f32>,
    /// Style inputs of the next iteration, computed while the current run was in flight.
    prefetched: Option<StyleStep>,
}

struct ProjectionSide {
    target_maps: Array4<f32>,
    targets: Outputs,
    target_names: Vec<String>,
    vgg_w: [f32; 1],
    render_w: [f32; 1],
    map_w: [f32; 4],
}

pub struct StepBench {
    pub kind: StepKind,
    pub session: GraphSession,
    pub vars: Variables,
    adam: Adam,
    light: LightInputs,
    transfer: Option<TransferSide>,
    projection: Option<ProjectionSide>,
    seed: u64,
    pub iteration: u64,
    /// Compute iteration t+1's style inputs on a second thread while ORT runs iteration t.
    pub pipeline: bool,
}

const STAGE_TRANSFER: u64 = 2;

fn light_preset(bundle: &Bundle, name: &str) -> anyhow::Result<LightInputs> {
    let p = &bundle.manifest["defaults"]["light_presets"][name];
    let v3 = |k: &str| -> anyhow::Result<[f32; 3]> {
        let a = p[k]
            .as_array()
            .with_context(|| format!("light preset {name}.{k}"))?;
        Ok([
            a[0].as_f64().unwrap_or(0.0) as f32,
            a[1].as_f64().unwrap_or(0.0) as f32,
            a[2].as_f64().unwrap_or(0.0) as f32,
        ])
    };
    Ok(LightInputs {
        pos: v3("position")?,
        cam: v3("camera")?,
        power: v3("power")?,
        size: [p["size"].as_f64().context("light size")? as f32],
        kind: [if p["kind"] == "dir" { 1.0 } else { 0.0 }],
    })
}

/// The bundle's initial latent with noise drawn from `seed` (as `JobRun::initial_latent`).
pub fn initial_latent(bundle: &Bundle, seed: u64) -> anyhow::Result<Variables> {
    let lat = &bundle.info.latent;
    let dims = |s: &[i64]| s.iter().map(|&d| d as usize).collect::<Vec<_>>();
    let mut parts = vec![(
        lat.w_plus.name.clone(),
        dims(&lat.w_plus.shape),
        bundle.latent_init()?,
    )];
    let mut rng = sampling::rng(seed, 99, 0);
    for n in &lat.noise {
        let shape = dims(&n.shape);
        let len = shape.iter().product();
        parts.push((n.name.clone(), shape, sampling::normal_vec(&mut rng, len)));
    }
    Ok(Variables::new(parts))
}

/// Another material: the initial latent with W+ moved by 0.5 N(0, 1) (noise alone may not
/// change an untrained generator's output).
fn perturbed_latent(bundle: &Bundle, seed: u64) -> anyhow::Result<Variables> {
    let mut v = initial_latent(bundle, seed)?;
    let n = v.part(0).len();
    let mut rng = sampling::rng(seed, 98, 0);
    let d = sampling::normal_vec(&mut rng, n);
    for (x, e) in v.data[..n].iter_mut().zip(d) {
        *x += 0.5 * e;
    }
    Ok(v)
}

impl StepBench {
    pub fn new(
        bundle: Arc<Bundle>,
        kind: StepKind,
        tuning: &SessionTuning,
        seed: u64,
    ) -> anyhow::Result<StepBench> {
        crate::runtime::ort_env::init()?;
        let res = bundle.info.resolution;
        let light = light_preset(&bundle, "point")?;
        let gen_tuning = SessionTuning {
            profile: None,
            ..tuning.clone()
        };
        // Input maps (the material) and a target rendering, from the generator at other seeds.
        let mut generator = GraphSession::open_tuned(&bundle, "generator", &gen_tuning)
            .or_else(|_| anyhow::bail!("the bundle has no generator graph"));
        let (input_maps, target_img) = match generator.as_mut() {
            Ok(g) => {
                let m = to4(g
                    .run(&perturbed_latent(&bundle, seed + 1000)?.inputs()?)?
                    .take("maps")?)?;
                let t = to4(g
                    .run(&perturbed_latent(&bundle, seed + 2000)?.inputs()?)?
                    .take("maps")?)?;
                (m, Some(t))
            }
            Err(_) => (
                Self::pseudo_maps(res, seed + 1000),
                Some(Self::pseudo_maps(res, seed + 2000)),
            ),
        };
        let d = bundle.manifest["defaults"].clone();
        let (transfer, projection, lr, betas) = match kind {
            StepKind::Transfer => {
                let content = Self::forward(
                    &bundle,
                    &gen_tuning,
                    &format!("content_features_{res}"),
                    &[("maps", view4(&input_maps))],
                )
                .and_then(|mut o| o.take("content"))
                .or_else(|_| Self::zeros_like_input(&bundle, kind.graph(), "content_target"))?;
                let slots = bundle.info.style_slots.clone();
                let target_feats: Vec<SlotFeatures> = match target_img.as_ref().map(|t| {
                    let mut inputs = vec![("maps", view4(t))];
                    inputs.extend(light.inputs());
                    Self::forward(&bundle, &gen_tuning, &format!("render_{res}"), &inputs)
                        .and_then(|mut o| to4(o.take("image")?))
                        .and_then(|img| {
                            Self::forward(
                                &bundle,
                                &gen_tuning,
                                &format!("style_features_{res}"),
                                &[("image", view4(&img))],
                            )
                        })
                }) {
                    Some(Ok(mut out)) => slots
                        .iter()
                        .map(|s| {
                            let a = out.take(&format!("style_{}", s.index))?;
                            Ok(SlotFeatures {
                                channels: s.channels,
                                positions: s.height * s.width,
                                data: a.into_raw_vec_and_offset().0,
                            })
                        })
                        .collect::<anyhow::Result<_>>()?,
                    // A bench bundle without the forward graphs: ReLU-like random features.
                    _ => slots
                        .iter()
                        .enumerate()
                        .map(|(k, s)| {
                            let mut rng = sampling::rng(seed, 500 + k as u64, 0);
                            let data =
                                sampling::normal_vec(&mut rng, s.channels * s.height * s.width)
                                    .into_iter()
                                    .map(f32::abs)
                                    .collect();
                            SlotFeatures {
                                channels: s.channels,
                                positions: s.height * s.width,
                                data,
                            }
                        })
                        .collect(),
                };
                let rules = vec![RuleRegions {
                    target: 0,
                    regions: slots
                        .iter()
                        .map(|s| {
                            let all: Vec<i64> = (0..(s.height * s.width) as i64).collect();
                            Some((all.clone(), all))
                        })
                        .collect(),
                }];
                let w = &d["weights"];
                let layer_w: Vec<f32> = w["style_layers"]
                    .as_array()
                    .context("style_layers")?
                    .iter()
                    .map(|v| v.as_f64().unwrap_or(0.0) as f32)
                    .collect();
                let style = StyleProblem {
                    slots,
                    targets: vec![target_feats],
                    rules,
                    graph_rules: 1,
                    sort_targets: true,
                };
                let t = &d["transfer"];
                let side = TransferSide {
                    content,
                    style,
                    sw: [w["style"].as_f64().unwrap_or(1.0) as f32],
                    cw: [w["content"].as_f64().unwrap_or(1.0) as f32],
                    layer_w,
                    prefetched: None,
                };
                let betas = t["betas"]
                    .as_array()
                    .map(|b| {
                        [
                            b[0].as_f64().unwrap_or(0.9) as f32,
                            b[1].as_f64().unwrap_or(0.999) as f32,
                        ]
                    })
                    .unwrap_or([0.9, 0.999]);
                (
                    Some(side),
                    None,
                    t["lr"].as_f64().unwrap_or(0.02) as f32,
                    betas,
                )
            }
            StepKind::Projection => {
                let p = &d["projection"];
                let mut inputs = vec![("maps", view4(&input_maps))];
                inputs.extend(light.inputs());
                let info = bundle.graph("projection")?.clone();
                let lat_names: Vec<&str> = std::iter::once(bundle.info.latent.w_plus.name.as_str())
                    .chain(bundle.info.latent.noise.iter().map(|n| n.name.as_str()))
                    .collect();
                let fixed = [
                    "target_maps",
                    "light_pos",
                    "camera_pos",
                    "light_power",
                    "plane_size",
                    "light_kind",
                    "map_weights",
                    "vgg_weight",
                    "render_weight",
                ];
                let target_names: Vec<String> = info
                    .inputs
                    .iter()
                    .map(|i| i.name.clone())
                    .filter(|n| !lat_names.contains(&n.as_str()) && !fixed.contains(&n.as_str()))
                    .collect();
                let targets =
                    match Self::forward(&bundle, &gen_tuning, "projection_features", &inputs) {
                        Ok(t) => t,
                        Err(_) => {
                            let mut m = std::collections::HashMap::new();
                            for n in &target_names {
                                m.insert(
                                    n.clone(),
                                    Self::zeros_like_input(&bundle, "projection", n)?,
                                );
                            }
                            Outputs(m)
                        }
                    };
                let side = ProjectionSide {
                    target_maps: input_maps.clone(),
                    targets,
                    target_names,
                    vgg_w: [p["vgg_weight"].as_f64().unwrap_or(1e-3) as f32],
                    render_w: [p["render_weight"].as_f64().unwrap_or(1.0) as f32],
                    map_w: [
                        1.0,
                        p["normal_weight_start"].as_f64().unwrap_or(10.0) as f32,
                        1.0,
                        1.0,
                    ],
                };
                (
                    None,
                    Some(side),
                    p["lr"].as_f64().unwrap_or(0.08) as f32,
                    [0.9, 0.999],
                )
            }
        };
        let session = GraphSession::open_tuned(&bundle, kind.graph(), tuning)?;
        let vars = initial_latent(&bundle, seed)?;
        let adam = Adam::new(vars.data.len(), lr, betas[0], betas[1]);
        Ok(StepBench {
            kind,
            session,
            vars,
            adam,
            light,
            transfer,
            projection,
            seed,
            iteration: 0,
            pipeline: false,
        })
    }

    fn forward(
        bundle: &Bundle,
        tuning: &SessionTuning,
        name: &str,
        inputs: &[(&str, Input<'_>)],
    ) -> anyhow::Result<Outputs> {
        bundle.graph(name)?;
        GraphSession::open_tuned(bundle, name, tuning)?.run(inputs)
    }

    fn zeros_like_input(bundle: &Bundle, graph: &str, input: &str) -> anyhow::Result<ArrayD<f32>> {
        let g = bundle.graph(graph)?;
        let t = g
            .inputs
            .iter()
            .find(|i| i.name == input)
            .with_context(|| format!("{graph} has no input {input}"))?;
        let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
        let n: usize = shape.iter().product();
        let mut rng = sampling::rng(17, 600, n as u64);
        Ok(ArrayD::from_shape_vec(
            shape,
            sampling::normal_vec(&mut rng, n)
                .into_iter()
                .map(f32::abs)
                .collect(),
        )?)
    }

    fn pseudo_maps(res: usize, seed: u64) -> Array4<f32> {
        let mut rng = sampling::rng(seed, 601, 0);
        let v: Vec<f32> = sampling::normal_vec(&mut rng, 9 * res * res)
            .into_iter()
            .map(|x| 0.6 * x.tanh())
            .collect();
        Array4::from_shape_vec((1, 9, res, res), v).expect("maps shape")
    }

    /// This iteration's style inputs (transfer only), as the engine computes them.
    pub fn style_step(&self, it: u64) -> Option<StyleStep> {
        self.transfer
            .as_ref()
            .map(|t| t.style.step(self.seed, STAGE_TRANSFER, it))
    }

    /// One optimisation step: style inputs, graph run, gradient, Adam.
    pub fn step(&mut self) -> anyhow::Result<StepTiming> {
        let t0 = Instant::now();
        let it = self.iteration;
        let style = match self.transfer.as_mut() {
            Some(t) => Some(match t.prefetched.take() {
                Some(s) => s,
                None => t.style.step(self.seed, STAGE_TRANSFER, it),
            }),
            None => None,
        };
        let t1 = Instant::now();
        let seed = self.seed;
        let mut out = if let (true, Some(transfer)) = (self.pipeline, self.transfer.as_mut()) {
            let (session, vars, light, proj) = (
                &mut self.session,
                &self.vars,
                &self.light,
                self.projection.as_ref(),
            );
            let (out, next) = std::thread::scope(|s| {
                let problem = &transfer.style;
                let h = s.spawn(move || problem.step(seed, STAGE_TRANSFER, it + 1));
                let out = build_inputs(vars, light, Some(&*transfer), proj, style.as_ref())
                    .and_then(|i| session.run(&i));
                (out, h.join().expect("prefetch thread"))
            });
            transfer.prefetched = Some(next);
            out?
        } else {
            let inputs = build_inputs(
                &self.vars,
                &self.light,
                self.transfer.as_ref(),
                self.projection.as_ref(),
                style.as_ref(),
            )?;
            self.session.run(&inputs)?
        };
        let t2 = Instant::now();
        let loss = out.scalar("loss")?;
        let grad = self.vars.gradient(&mut out)?;
        self.adam.update(&mut self.vars.data, &grad);
        let t3 = Instant::now();
        self.iteration += 1;
        Ok(StepTiming {
            style_s: (t1 - t0).as_secs_f64(),
            run_s: (t2 - t1).as_secs_f64(),
            update_s: (t3 - t2).as_secs_f64(),
            total_s: (t3 - t0).as_secs_f64(),
            loss,
        })
    }

    /// Write the inputs of the current iteration's graph run (raw little-endian files and an
    /// `index.json`), so the PyTorch reference (`models/mattransfer/bench.py`) times the same
    /// step on the same numbers. Also records the ORT loss of that run.
    pub fn dump_inputs(&mut self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir)?;
        let style = self.style_step(self.iteration);
        let mut index = Vec::new();
        {
            let inputs = build_inputs(
                &self.vars,
                &self.light,
                self.transfer.as_ref(),
                self.projection.as_ref(),
                style.as_ref(),
            )?;
            for (name, v) in &inputs {
                let file = format!("{name}.bin");
                let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join(&file))?);
                let (dtype, shape) = match v {
                    Input::F32(a) => {
                        for x in a.iter() {
                            f.write_all(&x.to_le_bytes())?;
                        }
                        ("float32", a.shape().to_vec())
                    }
                    Input::I64(a) => {
                        for x in a.iter() {
                            f.write_all(&x.to_le_bytes())?;
                        }
                        ("int64", a.shape().to_vec())
                    }
                };
                index.push(
                    serde_json::json!({"name": name, "dtype": dtype, "shape": shape, "file": file}),
                );
            }
        }
        // Not graph inputs: the target features and sampled target positions of every slot, so
        // the reference computes the target projections itself (the bench's rule covers the
        // whole map, so the positions are `arange`).
        if let Some(t) = &self.transfer {
            for (k, f) in t.style.targets[0].iter().enumerate() {
                let mut w = std::io::BufWriter::new(std::fs::File::create(
                    dir.join(format!("tgt_feat_{k}.bin")),
                )?);
                for x in &f.data {
                    w.write_all(&x.to_le_bytes())?;
                }
                let mut w = std::io::BufWriter::new(std::fs::File::create(
                    dir.join(format!("tgt_idx_{k}.bin")),
                )?);
                for i in 0..f.positions as i64 {
                    w.write_all(&i.to_le_bytes())?;
                }
                index.push(serde_json::json!({"name": format!("tgt_feat_{k}"), "dtype": "float32", "shape": [f.channels, f.positions], "file": format!("tgt_feat_{k}.bin"), "graph_input": false}));
                index.push(serde_json::json!({"name": format!("tgt_idx_{k}"), "dtype": "int64", "shape": [f.positions], "file": format!("tgt_idx_{k}.bin"), "graph_input": false}));
            }
        }
        let inputs = build_inputs(
            &self.vars,
            &self.light,
            self.transfer.as_ref(),
            self.projection.as_ref(),
            style.as_ref(),
        )?;
        let out = self.session.run(&inputs)?;
        let loss = out.scalar("loss")?;
        let doc = serde_json::json!({"graph": self.kind.graph(), "iteration": self.iteration, "ort_loss": loss, "inputs": index});
        std::fs::write(dir.join("index.json"), serde_json::to_vec_pretty(&doc)?)?;
        Ok(())
    }
}

/// Every input of one graph run, by name, as `JobRun::transfer_latent` / `projection` build them.
fn build_inputs<'a>(
    vars: &'a Variables,
    light: &'a LightInputs,
    transfer: Option<&'a TransferSide>,
    projection: Option<&'a ProjectionSide>,
    style: Option<&'a StyleStep>,
) -> anyhow::Result<Vec<(&'a str, Input<'a>)>> {
    let mut inputs = vars.inputs()?;
    inputs.extend(light.inputs());
    if let Some(t) = transfer {
        inputs.push(("content_target", Input::F32(t.content.view())));
        inputs.extend(style.context("style inputs")?.inputs()?);
        inputs.push(("style_weight", Input::f32(&t.sw, &[1])?));
        inputs.push(("content_weight", Input::f32(&t.cw, &[1])?));
        inputs.push((
            "style_layer_weights",
            Input::f32(&t.layer_w, &[t.layer_w.len()])?,
        ));
    }
    if let Some(p) = projection {
        inputs.push(("target_maps", view4(&p.target_maps)));
        for n in &p.target_names {
            inputs.push((n.as_str(), Input::F32(p.targets.0[n].view())));
        }
        inputs.push(("map_weights", Input::f32(&p.map_w, &[4])?));
        inputs.push(("vgg_weight", Input::f32(&p.vgg_w, &[1])?));
        inputs.push(("render_weight", Input::f32(&p.render_w, &[1])?));
    }
    Ok(inputs)
}

/// Peak resident set size of this process in KiB (`VmHWM`), 0 where /proc is unavailable.
pub fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}
