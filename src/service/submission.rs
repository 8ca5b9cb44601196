//! One submission, from the parts the API received to a queued job: a retry under its
//! idempotency key is answered before anything is decoded, the parts are checked and decoded
//! (`intake`), the webhook's host is resolved and checked, and the job is stored and queued.

use std::sync::Arc;

use tokio::sync::Semaphore;

use super::intake::{self, IntakeError, Upload};
use super::job_service::{JobService, ServiceError, Submitted};
use super::store::Idempotency;
use crate::job::Defaults;
use crate::material::DecodeLimits;

/// How submissions are checked: the bundle's defaults and the decoding limits.
#[derive(Debug, Clone)]
pub struct IntakeRules {
    pub defaults: Defaults,
    pub decode: DecodeLimits,
    /// Decoded samples all the images of one submission may hold, in bytes.
    pub max_decoded_bytes: u64,
}

/// A submission as received.
pub struct Submission {
    /// The `spec` part's bytes, if there was one.
    pub spec: Option<Vec<u8>>,
    pub uploads: Vec<Upload>,
    /// The API key that sent it (`None` on a server without keys).
    pub owner: Option<String>,
    pub idempotency: Option<Idempotency>,
}

#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error(transparent)]
    Intake(#[from] IntakeError),
    #[error("{0}")]
    WebhookNotAllowed(String),
    #[error(transparent)]
    Service(#[from] ServiceError),
}

impl JobService {
    /// The whole submission, decoding at most as many submissions at once as `decoding` has
    /// permits (each decode holds a whole image's samples).
    pub async fn submit_request(
        self: &Arc<Self>,
        s: Submission,
        rules: Arc<IntakeRules>,
        decoding: &Semaphore,
    ) -> Result<Submitted, SubmitError> {
        let Submission {
            spec,
            uploads,
            owner,
            idempotency,
        } = s;
        if let Some(idem) = &idempotency {
            let (svc, owner, idem) = (self.clone(), owner.clone(), idem.clone());
            if let Some(done) =
                blocking(move || svc.find_submitted(owner.as_deref(), &idem)).await??
            {
                return Ok(done);
            }
        }
        let _permit = decoding
            .acquire()
            .await
            .map_err(|_| ServiceError::ShuttingDown)?;
        let job = blocking(move || {
            intake::validate_within(
                spec.as_deref(),
                uploads,
                &rules.defaults,
                &rules.decode,
                rules.max_decoded_bytes,
            )
        })
        .await??;
        // Resolving the host is network I/O: done here, before the job exists.
        if let Some(target) = &job.spec.webhook {
            self.webhooks()
                .check(&target.url)
                .await
                .map_err(|e| SubmitError::WebhookNotAllowed(e.to_string()))?;
        }
        let svc = self.clone();
        Ok(
            blocking(move || svc.submit_with(job, owner.as_deref(), idempotency.as_ref()))
                .await??,
        )
    }
}

/// `f` on a blocking thread (the store and the decoders block).
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ServiceError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ServiceError::Internal(format!("a blocking task failed: {e}")))
}
