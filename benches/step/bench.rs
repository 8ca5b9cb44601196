//! One engine step outside a job, timed: the engine's own `Step` (the one a job's stage runs)
//! with inputs made from the bundle alone.
//!
//! The spec is the bundle's defaults resolved as for a job with the latent prior and the sliced
//! Wasserstein loss. The input maps and the target rendering come from the bundle's generator
//! at other seeds; a bundle exported with only the step graphs (`deploy/bench.sh`'s bench
//! bundles) gets random maps and features instead.

use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use ndarray::{Array4, ArrayD};

use material_transfer::engine::adam::Adam;
use material_transfer::engine::graphs::{view4, Graphs};
use material_transfer::engine::light::LightInputs;
use material_transfer::engine::step::{ProjectionStep, Step, TransferStep};
use material_transfer::engine::style::{RuleRegions, SlotFeatures, StyleProblem};
use material_transfer::engine::variables::Variables;
use material_transfer::engine::{latent, sampling};
use material_transfer::job::spec::{self, Defaults, InputSummary, JobSpec, LossKind, PriorKind};
use material_transfer::job::ResolvedSpec;
use material_transfer::runtime::{Bundle, GraphSession, Input, Outputs, SessionTuning};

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
}

/// Seconds spent in each part of one step.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepTiming {
    /// What changes per iteration: directions, resampling, target projections and their sort
    /// (0 when they were prefetched while the previous graph run was in flight).
    pub style_s: f64,
    /// Input binding, the ORT run and output extraction.
    pub run_s: f64,
    /// Gradient gather and the Adam update.
    pub update_s: f64,
    pub total_s: f64,
    pub loss: f32,
}

pub struct StepBench<S: Step> {
    pub step: S,
    session: GraphSession,
    vars: Variables,
    adam: Adam,
    iteration: u32,
    /// Compute iteration t+1's varying inputs on a second thread while ORT runs iteration t.
    pub pipeline: bool,
    prefetched: Option<S::Varying>,
}

/// The spec a job with the bundle's defaults runs, on the latent with sliced Wasserstein.
fn default_spec(bundle: &Bundle, seed: u64) -> anyhow::Result<ResolvedSpec> {
    let defaults = Defaults::from_manifest(&bundle.manifest)?;
    let asked = JobSpec {
        prior: Some(PriorKind::Gan),
        loss: Some(LossKind::Wasserstein),
        seed: Some(seed),
        ..JobSpec::default()
    };
    let inputs = InputSummary {
        num_targets: 1,
        ..InputSummary::default()
    };
    Ok(spec::resolve(&asked, &defaults, &inputs, || seed)?)
}

/// Another material: the initial latent with W+ moved by 0.5 N(0, 1) (noise alone may not
/// change an untrained generator's output).
fn perturbed_latent(bundle: &Bundle, seed: u64) -> anyhow::Result<Variables> {
    let mut v = latent::initial(bundle, seed)?;
    let n = v.part(0).len();
    let mut rng = sampling::rng(seed, 98, 0);
    let d = sampling::normal_vec(&mut rng, n);
    for (x, e) in v.data[..n].iter_mut().zip(d) {
        *x += 0.5 * e;
    }
    Ok(v)
}

fn pseudo_maps(res: usize, seed: u64) -> Array4<f32> {
    let mut rng = sampling::rng(seed, 601, 0);
    let v: Vec<f32> = sampling::normal_vec(&mut rng, 9 * res * res)
        .into_iter()
        .map(|x| 0.6 * x.tanh())
        .collect();
    Array4::from_shape_vec((1, 9, res, res), v).expect("maps shape")
}

/// ReLU-like random values in the shape of `graph`'s input `input`.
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

/// What the step's constant inputs are made from: the material, a target rendering, the spec.
struct Sources {
    graphs: Graphs,
    spec: ResolvedSpec,
    light: LightInputs,
    input_maps: Array4<f32>,
    target_maps: Array4<f32>,
    seed: u64,
}

