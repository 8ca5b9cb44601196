//! One job's run: its stages in order (projection and transfer on the latent, or transfer per
//! pixel; then the optional refinement), resumed from a checkpoint, and its outputs written.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{anyhow, Context};
use ndarray::Array4;

use super::checkpoint::Resume;
use super::graphs::{view4, Graphs};
use super::inputs::{JobInputs, MapImages};
use super::latent;
use super::optimise::{StagePlan, StageResult};
use super::outputs::{self, Outputs as JobOutputs};
use super::prepare::Prepared;
use super::quality;
use super::rss;
use super::step::{PixelStep, PixelTargets, ProjectionStep, Stage, TransferStep};
use super::variables::Variables;
use crate::job::spec::PriorKind;
use crate::job::{
    Fault, JobContext, JobControl, Phase, Progress, ResultFile, RunError, RunOutcome,
};
use crate::material::{self, DecodeLimits};

pub(super) struct JobRun<'a> {
    pub(super) graphs: &'a mut Graphs,
    pub(super) ctx: &'a JobContext,
    pub(super) ctl: &'a dyn JobControl,
    pub(super) prepared: Prepared<'a>,
    /// The generator resolution.
    res: usize,
    /// What the inputs were decoded with; the full-size maps are read with the output's side.
    limits: DecodeLimits,
    pub(super) resume: Option<Resume>,
    /// Summaries of the stages done so far, by stage name.
    pub(super) summaries: serde_json::Map<String, serde_json::Value>,
    started: Instant,
}

