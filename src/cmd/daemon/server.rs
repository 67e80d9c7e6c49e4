//! The command server: newline-delimited JSON over TCP (docs/protocol.md).
//! Each client has a reader (bounded lines, a token bucket, the token
//! check, an idle timeout) and a writer fed by a bounded channel that
//! merges its replies with the broadcast events. A client that misbehaves
//! gets an error line and never affects the session or another client: a
//! long line is refused and skipped, requests too fast are refused, a slow
//! reader misses events (and is told how many), never replies. A
//! connection whose first line is an HTTP request line is closed with
//! nothing done (a web page can make a browser send one: its body would
//! otherwise be read as requests). One client too many is still read: if
//! its first line is a STOP, the STOP is taken, and then it is closed. A
//! STOP bumps the motion thread's stop epoch before it is queued for the
//! session, and is never rate-limited or token-checked.

use std::sync::Arc;
use std::time::{Duration, Instant};

use pleura::config::ServerConfig;
use pleura::protocol::{parse_line, Command, Line};
use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{broadcast, mpsc, oneshot, OwnedSemaphorePermit, Semaphore};

use super::hub::{error, Msg};
use super::motion::Signal;

/// Lines waiting for a client's socket (replies and events together).
const CLIENT_QUEUE: usize = 256;
/// Requests one client may have awaiting their replies.
pub const IN_FLIGHT: usize = 8;
/// Connections past `max_clients` read at once for a STOP in their first
/// line; more than this are closed unread.
pub const OVERFLOW_CONNECTIONS: usize = 16;
/// How long a connection past `max_clients` has to send its first line.
const OVERFLOW_FIRST_LINE: Duration = Duration::from_secs(2);

/// What every connection shares.
#[derive(Clone)]
pub struct Shared {
    pub cfg: ServerConfig,
    pub hub: mpsc::Sender<Msg>,
    pub events: broadcast::Sender<String>,
    /// STOP's fast path: the motion thread's stop epoch.
    pub signal: Arc<Signal>,
    pub clients: Arc<Semaphore>,
    /// Connections past `max_clients` being read for a STOP.
    pub overflow: Arc<Semaphore>,
    /// The operator's pages streaming events now (`status` shows it).
    pub pages_open: Arc<std::sync::atomic::AtomicUsize>,
}

/// Accept clients until the listener fails or the task is dropped.
pub async fn serve(listener: TcpListener, shared: Shared) {
    loop {
        let Ok((sock, peer)) = listener.accept().await else {
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
            continue;
        };
        let _ = sock.set_nodelay(true);
        let shared = shared.clone();
        tokio::spawn(async move {
            let Ok(permit) = shared.clients.clone().try_acquire_owned() else {
                // Still read: a STOP is always taken.
                let Ok(extra) = shared.overflow.clone().try_acquire_owned() else {
                    return;
                };
                overflowing(sock, &shared).await;
                drop(extra);
                return;
            };
            tracing::info!(%peer, "client connected");
            client(sock, &shared).await;
            tracing::info!(%peer, "client gone");
            drop(permit);
        });
    }
}

