//! The command server: newline-delimited JSON over TCP (docs/protocol.md).
//! Each client has a reader (bounded lines, a token bucket, the token
//! check) and a writer fed by a bounded channel that merges its replies
//! with the broadcast events. A client that misbehaves gets an error line
//! and never affects the session or another client: a long line is
//! refused and skipped, requests too fast are refused, one client too many
//! is told so and closed, a slow reader misses events (and is told how
//! many), never replies. A STOP is passed to the motion thread before it
//! is queued for the session, and is never rate-limited or token-checked.

use std::sync::Arc;
use std::time::Instant;

use pleura::config::ServerConfig;
use pleura::protocol::{parse_line, Command, Line};
use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{broadcast, mpsc, oneshot, OwnedSemaphorePermit, Semaphore};

use super::hub::{error, Msg};

/// Lines waiting for a client's socket (replies and events together).
const CLIENT_QUEUE: usize = 256;
/// Requests one client may have awaiting their replies.
pub const IN_FLIGHT: usize = 8;

/// What every connection shares.
#[derive(Clone)]
pub struct Shared {
    pub cfg: ServerConfig,
    pub hub: mpsc::Sender<Msg>,
    pub events: broadcast::Sender<String>,
    /// STOP's fast path to the motion thread.
    pub stop: Arc<dyn Fn() + Send + Sync>,
    pub clients: Arc<Semaphore>,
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
                let mut sock = sock;
                let line = error(
                    "too_many_clients",
                    &format!("{} clients are connected already", shared.cfg.max_clients),
                );
                let _ = sock.write_all(format!("{line}\n").as_bytes()).await;
                return;
            };
            tracing::info!(%peer, "client connected");
            client(sock, &shared).await;
            tracing::info!(%peer, "client gone");
            drop(permit);
        });
    }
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

/// Constant-time comparison of the token.
fn same(a: &str, b: &str) -> bool {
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
    loop {
        buf.clear();
        let Ok(n) = (&mut reader)
            .take(max as u64 + 1)
            .read_until(b'\n', &mut buf)
            .await
        else {
            break;
        };
        if n == 0 {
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
    if is_stop {
        // Before anything else: the arm stops at its next cycle.
        (shared.stop)();
    } else {
        if !token_ok(&shared.cfg, line.token.as_deref()) {
            return Submitted::Now(error(
                "unauthorized",
                "this request needs the configured token",
            ));
        }
        if !rate_ok() {
            return Submitted::Now(error(
                "rate_limited",
                &format!(
                    "at most {} requests per second",
                    shared.cfg.max_requests_per_s
                ),
            ));
        }
    }
    let permit = if is_stop {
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
    };
    // STOP never waits behind a full queue: it was already acted on.
    let queued = if is_stop {
        shared.hub.try_send(msg).map_err(|_| ())
    } else {
        shared.hub.send(msg).await.map_err(|_| ())
    };
    if queued.is_err() {
        return Submitted::Now(if is_stop {
            json!({"ok": true, "note": "the arm was stopped; the session is busy"})
        } else {
            error("unavailable", "the session has ended")
        });
    }
    Submitted::Later(rx, permit)
}

/// Whether a request's token is the configured one (any, when none is set).
pub fn token_ok(cfg: &ServerConfig, token: Option<&str>) -> bool {
    cfg.token.is_empty() || token.is_some_and(|t| same(t, &cfg.token))
}
