//! Connections: the accept loop with a connection limit, header-read and idle keep-alive timeouts, a minimum body rate, and refusal of ambiguous framing.

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{Request, Response};
use axum::response::IntoResponse;
use axum::Router;
use bytes::Bytes;
use hyper::body::{Frame, Incoming, SizeHint};
use hyper_util::rt::TokioIo;
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio_util::sync::CancellationToken;
use tower::ServiceExt;

use super::framing::{Framer, Verdict, MAX_HEAD};
use super::ApiError;

/// What one connection may cost. Zero durations or rates switch a limit off.
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    /// From the first byte of a request (or the connection's start) to the end of its headers.
    pub header_read_timeout: Duration,
    /// Between requests on a kept-alive connection.
    pub idle_timeout: Duration,
    /// Slowest accepted request body, bytes per second, averaged from the end of the headers...
    pub min_body_rate: u64,
    /// ...after this much time, which every body gets for free.
    pub body_grace: Duration,
    /// Open connections; further ones get a 503 `too_many_connections` and are closed.
    pub max_connections: usize,
}

impl Default for ConnLimits {
    fn default() -> Self {
        ConnLimits {
            header_read_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            min_body_rate: 1024,
            body_grace: Duration::from_secs(10),
            max_connections: 256,
        }
    }
}

/// Shared between a connection's socket wrapper, its request service and its watchdog.
struct ConnState {
    born: Instant,
    /// Milliseconds since `born` of the last byte read or written.
    last_io_ms: AtomicU64,
    /// Milliseconds since `born` + 1 at which the current request head began; 0 = none.
    head_since_ms: AtomicU64,
    /// Requests whose response head is not ready yet.
    in_flight: AtomicUsize,
    /// The requests in the byte stream, for the framing check of every head.
    framer: Mutex<Framer>,
    /// A request body being read: milliseconds since `born` + 1 at which it began (0 = none),
    /// and its bytes so far. The slowest such upload gives way when every slot is taken.
    body_since_ms: AtomicU64,
    body_bytes: AtomicU64,
    /// Cancelled to shed this connection's upload (it then answers 408).
    shed: CancellationToken,
    /// Final response heads the router owes (requests handed to it, heads not yet written). A
    /// head written while none is owed is hyper's own answer to a request it could not parse.
    owed: AtomicUsize,
}

impl ConnState {
    fn new() -> ConnState {
        ConnState {
            born: Instant::now(),
            last_io_ms: AtomicU64::new(0),
            // The first request's head is awaited from the start: a silent connection is a
            // half-sent header too.
            head_since_ms: AtomicU64::new(1),
            in_flight: AtomicUsize::new(0),
            framer: Mutex::new(Framer::default()),
            body_since_ms: AtomicU64::new(0),
            body_bytes: AtomicU64::new(0),
            shed: CancellationToken::new(),
            owed: AtomicUsize::new(0),
        }
    }

    fn now_ms(&self) -> u64 {
        self.born.elapsed().as_millis() as u64
    }

    fn saw_io(&self) {
        self.last_io_ms.store(self.now_ms(), Ordering::Relaxed);
    }

    /// Bytes read from the client: between requests they begin (or continue) a head, and every
    /// byte goes to the framer (a pipelined head arrives while a request is in flight).
    fn read(&self, data: &[u8]) {
        self.saw_io();
        if data.is_empty() {
            return;
        }
        if self.in_flight.load(Ordering::Acquire) == 0 {
            let _ = self.head_since_ms.compare_exchange(
                0,
                self.now_ms() + 1,
                Ordering::AcqRel,
                Ordering::Relaxed,
            );
        }
        self.framer
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .feed(data);
    }

    /// hyper parsed a head and calls the service: that head's verdict.
    fn request_started(&self) -> Verdict {
        self.in_flight.fetch_add(1, Ordering::AcqRel);
        self.owed.fetch_add(1, Ordering::AcqRel);
        self.head_since_ms.store(0, Ordering::Release);
        self.framer
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .next_verdict()
    }

    fn body_progress(&self, bytes: u64) {
        let _ = self.body_since_ms.compare_exchange(
            0,
            self.now_ms() + 1,
            Ordering::AcqRel,
            Ordering::Relaxed,
        );
        self.body_bytes.store(bytes, Ordering::Release);
    }

    fn body_done(&self) {
        self.body_since_ms.store(0, Ordering::Release);
    }

