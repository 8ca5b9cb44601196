//! The composition root: parses the command line, loads the bundle, builds the engine's runner
//! factory and starts the HTTP service (`serve`) or one local job (`run`). Nothing else in the
//! library reads arguments or puts the parts together.

pub mod args;
mod run;
mod serve;

use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

pub use args::{EngineArgs, RunArgs, ServeArgs};

use crate::job::Defaults;
use crate::material::DecodeLimits;
use crate::runtime::Bundle;

#[derive(Debug, Parser)]
#[command(
    name = "material-transfer",
    version,
    about = "Make PBR material maps take on the look of photos"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

// Parsed once per process: the size of the serve variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP service.
    Serve(ServeArgs),
    /// Run one job locally, with a progress bar, and write its outputs to a folder.
    Run(RunArgs),
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(args) => {
            init_tracing("info,tower_http=warn", args.engine.log_format);
            let rt = match tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    eprintln!("error: cannot start the async runtime: {e}");
                    return ExitCode::FAILURE;
                }
            };
            match rt.block_on(serve::serve(args)) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {e:#}");
                    ExitCode::FAILURE
                }
            }
        }
        Command::Run(args) => {
            init_tracing("warn", args.engine.log_format);
            run::run(args)
        }
    }
}

fn init_tracing(default_filter: &str, format: args::LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    // Logs go to stderr: stdout carries only the `listening on` line (serve) or the summary of the results (run).
    use std::io::IsTerminal;
    let fmt = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        args::LogFormat::Text => fmt.with_ansi(std::io::stderr().is_terminal()).try_init(),
        // `span` is the innermost span (`job` with its `id` on every line of a job), `spans`
        // all of them; the thread name tells workers apart.
        args::LogFormat::Json => fmt
            .json()
            .with_current_span(true)
            .with_span_list(true)
            .with_thread_names(true)
            .try_init(),
    };
}

/// What `serve` and `run` both start from: the bundle, the spec defaults it gives (with the
/// command line's preview interval), and the decode limits uploads are checked with.
struct Loaded {
    bundle: Bundle,
    defaults: Defaults,
    decode: DecodeLimits,
}

fn load(args: &EngineArgs) -> anyhow::Result<Loaded> {
    crate::runtime::check_device(args.device)?;
    let bundle = Bundle::load(&args.bundle)
        .with_context(|| format!("loading the bundle {}", args.bundle.display()))?;
    let mut defaults = Defaults::from_manifest(&bundle.manifest)
        .with_context(|| format!("reading the defaults of {}", args.bundle.display()))?;
    if let Some(every) = args.preview_every {
        defaults.preview_every = every;
    }
    defaults.max_output_resolution = args.max_output_resolution;
    let decode = args.decode_limits_for(&bundle.manifest);
    Ok(Loaded {
        bundle,
        defaults,
        decode,
    })
}
