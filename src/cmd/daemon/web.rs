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
//! `[server] max_pages` event streams at once (more get 503); a page that
//! reads too slowly misses events (the broadcast's `lagged`, told to it),
//! never slows the session or the motion loop, which never wait on a page.

use std::convert::Infallible;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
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
}

#[derive(Default)]
struct Latest {
    localized: Option<(String, String)>,
    check_images: Option<(String, String)>,
}

impl Web {
    pub fn new(
        shared: Shared,
        journal: PathBuf,
        captures: Option<PathBuf>,
        info: Value,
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
        Arc::new(Self {
            bucket: Mutex::new(Bucket::new(shared.cfg.max_requests_per_s)),
            inflight: Arc::new(Semaphore::new(IN_FLIGHT)),
            pages: Arc::new(Semaphore::new(shared.cfg.max_pages)),
            shared,
            captures,
            latest,
            info,
            journal,
        })
    }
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
        .with_state(web)
}

/// Serve the page until the task is dropped.
pub async fn serve(listener: tokio::net::TcpListener, web: Arc<Web>) {
    if let Err(e) = axum::serve(listener, router(web)).await {
        tracing::error!("the operator's page stopped: {e}");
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

async fn index() -> Response {
    let mut r = asset(INDEX_HTML, "text/html; charset=utf-8");
    // Nothing but our own origin: no CDN, no inline script.
    r.headers_mut().insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; connect-src 'self'",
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

/// `POST /api/command`: one protocol request as the body.
async fn command(State(w): State<Arc<Web>>, body: axum::body::Bytes) -> Response {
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

/// `POST /api/stop`: STOP, whatever the body (no token, never limited).
async fn stop(State(w): State<Arc<Web>>) -> Json<Value> {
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
        (rx, first.into_iter(), permit),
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