    /// Bytes/s of the upload being read, if one has been for at least `settle`.
    fn upload_rate(&self, settle: Duration) -> Option<u64> {
        let since = self.body_since_ms.load(Ordering::Acquire);
        let elapsed = self.now_ms().checked_sub(since.checked_sub(1)?)?;
        (since > 0 && elapsed >= settle.as_millis() as u64)
            .then(|| self.body_bytes.load(Ordering::Acquire) * 1000 / elapsed.max(1))
    }

    fn request_done(&self) {
        self.saw_io();
        self.in_flight.fetch_sub(1, Ordering::AcqRel);
    }

    /// Why the watchdog should close the connection now, if it should.
    fn expired(&self, limits: &ConnLimits) -> Option<&'static str> {
        if self.in_flight.load(Ordering::Acquire) > 0 {
            return None;
        }
        let now = self.now_ms();
        let head = self.head_since_ms.load(Ordering::Acquire);
        if head > 0 {
            let t = limits.header_read_timeout.as_millis() as u64;
            return (t > 0 && now >= (head - 1) + t)
                .then_some("request headers not complete in time");
        }
        let t = limits.idle_timeout.as_millis() as u64;
        let last = self.last_io_ms.load(Ordering::Relaxed);
        (t > 0 && now >= last + t).then_some("idle keep-alive connection")
    }
}

/// The socket, reporting what passes through it to the connection's state. It also gives
/// hyper's own error answers (a malformed request line or header, headers too large: bare
/// statuses with empty bodies) the JSON body every other error has.
struct Watched {
    io: TcpStream,
    state: Arc<ConnState>,
    /// The JSON answer replacing hyper's, and how much of it is written. Once set, hyper's bytes
    /// are dropped: hyper closes the connection after such an answer.
    replacement: Option<(Vec<u8>, usize)>,
}

/// The status of a final response head at the start of `data`, if one starts there.
fn final_status(data: &[u8]) -> Option<u16> {
    if data.len() < 12 || !data.starts_with(b"HTTP/1.") {
        return None;
    }
    let code: u16 = std::str::from_utf8(&data[9..12]).ok()?.parse().ok()?;
    (code >= 200).then_some(code)
}

fn json_answer(status: u16) -> Vec<u8> {
    let status =
        axum::http::StatusCode::from_u16(status).unwrap_or(axum::http::StatusCode::BAD_REQUEST);
    let body = serde_json::to_vec(&ApiError::from_status(status).body()).unwrap_or_default();
    let mut out = format!(
        "HTTP/1.1 {} {}\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        status.as_u16(),
        status.canonical_reason().unwrap_or(""),
        body.len()
    )
    .into_bytes();
    out.extend(body);
    out
}

impl AsyncRead for Watched {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.io).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = &r {
            let state = self.state.clone();
            state.read(&buf.filled()[before..]);
        }
        r
    }
}

impl AsyncWrite for Watched {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<io::Result<usize>> {
        if self.replacement.is_none() {
            if let Some(status) = final_status(data) {
                let owed = &self.state.owed;
                if owed.load(Ordering::Acquire) > 0 {
                    owed.fetch_sub(1, Ordering::AcqRel);
                } else if status >= 400 {
                    self.replacement = Some((json_answer(status), 0));
                }
            }
        }
        let this = &mut *self;
        if let Some((answer, written)) = &mut this.replacement {
            while *written < answer.len() {
                match Pin::new(&mut this.io).poll_write(cx, &answer[*written..]) {
                    Poll::Ready(Ok(0)) => return Poll::Ready(Ok(0)),
                    Poll::Ready(Ok(n)) => *written += n,
                    other => return other,
                }
            }
            return Poll::Ready(Ok(data.len()));
        }
        let r = Pin::new(&mut self.io).poll_write(cx, data);
        if let Poll::Ready(Ok(n)) = &r {
            if *n > 0 {
                self.state.saw_io();
            }
        }
        r
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
}

/// The request body arrived slower than `--min-body-rate`, or was the slowest upload when every
/// connection slot was taken and a new connection needed one (`shed_at`: its rate then).
#[derive(Debug)]
pub struct BodyTooSlow {
    pub min_rate: u64,
    pub shed_at: Option<u64>,
}

impl std::fmt::Display for BodyTooSlow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.shed_at {
            Some(rate) => write!(
                f,
                "every connection slot was taken and this upload, at {rate} bytes/s, was the slowest: it gave its slot to a new connection; send it again"
            ),
            None => write!(
                f,
                "the request body arrived slower than {} bytes/s (server flag --min-body-rate)",
                self.min_rate
            ),
        }
    }
}

