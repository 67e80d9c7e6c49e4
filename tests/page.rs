//! The operator's page: what it shows and does in a real browser (Debian's
//! chromium through chromedriver), the rules of its routes, and that no
//! other web page can make it act — a second page served from another
//! loopback origin tries a no-cors fetch, a form POST, an iframe, and the
//! protocol's TCP port, and gets nowhere.

#[path = "common/mod.rs"]
mod common;
#[path = "common/daemon.rs"]
mod harness;
#[path = "common/webdriver.rs"]
mod webdriver;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::time::Duration;

use serde_json::{json, Value};

use harness::Daemon;

/// The replay cell's arm: the fake UR controller in-process through
/// `ur_rtde` (each test gives it its own loopback address).
#[cfg(feature = "ur-rtde")]
const FAKE_UR: (&str, &str) = ("robot", "driver = \"fake-ur\"");

fn port_of(page: &str) -> u16 {
    page.trim_end_matches('/')
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .expect("the page's port")
}

/// The operator's page in a real browser (headless chromium through
/// chromedriver) against the daemon: Localize shows both views drawn and
/// the targets table, a refusal is shown inline, Move T1 reaches `InContact`
/// with the force plot moving, STOP stops the arm (the protocol's events
/// say so: the arm was told `stop`, the approach finished `stopped`) and the
/// page shows Stopped. Screenshots of each step go to
/// `target/test-artefacts/page/`.
#[test]
fn the_operators_page_localizes_moves_and_stops_in_a_real_browser() {
    let Some((driver, chromium)) = webdriver::find() else {
        return;
    };
    #[cfg(feature = "ur-rtde")]
    let robot: &[(&str, &str)] = &[FAKE_UR, ("robot.ur_rtde", "host = \"127.0.0.151\"")];
    #[cfg(not(feature = "ur-rtde"))]
    let robot: &[(&str, &str)] = &[];
    // A hold long enough that the STOP below lands in it (a STOP once the
    // retract has begun lets the retract go on: no stop is sent).
    let mut robot = robot.to_vec();
    robot.push(("motion.approach", "hold_s = 5.0"));
    let d = Daemon::start("page", &robot);
    let mut watch = d.client();
    let shots = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/test-artefacts/page");
    std::fs::create_dir_all(&shots).expect("artefact folder");
    let b = webdriver::Browser::start(&driver, &chromium, 1280, 1700);
    let shot = |name: &str| {
        let png = b.screenshot();
        assert!(png.starts_with(b"\x89PNG"), "a PNG screenshot");
        std::fs::write(shots.join(format!("{name}.png")), png).expect("screenshot");
    };
    let explain = "return [document.getElementById('state').textContent, \
                   document.getElementById('message').textContent, \
                   document.getElementById('link').textContent].join(' | ')";
    let text = |id: &str| format!("document.getElementById('{id}').textContent");
    b.open(&d.page);
    b.wait(
        20.0,
        &format!(
            "return {} === 'live' && {} === 'Idle'",
            text("link"),
            text("state")
        ),
        explain,
    );
    shot("01-idle");

    // Localize: both views drawn with this localization, every target in
    // the table, the depth-on-colour pictures loaded.
    b.click("#localize-front");
    b.wait(
        30.0,
        &format!("return {} === 'Localized'", text("state")),
        explain,
    );
    let id = watch.until(10.0, |e| e["event"] == "localized")["localization_id"]
        .as_str()
        .expect("id")
        .to_owned();
    b.wait(
        20.0,
        &format!(
            "const c = [...document.querySelectorAll('canvas.view')]; \
             return c.length === 2 && c.every(x => x.dataset.drawn === '{id}')"
        ),
        explain,
    );
    b.wait(
        10.0,
        "return [...document.querySelectorAll('#check-images img')].filter(i => i.complete && i.naturalWidth > 0).length === 2",
        "return document.getElementById('check-images').innerHTML",
    );
    let rows = b.eval(
        "return [...document.querySelectorAll('#targets tbody tr')].map(r => [r.dataset.target, r.dataset.usable])",
    );
    let rows: Vec<(String, String)> = serde_json::from_value(rows).expect("rows");
    let names: Vec<&str> = rows.iter().map(|r| r.0.as_str()).collect();
    for t in ["T1", "T2", "T4", "T1L", "T2L", "T4L"] {
        assert!(names.contains(&t), "{t} in the table: {rows:?}");
    }
    assert!(
        rows.iter().any(|r| r.0 == "T1" && r.1 == "true"),
        "{rows:?}"
    );
    // The canvas really holds a drawing: a target's green somewhere.
    let green = b.eval(
        "const c = document.querySelector('canvas.view'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; \
         let n = 0; for (let i = 0; i < d.length; i += 4) { if (d[i] === 40 && d[i+1] === 220 && d[i+2] === 60) n++; } return n",
    );
    assert!(
        green.as_u64().unwrap_or(0) > 20,
        "target marks drawn: {green}"
    );
    // The journal panel links this localization's frames.
    b.wait(
        10.0,
        &format!(
            "return [...document.querySelectorAll('#sessions a')].some(a => a.href.includes('/captures/{id}/capture.json'))"
        ),
        "return document.getElementById('sessions').innerHTML",
    );
    shot("02-localized");

    // A refusal from the daemon, shown where the operator looks.
    b.click("#resume");
    b.wait(
        10.0,
        &format!(
            "return {}.includes('resume refused') && {}.includes('invalid_state')",
            text("message"),
            text("message")
        ),
        explain,
    );

    // A refused move shows the daemon's reason (a localization that is not
    // the current one, sent through the page's own request path).
    b.eval("post({cmd: 'move', target: 'T1', localization_id: 'L0-0'}); return true");
    b.wait(
        10.0,
        &format!(
            "return {}.includes('move refused — unknown_localization')",
            text("message")
        ),
        explain,
    );

    // Move to T1: the approach reaches contact, the force plot moves.
    b.eval("document.getElementById('move-target').value = 'T1'; return true");
    b.click("#move");
    b.wait(
        60.0,
        &format!(
            "return {} === 'InContact' || {} === 'Holding'",
            text("state"),
            text("state")
        ),
        explain,
    );
    b.wait(
        20.0,
        "return Number(document.getElementById('force-plot').dataset.samples) >= 3",
        "return document.getElementById('force-plot').dataset.samples",
    );
    // The patient check's outcome in T1's row (the replayed patient lies still).
    let check = b.eval(
        "return document.querySelector('#targets tr[data-target=\"T1\"]').children[4].textContent",
    );
    assert!(
        check
            .as_str()
            .is_some_and(|t| t.starts_with("ok, ") && t.contains("mm")),
        "{check}"
    );
    shot("03-in-contact");

    // STOP from the page: the arm is told to stop, the approach ends
    // stopped, the page says Stopped.
    let from = watch.log.len();
    b.click("#stop");
    b.wait(
        10.0,
        &format!("return {} === 'Stopped'", text("state")),
        explain,
    );
    let fin = watch.until(10.0, |e| e["event"] == "finished");
    assert_eq!(fin["outcome"], "stopped", "{fin}");
    assert!(
        watch.log[from..]
            .iter()
            .any(|e| e["event"] == "command" && e["command"] == "stop"),
        "the arm was sent its stop: {:?}",
        &watch.log[from..]
    );
    shot("04-stopped");
}

