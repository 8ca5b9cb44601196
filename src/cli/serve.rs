//! `material-transfer serve`: load the bundle, build the runner factory, start the job service,
//! bind, serve the router until SIGTERM/ctrl-c, shut down gracefully.

use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use super::args::ServeArgs;
use crate::api::{router, Access, ApiKeys, AppState, Limits};
use crate::job::RunnerFactory;
use crate::service::{Backend, JobService, ServiceConfig};

/// A factory whose every call fails with `why`: the server still starts, answers validation
/// errors and explains the problem in `/ready` instead of exiting.
fn failing_factory(why: String) -> RunnerFactory {
    Arc::new(move || Err(anyhow::anyhow!("{why}")))
}

pub async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let super::Loaded {
        bundle,
        defaults,
        decode,
    } = super::load(&args.engine)?;
    let manifest = bundle.manifest.clone();
    let threads = args.engine.threads_per_worker(args.workers);
    let access = Access {
        keys: match &args.api_keys {
            Some(path) => Some(ApiKeys::load(path)?),
            None => None,
        },
        allowed_origins: args
            .allowed_origins
            .iter()
            .map(|o| o.trim().to_string())
            .collect(),
        allowed_hosts: args.allowed_hosts(),
    };
    let factory = match crate::engine::runner_factory(
        Arc::new(bundle),
        args.engine.tuning(args.workers),
        decode,
    ) {
        Ok(f) => f,
        Err(e) => {
            tracing::error!("the engine cannot run jobs: {e:#}");
            failing_factory(format!("{e:#}"))
        }
    };
    let cluster = args.cluster()?;
    // The one choice of where the jobs live.
    let backend = match &cluster {
        None => Backend::embedded(&args.data_dir, args.queue_capacity)?,
        Some(c) => Backend::shared(&args.data_dir, c, args.queue_capacity)?,
    };
    let service = JobService::start(
        ServiceConfig {
            data_dir: args.data_dir.clone(),
            workers: args.workers,
            queue_capacity: args.queue_capacity,
            job_ttl: args.job_ttl(),
            retry_after_secs: args.retry_after_secs,
            stop_wait: Duration::from_secs(10),
            webhooks: args.webhooks()?,
        },
        backend,
        factory,
    )?;
    let limits = Limits {
        max_upload_bytes: args.max_upload_bytes,
        decode,
        max_decoded_bytes: args.max_decoded_bytes,
        max_buffered_upload_bytes: args.max_buffered_upload_bytes,
        upload_wait: Duration::from_secs(args.upload_wait_secs),
    };
    let keys = access.keys.as_ref().map_or(0, |k| k.len());
    #[cfg(unix)]
    reload_keys_on_sighup(args.api_keys.clone(), access.keys.clone());
    let app = AppState::new(service.clone(), manifest, defaults, limits)
        .with_keep_alive(sse_keep_alive(&args))
        .with_access(access);

    ensure_file_handles(args.max_connections);
    let listener = tokio::net::TcpListener::bind(args.bind)
        .await
        .with_context(|| format!("binding {}", args.bind))?;
    let addr = listener.local_addr()?;
    // The one line on stdout: scripts and tests read the address from it.
    println!("listening on http://{addr}");
    std::io::stdout().flush().ok();
    tracing::info!(%addr, workers = args.workers, intra_threads = threads, device = %args.engine.device, data_dir = %args.data_dir.display(), api_keys = keys, "serving");
    if let Some(c) = &cluster {
        tracing::info!(replica = %c.replica, files = %c.files, lease_secs = c.lease.as_secs(), "sharing jobs with the other replicas of the PostgreSQL store");
    }
    tokio::spawn(
        service
            .clone()
            .run_storage_watch(Duration::from_secs(args.storage_check_secs.max(1))),
    );

    if args.job_ttl().is_some() {
        tokio::spawn(
            service
                .clone()
                .run_sweeper(Duration::from_secs(args.sweep_interval_secs.max(1))),
        );
    }
    // A first sweep right away cleans up what expired while the server was down.
    {
        let svc = service.clone();
        tokio::task::spawn_blocking(move || svc.sweep());
    }

    let on_signal = service.clone();
    let on_shutdown = async move {
        shutdown_signal().await;
        tracing::info!("shutting down: interrupting running jobs (they resume at the next start)");
        // Ends event streams too, so open SSE connections do not hold the shutdown up.
        on_signal.begin_shutdown();
    };
    crate::api::conn::serve(
        listener,
        router(app),
        args.conn_limits(),
        on_shutdown,
        Duration::from_secs(10),
    )
    .await
    .context("serving HTTP")?;

    let grace = Duration::from_secs(args.shutdown_grace_secs);
    let svc = service.clone();
    let all_stopped = tokio::task::spawn_blocking(move || svc.shutdown(grace))
        .await
        .unwrap_or(false);
    if !all_stopped {
        // Their jobs stay `running` in the database and are re-queued at the next start.
        tracing::warn!(
            "some workers did not stop within {} s; exiting anyway",
            grace.as_secs()
        );
    }
    tracing::info!("stopped");
    Ok(())
}

