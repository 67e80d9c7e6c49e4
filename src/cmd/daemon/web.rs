//! The operator's page (docs/page.md): one page and its two assets,
//! embedded in the binary, over HTTP/1.1 on the daemon's own runtime
//! (axum). It speaks the TCP protocol's language and nothing else: a
//! button posts a protocol request (`/api/command`, the same parser, the
//! same token, rate and in-flight rules through `server::submit`), STOP has
//! its own route that sets the motion thread's flag before anything else,
//! and the page's live view is the daemon's event stream itself as
//! server-sent events (`/api/events`), preceded by a `status` reply and the
//! latest localization. The localization's frames are read from the
//! journal's capture folders (`/captures/<id>/<file>`).
//!
//! Bounds: request bodies are at most `[server] max_line_bytes`; at most
//! `[server] max_pages` event streams at once (more get 503) and
//! `[server] max_http_connections` connections (more wait in the backlog;
//! each request's headers must arrive within 10 s); a page that reads too
//! slowly misses events (the broadcast's `lagged`, told to it), never
//! slows the session or the motion loop, which never wait on a page.
//!
//! Only the operator's own page may act (docs/page.md "Who may act"):
//! every request must name the page's own host (`Host`: its listen
//! address, `localhost` at its port, or `[server] http_hosts` — DNS
//! rebinding gets nowhere); a command must come from the page's own
//! `Origin`, as `application/json`, with the per-start session token the
//! page carries in a header (`X-Pleura-Session`, never in a URL); STOP is
//! refused only from a foreign origin; no response may be framed
//! (`frame-ancestors 'none'`).

use std::convert::Infallible;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use pleura::protocol::{parse_line, Command, Line};
use serde::Deserialize;
use serde_json::{json, Value};
use tokio::sync::{broadcast, Semaphore};

use super::hub::error;
use super::server::{submit, token_ok, with_id, Bucket, Shared, Submitted};

/// Requests of all pages together awaiting their replies.
const IN_FLIGHT: usize = 16;
/// A request's headers must arrive within this (slow clients cannot hold
/// connections).
const HEADER_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);
/// The header that carries the page's per-start session token.
pub const SESSION_HEADER: &str = "x-pleura-session";
/// Where the page's HTML holds its session token.
const SESSION_MARK: &str = "__PLEURA_SESSION__";
/// The largest file `/captures/` serves (a colour frame is ~1 MB).
const MAX_FILE_BYTES: u64 = 32 << 20;

const INDEX_HTML: &str = include_str!("page/index.html");
const APP_JS: &str = include_str!("page/app.js");
const APP_CSS: &str = include_str!("page/app.css");

/// What the page's handlers share.
pub struct Web {
    shared: Shared,
    /// One bucket for every page (HTTP requests have no connection to
    /// belong to).
    bucket: Mutex<Bucket>,
    inflight: Arc<Semaphore>,
    pages: Arc<Semaphore>,
    /// The journal's capture folders (none: captures are not written).
    captures: Option<PathBuf>,
    /// The latest `localized` event and its `check_images`, for a page
    /// that opens after them.
    latest: Arc<Mutex<Latest>>,
    /// Contact force limits, for the plot.
    info: Value,
    /// The journal's database, for its recent sessions.
    journal: PathBuf,
    /// The `Host` values this page answers to, lower case.
    hosts: Vec<String>,
    /// The per-start token: only a page this daemon served holds it.
    session: String,
}

#[derive(Default)]
struct Latest {
    localized: Option<(String, String)>,
    check_images: Option<(String, String)>,
}

/// A fresh random token (128 bits from the kernel's generator, hex).
pub fn new_session_token() -> std::io::Result<String> {
    use std::io::Read;
    let mut b = [0u8; 16];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut b)?;
    Ok(b.iter().fold(String::with_capacity(32), |mut s, x| {
        use std::fmt::Write as _;
        let _ = write!(s, "{x:02x}");
        s
    }))
}

/// The `Host` values a page listening on `at` answers to: its own address,
/// `localhost` at its port (loopback only), and the configured others.
pub fn allowed_hosts(at: std::net::SocketAddr, extra: &[String]) -> Vec<String> {
    let port = at.port();
    let mut hosts: Vec<String> = extra.iter().map(|h| h.to_ascii_lowercase()).collect();
    if !at.ip().is_unspecified() {
        hosts.push(at.to_string());
    }
    if at.ip().is_loopback() {
        hosts.push(format!("localhost:{port}"));
        hosts.push(format!("127.0.0.1:{port}"));
        hosts.push(format!("[::1]:{port}"));
    }
    hosts.sort();
    hosts.dedup();
    hosts
}

