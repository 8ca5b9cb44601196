//! The one table of error codes a client can see: the `code` of every HTTP error body, with its
//! status, and the `code` of a failed job. `proto/openapi.yaml` lists the same table (a test
//! compares them). Never rename a code: clients switch on them.

/// `table!` rows: variant, code, HTTP status (`-` for a code that only a failed job carries),
/// whether a failed job can carry it, and what it means.
macro_rules! table {
    ($($variant:ident $code:literal $status:tt $job:literal $meaning:literal;)*) => {
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum ErrorCode {
            $($variant,)*
        }

        impl ErrorCode {
            /// Every code, in the table's order.
            pub const ALL: &'static [ErrorCode] = &[$(ErrorCode::$variant,)*];

            pub fn as_str(self) -> &'static str {
                match self {
                    $(ErrorCode::$variant => $code,)*
                }
            }

            /// The HTTP status of an error body with this code; `None` for job failures only.
            pub fn status(self) -> Option<u16> {
                match self {
                    $(ErrorCode::$variant => table!(@status $status),)*
                }
            }

            /// Whether a failed job can carry this code (`JobError.code`).
            pub fn is_job_failure(self) -> bool {
                match self {
                    $(ErrorCode::$variant => $job,)*
                }
            }

            /// What the code means, for the API document.
            pub fn meaning(self) -> &'static str {
                match self {
                    $(ErrorCode::$variant => $meaning,)*
                }
            }
        }
    };
    (@status -) => { None };
    (@status $s:literal) => { Some($s) };
}

table! {
    InvalidSpec "invalid_spec" 422 false "a spec value is wrong or out of range, or rules do not fit the masks";
    UnknownField "unknown_field" 422 false "an unknown upload field or spec key";
    MissingField "missing_field" 422 false "a required upload is missing (a target, a mask a rule needs)";
    DuplicateField "duplicate_field" 422 false "the same upload twice";
    InvalidMultipart "invalid_multipart" 400 false "the multipart body is malformed";
    UnsupportedMediaType "unsupported_media_type" 415 false "the body is not multipart/form-data";
    UnknownFormat "unknown_format" 415 false "an upload is not a PNG, JPEG, BMP or OpenEXR image";
    InvalidImage "invalid_image" 422 false "a corrupt or truncated image";
    UnsupportedImage "unsupported_image" 422 false "a readable image that cannot be used (e.g. a grayscale normal map)";
    WebhookNotAllowed "webhook_not_allowed" 422 false "the spec's webhook may not be called: no --webhook-secret, or a host that is not public and not in --webhook-allowed-hosts";
    ImageTooLarge "image_too_large" 413 false "declared dimensions over the limit (decompression bombs)";
    PayloadTooLarge "payload_too_large" 413 false "the body is over --max-upload-bytes";
    InvalidQuery "invalid_query" 400 false "a bad query parameter";
    InvalidHeader "invalid_header" 400 false "a request header the API reads has a value it does not take (Idempotency-Key, Last-Event-ID)";
    QueueFull "queue_full" 429 false "retry after Retry-After seconds";
    JobNotFound "job_not_found" 404 false "no such job (or not this API key's)";
    FileNotFound "file_not_found" 404 false "the job has no such file";
    RouteNotFound "route_not_found" 404 false "no such route";
    MethodNotAllowed "method_not_allowed" 405 false "the route does not take this method";
    JobNotFinished "job_not_finished" 409 false "the job is still queued or running";
    Conflict "conflict" 409 false "the request does not fit the job's state (e.g. cancel a succeeded job)";
    IdempotencyKeyReused "idempotency_key_reused" 409 false "the Idempotency-Key was sent before with a different request (send a new key for a new job)";
    ShuttingDown "shutting_down" 503 false "the server is stopping; retry after Retry-After seconds";
    StorageUnavailable "storage_unavailable" 503 false "the data folder or database was replaced or cannot be written (see /ready)";
    InvalidRequest "invalid_request" 400 false "a request that cannot be read safely (both Transfer-Encoding and Content-Length, framing errors)";
    HttpVersionNotSupported "http_version_not_supported" 505 false "a connection that opens with the HTTP/2 preface (prior knowledge): the server speaks HTTP/1.1";
    RequestTimeout "request_timeout" 408 false "the body arrived slower than --min-body-rate";
    TooManyConnections "too_many_connections" 503 false "the server holds --max-connections connections";
    UploadsBusy "uploads_busy" 503 false "the server holds --max-buffered-upload-bytes of uploads; retry after Retry-After seconds";
    Unauthorized "unauthorized" 401 false "no API key or an unknown one (servers started with --api-keys)";
    OriginNotAllowed "origin_not_allowed" 403 false "a browser request from an origin not in --allowed-origins";
    HostNotAllowed "host_not_allowed" 421 false "a Host not in --allowed-hosts (loopback servers accept only loopback names)";
    InternalError "internal_error" 500 true "a fault of the server (for a job: the engine crashed on it)";
    EngineError "engine_error" - true "the engine could not run the job: an ONNX Runtime fault, or inputs or a spec that do not fit the bundle";
    StorageError "storage_error" - true "the job's files or its outcome could not be read or written";
}

impl ErrorCode {
    /// The codes of HTTP error bodies, in the table's order.
    pub fn http() -> impl Iterator<Item = ErrorCode> {
        ErrorCode::ALL
            .iter()
            .copied()
            .filter(|c| c.status().is_some())
    }

    /// The codes a failed job can carry, in the table's order.
    pub fn job_failures() -> impl Iterator<Item = ErrorCode> {
        ErrorCode::ALL
            .iter()
            .copied()
            .filter(|c| c.is_job_failure())
    }
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_unique_snake_case_and_each_is_used_somewhere() {
        let mut seen = std::collections::BTreeSet::new();
        for c in ErrorCode::ALL {
            assert!(seen.insert(c.as_str()), "{c} twice");
            assert!(
                c.as_str()
                    .bytes()
                    .all(|b| b.is_ascii_lowercase() || b == b'_'),
                "{c}"
            );
            assert!(
                c.status().is_some() || c.is_job_failure(),
                "{c} is never sent"
            );
            if let Some(s) = c.status() {
                assert!((400..600).contains(&s), "{c}: {s}");
            }
        }
    }
}
