//! The requests in a connection's byte stream, followed head by head: each head is judged as it
//! arrives, pipelined heads included, and the verdicts wait in order until hyper hands their
//! requests to the service.
//!
//! Refused: a head naming both Transfer-Encoding and Content-Length (hyper prefers chunked; a
//! proxy in front may have preferred the length: request smuggling; hyper does not show the
//! service both headers, so the check reads the bytes), and a head with two Host headers (hyper
//! keeps the first; a proxy may have routed by the other). Bodies are skipped by the framing hyper
//! itself uses, so the next head is found where hyper finds it.

use std::collections::VecDeque;

/// Largest request head: hyper's read buffer (conn.rs sets it), so hyper answers 431 to longer
/// heads and closes the connection, and every head it parses is followed whole here.
pub(super) const MAX_HEAD: usize = 64 * 1024;
/// Longest chunk-size or trailer line followed.
const MAX_LINE: usize = 4096;

#[derive(Debug, Default)]
pub(super) struct Framer {
    phase: Phase,
    /// The head or line being read.
    buf: Vec<u8>,
    /// One per complete head, oldest first.
    verdicts: VecDeque<Verdict>,
}

/// What a head is judged to be.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub(super) enum Verdict {
    #[default]
    Fine,
    /// Both Transfer-Encoding and Content-Length.
    BothFramings,
    /// More than one Host header.
    TwoHosts,
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
enum Phase {
    #[default]
    Head,
    /// Bytes of a Content-Length body still to come.
    Fixed(u64),
    ChunkSize,
    /// Bytes of a chunk still to come, then its CRLF.
    ChunkData(u64),
    Trailers,
    /// Framing hyper refuses (a bad length or coding, a head too long): hyper answers and
    /// closes, so nothing after it is followed.
    Lost,
}

impl Framer {
    /// Bytes the client sent, in order.
    pub(super) fn feed(&mut self, mut data: &[u8]) {
        while !data.is_empty() {
            data = match self.phase {
                Phase::Lost => return,
                Phase::Head => self.head(data),
                Phase::Fixed(n) => {
                    let k = (n.min(data.len() as u64)) as usize;
                    self.phase = if k as u64 == n {
                        Phase::Head
                    } else {
                        Phase::Fixed(n - k as u64)
                    };
                    &data[k..]
                }
                Phase::ChunkData(n) => {
                    // The chunk's bytes and the CRLF after them.
                    let k = ((n).min(data.len() as u64)) as usize;
                    self.phase = if k as u64 == n {
                        Phase::ChunkSize
                    } else {
                        Phase::ChunkData(n - k as u64)
                    };
                    &data[k..]
                }
                Phase::ChunkSize | Phase::Trailers => self.line(data),
            };
        }
    }

    /// The verdict on the oldest head not yet handed out.
    pub(super) fn next_verdict(&mut self) -> Verdict {
        self.verdicts.pop_front().unwrap_or_default()
    }

    fn head<'a>(&mut self, data: &'a [u8]) -> &'a [u8] {
        // Empty lines before a request line are allowed (RFC 9112 2.2).
        if self.buf.is_empty() {
            let skip = data
                .iter()
                .take_while(|b| matches!(b, b'\r' | b'\n'))
                .count();
            if skip > 0 {
                return &data[skip..];
            }
        }
        let from = self.buf.len().saturating_sub(3);
        let take = data.len().min(MAX_HEAD - self.buf.len());
        self.buf.extend_from_slice(&data[..take]);
        let Some(pos) = find(&self.buf[from..], b"\r\n\r\n") else {
            if self.buf.len() >= MAX_HEAD {
                self.phase = Phase::Lost;
            }
            return &data[take..];
        };
        let end = from + pos + 4;
        let rest = &data[take - (self.buf.len() - end)..];
        self.buf.truncate(end);
        let (verdict, phase) = judge(&self.buf);
        self.verdicts.push_back(verdict);
        self.phase = phase;
        self.buf.clear();
        rest
    }

    /// A chunk-size line, or a trailer line (an empty one ends the body).
    fn line<'a>(&mut self, data: &'a [u8]) -> &'a [u8] {
        let Some(nl) = data.iter().position(|b| *b == b'\n') else {
            self.buf.extend_from_slice(data);
            if self.buf.len() > MAX_LINE {
                self.phase = Phase::Lost;
            }
            return &[];
        };
        self.buf.extend_from_slice(&data[..nl]);
        let line = self.buf.trim_ascii();
        self.phase = match self.phase {
            Phase::ChunkSize => {
                let size = line.split(|b| *b == b';').next().unwrap_or(b"");
                match std::str::from_utf8(size.trim_ascii())
                    .ok()
                    .and_then(|s| u64::from_str_radix(s, 16).ok())
                {
                    Some(0) => Phase::Trailers,
                    Some(n) => Phase::ChunkData(n.saturating_add(2)),
                    None => Phase::Lost,
                }
            }
            _ if line.is_empty() => Phase::Head,
            other => other,
        };
        self.buf.clear();
        &data[nl + 1..]
    }
}