impl std::error::Error for BodyTooSlow {}

/// A request body that fails once it falls behind `min_rate` bytes/s after `grace`: a body
/// trickling in at 1 byte/s would otherwise hold its connection (and file handle) for hours.
struct MinRate {
    inner: Incoming,
    min_rate: u64,
    started: Instant,
    grace: Duration,
    received: u64,
    timer: Pin<Box<tokio::time::Sleep>>,
    /// The connection's state: the body's progress goes there, for the choice of what to shed.
    state: Arc<ConnState>,
    shed: Pin<Box<tokio_util::sync::WaitForCancellationFutureOwned>>,
}

impl MinRate {
    fn new(inner: Incoming, min_rate: u64, grace: Duration, state: Arc<ConnState>) -> MinRate {
        let started = Instant::now();
        MinRate {
            inner,
            min_rate,
            started,
            grace,
            received: 0,
            timer: Box::pin(tokio::time::sleep_until((started + grace).into())),
            shed: Box::pin(state.shed.clone().cancelled_owned()),
            state,
        }
    }

    /// The error of an upload shed for a new connection.
    fn shed_error(&self) -> Box<dyn std::error::Error + Send + Sync> {
        self.state.body_done();
        let rate = self.received * 1000 / (self.started.elapsed().as_millis() as u64).max(1);
        Box::new(BodyTooSlow {
            min_rate: self.min_rate,
            shed_at: Some(rate),
        })
    }

    /// When the bytes received so far stop being enough.
    fn deadline(&self) -> Instant {
        let earned = Duration::from_secs_f64(self.received as f64 / self.min_rate as f64);
        self.started + self.grace + earned
    }
}

impl Drop for MinRate {
    fn drop(&mut self) {
        self.state.body_done();
    }
}