impl Web {
    pub fn new(
        shared: Shared,
        journal: PathBuf,
        captures: Option<PathBuf>,
        info: Value,
        at: std::net::SocketAddr,
        session: String,
    ) -> Arc<Self> {
        let latest = Arc::new(Mutex::new(Latest::default()));
        // Keep the latest localization (one subscriber, ends with the bus).
        let mut rx = shared.events.subscribe();
        let keep = latest.clone();
        tokio::spawn(async move {
            loop {
                match rx.recv().await {
                    Ok(line) => remember(&keep, line),
                    Err(broadcast::error::RecvError::Lagged(_)) => {}
                    Err(broadcast::error::RecvError::Closed) => break,
                }
            }
        });
        let shared_hosts = shared.cfg.http_hosts.clone();
        Arc::new(Self {
            bucket: Mutex::new(Bucket::new(shared.cfg.max_requests_per_s)),
            inflight: Arc::new(Semaphore::new(IN_FLIGHT)),
            pages: Arc::new(Semaphore::new(shared.cfg.max_pages)),
            shared,
            captures,
            latest,
            info,
            journal,
            hosts: allowed_hosts(at, &shared_hosts),
            session,
        })
    }

    fn host_ok(&self, headers: &HeaderMap) -> bool {
        headers
            .get(header::HOST)
            .and_then(|h| h.to_str().ok())
            .is_some_and(|h| self.hosts.iter().any(|a| a.eq_ignore_ascii_case(h)))
    }

    /// The request's `Origin`: `None` when it sent none, `Some(ours)`.
    fn origin(&self, headers: &HeaderMap) -> Option<bool> {
        headers.get(header::ORIGIN).map(|o| {
            o.to_str().ok().is_some_and(|o| {
                o.strip_prefix("http://")
                    .is_some_and(|h| self.hosts.iter().any(|a| a.eq_ignore_ascii_case(h)))
            })
        })
    }

    /// Whether a command comes from this daemon's own page: its origin, as
    /// JSON, with its session token. `Err`: the refusal.
    fn is_the_pages(&self, headers: &HeaderMap) -> Result<(), Response> {
        if self.origin(headers) != Some(true) {
            return Err(refused(
                StatusCode::FORBIDDEN,
                "forbidden_origin",
                "commands are taken from the operator's page only (its own Origin)",
            ));
        }
        let json = headers
            .get(header::CONTENT_TYPE)
            .and_then(|c| c.to_str().ok())
            .is_some_and(|c| {
                c.split(';')
                    .next()
                    .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
            });
        if !json {
            return Err(refused(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "bad_content_type",
                "a command is application/json",
            ));
        }
        let token = headers.get(SESSION_HEADER).and_then(|t| t.to_str().ok());
        if !token.is_some_and(|t| super::server::same_token(t, &self.session)) {
            return Err(refused(
                StatusCode::FORBIDDEN,
                "unauthorized",
                "a command needs the page's session token (reload the page: the daemon restarted)",
            ));
        }
        Ok(())
    }
}

/// Every request: the page's own host only; every response: not to be
/// framed, sniffed or referred.
async fn guard(State(w): State<Arc<Web>>, req: Request, next: Next) -> Response {
    let mut r = if w.host_ok(req.headers()) {
        next.run(req).await
    } else {
        refused(
            StatusCode::MISDIRECTED_REQUEST,
            "forbidden_host",
            "this page answers to its own address only",
        )
    };
    let h = r.headers_mut();
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    if !h.contains_key(header::CONTENT_SECURITY_POLICY) {
        h.insert(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static("frame-ancestors 'none'"),
        );
    }
    r
}

fn remember(keep: &Mutex<Latest>, line: String) {
    let Ok(v) = serde_json::from_str::<Value>(&line) else {
        return;
    };
    let id = v["localization_id"].as_str().unwrap_or_default().to_owned();
    let mut l = keep
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    match v["event"].as_str() {
        Some("localized") => {
            l.localized = Some((id, line));
            l.check_images = None;
        }
        Some("check_images") if l.localized.as_ref().is_some_and(|(i, _)| *i == id) => {
            l.check_images = Some((id, line));
        }
        _ => {}
    }
}