/// A client past `max_clients`: its first line is read (bounded, within
/// [`OVERFLOW_FIRST_LINE`]); a STOP is taken and answered, anything else
/// is told the server is full; then it is closed.
async fn overflowing(sock: TcpStream, shared: &Shared) {
    let (rd, mut wr) = sock.into_split();
    let mut reader = BufReader::new(rd);
    let mut buf = Vec::new();
    let max = shared.cfg.max_line_bytes as u64;
    let read = tokio::time::timeout(
        OVERFLOW_FIRST_LINE,
        (&mut reader).take(max + 1).read_until(b'\n', &mut buf),
    )
    .await;
    let full = error(
        "too_many_clients",
        &format!(
            "{} clients are connected already: this connection takes a STOP only",
            shared.cfg.max_clients
        ),
    );
    let line = match (read, std::str::from_utf8(&buf).map(parse_line)) {
        (Ok(Ok(_)), Ok(Ok(l))) if l.command == (Command::Stop {}) => {
            let id = l.id.clone();
            let inflight = Arc::new(Semaphore::new(1));
            let mut never = || false;
            let v = match submit(l, shared, &mut never, &inflight, 1).await {
                Submitted::Now(v) => v,
                Submitted::Later(rx, _) => {
                    match tokio::time::timeout(Duration::from_secs(2), rx).await {
                        Ok(Ok(v)) => v,
                        _ => {
                            json!({"ok": true, "note": "the arm was stopped; the session did not answer in time"})
                        }
                    }
                }
            };
            let mut v = with_id(v, id.as_ref());
            v["note"] = json!("too many clients: this connection took the STOP and is closed");
            v
        }
        _ => full,
    };
    let _ = wr.write_all(format!("{line}\n").as_bytes()).await;
}

/// `METHOD target HTTP/x.y`: the first line of an HTTP request, which a
/// browser sends for any page that asks it to (a fetch, a form).
fn http_request_line(line: &str) -> bool {
    let mut parts = line.trim_end_matches(['\r', '\n']).split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return false;
    };
    (1..=16).contains(&method.len())
        && method.bytes().all(|b| b.is_ascii_uppercase())
        && !target.is_empty()
        && version.starts_with("HTTP/")
}

/// A token bucket of `rate` per second, `rate` deep.
pub struct Bucket {
    rate: f64,
    tokens: f64,
    at: Instant,
}

impl Bucket {
    pub fn new(rate: f64) -> Self {
        Self {
            rate,
            tokens: rate,
            at: Instant::now(),
        }
    }