/// Event streams must write more often than the idle timeout, or it would cut them.
fn sse_keep_alive(args: &ServeArgs) -> Duration {
    let every = args.sse_keep_alive_secs.max(1);
    let idle = args.idle_timeout_secs;
    if idle > 0 && every * 2 > idle {
        let every = (idle / 2).max(1);
        tracing::warn!("--sse-keep-alive-secs lowered to {every} s, half of --idle-timeout-secs");
        return Duration::from_secs(every);
    }
    Duration::from_secs(every)
}

/// Every connection holds a file handle, and so do the database, the jobs' files and ONNX
/// Runtime: running out fails jobs. Raise the soft limit to what `--max-connections` needs (up
/// to the hard limit), or say that it does not fit.
#[cfg(unix)]
fn ensure_file_handles(max_connections: usize) {
    // Handles besides connections: database, job files, bundle, runtime, logs.
    const RESERVE: u64 = 128;
    if max_connections == 0 {
        return;
    }
    let need = max_connections as u64 + RESERVE;
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit only writes the struct it is given.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } != 0 || lim.rlim_cur >= need {
        return;
    }
    let raised = libc::rlimit {
        rlim_cur: need.min(lim.rlim_max),
        rlim_max: lim.rlim_max,
    };
    // SAFETY: setrlimit only reads the struct it is given.
    if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
        lim.rlim_cur = raised.rlim_cur;
    }
    if lim.rlim_cur < need {
        tracing::warn!(
            open_files = lim.rlim_cur,
            "--max-connections {max_connections} needs about {need} open files; lower it or raise `ulimit -n`"
        );
    }
}

#[cfg(not(unix))]
fn ensure_file_handles(_max_connections: usize) {}

/// SIGHUP reads the key file again: added keys work and removed ones stop at once, without a
/// restart. A file that does not parse leaves the keys as they were. Without `--api-keys` the
/// signal is logged and ignored (it would otherwise end the process).
#[cfg(unix)]
fn reload_keys_on_sighup(path: Option<std::path::PathBuf>, keys: Option<ApiKeys>) {
    use tokio::signal::unix::{signal, SignalKind};
    let Ok(mut hup) = signal(SignalKind::hangup()) else {
        tracing::warn!("SIGHUP cannot be handled here; the API keys reload only at a restart");
        return;
    };
    tokio::spawn(async move {
        while hup.recv().await.is_some() {
            let (Some(path), Some(keys)) = (&path, &keys) else {
                tracing::info!("SIGHUP: no --api-keys file to reload; ignored");
                continue;
            };
            match ApiKeys::load(path) {
                Ok(new) => {
                    let n = new.len();
                    keys.replace(new);
                    tracing::info!(keys = n, file = %path.display(), "SIGHUP: API keys reloaded");
                }
                Err(e) => tracing::error!("SIGHUP: the API keys stay as they were: {e:#}"),
            }
        }
    });
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