/// The page's routes.
pub fn router(web: Arc<Web>) -> Router {
    let max_body = web.shared.cfg.max_line_bytes;
    Router::new()
        .route("/", get(index))
        .route(
            "/app.js",
            get(|| async { asset(APP_JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/app.css",
            get(|| async { asset(APP_CSS, "text/css; charset=utf-8") }),
        )
        .route("/api/info", get(info))
        .route("/api/events", get(events))
        .route("/api/command", post(command))
        .route("/api/stop", post(stop))
        .route("/api/journal", get(journal))
        .route("/captures/{id}/{file}", get(capture_file))
        .layer(DefaultBodyLimit::max(max_body))
        .layer(axum::middleware::from_fn_with_state(web.clone(), guard))
        .with_state(web)
}

/// Serve the page until the task is dropped: at most
/// `max_http_connections` connections at once (the next waits in the
/// listen backlog), each request's headers within [`HEADER_TIMEOUT`].
pub async fn serve(listener: tokio::net::TcpListener, web: Arc<Web>) {
    let conns = Arc::new(Semaphore::new(web.shared.cfg.max_http_connections));
    let app = router(web);
    loop {
        let Ok(permit) = conns.clone().acquire_owned().await else {
            return;
        };
        let Ok((sock, _)) = listener.accept().await else {
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
            continue;
        };
        let svc = hyper_util::service::TowerToHyperService::new(app.clone());
        tokio::spawn(async move {
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(hyper_util::rt::TokioTimer::new())
                .header_read_timeout(HEADER_TIMEOUT)
                .serve_connection(hyper_util::rt::TokioIo::new(sock), svc);
            if let Err(e) = conn.await {
                tracing::debug!("a page connection ended: {e}");
            }
            drop(permit);
        });
    }
}

fn asset(body: &'static str, kind: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(kind)),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        body,
    )
        .into_response()
}

async fn index(State(w): State<Arc<Web>>) -> Response {
    // The page carries its session token (in the document, never a URL).
    let html = INDEX_HTML.replace(SESSION_MARK, &w.session);
    let mut r = (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/html; charset=utf-8"),
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
        ],
        html,
    )
        .into_response();
    // Nothing but our own origin: no CDN, no inline script, no framing.
    r.headers_mut().insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; connect-src 'self'; frame-ancestors 'none'; form-action 'self'; base-uri 'none'",
        ),
    );
    r
}

#[derive(Deserialize)]
struct TokenQuery {
    token: Option<String>,
}

fn refused(status: StatusCode, kind: &str, message: &str) -> Response {
    (status, Json(error(kind, message))).into_response()
}

fn unauthorized() -> Response {
    refused(
        StatusCode::UNAUTHORIZED,
        "unauthorized",
        "this request needs the configured token",
    )
}

async fn info(State(w): State<Arc<Web>>) -> Json<Value> {
    let mut v = w.info.clone();
    v["token_required"] = json!(!w.shared.cfg.token.is_empty());
    Json(v)
}

/// Submit one request and wait for its reply (the page has one request
/// per HTTP exchange).
async fn run(w: &Web, line: Line) -> Value {
    let id = line.id.clone();
    let bucket = &w.bucket;
    let mut rate_ok = || {
        bucket
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take()
    };
    let submitted = submit(line, &w.shared, &mut rate_ok, &w.inflight, IN_FLIGHT).await;
    let v = match submitted {
        Submitted::Now(v) => v,
        Submitted::Later(rx, permit) => {
            let v = rx
                .await
                .unwrap_or_else(|_| error("unavailable", "the session has ended"));
            drop(permit);
            v
        }
    };
    with_id(v, id.as_ref())
}

/// `POST /api/command`: one protocol request as the body, from the page.
async fn command(
    State(w): State<Arc<Web>>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    if let Err(r) = w.is_the_pages(&headers) {
        return r;
    }
    let Ok(text) = std::str::from_utf8(&body) else {
        return Json(error("bad_request", "a request must be UTF-8")).into_response();
    };
    if text.trim().is_empty() {
        return Json(error("bad_request", "an empty body is not a request")).into_response();
    }
    match parse_line(text) {
        Ok(line) => Json(run(&w, line).await).into_response(),
        Err((e, id)) => Json(with_id(error(e.kind, &e.message), id.as_ref())).into_response(),
    }
}

/// `POST /api/stop`: STOP, whatever the body (no token, never limited),
/// from anything but a foreign origin.
async fn stop(State(w): State<Arc<Web>>, headers: HeaderMap) -> Response {
    if w.origin(&headers) == Some(false) {
        return refused(
            StatusCode::FORBIDDEN,
            "forbidden_origin",
            "STOP from another web page is not taken",
        );
    }
    Json(
        run(
            &w,
            Line {
                id: None,
                token: None,
                command: Command::Stop {},
            },
        )
        .await,
    )
    .into_response()
}

/// One page streaming: counted while its stream lives.
struct PageOpen(Arc<std::sync::atomic::AtomicUsize>);

impl PageOpen {
    fn new(n: Arc<std::sync::atomic::AtomicUsize>) -> Self {
        n.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Self(n)
    }
}

impl Drop for PageOpen {
    fn drop(&mut self) {
        self.0.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
    }
}