/// The page's HTTP rules. Only the page's own host is answered (DNS
/// rebinding), nothing may frame it; a command needs the page's own
/// origin, JSON and the per-start session token the page carries in a
/// header — and the configured token where one is set, as over TCP; STOP
/// is refused only from a foreign origin; at most `max_pages` event
/// streams; capture files only by plain names. (Before: a cross-origin
/// `text/plain` POST with no token executed `localize`; a foreign `Host`
/// was served; the CSP had no `frame-ancestors`.)
#[test]
fn the_pages_routes_answer_the_operators_page_only() {
    let token = "0123456789abcdef0123";
    let d = Daemon::start(
        "page-rules",
        &[("server", &format!("token = \"{token}\"\nmax_pages = 2"))],
    );
    let port = port_of(&d.page);
    let host = format!("127.0.0.1:{port}");
    let origin = format!("http://{host}");
    let http = |method: &str, path: &str, headers: &[(&str, &str)], body: &str| {
        webdriver::exchange_with(port, method, path, headers, body).expect("an HTTP exchange")
    };
    let json = |s: &str| serde_json::from_str::<Value>(s).unwrap_or_else(|e| panic!("{s}: {e}"));
    // The page (with its session token) to its own host, and to localhost.
    let (code, head, page) = http("GET", "/", &[("Host", &host)], "");
    assert_eq!(code, 200);
    assert!(page.contains("id=\"stop\""), "{page:.200}");
    let session = page
        .split("name=\"pleura-session\" content=\"")
        .nth(1)
        .and_then(|r| r.split('"').next())
        .expect("the page carries its session token")
        .to_owned();
    assert_eq!(session.len(), 32, "{session}");
    assert!(!session.contains("PLEURA"), "the token was filled in");
    assert!(head.contains("frame-ancestors 'none'"), "{head}");
    assert!(head.contains("x-frame-options: deny"), "{head}");
    assert_eq!(
        http("GET", "/", &[("Host", &format!("localhost:{port}"))], "").0,
        200
    );
    // Any other host, or none, is refused on every route (DNS rebinding).
    for h in [
        "evil.example",
        "evil.example:80",
        &format!("evil.example:{port}"),
        "127.0.0.1:1",
    ] {
        for path in [
            "/",
            "/api/events",
            "/api/journal",
            "/captures/L1/a.png",
            "/app.js",
        ] {
            let (code, head, _) = http("GET", path, &[("Host", h)], "");
            assert_eq!(code, 421, "{h} {path}");
            assert!(head.contains("frame-ancestors 'none'"), "{head}");
        }
    }
    assert_eq!(http("GET", "/", &[], "").0, 421, "no Host");
    // A command: its own origin, JSON, the session token, the token.
    let good = format!(r#"{{"cmd": "status", "token": "{token}", "id": 7}}"#);
    let command = |headers: &[(&str, &str)], body: &str| {
        let (code, _, b) = http("POST", "/api/command", headers, body);
        (code, json(&b))
    };
    let base = [
        ("Host", host.as_str()),
        ("Origin", origin.as_str()),
        ("Content-Type", "application/json"),
        ("X-Pleura-Session", session.as_str()),
    ];
    let (code, r) = command(&base, &good);
    assert_eq!(
        (code, r["ok"].clone(), r["id"].clone()),
        (200, json!(true), json!(7)),
        "{r}"
    );
    let without = |skip: &str| -> Vec<(&str, &str)> {
        base.iter().filter(|(k, _)| *k != skip).copied().collect()
    };
    for (skip, code_wanted, kind) in [
        ("Origin", 403, "forbidden_origin"),
        ("Content-Type", 415, "bad_content_type"),
        ("X-Pleura-Session", 403, "unauthorized"),
    ] {
        let (code, r) = command(&without(skip), &good);
        assert_eq!(
            (code, r["error"]["kind"].as_str()),
            (code_wanted, Some(kind)),
            "without {skip}: {r}"
        );
    }
    let mut foreign = without("Origin");
    foreign.push(("Origin", "http://evil.example"));
    assert_eq!(
        command(&foreign, &good).1["error"]["kind"],
        "forbidden_origin"
    );
    let mut plain = without("Content-Type");
    plain.push(("Content-Type", "text/plain"));
    assert_eq!(
        command(&plain, &good).1["error"]["kind"],
        "bad_content_type"
    );
    let mut wrong = without("X-Pleura-Session");
    wrong.push(("X-Pleura-Session", "00000000000000000000000000000000"));
    assert_eq!(command(&wrong, &good).1["error"]["kind"], "unauthorized");
    // The configured token still applies, and the protocol's parser.
    let (_, r) = command(&base, r#"{"cmd": "status"}"#);
    assert_eq!(r["error"]["kind"], "unauthorized", "{r}");
    let (_, r) = command(
        &base,
        &format!(r#"{{"cmd": "status", "token": "{token}", "x": 1}}"#),
    );
    assert_eq!(r["error"]["kind"], "bad_request", "{r}");
    // STOP: no token; refused only from a foreign origin.
    let (code, _, b) = http("POST", "/api/stop", &[("Host", &host)], "");
    assert_eq!((code, json(&b)["ok"].clone()), (200, json!(true)), "{b}");
    let (code, _, b) = http(
        "POST",
        "/api/stop",
        &[("Host", &host), ("Origin", "http://evil.example")],
        "",
    );
    assert_eq!(
        (code, json(&b)["error"]["kind"].clone()),
        (403, json!("forbidden_origin")),
        "{b}"
    );
    // Events: the token, then at most two streams.
    let get = |path: &str| http("GET", path, &[("Host", &host)], "");
    assert_eq!(get("/api/events").0, 401);
    let open = |n: usize| {
        let mut s = TcpStream::connect(("127.0.0.1", port)).expect("connect");
        s.set_read_timeout(Some(Duration::from_secs(10)))
            .expect("timeout");
        write!(
            s,
            "GET /api/events?token={token} HTTP/1.1\r\nHost: {host}\r\n\r\n"
        )
        .expect("send");
        let mut r = BufReader::new(s);
        let mut head = String::new();
        r.read_line(&mut head).expect("status line");
        assert!(head.contains(" 200 "), "stream {n}: {head}");
        let mut l = String::new();
        while !l.starts_with("data:") {
            l.clear();
            r.read_line(&mut l).expect("a line");
        }
        assert_eq!(
            json(l.trim_start_matches("data:").trim())["event"],
            "status",
            "{l}"
        );
        r
    };
    let streams = [open(1), open(2)];
    let (code, _, body) = get(&format!("/api/events?token={token}"));
    assert_eq!(code, 503, "{body}");
    assert_eq!(json(&body)["error"]["kind"], "too_many_clients");
    drop(streams);
    // The journal's sessions and the capture files, as before.
    assert_eq!(get("/api/journal").0, 401);
    let j = json(&get(&format!("/api/journal?token={token}")).2);
    assert_eq!(j["sessions"][0]["status"], "open", "{j}");
    assert_eq!(get("/captures/L1-1/capture.json").0, 401);
    for bad in [
        "/captures/../cell.toml",
        "/captures/L1/..%2F..%2Fcell.png",
        "/captures/.x/a.png",
        "/captures/L1/a.toml",
        "/captures/L1/missing.png",
    ] {
        assert_eq!(get(&format!("{bad}?token={token}")).0, 404, "{bad}");
    }
}

/// A web page the bedside browser opens from another loopback origin
/// tries everything a page can: a no-cors `fetch` of a command (the
/// `text/plain` body any site can send), a form POST shaped to carry JSON,
/// its own session header (a preflight the daemon never grants), STOP, an
/// iframe of the operator's page, and an HTTP POST to the protocol's TCP
/// port carrying a JSON line. Nothing happens: nothing is localized or shut
/// down, no request reaches the journal, the framed page never runs (no
/// event stream opens), and the daemon serves on.
#[test]
fn a_page_from_another_origin_gets_nowhere() {
    let Some((driver, chromium)) = webdriver::find() else {
        return;
    };
    let d = Daemon::start("page-evil", &[]);
    let page_port = port_of(&d.page);
    let tcp_port: u16 = d
        .addr
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .expect("port");
    let target = format!("http://127.0.0.1:{page_port}");
    let evil_html = format!(
        r#"<!doctype html><html><head><title>evil</title></head><body>
<iframe id="framed" src="{target}/" width="400" height="300"></iframe>
<iframe name="sink" id="sink"></iframe>
<form id="f" method="POST" action="{target}/api/command" enctype="text/plain" target="sink">
<input name='{{"cmd":"localize","posture":"front","x":"' value='"}}'>
</form>
<script>
const out = [];
async function attack() {{
  const tries = [
    ["no-cors localize", fetch("{target}/api/command", {{method: "POST", mode: "no-cors", headers: {{"Content-Type": "text/plain"}}, body: JSON.stringify({{cmd: "localize", posture: "front"}})}})],
    ["no-cors shutdown", fetch("{target}/api/command", {{method: "POST", mode: "no-cors", body: JSON.stringify({{cmd: "shutdown"}})}})],
    ["cors with a session header", fetch("{target}/api/command", {{method: "POST", headers: {{"Content-Type": "application/json", "X-Pleura-Session": "guess"}}, body: JSON.stringify({{cmd: "shutdown"}})}})],
    ["no-cors stop", fetch("{target}/api/stop", {{method: "POST", mode: "no-cors"}})],
    ["the TCP port", fetch("http://127.0.0.1:{tcp_port}/", {{method: "POST", mode: "no-cors", body: "\n" + JSON.stringify({{cmd: "shutdown"}}) + "\n" + JSON.stringify({{cmd: "localize", posture: "front"}}) + "\n"}})],
  ];
  for (const [name, p] of tries) {{
    try {{ await p; out.push(name + ": sent"); }} catch (e) {{ out.push(name + ": " + e); }}
  }}
  document.getElementById("f").submit();
  setTimeout(() => {{ document.title = "done"; window.results = out; }}, 3000);
}}
attack();
</script></body></html>"#
    );
    let evil = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let evil_port = evil.local_addr().expect("addr").port();
    std::thread::spawn(move || {
        for s in evil.incoming() {
            let Ok(mut s) = s else { continue };
            let mut buf = [0u8; 4096];
            let n = s.read(&mut buf).unwrap_or(0);
            let req = String::from_utf8_lossy(&buf[..n]);
            let (code, body) = if req.starts_with("GET / ") {
                ("200 OK", evil_html.clone())
            } else {
                ("404 Not Found", String::new())
            };
            let _ = write!(
                s,
                "HTTP/1.1 {code}\r\nContent-Type: text/html\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
        }
    });
    let b = webdriver::Browser::start(&driver, &chromium, 1024, 768);
    b.open(&format!("http://127.0.0.1:{evil_port}/"));
    b.wait(
        30.0,
        "return document.title === 'done'",
        "return document.title + ' ' + (typeof out === 'undefined' ? '-' : JSON.stringify(out))",
    );
    let results = b.eval("return window.results");
    eprintln!("the other page's tries: {results}");
    // The framed page never ran: no event stream opened, while the daemon
    // still counts one when the page is opened for real.
    let mut c = d.client();
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(s["pages"], 0, "the framed page ran: {s}");
    assert_eq!(s["state"], "Idle", "something acted: {s}");
    assert_eq!(s["shutting_down"], false, "{s}");
    assert!(s["localization_id"].is_null(), "{s}");
    // Nothing the other page sent reached the session's journal.
    let text = d.journal(&["show", "1", "--kind", "request"]);
    assert!(
        !text.contains("localize") && !text.contains("shutdown"),
        "{text}"
    );
    // The real page, opened in the same browser, does stream.
    b.open(&d.page);
    b.wait(
        20.0,
        "return document.getElementById('link').textContent === 'live'",
        "return document.getElementById('link').textContent",
    );
    let s = c.ask(json!({"cmd": "status"}));
    assert_eq!(s["pages"], 1, "{s}");
}

/// The journal's free-space warning is on the page, in its header, where
/// the operator sees it before the floor refuses work (the floors set past
/// any disk's size, so the test does not depend on the host's free space).
#[test]
fn the_page_shows_the_journals_disk_warning() {
    let Some((driver, chromium)) = webdriver::find() else {
        return;
    };
    let d = Daemon::start(
        "page-disk",
        &[("journal", "warn_free_mb = 16000000.0\nmin_free_mb = 0.0")],
    );
    let b = webdriver::Browser::start(&driver, &chromium, 1280, 900);
    b.open(&d.page);
    b.wait(
        20.0,
        "const d = document.getElementById('disk'); \
         return !d.hidden && d.textContent.includes('warn_free_mb') && d.dataset.level === 'low'",
        "const d = document.getElementById('disk'); \
         return [d.hidden, d.dataset.level, d.textContent].join(' | ')",
    );
    let shots = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/test-artefacts/page");
    std::fs::create_dir_all(&shots).expect("artefact folder");
    std::fs::write(shots.join("disk-low.png"), b.screenshot()).expect("screenshot");
    // With room on the disk, no banner.
    drop(b);
    drop(d);
    let d = Daemon::start("page-disk-ok", &[]);
    let b = webdriver::Browser::start(&driver, &chromium, 1280, 900);
    b.open(&d.page);
    b.wait(
        20.0,
        "return document.getElementById('link').textContent === 'live'",
        "return document.getElementById('link').textContent",
    );
    assert_eq!(
        b.eval("return document.getElementById('disk').hidden"),
        json!(true)
    );
}
