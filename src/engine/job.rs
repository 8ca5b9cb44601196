//! One job's optimisation: projection, transfer (latent or per-pixel), optional refinement,
//! with checkpoints, previews, cancellation and the best iterate kept.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use ndarray::{Array4, ArrayD, IxDyn};

use super::adam::Adam;
use super::checkpoint::Checkpoint;
use super::inputs::JobInputs;
use super::outputs::{self, Outputs as JobOutputs};
use super::sampling;
use super::style::{RuleRegions, SlotFeatures, StyleProblem, WrapShift};
use super::variables::Variables;
use crate::jobs::runner::{JobContext, JobControl, JobRunner, Progress, RunOutcome};
use crate::jobs::spec::{LightKind, LossKind, PriorKind, ResolvedSpec};
use crate::jobs::state::Phase;
use crate::material::{self, erosion_kernel, DecodeLimits};
use crate::runtime::{Bundle, GraphSession, Input, Outputs, SessionTuning, SlotInfo};

/// Write a checkpoint every this many iterations (and when stopping).
const CHECKPOINT_EVERY: u32 = 10;

const STAGE_PROJECTION: u64 = 1;
const STAGE_TRANSFER: u64 = 2;
const STAGE_REFINE: u64 = 3;
const STAGE_NOISE_INIT: u64 = 99;

/// Seam z from which a map counts as not tileable (an ordinary pixel boundary stays below it).
const SEAM_Z_TILES: f32 = 3.0;

/// Channels of albedo, normal, roughness and specular in a maps tensor.
const MAP_CHANNELS: [(usize, usize); 4] = [(0, 3), (3, 5), (5, 6), (6, 9)];

/// With `prepare.tileable`: which maps do not tile: a seam z of 3 or more, and a wrap-around step
/// larger than every step inside the map (`seam_excess` above 1). A map that tiles is left as it
/// is: its periodic component turns the wrap's mean jump into a ramp across the whole map, for a
/// normal map a tilt of the whole surface (a grout line cut in half along the border tilted the
/// edges of a tile sample by 0.38 in n_x). Judged once, at the job's output resolution, so the
/// 64 px stage and the refinement treat the same maps the same way.
fn non_tiling_maps(inputs: &JobInputs, spec: &ResolvedSpec, res: usize) -> [bool; 4] {
    if !spec.prepare.tileable {
        return [false; 4];
    }
    let judge_res = spec.refine.map_or(res, |r| r.resolution as usize);
    let maps = inputs.maps(judge_res, spec.normals.input);
    MAP_CHANNELS.map(|(lo, hi)| {
        let map = maps.slice(ndarray::s![.., lo..hi, .., ..]).to_owned();
        material::seam_z(&map) >= SEAM_Z_TILES && material::seam_excess(&map) > 1.0
    })
}

/// The engine behind `JobRunner`: owns its ORT sessions (opened on first use) for the life of
/// its worker thread.
pub struct EngineRunner {
    pub bundle: Arc<Bundle>,
    tuning: SessionTuning,
    sessions: HashMap<String, GraphSession>,
    pub limits: DecodeLimits,
}

/// Light as the five graph inputs.
#[derive(Clone)]
pub struct LightInputs {
    pub pos: [f32; 3],
    pub cam: [f32; 3],
    pub power: [f32; 3],
    pub size: [f32; 1],
    pub kind: [f32; 1],
}