impl hyper::body::Body for MinRate {
    type Data = Bytes;
    type Error = Box<dyn std::error::Error + Send + Sync>;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        // An upload counts (for shedding) from the first read of its body: one still waiting
        // for its share of the upload budget holds no bytes and is not read.
        self.state.body_progress(self.received);
        if self.state.shed.is_cancelled() {
            return Poll::Ready(Some(Err(self.shed_error())));
        }
        match Pin::new(&mut self.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(d) = frame.data_ref() {
                    self.received += d.len() as u64;
                    let next = self.deadline();
                    self.timer.as_mut().reset(next.into());
                    self.state.body_progress(self.received);
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Ready(Some(Err(e))) => Poll::Ready(Some(Err(e.into()))),
            Poll::Ready(None) => {
                self.state.body_done();
                Poll::Ready(None)
            }
            Poll::Pending => {
                if self.shed.as_mut().poll(cx).is_ready() {
                    return Poll::Ready(Some(Err(self.shed_error())));
                }
                match self.timer.as_mut().poll(cx) {
                    Poll::Ready(()) => {
                        self.state.body_done();
                        Poll::Ready(Some(Err(Box::new(BodyTooSlow {
                            min_rate: self.min_rate,
                            shed_at: None,
                        }))))
                    }
                    Poll::Pending => Poll::Pending,
                }
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// Serve `router` on `listener` until `shutdown`, then let open connections finish their
/// current request (at most `drain`).
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
    drain: Duration,
) -> io::Result<()> {
    let stop = CancellationToken::new();
    {
        let stop = stop.clone();
        tokio::spawn(async move {
            shutdown.await;
            stop.cancel();
        });
    }
    let max = if limits.max_connections == 0 {
        tokio::sync::Semaphore::MAX_PERMITS
    } else {
        limits.max_connections
    };
    let slots = Arc::new(tokio::sync::Semaphore::new(max));
    let open: Arc<Mutex<HashMap<u64, Arc<ConnState>>>> = Arc::default();
    let mut next_id = 0u64;
    let tracker = tokio_util::task::TaskTracker::new();
    loop {
        let (stream, peer) = tokio::select! {
            _ = stop.cancelled() => break,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    // Out of file handles and the like: wait instead of spinning.
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let slot = match slots.clone().try_acquire_owned() {
            Ok(permit) => Slot::Now(permit),
            // Every slot is taken: the slowest upload (one that has run for a second) gives way,
            // so probes and ordinary clients are not locked out by bodies that trickle in.
            Err(_) => match shed_slowest(&open) {
                Some(rate) => {
                    tracing::warn!(%peer, upload_bytes_per_s = rate, "every connection slot is taken: shed the slowest upload (answered 408) for a new connection");
                    Slot::Freed(slots.clone())
                }
                None => {
                    tracker.spawn(refuse(stream, limits.max_connections));
                    continue;
                }
            },
        };
        let _ = stream.set_nodelay(true);
        let router = router.clone();
        let stop = stop.clone();
        let open = open.clone();
        next_id += 1;
        let id = next_id;
        tracker.spawn(async move {
            let permit = match slot {
                Slot::Now(permit) => permit,
                Slot::Freed(slots) => {
                    match tokio::time::timeout(SHED_WAIT, slots.acquire_owned()).await {
                        Ok(Ok(permit)) => permit,
                        _ => return refuse(stream, limits.max_connections).await,
                    }
                }
            };
            let state = Arc::new(ConnState::new());
            open.lock()
                .unwrap_or_else(|p| p.into_inner())
                .insert(id, state.clone());
            connection(stream, router, limits, stop, state).await;
            open.lock().unwrap_or_else(|p| p.into_inner()).remove(&id);
            drop(permit);
            tracing::trace!(%peer, "connection closed");
        });
    }
    tracker.close();
    if tokio::time::timeout(drain, tracker.wait()).await.is_err() {
        tracing::warn!(
            "connections still open after {} s; closing them",
            drain.as_secs()
        );
    }
    Ok(())
}

/// How long a new connection waits for the slot of the upload shed for it.
const SHED_WAIT: Duration = Duration::from_secs(5);

/// A new connection's slot: free now, or freed by shedding an upload.
enum Slot {
    Now(tokio::sync::OwnedSemaphorePermit),
    Freed(Arc<tokio::sync::Semaphore>),
}

/// Shed the slowest upload that has run for a second and is not being shed already; its rate.
fn shed_slowest(open: &Mutex<HashMap<u64, Arc<ConnState>>>) -> Option<u64> {
    let open = open.lock().unwrap_or_else(|p| p.into_inner());
    let (rate, state) = open
        .values()
        .filter(|s| !s.shed.is_cancelled())
        .filter_map(|s| Some((s.upload_rate(Duration::from_secs(1))?, s)))
        .min_by_key(|(rate, _)| *rate)?;
    state.shed.cancel();
    Some(rate)
}

/// Over the connection limit: answer 503 in JSON and close, without reading the request.
async fn refuse(mut stream: TcpStream, limit: usize) {
    let body =
        serde_json::to_vec(&ApiError::TooManyConnections { limit }.body()).unwrap_or_default();
    let head = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nretry-after: 5\r\nconnection: close\r\n\r\n",
        body.len()
    );
    let write = async {
        stream.write_all(head.as_bytes()).await?;
        stream.write_all(&body).await?;
        stream.shutdown().await
    };
    let _ = tokio::time::timeout(Duration::from_secs(2), write).await;
}

/// A connection that opened with the HTTP/2 preface, which hyper drops without a word: the 505
/// every other version gets. What the client sends meanwhile is read and dropped until it closes
/// (or a second passes), so that unread bytes do not turn the close into a reset that could
/// discard the answer before the client reads it.
async fn answer_http2(mut stream: TcpStream) {
    let answer = json_answer(505);
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        stream.write_all(&answer).await?;
        stream.shutdown().await
    })
    .await;
    let mut sink = [0u8; 4096];
    let drain = async {
        while matches!(tokio::io::AsyncReadExt::read(&mut stream, &mut sink).await, Ok(n) if n > 0)
        {
        }
    };
    let _ = tokio::time::timeout(Duration::from_secs(1), drain).await;
}

async fn connection(
    stream: TcpStream,
    router: Router,
    limits: ConnLimits,
    stop: CancellationToken,
    state: Arc<ConnState>,
) {
    let io = TokioIo::new(Watched {
        io: stream,
        state: state.clone(),
        replacement: None,
    });
    let svc_state = state.clone();
    let service = hyper::service::service_fn(move |req: Request<Incoming>| {
        let state = svc_state.clone();
        let router = router.clone();
        async move {
            let verdict = state.request_started();
            struct Done(Arc<ConnState>);
            impl Drop for Done {
                fn drop(&mut self) {
                    self.0.request_done();
                }
            }
            let _done = Done(state.clone());
            let refusal = match verdict {
                Verdict::Fine => None,
                Verdict::BothFramings => Some("a request with both Transfer-Encoding and Content-Length is ambiguous; send one of them"),
                Verdict::TwoHosts => Some("a request with more than one Host header is ambiguous; send one"),
            };
            if let Some(why) = refusal {
                // What such a request means is in doubt, and where it ends too: nothing after it
                // on the connection is trusted either, so it is closed.
                let mut resp = ApiError::InvalidRequest(why.into()).into_response();
                resp.headers_mut().insert(
                    axum::http::header::CONNECTION,
                    axum::http::HeaderValue::from_static("close"),
                );
                return Ok::<_, Infallible>(resp);
            }
            let req = if limits.min_body_rate > 0 {
                req.map(|b| {
                    Body::new(MinRate::new(
                        b,
                        limits.min_body_rate,
                        limits.body_grace,
                        state.clone(),
                    ))
                })
            } else {
                req.map(Body::new)
            };
            let resp: Response<Body> = router.oneshot(req).await.unwrap_or_else(|e| match e {});
            Ok(resp)
        }
    });
    let mut builder = hyper::server::conn::http1::Builder::new();
    // The watchdog below times heads and idle connections; hyper's own header timer would
    // also run between requests and cut keep-alive short.
    builder.timer(hyper_util::rt::TokioTimer::new());
    builder.header_read_timeout(None::<Duration>);
    builder.max_buf_size(MAX_HEAD);
    // Not pinned in place: after an HTTP/2 preface the socket is taken back to answer it.
    let mut conn = builder.serve_connection(io, service);
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    let mut draining = false;
    loop {
        tokio::select! {
            r = &mut conn => {
                match r {
                    Err(e) if e.is_parse_version_h2() => {
                        answer_http2(conn.into_parts().io.into_inner().io).await;
                    }
                    Err(e) => tracing::debug!("connection ended: {e}"),
                    Ok(()) => {}
                }
                return;
            }
            _ = stop.cancelled(), if !draining => {
                draining = true;
                Pin::new(&mut conn).graceful_shutdown();
            }
            _ = tick.tick() => {
                if let Some(why) = state.expired(&limits) {
                    tracing::debug!("closing a connection: {why}");
                    return;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heads_are_judged_in_the_order_hyper_hands_them_out() {
        let s = ConnState::new();
        let head = b"POST /jobs HTTP/1.1\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n";
        for b in head.iter() {
            s.read(std::slice::from_ref(b));
        }
        assert_eq!(s.request_started(), Verdict::BothFramings);
        s.request_done();
        s.read(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n");
        assert_eq!(
            s.request_started(),
            Verdict::Fine,
            "the next head is judged on its own"
        );
        // Pipelined behind a request in flight: read before hyper hands it out.
        s.read(head);
        s.request_done();
        assert_eq!(
            s.request_started(),
            Verdict::BothFramings,
            "a pipelined head is judged too"
        );
    }

    #[test]
    fn only_final_heads_count() {
        assert_eq!(final_status(b"HTTP/1.1 400 Bad Request\r\n"), Some(400));
        assert_eq!(final_status(b"HTTP/1.1 100 Continue\r\n\r\n"), None);
        assert_eq!(final_status(b"data: {}\n\n"), None);
        let a = String::from_utf8(json_answer(431)).unwrap();
        assert!(
            a.starts_with("HTTP/1.1 431 Request Header Fields Too Large\r\n"),
            "{a}"
        );
        assert!(
            a.ends_with(
                r#""code":"invalid_request","message":"the request headers are too large"}"#
            ),
            "{a}"
        );
    }

    #[test]
    fn watchdog_times_heads_then_idleness() {
        let limits = ConnLimits {
            header_read_timeout: Duration::from_millis(30),
            idle_timeout: Duration::from_millis(60),
            ..ConnLimits::default()
        };
        let s = ConnState::new();
        assert_eq!(s.expired(&limits), None);
        std::thread::sleep(Duration::from_millis(40));
        assert!(s.expired(&limits).unwrap().contains("headers"));
        s.request_started();
        assert_eq!(s.expired(&limits), None, "a request in flight is never cut");
        s.request_done();
        std::thread::sleep(Duration::from_millis(40));
        assert_eq!(
            s.expired(&limits),
            None,
            "idle, but within the idle timeout"
        );
        std::thread::sleep(Duration::from_millis(30));
        assert!(s.expired(&limits).unwrap().contains("idle"));
    }
}