/// `GET /api/events`: the daemon's events as server-sent events, after a
/// `status` reply (as `{"event": "status", ...}`) and the latest
/// localization.
async fn events(State(w): State<Arc<Web>>, Query(q): Query<TokenQuery>) -> Response {
    if !token_ok(&w.shared.cfg, q.token.as_deref()) {
        return unauthorized();
    }
    let Ok(permit) = w.pages.clone().try_acquire_owned() else {
        return refused(
            StatusCode::SERVICE_UNAVAILABLE,
            "too_many_clients",
            &format!("{} pages are streaming already", w.shared.cfg.max_pages),
        );
    };
    let open = PageOpen::new(w.shared.pages_open.clone());
    // Subscribed before the snapshot: nothing falls between the two.
    let rx = w.shared.events.subscribe();
    let mut status = run(
        &w,
        Line {
            id: None,
            token: q.token.clone(),
            command: Command::Status {},
        },
    )
    .await;
    status["event"] = json!("status");
    let mut first = vec![status.to_string()];
    {
        let l = w
            .latest
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        first.extend(l.localized.as_ref().map(|x| x.1.clone()));
        first.extend(l.check_images.as_ref().map(|x| x.1.clone()));
    }
    let stream = futures_util::stream::unfold(
        (rx, first.into_iter(), (permit, open)),
        |(mut rx, mut first, permit)| async move {
            if let Some(line) = first.next() {
                return Some((
                    Ok::<_, Infallible>(Event::default().data(line)),
                    (rx, first, permit),
                ));
            }
            let line = match rx.recv().await {
                Ok(line) => line,
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    json!({"event": "lagged", "missed": n}).to_string()
                }
                Err(broadcast::error::RecvError::Closed) => return None,
            };
            Some((Ok(Event::default().data(line)), (rx, first, permit)))
        },
    );
    Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// `GET /api/journal`: the recent sessions and their localizations, with
/// the files of each capture folder (read on the blocking pool, read-only).
async fn journal(State(w): State<Arc<Web>>, Query(q): Query<TokenQuery>) -> Response {
    if !token_ok(&w.shared.cfg, q.token.as_deref()) {
        return unauthorized();
    }
    let (db, captures) = (w.journal.clone(), w.captures.clone().unwrap_or_default());
    match tokio::task::spawn_blocking(move || super::journal::recent(&db, &captures, 10)).await {
        Ok(Ok(sessions)) => Json(json!({"ok": true, "sessions": sessions})).into_response(),
        Ok(Err(e)) => Json(error("journal_unavailable", &e)).into_response(),
        Err(e) => Json(error("journal_unavailable", &e.to_string())).into_response(),
    }
}

/// A name the capture routes accept: letters, digits, `-`, `_`, `.`, not
/// starting with a dot (no path can be built from it but a file in the
/// folder).
fn plain_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 128
        && !s.starts_with('.')
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'))
}

/// `GET /captures/<localization id>/<file>`: a picture or the metadata of
/// a capture the journal wrote.
async fn capture_file(
    State(w): State<Arc<Web>>,
    Path((id, file)): Path<(String, String)>,
    Query(q): Query<TokenQuery>,
) -> Response {
    if !token_ok(&w.shared.cfg, q.token.as_deref()) {
        return unauthorized();
    }
    let Some(root) = &w.captures else {
        return refused(
            StatusCode::NOT_FOUND,
            "not_found",
            "this daemon does not write captures ([journal] write_captures)",
        );
    };
    let kind = match file.rsplit_once('.').map(|(_, e)| e) {
        Some("png") => "image/png",
        Some("jpg" | "jpeg") => "image/jpeg",
        Some("json") => "application/json",
        _ => return refused(StatusCode::NOT_FOUND, "not_found", "no such file"),
    };
    if !plain_name(&id) || !plain_name(&file) {
        return refused(StatusCode::NOT_FOUND, "not_found", "no such file");
    }
    let path = root.join(&id).join(&file);
    let bytes = match tokio::fs::metadata(&path).await {
        Ok(m) if m.is_file() && m.len() <= MAX_FILE_BYTES => tokio::fs::read(&path).await,
        Ok(_) => return refused(StatusCode::NOT_FOUND, "not_found", "no such file"),
        Err(e) => Err(e),
    };
    match bytes {
        Ok(b) => ([(header::CONTENT_TYPE, HeaderValue::from_static(kind))], b).into_response(),
        Err(_) => refused(StatusCode::NOT_FOUND, "not_found", "no such file"),
    }
}

#[cfg(test)]
mod tests {
    use super::plain_name;

    #[test]
    fn capture_names_cannot_leave_the_folder() {
        for ok in [
            "L1-1797399150628",
            "cam0_color.png",
            "cam1_depth_on_color.png",
        ] {
            assert!(plain_name(ok), "{ok}");
        }
        for bad in ["", "..", ".hidden", "a/b", "a\\b", "..%2f", "x y", "é"] {
            assert!(!plain_name(bad), "{bad}");
        }
    }
}