    pub fn take(&mut self) -> bool {
        let now = Instant::now();
        self.tokens =
            (self.tokens + now.duration_since(self.at).as_secs_f64() * self.rate).min(self.rate);
        self.at = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

pub fn with_id(mut v: Value, id: Option<&Value>) -> Value {
    if let Some(id) = id {
        v["id"] = id.clone();
    }
    v
}

/// Constant-time comparison of a token (the protocol's, the page's
/// session token).
pub(super) fn same_token(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

async fn client(sock: TcpStream, shared: &Shared) {
    let (rd, mut wr) = sock.into_split();
    let (out_tx, mut out_rx) = mpsc::channel::<String>(CLIENT_QUEUE);
    // Writer: replies and events, in order, to the socket.
    let writer = tokio::spawn(async move {
        while let Some(line) = out_rx.recv().await {
            if wr.write_all(line.as_bytes()).await.is_err() || wr.write_all(b"\n").await.is_err() {
                break;
            }
        }
    });
    // Events: dropped for this client when its queue is full, and counted.
    let mut sub = shared.events.subscribe();
    let ev_tx = out_tx.clone();
    let events = tokio::spawn(async move {
        let mut missed = 0u64;
        loop {
            let line = match sub.recv().await {
                Ok(l) => l,
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    missed += n;
                    continue;
                }
                Err(broadcast::error::RecvError::Closed) => break,
            };
            if missed > 0
                && ev_tx
                    .try_send(json!({"event": "lagged", "missed": missed}).to_string())
                    .is_ok()
            {
                missed = 0;
            }
            if ev_tx.try_send(line).is_err() {
                if ev_tx.is_closed() {
                    break;
                }
                missed += 1;
            }
        }
    });
    let max = shared.cfg.max_line_bytes;
    let mut reader = BufReader::new(rd);
    let mut bucket = Bucket::new(shared.cfg.max_requests_per_s);
    let mut buf = Vec::with_capacity(1024);
    // Requests of this client awaiting their reply (a localize, a move):
    // the reader goes on meanwhile, so a STOP is read at once.
    let inflight = Arc::new(Semaphore::new(IN_FLIGHT));
    let idle = Duration::from_secs_f64(shared.cfg.idle_timeout_s);
    let mut first = true;
    // A read cut by the idle timeout keeps what it read (read_until
    // appends): the next read goes on with the same line.
    let mut partial = false;
    loop {
        if !std::mem::take(&mut partial) {
            buf.clear();
        }
        let read = tokio::time::timeout(
            idle,
            (&mut reader)
                .take(max as u64 + 1)
                .read_until(b'\n', &mut buf),
        )
        .await;
        let n = match read {
            Ok(Ok(n)) => n,
            Ok(Err(_)) => break,
            Err(_) if inflight.available_permits() < IN_FLIGHT => {
                // A request still awaits its reply: not idle.
                partial = true;
                continue;
            }
            Err(_) => {
                let bye = json!({"event": "closed", "reason": format!(
                    "no request for {:.0} s: idle connections are closed", idle.as_secs_f64()
                )});
                let _ = out_tx.send(bye.to_string()).await;
                break;
            }
        };
        if n == 0 {
            break;
        }
        if std::mem::take(&mut first) && std::str::from_utf8(&buf).is_ok_and(http_request_line) {
            // A browser made to talk to this port by some web page: close
            // it with nothing done.
            tracing::warn!("an HTTP request on the protocol's port: closed unread");
            let e = error(
                "not_the_protocol",
                "this port speaks newline-delimited JSON, not HTTP: closed",
            );
            let _ = out_tx.send(e.to_string()).await;
            break;
        }
        if buf.last() != Some(&b'\n') {
            if buf.len() > max {
                // Too long: refuse it and skip to its end.
                let e = error(
                    "line_too_long",
                    &format!("a request line is at most {max} bytes"),
                );
                if out_tx.send(e.to_string()).await.is_err() {
                    break;
                }
                if !skip_line(&mut reader).await {
                    break;
                }
                continue;
            }
            // The peer closed mid-line: nothing to answer.
            break;
        }
        let Ok(text) = std::str::from_utf8(&buf) else {
            let e = error("bad_request", "a request line must be UTF-8");
            if out_tx.send(e.to_string()).await.is_err() {
                break;
            }
            continue;
        };
        if let Some(reply) = handle_line(text, shared, &mut bucket, &out_tx, &inflight).await {
            if out_tx.send(reply.to_string()).await.is_err() {
                break;
            }
        }
    }
    events.abort();
    drop(out_tx);
    let _ = writer.await;
}

/// Read and drop bytes up to the next newline; `false` at the end of the
/// stream.
async fn skip_line<R: tokio::io::AsyncBufRead + Unpin>(r: &mut R) -> bool {
    loop {
        let chunk = match r.fill_buf().await {
            Ok([]) | Err(_) => return false,
            Ok(c) => c,
        };
        if let Some(i) = chunk.iter().position(|b| *b == b'\n') {
            r.consume(i + 1);
            return true;
        }
        let n = chunk.len();
        r.consume(n);
    }
}

/// Handle one line: the reply now, or `None` when a task sends it later
/// (work that takes time: the reader must go on to see a STOP).
async fn handle_line(
    text: &str,
    shared: &Shared,
    bucket: &mut Bucket,
    out: &mpsc::Sender<String>,
    inflight: &Arc<Semaphore>,
) -> Option<Value> {
    if text.trim().is_empty() {
        return Some(error("bad_request", "an empty line is not a request"));
    }
    let line = match parse_line(text) {
        Ok(l) => l,
        Err((e, id)) => return Some(with_id(error(e.kind, &e.message), id.as_ref())),
    };
    let id = line.id.clone();
    match submit(line, shared, &mut || bucket.take(), inflight, IN_FLIGHT).await {
        Submitted::Now(v) => Some(with_id(v, id.as_ref())),
        Submitted::Later(rx, permit) => {
            let out = out.clone();
            tokio::spawn(async move {
                let v = rx
                    .await
                    .unwrap_or_else(|_| error("unavailable", "the session has ended"));
                let _ = out.send(with_id(v, id.as_ref()).to_string()).await;
                drop(permit);
            });
            None
        }
    }
}

/// What became of a request.
pub enum Submitted {
    /// Answered at once (a refusal before the session saw it).
    Now(Value),
    /// Queued for the session: its reply comes on the channel; the permit
    /// (none for STOP) counts it among the requests awaiting replies.
    Later(oneshot::Receiver<Value>, Option<OwnedSemaphorePermit>),
}

/// Pass one parsed request to the session, as every front end does (the
/// TCP protocol, the page): STOP first to the motion thread, then the
/// token, the rate (`rate_ok` takes from the caller's bucket) and the
/// in-flight limits for everything else.
pub async fn submit(
    line: Line,
    shared: &Shared,
    rate_ok: &mut (dyn FnMut() -> bool + Send),
    inflight: &Arc<Semaphore>,
    inflight_max: usize,
) -> Submitted {
    let is_stop = line.command == (Command::Stop {});
    let is_halt = line.command == (Command::Halt {});
    let mut stop_epoch = None;
    if is_stop {
        // Before anything else: the arm stops at once.
        stop_epoch = Some(shared.signal.stop());
    } else {
        if !token_ok(&shared.cfg, line.token.as_deref()) {
            return Submitted::Now(error(
                "unauthorized",
                "this request needs the configured token",
            ));
        }
        if is_halt {
            // Never rate-limited: the arm freezes at once.
            stop_epoch = Some(shared.signal.halt());
        } else if !rate_ok() {
            return Submitted::Now(error(
                "rate_limited",
                &format!(
                    "at most {} requests per second",
                    shared.cfg.max_requests_per_s
                ),
            ));
        }
    }
    let permit = if is_stop || is_halt {
        None
    } else {
        match inflight.clone().try_acquire_owned() {
            Ok(p) => Some(p),
            Err(_) => {
                return Submitted::Now(error(
                    "too_many_requests",
                    &format!("at most {inflight_max} requests may await their replies"),
                ))
            }
        }
    };
    let (tx, rx) = oneshot::channel();
    let msg = Msg::Request {
        command: line.command,
        reply: tx,
        stop_epoch,
    };
    // STOP never waits behind a full queue: it was already acted on (and
    // the session task hears of it by the signal).
    let queued = if stop_epoch.is_some() {
        shared.hub.try_send(msg).map_err(|_| ())
    } else {
        shared.hub.send(msg).await.map_err(|_| ())
    };
    if queued.is_err() {
        return Submitted::Now(if stop_epoch.is_some() {
            json!({"ok": true, "note": "the arm was stopped; the session is busy"})
        } else {
            error("unavailable", "the session has ended")
        });
    }
    Submitted::Later(rx, permit)
}

/// Whether a request's token is the configured one (any, when none is set).
pub fn token_ok(cfg: &ServerConfig, token: Option<&str>) -> bool {
    cfg.token.is_empty() || token.is_some_and(|t| same_token(t, &cfg.token))
}

#[cfg(test)]
mod tests {
    use super::http_request_line;

    #[test]
    fn http_request_lines_are_told_from_protocol_lines() {
        for http in [
            "POST / HTTP/1.1\r\n",
            "GET /api/events HTTP/1.0\n",
            "OPTIONS * HTTP/1.1\r\n",
            "PUT /x HTTP/2\r\n",
        ] {
            assert!(http_request_line(http), "{http:?}");
        }
        for line in [
            "STOP\n",
            "{\"cmd\":\"status\"}\n",
            "GET\n",
            "get / http/1.1\n",
            "POST / HTTP/1.1 extra\n",
            "POST  HTTP/1.1\n",
        ] {
            assert!(!http_request_line(line), "{line:?}");
        }
    }
}