impl Sources {
    fn new(bundle: &Arc<Bundle>, tuning: &SessionTuning, seed: u64) -> anyhow::Result<Sources> {
        material_transfer::runtime::ort_env::init()?;
        let spec = default_spec(bundle, seed)?;
        // The forward graphs write no ORT profile: only the timed step's does.
        let tuning = SessionTuning {
            profile: None,
            ..tuning.clone()
        };
        let mut graphs = Graphs::new(bundle.clone(), tuning);
        let res = bundle.info.resolution;
        let (input_maps, target_maps) = match bundle.graph("generator") {
            Ok(_) => (
                graphs.generate(&perturbed_latent(bundle, seed + 1000)?)?,
                graphs.generate(&perturbed_latent(bundle, seed + 2000)?)?,
            ),
            Err(_) => (pseudo_maps(res, seed + 1000), pseudo_maps(res, seed + 2000)),
        };
        Ok(Sources {
            light: LightInputs::from_spec(&spec.light),
            graphs,
            spec,
            input_maps,
            target_maps,
            seed,
        })
    }

    fn bundle(&self) -> Arc<Bundle> {
        self.graphs.bundle.clone()
    }

    /// The transfer step on one rule over the whole map.
    fn transfer(&mut self) -> anyhow::Result<TransferStep> {
        let bundle = self.bundle();
        let res = bundle.info.resolution;
        let content = self
            .graphs
            .forward(
                &format!("content_features_{res}"),
                &[("maps", view4(&self.input_maps))],
            )
            .and_then(|mut o| o.take("content"))
            .or_else(|_| zeros_like_input(&bundle, "transfer_wasserstein_r1", "content_target"))?;
        let slots = bundle.info.style_slots.clone();
        let features = self
            .graphs
            .render(&self.target_maps, &self.light)
            .and_then(|img| {
                self.graphs
                    .forward(&format!("style_features_{res}"), &[("image", view4(&img))])
            });
        let target = match features {
            Ok(mut out) => SlotFeatures::from_outputs(&mut out, &slots)?,
            // A bench bundle without the forward graphs: ReLU-like random features.
            Err(_) => slots
                .iter()
                .enumerate()
                .map(|(k, s)| {
                    let mut rng = sampling::rng(self.seed, 500 + k as u64, 0);
                    let data = sampling::normal_vec(&mut rng, s.channels * s.height * s.width)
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
        let style = StyleProblem {
            rules: vec![RuleRegions::whole(0, &slots)],
            slots,
            targets: vec![target],
            graph_rules: 1,
            sort_targets: true,
        };
        Ok(TransferStep::new(&bundle, &self.spec, content, style)?)
    }

    /// The projection step towards the input maps.
    fn projection(&mut self) -> anyhow::Result<ProjectionStep> {
        let bundle = self.bundle();
        let mut inputs = vec![("maps", view4(&self.input_maps))];
        inputs.extend(self.light.inputs());
        let targets = match self.graphs.forward("projection_features", &inputs) {
            Ok(t) => t,
            // A bench bundle without the graph: random targets for every other input.
            Err(_) => {
                let info = bundle.graph("projection")?;
                let latent = &bundle.info.latent;
                let own: Vec<&str> = std::iter::once(latent.w_plus.name.as_str())
                    .chain(latent.noise.iter().map(|n| n.name.as_str()))
                    .chain([
                        "target_maps",
                        "light_pos",
                        "camera_pos",
                        "light_power",
                        "plane_size",
                        "light_kind",
                        "map_weights",
                        "vgg_weight",
                        "render_weight",
                    ])
                    .collect();
                let mut m = std::collections::HashMap::new();
                for i in info
                    .inputs
                    .iter()
                    .filter(|i| !own.contains(&i.name.as_str()))
                {
                    m.insert(
                        i.name.clone(),
                        zeros_like_input(&bundle, "projection", &i.name)?,
                    );
                }
                Outputs(m)
            }
        };
        Ok(ProjectionStep::new(
            self.input_maps.clone(),
            targets,
            &self.spec,
        ))
    }
}

/// The transfer step of seed `seed`, ready to time.
pub fn transfer(
    bundle: &Arc<Bundle>,
    tuning: &SessionTuning,
    seed: u64,
) -> anyhow::Result<StepBench<TransferStep>> {
    let mut src = Sources::new(bundle, tuning, seed)?;
    let step = src.transfer()?;
    let t = &src.spec.transfer;
    StepBench::new(bundle, step, tuning, seed, t.lr, t.betas)
}

/// The projection step of seed `seed`, ready to time.
pub fn projection(
    bundle: &Arc<Bundle>,
    tuning: &SessionTuning,
    seed: u64,
) -> anyhow::Result<StepBench<ProjectionStep>> {
    let mut src = Sources::new(bundle, tuning, seed)?;
    let step = src.projection()?;
    let lr = src.spec.projection.lr;
    StepBench::new(bundle, step, tuning, seed, lr, [0.9, 0.999])
}

impl<S: Step + Send + Sync> StepBench<S> {
    fn new(
        bundle: &Bundle,
        step: S,
        tuning: &SessionTuning,
        seed: u64,
        lr: f32,
        betas: [f32; 2],
    ) -> anyhow::Result<StepBench<S>> {
        let session = GraphSession::open_tuned(bundle, step.graph(), tuning)?;
        let vars = latent::initial(bundle, seed)?;
        Ok(StepBench {
            adam: Adam::for_variables(&vars, lr, betas),
            step,
            session,
            vars,
            iteration: 0,
            pipeline: false,
            prefetched: None,
        })
    }

    /// One optimisation step as a job's stage runs it: varying inputs, graph run, gradient,
    /// Adam.
    pub fn step(&mut self) -> anyhow::Result<StepTiming> {
        let t0 = Instant::now();
        let it = self.iteration;
        let varying = match self.prefetched.take() {
            Some(v) => v,
            None => self.step.varying(it),
        };
        let t1 = Instant::now();
        let mut out = if self.pipeline {
            let (step, session, vars) = (&self.step, &mut self.session, &self.vars);
            let (out, next) = std::thread::scope(|s| {
                let h = s.spawn(move || step.varying(it + 1));
                let out = step.run(session, vars, &varying);
                (out, h.join().expect("prefetch thread"))
            });
            self.prefetched = Some(next);
            out?
        } else {
            self.step.run(&mut self.session, &self.vars, &varying)?
        };
        let t2 = Instant::now();
        let loss = out.scalar("loss")?;
        self.step.update(&mut self.vars, &mut self.adam, &mut out)?;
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
    /// `index.json`), so the PyTorch reference (`models/mattransfer/evaluation/bench.py`) times the
    /// same step on the same numbers; `extra` adds files that are not graph inputs. Also records
    /// the ORT loss of that run.
    pub fn dump_inputs(
        &mut self,
        dir: &Path,
        extra: impl FnOnce(&S, &Path) -> anyhow::Result<Vec<serde_json::Value>>,
    ) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir)?;
        let varying = self.step.varying(self.iteration);
        let inputs = self.step.inputs(&self.vars, &varying)?;
        let mut index = Vec::new();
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
        index.extend(extra(&self.step, dir)?);
        let out = self.session.run(&inputs)?;
        let loss = out.scalar("loss")?;
        let doc = serde_json::json!({"graph": self.step.graph(), "iteration": self.iteration, "ort_loss": loss, "inputs": index});
        std::fs::write(dir.join("index.json"), serde_json::to_vec_pretty(&doc)?)?;
        Ok(())
    }
}

/// Not graph inputs: the target features and sampled target positions of every slot, so the
/// reference computes the target projections itself (the bench's rule covers the whole map, so
/// the positions are `arange`).
pub fn dump_style_targets(
    step: &TransferStep,
    dir: &Path,
) -> anyhow::Result<Vec<serde_json::Value>> {
    let mut index = Vec::new();
    for (k, f) in step.style.targets[0].iter().enumerate() {
        let mut w = std::io::BufWriter::new(std::fs::File::create(
            dir.join(format!("tgt_feat_{k}.bin")),
        )?);
        for x in &f.data {
            w.write_all(&x.to_le_bytes())?;
        }
        let mut w =
            std::io::BufWriter::new(std::fs::File::create(dir.join(format!("tgt_idx_{k}.bin")))?);
        for i in 0..f.positions as i64 {
            w.write_all(&i.to_le_bytes())?;
        }
        index.push(serde_json::json!({"name": format!("tgt_feat_{k}"), "dtype": "float32", "shape": [f.channels, f.positions], "file": format!("tgt_feat_{k}.bin"), "graph_input": false}));
        index.push(serde_json::json!({"name": format!("tgt_idx_{k}"), "dtype": "int64", "shape": [f.positions], "file": format!("tgt_idx_{k}.bin"), "graph_input": false}));
    }
    Ok(index)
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
