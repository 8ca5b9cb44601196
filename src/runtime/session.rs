//! One ONNX graph in one ORT session, with inputs and outputs checked by name against the manifest.

use std::collections::HashMap;

use anyhow::{anyhow, bail, Context};
use ndarray::{ArrayD, ArrayViewD, IxDyn};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;

use super::bundle::{Bundle, GraphInfo};
use super::ort_env;

/// A borrowed input tensor.
pub enum Input<'a> {
    F32(ArrayViewD<'a, f32>),
    I64(ArrayViewD<'a, i64>),
}

impl<'a> Input<'a> {
    /// A float input from a flat slice and a shape.
    pub fn f32(data: &'a [f32], shape: &[usize]) -> anyhow::Result<Input<'a>> {
        Ok(Input::F32(
            ArrayViewD::from_shape(IxDyn(shape), data)
                .context("input shape does not match its data")?,
        ))
    }
    pub fn i64(data: &'a [i64], shape: &[usize]) -> anyhow::Result<Input<'a>> {
        Ok(Input::I64(
            ArrayViewD::from_shape(IxDyn(shape), data)
                .context("input shape does not match its data")?,
        ))
    }
}

/// A graph's outputs by name.
pub struct Outputs(pub HashMap<String, ArrayD<f32>>);

impl Outputs {
    pub fn take(&mut self, name: &str) -> anyhow::Result<ArrayD<f32>> {
        self.0
            .remove(name)
            .ok_or_else(|| anyhow!("graph output `{name}` missing"))
    }
    pub fn scalar(&self, name: &str) -> anyhow::Result<f32> {
        self.0
            .get(name)
            .and_then(|a| a.iter().next().copied())
            .ok_or_else(|| anyhow!("graph output `{name}` missing"))
    }
}

pub struct GraphSession {
    pub name: String,
    pub info: GraphInfo,
    session: Session,
}

/// Where the graphs run. `Cuda` needs the `cuda` cargo feature and an ONNX Runtime library with
/// the CUDA execution provider (`onnxruntime-gpu`, via `ORT_DYLIB_PATH`); nodes that provider
/// lacks fall back to the CPU inside ORT.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    #[default]
    Cpu,
    Cuda {
        device_id: i32,
    },
}

impl std::str::FromStr for Device {
    type Err = String;
    fn from_str(s: &str) -> Result<Device, String> {
        match s {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda { device_id: 0 }),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(|device_id| Device::Cuda { device_id })
                .ok_or_else(|| format!("`{s}` is not a device: use cpu, cuda or cuda:N")),
        }
    }
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Device::Cpu => write!(f, "cpu"),
            Device::Cuda { device_id } => write!(f, "cuda:{device_id}"),
        }
    }
}

/// ORT session settings. `SessionTuning::new(threads)` is what the engine uses; the benchmark
/// (`benches/step.rs`) varies the rest to measure each one.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionTuning {
    pub intra_threads: usize,
    /// 0 = disable all, 1 = basic, 2 = extended, 3 = all (layout) optimisations.
    pub opt_level: u8,
    /// Let idle intra-op threads spin between parallel sections (ORT's default). On a quiet
    /// machine it was faster (default transfer step 1006 vs 1149 ms, docs/benchmark.md); on a
    /// host shared with other work it was 20-40% slower, since spinning threads take the cores
    /// the other work needs. `--intra-spinning false` for shared hosts.
    pub spinning: bool,
    /// ORT's memory pattern planner (default on).
    pub memory_pattern: bool,
    /// Write an ORT profile (JSON) with this file prefix.
    pub profile: Option<std::path::PathBuf>,
    pub device: Device,
}

impl SessionTuning {
    pub fn new(intra_threads: usize) -> SessionTuning {
        SessionTuning {
            intra_threads: intra_threads.max(1),
            opt_level: 3,
            spinning: true,
            memory_pattern: true,
            profile: None,
            device: Device::Cpu,
        }
    }
}

/// Whether `device` can run here, checked once at start: a server or run that asks for CUDA on
/// a build or an ONNX Runtime library without it stops with the reason instead of failing every
/// job. (A library with the provider can still fail to open the GPU; sessions report that.)
#[cfg(feature = "cuda")]
pub fn check_device(device: Device) -> anyhow::Result<()> {
    use ort::ep::ExecutionProvider;
    if device == Device::Cpu {
        return Ok(());
    }
    super::ort_env::init()?;
    let library =
        super::ort_env::loaded_library().map_or_else(String::new, |p| p.display().to_string());
    match ort::ep::CUDA::is_available() {
        Ok(true) => Ok(()),
        Ok(false) => anyhow::bail!(
            "device {device}: the ONNX Runtime library {library} has no CUDA execution provider (the PyPI `onnxruntime` wheel is CPU-only; set ORT_DYLIB_PATH to the library of an `onnxruntime-gpu` install)"
        ),
        Err(e) => anyhow::bail!("device {device}: asking ONNX Runtime ({library}) for CUDA failed: {e}"),
    }
}

#[cfg(not(feature = "cuda"))]
pub fn check_device(device: Device) -> anyhow::Result<()> {
    match device {
        Device::Cpu => Ok(()),
        Device::Cuda { .. } => anyhow::bail!(
            "device {device}: this build has no CUDA support (build it with `cargo build --release --features cuda`)"
        ),
    }
}