/// A complete head's verdict, and how its body is framed (as hyper frames it).
fn judge(head: &[u8]) -> (Verdict, Phase) {
    let (mut te, mut cl, mut hosts) = (None::<&[u8]>, None::<&[u8]>, 0);
    for line in head.split(|b| *b == b'\n').skip(1) {
        let Some(colon) = line.iter().position(|b| *b == b':') else {
            continue;
        };
        let (name, value) = (line[..colon].trim_ascii(), line[colon + 1..].trim_ascii());
        if name.eq_ignore_ascii_case(b"transfer-encoding") {
            te = Some(value);
        } else if name.eq_ignore_ascii_case(b"content-length") {
            cl = Some(value);
        } else if name.eq_ignore_ascii_case(b"host") {
            hosts += 1;
        }
    }
    let phase = match (te, cl) {
        (Some(te), _) => {
            let last = te.rsplit(|b| *b == b',').next().unwrap_or(b"").trim_ascii();
            if last.eq_ignore_ascii_case(b"chunked") {
                Phase::ChunkSize
            } else {
                Phase::Lost
            }
        }
        (None, Some(cl)) => match content_length(cl) {
            Some(0) => Phase::Head,
            Some(n) => Phase::Fixed(n),
            None => Phase::Lost,
        },
        (None, None) => Phase::Head,
    };
    let verdict = if te.is_some() && cl.is_some() {
        Verdict::BothFramings
    } else if hosts > 1 {
        Verdict::TwoHosts
    } else {
        Verdict::Fine
    };
    (verdict, phase)
}

/// A Content-Length value; a list of equal values counts as one (as hyper reads it).
fn content_length(value: &[u8]) -> Option<u64> {
    let mut lengths = value.split(|b| *b == b',').map(|v| {
        std::str::from_utf8(v.trim_ascii())
            .ok()?
            .parse::<u64>()
            .ok()
    });
    let first = lengths.next()??;
    lengths.all(|l| l == Some(first)).then_some(first)
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;

    use Verdict::{BothFramings, Fine, TwoHosts};

    fn verdicts(stream: &[&[u8]]) -> Vec<Verdict> {
        let mut f = Framer::default();
        for part in stream {
            f.feed(part);
        }
        f.verdicts.into_iter().collect()
    }

    const AMBIGUOUS: &[u8] =
        b"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n";

    #[test]
    fn both_framings_are_seen_in_either_order_and_any_case() {
        let v = |h: &[u8]| judge(h).0;
        let te_cl = b"POST /jobs HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\ncontent-length: 5\r\n\r\n";
        assert_eq!(v(te_cl), BothFramings);
        let cl_te =
            b"POST /jobs HTTP/1.1\r\nContent-Length: 5\r\ntransfer-encoding : chunked\r\n\r\n";
        assert_eq!(v(cl_te), BothFramings);
        let other =
            b"POST /jobs HTTP/1.1\r\nContent-Length: 5\r\nX-Transfer-Encoding: chunked\r\n\r\n";
        assert_eq!(v(other), Fine);
    }

    #[test]
    fn two_host_headers_are_seen() {
        assert_eq!(
            judge(b"GET /jobs HTTP/1.1\r\nHost: a\r\nhost: b\r\n\r\n").0,
            TwoHosts
        );
        assert_eq!(
            judge(b"GET /jobs HTTP/1.1\r\nHost: a\r\nX-Host: b\r\n\r\n").0,
            Fine
        );
    }

    #[test]
    fn pipelined_heads_are_each_judged() {
        let health = b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n".as_slice();
        let stream = [health, AMBIGUOUS, health].concat();
        assert_eq!(verdicts(&[&stream]), [Fine, BothFramings, Fine]);
        // The same stream a byte at a time.
        let bytes: Vec<&[u8]> = stream.chunks(1).collect();
        assert_eq!(verdicts(&bytes), [Fine, BothFramings, Fine]);
    }

    #[test]
    fn bodies_are_skipped_by_their_framing() {
        // A body that looks like an ambiguous head is a body, not a head.
        let body = AMBIGUOUS;
        let fixed = [
            format!(
                "POST /jobs HTTP/1.1\r\nContent-Length: {}\r\n\r\n",
                body.len()
            )
            .as_bytes(),
            body,
            b"GET /health HTTP/1.1\r\n\r\n",
        ]
        .concat();
        assert_eq!(verdicts(&[&fixed]), [Fine, Fine]);
        let chunked = [
            format!(
                "POST /jobs HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n{:x};ext=1\r\n",
                body.len()
            )
            .as_bytes(),
            body,
            b"\r\n0\r\nX-Trailer: y\r\n\r\n",
            AMBIGUOUS,
        ]
        .concat();
        assert_eq!(verdicts(&[&chunked]), [Fine, BothFramings]);
        let bytes: Vec<&[u8]> = chunked.chunks(3).collect();
        assert_eq!(verdicts(&bytes), [Fine, BothFramings]);
    }

    #[test]
    fn framing_hyper_refuses_stops_the_following() {
        let bad_length = b"POST /jobs HTTP/1.1\r\nContent-Length: abc\r\n\r\n".as_slice();
        assert_eq!(verdicts(&[bad_length, AMBIGUOUS]), [Fine]);
        let gzip_only = b"POST /jobs HTTP/1.1\r\nTransfer-Encoding: gzip\r\n\r\n".as_slice();
        assert_eq!(content_length(b"5, 5"), Some(5));
        assert_eq!(content_length(b"5, 6"), None);
        assert_eq!(verdicts(&[gzip_only, AMBIGUOUS]), [Fine]);
    }
}