impl LightInputs {
    pub fn from_spec(l: &crate::jobs::spec::Light) -> LightInputs {
        LightInputs {
            pos: l.position,
            cam: l.camera,
            power: l.power,
            size: [l.size],
            kind: [if l.kind == LightKind::Dir { 1.0 } else { 0.0 }],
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

pub fn view4(a: &Array4<f32>) -> Input<'_> {
    Input::F32(a.view().into_dyn())
}

pub fn to4(a: ArrayD<f32>) -> anyhow::Result<Array4<f32>> {
    a.into_dimensionality().context("expected a 4-D tensor")
}

impl EngineRunner {
    pub fn new(bundle: Arc<Bundle>, tuning: SessionTuning) -> anyhow::Result<EngineRunner> {
        let mut r = EngineRunner {
            bundle,
            tuning,
            sessions: HashMap::new(),
            limits: DecodeLimits::default(),
        };
        // Open the generator now: a worker whose runtime does not work says so before any job.
        let g = r.checkout("generator")?;
        r.checkin(g);
        Ok(r)
    }

    pub fn checkout(&mut self, name: &str) -> anyhow::Result<GraphSession> {
        match self.sessions.remove(name) {
            Some(s) => Ok(s),
            None => GraphSession::open_tuned(&self.bundle, name, &self.tuning),
        }
    }

    pub fn checkin(&mut self, s: GraphSession) {
        self.sessions.insert(s.name.clone(), s);
    }

    /// Run a forward graph once with a single maps/image input (plus light if it takes one).
    pub fn forward(&mut self, name: &str, inputs: &[(&str, Input<'_>)]) -> anyhow::Result<Outputs> {
        let mut s = self.checkout(name)?;
        let out = s.run(inputs);
        self.checkin(s);
        out
    }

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

    pub fn generate(&mut self, latent: &Variables) -> anyhow::Result<Array4<f32>> {
        to4(self.forward("generator", &latent.inputs()?)?.take("maps")?)
    }
}

impl JobRunner for EngineRunner {
    fn run(&mut self, ctx: &JobContext, ctl: &dyn JobControl) -> anyhow::Result<RunOutcome> {
        JobRun::new(self, ctx, ctl)?.run()
    }
}

/// What a stage ends with.
struct StageResult {
    best: Variables,
    summary: serde_json::Value,
    canceled: bool,
}

/// State carried in a checkpoint for the stage in progress.
struct Resume {
    stage: u64,
    iteration: u32,
    vars: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
    adam_step: u32,
    best: Vec<f32>,
    best_loss: f32,
    first_losses: BTreeMap<String, f32>,
    summaries: serde_json::Value,
}

struct JobRun<'a> {
    eng: &'a mut EngineRunner,
    ctx: &'a JobContext,
    ctl: &'a dyn JobControl,
    spec: ResolvedSpec,
    inputs: JobInputs,
    light: LightInputs,
    res: usize,
    resume: Option<Resume>,
    /// Summaries of the stages done so far, by stage name.
    summaries: serde_json::Map<String, serde_json::Value>,
    /// Which maps are made periodic before optimising (`non_tiling_maps`).
    periodic: [bool; 4],
    started: Instant,
}

impl<'a> JobRun<'a> {
    fn new(
        eng: &'a mut EngineRunner,
        ctx: &'a JobContext,
        ctl: &'a dyn JobControl,
    ) -> anyhow::Result<JobRun<'a>> {
        let spec = ctx.spec.clone();
        let inputs = JobInputs::load(&ctx.input_dir, spec.num_targets as usize, &eng.limits)?;
        let resume = if ctx.checkpoint_path.exists() {
            match load_resume(&ctx.checkpoint_path) {
                Ok(r) => Some(r),
                Err(e) => {
                    tracing::warn!(job = %ctx.id, error = %e, "checkpoint unreadable, starting over");
                    None
                }
            }
        } else {
            None
        };
        let summaries = resume
            .as_ref()
            .and_then(|r| r.summaries.as_object().cloned())
            .unwrap_or_default();
        let periodic = non_tiling_maps(&inputs, &spec, eng.bundle.info.resolution);
        Ok(JobRun {
            periodic,
            res: eng.bundle.info.resolution,
            light: LightInputs::from_spec(&spec.light),
            eng,
            ctx,
            ctl,
            spec,
            inputs,
            resume,
            summaries,
            started: Instant::now(),
        })
    }

    fn run(mut self) -> anyhow::Result<RunOutcome> {
        std::fs::create_dir_all(self.ctx.output_dir.join("previews"))?;
        let input_maps = self.prepared_maps(self.res);
        let resume_stage = self.resume.as_ref().map_or(0, |r| r.stage);

        // Stage 1 and 2: the result at the generator resolution.
        let maps = match self.spec.prior {
            PriorKind::Gan => {
                let projected = if resume_stage <= STAGE_PROJECTION {
                    let r = self.projection(&input_maps)?;
                    if r.canceled {
                        return Ok(RunOutcome::Canceled);
                    }
                    self.summaries.insert("projection".into(), r.summary);
                    r.best
                } else {
                    self.latent_shell()
                };
                let r = if resume_stage <= STAGE_TRANSFER {
                    Some(self.transfer_latent(&input_maps, projected)?)
                } else {
                    None
                };
                match r {
                    Some(r) if r.canceled => return Ok(RunOutcome::Canceled),
                    Some(r) => {
                        self.summaries.insert("transfer".into(), r.summary);
                        self.eng.generate(&r.best)?
                    }
                    None => Array4::zeros((1, 9, self.res, self.res)), // replaced by the refine checkpoint
                }
            }
            PriorKind::Pixel => {
                if resume_stage <= STAGE_TRANSFER {
                    let start = self.pixel_start(&input_maps)?;
                    let r = self.pixel_stage(&start, start.clone(), STAGE_TRANSFER)?;
                    if r.canceled {
                        return Ok(RunOutcome::Canceled);
                    }
                    self.summaries.insert("transfer".into(), r.summary);
                    maps_of(&r.best)?
                } else {
                    Array4::zeros((1, 9, self.res, self.res))
                }
            }
        };

        // Stage 3: optional per-pixel refinement at the refinement resolution.
        let maps = if let Some(refine) = self.spec.refine {
            let rres = self.eng.bundle.info.refine_resolution;
            anyhow::ensure!(
                refine.resolution as usize == rres,
                "the bundle refines at {rres} px only"
            );
            // Circular bilinear doubling keeps the result tileable on the way up.
            let mut start = maps;
            while start.shape()[3] < rres {
                start = material::upsample2x_circular(&start);
            }
            anyhow::ensure!(
                start.shape()[3] == rres,
                "refine resolution {rres} is not a power-of-two multiple of {}",
                self.res
            );
            let reference = self.pixel_start(&self.prepared_maps(rres))?;
            let r = self.pixel_stage(&reference, start, STAGE_REFINE)?;
            if r.canceled {
                return Ok(RunOutcome::Canceled);
            }
            self.summaries.insert("refine".into(), r.summary);
            maps_of(&r.best)?
        } else {
            maps
        };

        self.ctl.progress(&Progress {
            phase: Phase::Writing,
            iteration: 0,
            total: 0,
            losses: BTreeMap::new(),
        });
        let out = JobOutputs {
            dir: &self.ctx.output_dir,
            maps: &maps,
            input_maps: &self.inputs.maps(maps.shape()[3], self.spec.normals.input),
            spec: &self.spec,
            light: &self.light,
        };
        let (files, mut report) = outputs::write_all(self.eng, &out)?;
        report["stages"] = serde_json::Value::Object(self.summaries.clone());
        report["wall_seconds"] = serde_json::json!(self.started.elapsed().as_secs_f64());
        report["bundle"] = serde_json::json!(self.eng.bundle.info.name);
        std::fs::write(
            self.ctx.output_dir.join("report.json"),
            serde_json::to_vec_pretty(&report)?,
        )?;
        let mut files = files;
        files.push(crate::jobs::runner::ResultFile {
            name: "report.json".into(),
            media_type: "application/json".into(),
            kind: "report".into(),
        });
        let _ = std::fs::remove_file(&self.ctx.checkpoint_path);
        Ok(RunOutcome::Completed {
            files,
            summary: report,
        })
    }

    // -- inputs as the optimisation sees them ------------------------------------------------
    /// The input maps at `res`, each map in `self.periodic` replaced by its periodic component
    /// (see `non_tiling_maps`), so the result tiles even when the input does not.
    fn prepared_maps(&self, res: usize) -> Array4<f32> {
        let mut maps = self.inputs.maps(res, self.spec.normals.input);
        if self.periodic.iter().any(|&p| p) {
            for (&(lo, hi), _) in MAP_CHANNELS.iter().zip(self.periodic).filter(|(_, p)| *p) {
                let part = maps.slice(ndarray::s![.., lo..hi, .., ..]).to_owned();
                let periodic = material::periodic_component(&part).mapv(|v| v.clamp(-1.0, 1.0));
                maps.slice_mut(ndarray::s![.., lo..hi, .., ..])
                    .assign(&periodic);
            }
            material::renormalize_normals(&mut maps);
        }
        maps
    }

    /// Target photo `t` at `res` as the style loss sees it: with `even_lighting`, its own
    /// large-scale lighting replaced by the falloff the renderer gives a uniform material.
    fn target_image(&mut self, t: usize, res: usize) -> anyhow::Result<Array4<f32>> {
        let img = material::image_tensor(&self.inputs.targets[t], res);
        if !self.spec.prepare.even_lighting {
            return Ok(img);
        }
        // A uniform material with the input's mean albedo, roughness and specular, flat normal.
        let maps = self.prepared_maps(res);
        let mut flat = Array4::<f32>::zeros((1, 9, res, res));
        for c in [0, 1, 2, 5, 6, 7, 8] {
            let mean = maps.slice(ndarray::s![0, c, .., ..]).mean().unwrap_or(0.0);
            flat.slice_mut(ndarray::s![0, c, .., ..]).fill(mean);
        }
        let flat_render = self.eng.render(&flat, &self.light)?;
        Ok(material::relight_photo(&img, &flat_render))
    }

    /// Where a per-pixel stage starts and what it is held to: the prepared input, with its albedo
    /// moved to each rule's target colours when the spec asks (`match_colour`).
    fn pixel_start(&mut self, maps: &Array4<f32>) -> anyhow::Result<Array4<f32>> {
        let mut out = maps.clone();
        if !self.spec.prepare.match_colour {
            return Ok(out);
        }
        let res = maps.dim().3;
        let pixels = |img: &Array4<f32>, region: &[bool]| -> Vec<[f32; 3]> {
            (0..res * res)
                .filter(|&i| region[i])
                .map(|i| [0, 1, 2].map(|c| img[[0, c, i / res, i % res]]))
                .collect()
        };
        if self.spec.rules.is_empty() {
            let photo = self.target_image(0, res)?;
            let all = vec![true; res * res];
            let to = material::lab_stats(pixels(&photo, &all).into_iter());
            material::match_albedo(&mut out, &all, to);
            let rendered = self.eng.render(&out, &self.light)?;
            let seen = material::lab_stats(pixels(&rendered, &all).into_iter());
            material::match_albedo(&mut out, &all, material::correct_for_shading(to, seen));
            return Ok(out);
        }
        let mat = self
            .inputs
            .material_mask
            .clone()
            .context("rules need a material_mask")?;
        let mut matches = Vec::new();
        for rule in self.spec.rules.clone() {
            let t = rule.target as usize;
            let tmask = self
                .inputs
                .target_masks
                .get(&t)
                .with_context(|| format!("rule needs target_mask{t}"))?;
            let target_region = tmask
                .resize_nearest(res as u32, res as u32)
                .erode(rule.target_label, 1);
            let material_region = mat
                .resize_nearest(res as u32, res as u32)
                .erode(rule.material_label, 1);
            if target_region.iter().any(|&b| b) && material_region.iter().any(|&b| b) {
                let photo = self.target_image(t, res)?;
                matches.push((
                    material_region.clone(),
                    material::lab_stats(pixels(&photo, &target_region).into_iter()),
                ));
            }
        }
        for (region, to) in &matches {
            material::match_albedo(&mut out, region, *to);
        }
        // The photo shows albedo times shading: correct each region by how its rendering
        // under the job's light misses the photo's colours.
        let rendered = self.eng.render(&out, &self.light)?;
        for (region, to) in &matches {
            let seen = material::lab_stats(pixels(&rendered, region).into_iter());
            material::match_albedo(&mut out, region, material::correct_for_shading(*to, seen));
        }
        Ok(out)
    }

    /// A latent with the bundle's shapes; values come from a checkpoint.
    fn latent_shell(&self) -> Variables {
        let lat = &self.eng.bundle.info.latent;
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

    fn initial_latent(&self) -> anyhow::Result<Variables> {
        let lat = &self.eng.bundle.info.latent;
        let mut parts = vec![(
            lat.w_plus.name.clone(),
            dims(&lat.w_plus.shape),
            self.eng.bundle.latent_init()?,
        )];
        let mut rng = sampling::rng(self.spec.seed, STAGE_NOISE_INIT, 0);
        for n in &lat.noise {
            parts.push((
                n.name.clone(),
                dims(&n.shape),
                sampling::normal_vec(&mut rng, numel(&n.shape)),
            ));
        }
        Ok(Variables::new(parts))
    }

    // -- stages ------------------------------------------------------------------------------
    fn projection(&mut self, input_maps: &Array4<f32>) -> anyhow::Result<StageResult> {
        let p = self.spec.projection.clone();
        let start = self.initial_latent()?;
        let point = LightInputs::from_spec(&self.spec.light);
        // Constant targets of the projection loss.
        let mut fin = vec![("maps", view4(input_maps))];
        fin.extend(point.inputs());
        let targets = self.eng.forward("projection_features", &fin)?;
        let mut session = self.eng.checkout("projection")?;
        let target_names: Vec<String> = self
            .eng
            .bundle
            .graph("projection_features")?
            .outputs
            .iter()
            .map(|o| o.name.clone())
            .collect();
        let vgg_w = [p.vgg_weight];
        let render_w = [p.render_weight];
        let light = &self.light.clone();
        let iterations = p.iterations;
        let result = self.optimise(
            "projection",
            Phase::Projection,
            STAGE_PROJECTION,
            start,
            iterations,
            p.lr,
            [0.9, 0.999],
            Some(p.early_stop_loss),
            |vars, it| {
                // Normal weight annealed linearly from start to end over the stage.
                let t = if iterations > 1 {
                    it as f32 / (iterations - 1) as f32
                } else {
                    1.0
                };
                let wn = p.normal_weight_start + (p.normal_weight_end - p.normal_weight_start) * t;
                let map_w = [1.0, wn, 1.0, 1.0];
                let mut inputs = vars.inputs()?;
                inputs.push(("target_maps", view4(input_maps)));
                for n in &target_names {
                    inputs.push((n.as_str(), Input::F32(targets.0[n].view())));
                }
                inputs.extend(light.inputs());
                inputs.push(("map_weights", Input::f32(&map_w, &[4])?));
                inputs.push(("vgg_weight", Input::f32(&vgg_w, &[1])?));
                inputs.push(("render_weight", Input::f32(&render_w, &[1])?));
                session.run(&inputs)
            },
            |_| {},
        );
        self.eng.checkin(session);
        result
    }

    fn transfer_latent(
        &mut self,
        input_maps: &Array4<f32>,
        start: Variables,
    ) -> anyhow::Result<StageResult> {
        let res = self.res;
        let content = self
            .eng
            .forward(
                &format!("content_features_{res}"),
                &[("maps", view4(input_maps))],
            )?
            .take("content")?;
        let slots = self.eng.bundle.info.style_slots.clone();
        let style = self.style_problem(res, &slots)?;
        let graph = self.eng.bundle.rule_variant(
            "transfer_",
            self.spec.loss.as_str(),
            style.rules.len(),
        )?;
        let rules = self.eng.bundle.graph(&graph)?.max_rules.unwrap_or(1);
        let style = StyleProblem {
            graph_rules: rules,
            ..style
        };
        let mut session = self.eng.checkout(&graph)?;
        let t = self.spec.transfer.clone();
        let w = self.spec.weights.clone();
        let (sw, cw) = ([w.style], [w.content]);
        let light = &self.light.clone();
        let seed = self.spec.seed;
        let result = self.optimise(
            "transfer",
            Phase::Transfer,
            STAGE_TRANSFER,
            start,
            t.iterations,
            t.lr,
            t.betas,
            None,
            |vars, it| {
                let step = style.step(seed, STAGE_TRANSFER, it as u64);
                let mut inputs = vars.inputs()?;
                inputs.extend(light.inputs());
                inputs.push(("content_target", Input::F32(content.view())));
                inputs.extend(step.inputs()?);
                inputs.extend(loss_weight_inputs(&sw, &cw, &w.style_layers)?);
                session.run(&inputs)
            },
            |_| {},
        );
        self.eng.checkin(session);
        result
    }

    /// Per-pixel optimisation of the maps: the `pixel` prior at the generator resolution
    /// (`stage` = transfer) or the refinement at the refinement resolution.
    fn pixel_stage(
        &mut self,
        reference: &Array4<f32>,
        start: Array4<f32>,
        stage: u64,
    ) -> anyhow::Result<StageResult> {
        let res = start.shape()[3];
        let (prefix, phase, name, iterations, lr, betas) = if stage == STAGE_REFINE {
            let r = self
                .spec
                .refine
                .context("refine stage without refine parameters")?;
            (
                "refine_",
                Phase::Refine,
                "refine",
                r.iterations,
                r.lr,
                [0.9, 0.999],
            )
        } else {
            let t = &self.spec.transfer;
            (
                "pixel_",
                Phase::Transfer,
                "transfer",
                t.iterations,
                t.lr,
                t.betas,
            )
        };
        let content = self
            .eng
            .forward(
                &format!("content_features_circular_{res}"),
                &[("maps", view4(reference))],
            )?
            .take("content")?;
        let slots = if res == self.res {
            self.eng.bundle.info.style_slots.clone()
        } else {
            self.eng.bundle.info.refine_style_slots.clone()
        };
        let style = self.style_problem(res, &slots)?;
        let graph =
            self.eng
                .bundle
                .rule_variant(prefix, self.spec.loss.as_str(), style.rules.len())?;
        let rules = self.eng.bundle.graph(&graph)?.max_rules.unwrap_or(1);
        let style = StyleProblem {
            graph_rules: rules,
            ..style
        };
        let mut session = self.eng.checkout(&graph)?;
        let w = self.spec.weights.clone();
        let (sw, cw, rw, smw) = ([w.style], [w.content], [w.reference], [w.normal_smoothness]);
        let light = &self.light.clone();
        let seed = self.spec.seed;
        let multiple = self.eng.bundle.info.sampling.pixel_shift_multiple;
        let shape = start.shape().to_vec();
        let plane = res * res;
        // Resuming this stage, `start` is a placeholder (the previous stage did not run again);
        // the checkpoint holds the maps, the specular kept below included.
        let start = match self.resume.as_ref().filter(|r| r.stage == stage) {
            Some(r) if r.vars.len() == start.len() => {
                Array4::from_shape_vec(start.raw_dim(), r.vars.clone())?
            }
            _ => start,
        };
        // The specular map is not optimised per pixel: under one light a photo cannot tell F0
        // from albedo, and a free per-channel F0 paints coloured highlights.
        let specular: Vec<f32> = start
            .slice(ndarray::s![0, 6..9, .., ..])
            .iter()
            .copied()
            .collect();
        // No normal leans further than the input's steepest (within 0.7..0.95): see `limit_tilt`.
        let max_tilt = material::steepest_tilt(reference).clamp(0.7, 0.95);
        let vars = Variables::new(vec![(
            "maps".into(),
            shape,
            start.into_raw_vec_and_offset().0,
        )]);
        let result = self.optimise(
            name,
            phase,
            stage,
            vars,
            iterations,
            lr,
            betas,
            None,
            |vars, it| {
                // A new origin each step, so no pixel is always next to the rendering's border.
                let shift = WrapShift::draw(seed, stage, it as u64, res, multiple);
                let step = style.step_in_view(seed, stage, it as u64, Some(shift));
                let shift = shift.input();
                let mut inputs = vars.inputs()?;
                inputs.push(("reference_maps", view4(reference)));
                inputs.extend(light.inputs());
                inputs.push(("content_target", Input::F32(content.view())));
                inputs.extend(step.inputs()?);
                inputs.extend(loss_weight_inputs(&sw, &cw, &w.style_layers)?);
                inputs.push(("reference_weight", Input::f32(&rw, &[1])?));
                inputs.push(("smooth_weight", Input::f32(&smw, &[1])?));
                inputs.push(("shift", Input::i64(&shift, &[2])?));
                session.run(&inputs)
            },
            |x| {
                // Maps stay in their value range.
                for v in x.iter_mut() {
                    *v = v.clamp(-1.0, 1.0);
                }
                let (nx, ny) = x[3 * plane..5 * plane].split_at_mut(plane);
                material::limit_tilt(nx, ny, max_tilt);
                x[6 * plane..9 * plane].copy_from_slice(&specular);
            },
        );
        self.eng.checkin(session);
        result
    }

    /// Target features per slot and the rules' regions at every slot.
    fn style_problem(&mut self, res: usize, slots: &[SlotInfo]) -> anyhow::Result<StyleProblem> {
        let mut targets = Vec::new();
        for t in 0..self.inputs.targets.len() {
            let img = self.target_image(t, res)?;
            let mut out = self
                .eng
                .forward(&format!("style_features_{res}"), &[("image", view4(&img))])?;
            let mut per_slot = Vec::new();
            for s in slots {
                let a = out.take(&format!("style_{}", s.index))?;
                per_slot.push(SlotFeatures {
                    channels: s.channels,
                    positions: s.height * s.width,
                    data: a.into_raw_vec_and_offset().0,
                });
            }
            targets.push(per_slot);
        }
        let kernel = erosion_kernel(res);
        let mut rules = Vec::new();
        if self.spec.rules.is_empty() {
            rules.push(RuleRegions {
                target: 0,
                regions: slots
                    .iter()
                    .map(|s| {
                        let all: Vec<i64> = (0..(s.height * s.width) as i64).collect();
                        Some((all.clone(), all))
                    })
                    .collect(),
            });
        } else {
            let mat = self
                .inputs
                .material_mask
                .as_ref()
                .context("rules need a material_mask")?;
            for rule in &self.spec.rules {
                let t = rule.target as usize;
                let tmask = self
                    .inputs
                    .target_masks
                    .get(&t)
                    .with_context(|| format!("rule needs target_mask{t}"))?;
                let regions = slots
                    .iter()
                    .map(|s| {
                        let m = mat.region_indices(
                            rule.material_label,
                            s.width as u32,
                            s.height as u32,
                            kernel,
                        );
                        let g = tmask.region_indices(
                            rule.target_label,
                            s.width as u32,
                            s.height as u32,
                            kernel,
                        );
                        (!m.is_empty() && !g.is_empty()).then_some((m, g))
                    })
                    .collect();
                rules.push(RuleRegions { target: t, regions });
            }
        }
        Ok(StyleProblem {
            slots: slots.to_vec(),
            targets,
            rules,
            graph_rules: 1,
            sort_targets: self.spec.loss == LossKind::Wasserstein,
        })
    }

    /// The optimisation loop shared by every stage: Adam, best iterate, progress, previews,
    /// checkpoints, cancellation, resume.
    #[allow(clippy::too_many_arguments)]
    fn optimise(
        &mut self,
        name: &str,
        phase: Phase,
        stage: u64,
        start: Variables,
        iterations: u32,
        lr: f32,
        betas: [f32; 2],
        early_stop: Option<f32>,
        mut eval: impl FnMut(&Variables, u32) -> anyhow::Result<Outputs>,
        mut project: impl FnMut(&mut [f32]),
    ) -> anyhow::Result<StageResult> {
        let mut vars = start;
        // Maps optimised per pixel share one second moment (see `Adam::shared`); latents do not.
        let per_pixel = vars.names.len() == 1 && vars.names[0] == "maps";
        let mut adam = if per_pixel {
            Adam::shared(vars.data.len(), lr, betas[0], betas[1])
        } else {
            Adam::new(vars.data.len(), lr, betas[0], betas[1])
        };
        let mut best = vars.data.clone();
        let mut best_loss = f32::INFINITY;
        let mut first: BTreeMap<String, f32> = BTreeMap::new();
        let mut it0 = 0;
        if let Some(r) = self.resume.take_if(|r| r.stage == stage) {
            anyhow::ensure!(
                r.vars.len() == vars.data.len(),
                "checkpoint does not fit this stage"
            );
            anyhow::ensure!(
                r.v.len() == adam.v.len(),
                "checkpoint's optimiser state does not fit this stage"
            );
            vars.data = r.vars;
            adam.m = r.m;
            adam.v = r.v;
            adam.step = r.adam_step;
            best = r.best;
            best_loss = r.best_loss;
            first = r.first_losses;
            it0 = r.iteration;
            tracing::info!(job = %self.ctx.id, stage = name, iteration = it0, "resuming from checkpoint");
        }
        let mut last: BTreeMap<String, f32> = BTreeMap::new();
        let t0 = Instant::now();
        let mut it = it0;
        let mut stopped_early = false;
        while it < iterations {
            if self.ctl.is_canceled() {
                self.save(stage, it, &vars, &adam, &best, best_loss, &first)?;
                return Ok(StageResult {
                    best: vars,
                    summary: serde_json::Value::Null,
                    canceled: true,
                });
            }
            let mut out = eval(&vars, it)?;
            let loss = out.scalar("loss")?;
            last = scalar_terms(&out);
            if first.is_empty() {
                first = last.clone();
            }
            if loss.is_finite() && loss < best_loss {
                best_loss = loss;
                best.copy_from_slice(&vars.data);
            }
            let grad = vars.gradient(&mut out)?;
            adam.update(&mut vars.data, &grad);
            project(&mut vars.data);
            it += 1;
            self.ctl.progress(&Progress {
                phase,
                iteration: it,
                total: iterations,
                losses: last.clone(),
            });
            let every = self.spec.preview_every;
            if every > 0 && (it % every == 0 || it == iterations) {
                self.preview(name, it, &vars)?;
            }
            if it % CHECKPOINT_EVERY == 0 && it < iterations {
                self.save(stage, it, &vars, &adam, &best, best_loss, &first)?;
            }
            if early_stop.is_some_and(|e| loss < e) {
                stopped_early = true;
                break;
            }
        }
        if !best_loss.is_finite() {
            if iterations > 0 {
                bail!("{name}: the loss was never finite");
            }
            best.copy_from_slice(&vars.data);
        }
        let mut best_vars = vars.clone();
        best_vars.data = best;
        let secs = t0.elapsed().as_secs_f64();
        let done = it - it0;
        let summary = serde_json::json!({
            "iterations": it,
            "iterations_this_run": done,
            "seconds_this_run": secs,
            "seconds_per_iteration": if done > 0 { secs / done as f64 } else { 0.0 },
            "stopped_early": stopped_early,
            "first_losses": first,
            "last_losses": last,
            "best_loss": best_loss,
        });
        // The next stage starts from here; a checkpoint at its iteration 0 follows.
        self.summaries.insert(name.to_string(), summary.clone());
        Ok(StageResult {
            best: best_vars,
            summary,
            canceled: false,
        })
    }

    fn preview(&mut self, name: &str, it: u32, vars: &Variables) -> anyhow::Result<()> {
        let maps = if vars.names.len() == 1 && vars.names[0] == "maps" {
            maps_of(vars)?
        } else {
            self.eng.generate(vars)?
        };
        let img = self.eng.render(&maps, &self.light)?;
        let file = format!("previews/{name}_{it:04}.png");
        let path = self.ctx.output_dir.join(&file);
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, material::try_encode_rgb_png8(&img)?)?;
        std::fs::rename(&tmp, &path)?;
        self.ctl.preview_ready(&file);
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn save(
        &self,
        stage: u64,
        it: u32,
        vars: &Variables,
        adam: &Adam,
        best: &[f32],
        best_loss: f32,
        first: &BTreeMap<String, f32>,
    ) -> anyhow::Result<()> {
        let mut arrays = BTreeMap::new();
        arrays.insert("vars".to_string(), vars.data.clone());
        arrays.insert("m".to_string(), adam.m.clone());
        arrays.insert("v".to_string(), adam.v.clone());
        arrays.insert("best".to_string(), best.to_vec());
        let meta = serde_json::json!({
            "stage": stage, "iteration": it, "adam_step": adam.step,
            "best_loss": if best_loss.is_finite() { Some(best_loss) } else { None },
            "first_losses": first, "summaries": self.summaries,
        });
        Checkpoint { meta, arrays }.save(&self.ctx.checkpoint_path)
    }
}

fn load_resume(path: &std::path::Path) -> anyhow::Result<Resume> {
    let mut c = Checkpoint::load(path)?;
    let m = &c.meta;
    let get = |k: &str| {
        m.get(k)
            .with_context(|| format!("checkpoint meta lacks {k}"))
    };
    Ok(Resume {
        stage: get("stage")?.as_u64().context("stage")?,
        iteration: get("iteration")?.as_u64().context("iteration")? as u32,
        adam_step: get("adam_step")?.as_u64().context("adam_step")? as u32,
        best_loss: m
            .get("best_loss")
            .and_then(|v| v.as_f64())
            .map_or(f32::INFINITY, |v| v as f32),
        first_losses: serde_json::from_value(get("first_losses")?.clone())?,
        summaries: m
            .get("summaries")
            .cloned()
            .unwrap_or(serde_json::Value::Null),
        vars: c.arrays.remove("vars").context("vars")?,
        m: c.arrays.remove("m").context("m")?,
        v: c.arrays.remove("v").context("v")?,
        best: c.arrays.remove("best").context("best")?,
    })
}

/// The loss weights every transfer and per-pixel graph takes.
fn loss_weight_inputs<'w>(
    style: &'w [f32; 1],
    content: &'w [f32; 1],
    layers: &'w [f32],
) -> anyhow::Result<[(&'static str, Input<'w>); 3]> {
    Ok([
        ("style_weight", Input::f32(style, &[1])?),
        ("content_weight", Input::f32(content, &[1])?),
        ("style_layer_weights", Input::f32(layers, &[layers.len()])?),
    ])
}

fn scalar_terms(out: &Outputs) -> BTreeMap<String, f32> {
    out.0
        .iter()
        .filter(|(k, a)| !k.starts_with("grad_") && a.ndim() == 0)
        .map(|(k, a)| (k.clone(), a.iter().next().copied().unwrap_or(f32::NAN)))
        .collect()
}

fn maps_of(v: &Variables) -> anyhow::Result<Array4<f32>> {
    let data = v.part_by_name("maps").context("no maps variable")?.to_vec();
    let s = &v.shapes[0];
    Ok(ArrayD::from_shape_vec(IxDyn(s), data)?.into_dimensionality()?)
}

fn dims(shape: &[i64]) -> Vec<usize> {
    shape.iter().map(|&d| d as usize).collect()
}

fn numel(shape: &[i64]) -> usize {
    shape.iter().product::<i64>() as usize
}