impl<'a> JobRun<'a> {
    pub(super) fn new(
        graphs: &'a mut Graphs,
        limits: &DecodeLimits,
        ctx: &'a JobContext,
        ctl: &'a dyn JobControl,
    ) -> Result<JobRun<'a>, RunError> {
        let spec = &ctx.spec;
        let inputs = JobInputs::load(&ctx.input_dir, spec.num_targets as usize, limits)?;
        let resume = if ctx.checkpoint_path.exists() {
            match Resume::load(&ctx.checkpoint_path) {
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
        let res = graphs.bundle.info.resolution;
        Ok(JobRun {
            prepared: Prepared::new(inputs, spec, res),
            res,
            limits: *limits,
            graphs,
            ctx,
            ctl,
            resume,
            summaries,
            started: Instant::now(),
        })
    }

    pub(super) fn run(mut self) -> Result<RunOutcome, RunError> {
        let spec = &self.ctx.spec;
        std::fs::create_dir_all(self.ctx.output_dir.join("previews"))?;
        let input_maps = self.prepared.maps(self.res);
        let resume_stage = self.resume.as_ref().map_or(0, |r| r.stage);

        // Stage 1 and 2: the result at the generator resolution.
        let maps = match spec.prior {
            PriorKind::Gan => {
                let projected = if resume_stage <= Stage::Projection.id() {
                    let r = self.projection(&input_maps)?;
                    if r.canceled {
                        return Ok(RunOutcome::Canceled);
                    }
                    self.summaries.insert("projection".into(), r.summary);
                    r.best
                } else {
                    latent::shell(&self.graphs.bundle)
                };
                let r = if resume_stage <= Stage::Transfer.id() {
                    Some(self.transfer_latent(&input_maps, projected)?)
                } else {
                    None
                };
                match r {
                    Some(r) if r.canceled => return Ok(RunOutcome::Canceled),
                    Some(r) => {
                        self.summaries.insert("transfer".into(), r.summary);
                        self.graphs.generate(&r.best)?
                    }
                    None => Array4::zeros((1, 9, self.res, self.res)), // replaced by the refine checkpoint
                }
            }
            PriorKind::Pixel => {
                if resume_stage <= Stage::Transfer.id() {
                    let start = self.prepared.pixel_start(self.graphs, &input_maps)?;
                    let r = self.pixel_stage(&start, start.clone(), Stage::Transfer)?;
                    if r.canceled {
                        return Ok(RunOutcome::Canceled);
                    }
                    self.summaries.insert("transfer".into(), r.summary);
                    r.best.to_maps()?
                } else {
                    Array4::zeros((1, 9, self.res, self.res))
                }
            }
        };

        // Stage 3: optional per-pixel refinement at the refinement resolution.
        let maps = if let Some(refine) = spec.refine {
            let rres = refine.resolution as usize;
            let offered = self.graphs.bundle.refine_resolutions();
            if !offered.contains(&rres) {
                return Err(RunError::Input(anyhow!(
                    "the bundle refines at {offered:?} px, not {rres}"
                )));
            }
            // Circular bilinear doubling keeps the result tileable on the way up.
            let mut start = maps;
            while start.shape()[3] < rres {
                start = material::upsample2x_circular(&start);
            }
            if start.shape()[3] != rres {
                return Err(RunError::Input(anyhow!(
                    "refine resolution {rres} is not a power-of-two multiple of {}",
                    self.res
                )));
            }
            let prepared = self.prepared.maps(rres);
            let reference = self.prepared.pixel_start(self.graphs, &prepared)?;
            let r = self.pixel_stage(&reference, start, Stage::Refine)?;
            if r.canceled {
                return Ok(RunOutcome::Canceled);
            }
            self.summaries.insert("refine".into(), r.summary);
            r.best.to_maps()?
        } else {
            maps
        };

        self.ctl.progress(&Progress {
            phase: Phase::Writing,
            iteration: 0,
            total: 0,
            losses: BTreeMap::new(),
        });
        let working = maps.shape()[3];
        let full = self.full_resolution(&maps)?;
        let working_input = self.prepared.input_maps(working);
        let out = JobOutputs {
            dir: &self.ctx.output_dir,
            maps: full.as_ref().map_or(&maps, |f| &f.maps),
            input_maps: full.as_ref().map_or(&working_input, |f| &f.input),
            working_maps: &maps,
            working_input: &working_input,
            spec,
            light: &self.prepared.light,
        };
        let (mut files, mut report) = outputs::write_all(self.graphs, &out)?;
        report["quality"] = quality::measure(&self.prepared, out.maps, out.input_maps)?;
        if let Some(f) = &full {
            report["full_resolution"] = f.report(working);
        }
        report["stages"] = serde_json::Value::Object(self.summaries.clone());
        report["wall_seconds"] = serde_json::json!(self.started.elapsed().as_secs_f64());
        report["bundle"] = serde_json::json!(self.graphs.bundle.info.name);
        let report_json = serde_json::to_vec_pretty(&report).map_err(anyhow::Error::from)?;
        std::fs::write(self.ctx.output_dir.join("report.json"), report_json)?;
        files.push(ResultFile {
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

    /// How much the photos' colour varies from pixel to pixel at `res` below the spec's chroma
    /// box (`material::chroma::fine_spread`, in the albedo's [-1, 1]), the mean over the photos.
    fn photo_chroma(&mut self, res: usize) -> Result<f32, RunError> {
        let radius = material::chroma::radius_for(self.ctx.spec.weights.chroma_scale, res);
        if radius == 0 {
            return Ok(0.0);
        }
        let n = self.prepared.inputs.targets.len();
        let mut spread = 0.0;
        for t in 0..n {
            let photo = self
                .prepared
                .target_image(self.graphs, t, res)?
                .mapv(|v| 2.0 * v - 1.0);
            let photo = photo.as_standard_layout();
            let planes = photo.as_slice().expect("standard layout");
            let chroma = material::chroma::chroma(planes, res * res);
            spread += material::chroma::fine_spread(&chroma, res, radius) / n as f32;
        }
        Ok(spread)
    }

    /// The maps at the output resolution when it is not the working one: the result carried to
    /// the input's full-size maps (`material::upscale`).
    fn full_resolution(&self, working: &Array4<f32>) -> Result<Option<FullResolution>, RunError> {
        let side = self.ctx.spec.output() as usize;
        if side == working.shape()[3] {
            return Ok(None);
        }
        let t0 = Instant::now();
        let (rss_before, peak_known) = (rss::current(), rss::reset_peak());
        let limits = DecodeLimits {
            working_side: Some(side as u32),
            ..self.limits
        };
        let images = MapImages::load(&self.ctx.input_dir, &limits)?;
        let input = self.prepared.input_maps_of(&images, side);
        let prepared = self.prepared.prepare_again(input.clone());
        let strength = self.detail_strength(&images, &prepared, working.shape()[3]);
        let maps = material::carry_to_input(working, &prepared, strength);
        drop(prepared);
        let seconds = t0.elapsed().as_secs_f64();
        let peak = rss::peak().filter(|_| peak_known);
        Ok(Some(FullResolution {
            maps,
            input,
            strength,
            seconds,
            rss_mib: [rss_before, peak].map(|b| b.map(|b| b as f64 / (1024.0 * 1024.0))),
        }))
    }

    /// `material::detail_strength` at the largest side the photos and the output share, the
    /// mean over the photos; `prepared` is the input prepared at the output's side, rendered
    /// as it is when the photos are no smaller.
    fn detail_strength(&self, images: &MapImages, prepared: &Array4<f32>, working: usize) -> f32 {
        let side = prepared.shape()[3];
        let targets = &self.prepared.inputs.targets;
        let shared = targets
            .iter()
            .map(|t| t.width.min(t.height) as usize)
            .min()
            .unwrap_or(0)
            .min(side);
        if shared <= working || targets.is_empty() {
            return 1.0;
        }
        let light = self.prepared.light.cpu();
        let rendering = if shared == side {
            material::render::render(prepared, &light)
        } else {
            let smaller = self.prepared.input_maps_of(images, shared);
            material::render::render(&self.prepared.prepare_again(smaller), &light)
        };
        let sum: f32 = targets
            .iter()
            .map(|t| {
                material::detail_strength(&material::image_tensor(t, shared), &rendering, working)
            })
            .sum();
        sum / targets.len() as f32
    }

    /// The latent fitted to the input maps, from the bundle's mean W+ and noise from the seed.
    fn projection(&mut self, input_maps: &Array4<f32>) -> Result<StageResult, RunError> {
        let spec = &self.ctx.spec;
        let start = latent::initial(&self.graphs.bundle, spec.seed)?;
        // Constant targets of the projection loss.
        let mut fin = vec![("maps", view4(input_maps))];
        fin.extend(self.prepared.light.inputs());
        let targets = self.graphs.forward("projection_features", &fin)?;
        let step = ProjectionStep::new(input_maps.clone(), targets, spec);
        let p = &spec.projection;
        let plan = StagePlan {
            stage: Stage::Projection,
            iterations: p.iterations,
            lr: p.lr,
            betas: [0.9, 0.999],
            early_stop: Some(p.early_stop_loss),
        };
        self.optimise(&plan, &step, start)
    }

    /// The transfer on the latent, from the projected one.
    fn transfer_latent(
        &mut self,
        input_maps: &Array4<f32>,
        start: Variables,
    ) -> Result<StageResult, RunError> {
        let spec = &self.ctx.spec;
        let res = self.res;
        let content = self
            .graphs
            .forward(
                &format!("content_features_{res}"),
                &[("maps", view4(input_maps))],
            )?
            .take("content")?;
        let slots = self.graphs.bundle.info.style_slots.clone();
        let style = self.prepared.style_problem(self.graphs, res, &slots)?;
        let step = TransferStep::new(&self.graphs.bundle, spec, content, style)?;
        let t = &spec.transfer;
        let plan = StagePlan {
            stage: Stage::Transfer,
            iterations: t.iterations,
            lr: t.lr,
            betas: t.betas,
            early_stop: None,
        };
        self.optimise(&plan, &step, start)
    }

    /// Per-pixel optimisation of the maps from `start`, held to `reference`: the `pixel` prior
    /// at the generator resolution (`stage` = transfer) or the refinement at the refinement
    /// resolution.
    fn pixel_stage(
        &mut self,
        reference: &Array4<f32>,
        start: Array4<f32>,
        stage: Stage,
    ) -> Result<StageResult, RunError> {
        let spec = &self.ctx.spec;
        let res = start.shape()[3];
        let (iterations, lr, betas) = if stage == Stage::Refine {
            let r = spec
                .refine
                .context("refine stage without refine parameters")
                .input_fault()?;
            (r.iterations, r.lr, [0.9, 0.999])
        } else {
            let t = &spec.transfer;
            (t.iterations, t.lr, t.betas)
        };
        let content = self
            .graphs
            .forward(
                &format!("content_features_circular_{res}"),
                &[("maps", view4(reference))],
            )?
            .take("content")?;
        let slots = if stage == Stage::Refine {
            self.graphs
                .bundle
                .refine_style_slots(res)
                .with_context(|| format!("the bundle has no style slots for {res} px"))
                .input_fault()?
        } else {
            self.graphs.bundle.info.style_slots.clone()
        };
        let style = self.prepared.style_problem(self.graphs, res, &slots)?;
        let chroma_allowed = self.photo_chroma(res)?;
        let targets = PixelTargets {
            reference: reference.clone(),
            content,
            style,
            chroma_allowed,
        };
        // Resuming this stage, `start` is a placeholder (the previous stage did not run again);
        // the checkpoint holds the maps, the specular that the step keeps included.
        let start = match self.resume.as_ref().filter(|r| r.stage == stage.id()) {
            Some(r) if r.vars().len() == start.len() => {
                Array4::from_shape_vec(start.raw_dim(), r.vars().to_vec())
                    .map_err(anyhow::Error::from)?
            }
            _ => start,
        };
        let step = PixelStep::new(&self.graphs.bundle, stage, spec, targets, &start)?;
        let plan = StagePlan {
            stage,
            iterations,
            lr,
            betas,
            early_stop: None,
        };
        self.optimise(&plan, &step, Variables::maps(start))
    }
}

/// The result at the output resolution, and what the report says of it.
struct FullResolution {
    maps: Array4<f32>,
    /// The input maps at the output resolution, as uploaded.
    input: Array4<f32>,
    /// How strongly the input's detail was put back (`material::detail_strength`).
    strength: f32,
    /// How long carrying the result to the output resolution took.
    seconds: f64,
    /// The process's resident memory before that step and its peak during it, MiB.
    rss_mib: [Option<f64>; 2],
}

impl FullResolution {
    fn report(&self, working: usize) -> serde_json::Value {
        serde_json::json!({
            "seconds": self.seconds,
            "detail_strength": self.strength,
            "rss_mib_before": self.rss_mib[0],
            "rss_mib_peak": self.rss_mib[1],
            "detail_kept": material::detail_kept(&self.input, &self.maps, working),
        })
    }
}