#[cfg(feature = "cuda")]
fn with_device(
    builder: ort::session::builder::SessionBuilder,
    device: Device,
) -> anyhow::Result<ort::session::builder::SessionBuilder> {
    match device {
        Device::Cpu => Ok(builder),
        Device::Cuda { device_id } => builder
            .with_execution_providers([ort::ep::CUDA::default()
                .with_device_id(device_id)
                .build()
                .error_on_failure()])
            .map_err(|x| anyhow!("the CUDA execution provider is not available: {x}")),
    }
}

#[cfg(not(feature = "cuda"))]
fn with_device(
    builder: ort::session::builder::SessionBuilder,
    device: Device,
) -> anyhow::Result<ort::session::builder::SessionBuilder> {
    match device {
        Device::Cpu => Ok(builder),
        Device::Cuda { .. } => anyhow::bail!(
            "device {device}: this build has no CUDA support (cargo build --features cuda)"
        ),
    }
}

impl GraphSession {
    pub fn open_tuned(
        bundle: &Bundle,
        name: &str,
        tuning: &SessionTuning,
    ) -> anyhow::Result<GraphSession> {
        let info = bundle.graph(name)?.clone();
        let env = ort_env::environment()?;
        let path = bundle.dir.join(&info.file);
        let level = match tuning.opt_level {
            0 => GraphOptimizationLevel::Disable,
            1 => GraphOptimizationLevel::Level1,
            2 => GraphOptimizationLevel::Level2,
            _ => GraphOptimizationLevel::Level3,
        };
        // Builder errors hold the builder (not Send): keep their text only.
        let e = |e: ort::Error| anyhow!(e.to_string());
        let mut builder = Session::builder(env)
            .map_err(e)?
            .with_optimization_level(level)
            .map_err(|x| anyhow!(x.to_string()))?
            .with_intra_threads(tuning.intra_threads.max(1))
            .map_err(|x| anyhow!(x.to_string()))?
            .with_intra_op_spinning(tuning.spinning)
            .map_err(|x| anyhow!(x.to_string()))?
            .with_memory_pattern(tuning.memory_pattern)
            .map_err(|x| anyhow!(x.to_string()))?;
        if let Some(p) = &tuning.profile {
            builder = builder
                .with_profiling(p)
                .map_err(|x| anyhow!(x.to_string()))?;
        }
        builder = with_device(builder, tuning.device)?;
        let session = builder
            .commit_from_file(&path)
            .map_err(|x| anyhow!(x.to_string()))
            .with_context(|| format!("loading graph {name} from {}", path.display()))?;
        Ok(GraphSession {
            name: name.to_string(),
            info,
            session,
        })
    }

    /// Run with every input of the graph given by name (extra names are an error too: they
    /// mean the caller and the manifest disagree).
    pub fn run(&mut self, inputs: &[(&str, Input<'_>)]) -> anyhow::Result<Outputs> {
        let given: HashMap<&str, &Input> = inputs.iter().map(|(n, v)| (*n, v)).collect();
        let mut values = Vec::with_capacity(self.info.inputs.len());
        for spec in &self.info.inputs {
            let v = given
                .get(spec.name.as_str())
                .ok_or_else(|| anyhow!("graph {}: input `{}` not given", self.name, spec.name))?;
            let shape: Vec<usize> = match v {
                Input::F32(a) => a.shape().to_vec(),
                Input::I64(a) => a.shape().to_vec(),
            };
            if shape.len() != spec.shape.len()
                || shape
                    .iter()
                    .zip(&spec.shape)
                    .any(|(&a, &b)| b >= 0 && a as i64 != b)
            {
                bail!(
                    "graph {}: input `{}` has shape {:?}, the manifest says {:?}",
                    self.name,
                    spec.name,
                    shape,
                    spec.shape
                );
            }
            let value: ort::session::SessionInputValue = match v {
                Input::F32(a) => TensorRef::from_array_view(a.view())
                    .map_err(|e| anyhow!(e.to_string()))?
                    .into(),
                Input::I64(a) => TensorRef::from_array_view(a.view())
                    .map_err(|e| anyhow!(e.to_string()))?
                    .into(),
            };
            values.push((spec.name.clone(), value));
        }
        if given.len() != self.info.inputs.len() {
            let known: Vec<&str> = self.info.inputs.iter().map(|s| s.name.as_str()).collect();
            let extra: Vec<&&str> = given.keys().filter(|k| !known.contains(k)).collect();
            bail!("graph {}: unknown inputs {:?}", self.name, extra);
        }
        let outputs = self
            .session
            .run(values)
            .map_err(|e| anyhow!("graph {}: {e}", self.name))?;
        let mut out = HashMap::with_capacity(self.info.outputs.len());
        for spec in &self.info.outputs {
            let arr = outputs[spec.name.as_str()]
                .try_extract_array::<f32>()
                .map_err(|e| anyhow!("graph {}: output {}: {e}", self.name, spec.name))?;
            out.insert(spec.name.clone(), arr.to_owned());
        }
        Ok(Outputs(out))
    }
}
