//! A real browser for the tests: Debian's `chromium` driven through
//! `chromedriver` (package `chromium-driver`) over the W3C `WebDriver`
//! protocol, spoken here directly (HTTP/1.1, one request per connection:
//! a dozen endpoints, no client library needed).

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

/// The browser's binaries, or why the test cannot run (`None` off CI: the
/// caller skips, saying so; under CI a missing browser fails).
pub fn find() -> Option<(String, String)> {
    let which = |name: &str| {
        ["/usr/bin/", "/usr/local/bin/"]
            .iter()
            .map(|d| format!("{d}{name}"))
            .find(|p| std::path::Path::new(p).exists())
    };
    if let (Some(d), Some(c)) = (which("chromedriver"), which("chromium")) {
        return Some((d, c));
    }
    let ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "0" && v != "false");
    assert!(
        !ci,
        "chromium and chromedriver are missing under CI (scripts/setup.sh installs Debian's chromium and chromium-driver)"
    );
    eprintln!(
        "SKIPPED: chromium / chromedriver not found (Debian: apt install chromium chromium-driver)"
    );
    None
}

/// A chromedriver process and one headless browser session.
pub struct Browser {
    driver: Child,
    port: u16,
    session: String,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = request(
            self.port,
            "DELETE",
            &format!("/session/{}", self.session),
            None,
        );
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// One `WebDriver` request; the reply's JSON.
fn request(port: u16, method: &str, path: &str, body: Option<&Value>) -> std::io::Result<Value> {
    let body = body.map(Value::to_string).unwrap_or_default();
    let (_, text) = exchange(port, method, path, &body)?;
    serde_json::from_str(&text)
        .map_err(|e| std::io::Error::other(format!("{method} {path}: {e}: {text:.200}")))
}

/// One HTTP/1.1 exchange with a server on loopback: the status and the
/// body (as long as the head says; chunked or unsized: to the end).
pub fn exchange(port: u16, method: &str, path: &str, body: &str) -> std::io::Result<(u16, String)> {
    exchange_with(
        port,
        method,
        path,
        &[
            ("Host", &format!("127.0.0.1:{port}")),
            ("Content-Type", "application/json"),
        ],
        body,
    )
    .map(|(status, _, body)| (status, body))
}

/// [`exchange`] with these headers (none added but the length): the
/// status, the head (lower case) and the body.
pub fn exchange_with(
    port: u16,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> std::io::Result<(u16, String, String)> {
    let mut s = TcpStream::connect(("127.0.0.1", port))?;
    s.set_read_timeout(Some(Duration::from_secs(60)))?;
    let mut req = format!("{method} {path} HTTP/1.1\r\n");
    for (k, v) in headers {
        req = req + k + ": " + v + "\r\n";
    }
    req =
        req + "Content-Length: " + &body.len().to_string() + "\r\nConnection: close\r\n\r\n" + body;
    s.write_all(req.as_bytes())?;
    // Read the head, then exactly the body its length says (chromedriver
    // keeps the connection open whatever the request asks).
    let mut raw = Vec::new();
    let mut buf = [0u8; 16384];
    let head_end = loop {
        let n = s.read(&mut buf)?;
        if n == 0 {
            return Err(std::io::Error::other(format!("{method} {path}: no reply")));
        }
        raw.extend_from_slice(&buf[..n]);
        if let Some(i) = raw.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
    };
    let head = String::from_utf8_lossy(&raw[..head_end]).to_ascii_lowercase();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse::<u16>().ok())
        .unwrap_or(0);
    let length = head
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .and_then(|v| v.trim().parse::<usize>().ok());
    let body = if let Some(n) = length {
        while raw.len() < head_end + n {
            let k = s.read(&mut buf)?;
            if k == 0 {
                break;
            }
            raw.extend_from_slice(&buf[..k]);
        }
        String::from_utf8_lossy(&raw[head_end..(head_end + n).min(raw.len())]).into_owned()
    } else {
        // Chunked (or closed): to the end of the stream.
        let mut rest = Vec::new();
        s.read_to_end(&mut rest)?;
        raw.extend_from_slice(&rest);
        dechunk(&String::from_utf8_lossy(&raw[head_end..]))
    };
    Ok((status, head, body))
}

fn dechunk(mut s: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = s.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 || rest.len() < n {
            break;
        }
        out.push_str(&rest[..n]);
        s = rest[n..].trim_start_matches("\r\n");
    }
    out
}

impl Browser {
    /// Start chromedriver and a headless chromium of `width`×`height`.
    pub fn start(driver: &str, chromium: &str, width: u32, height: u32) -> Self {
        let port = free_port();
        let child = Command::new(driver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let t = Instant::now();
        while request(port, "GET", "/status", None).map_or(true, |v| v["value"]["ready"] != true) {
            assert!(
                t.elapsed() < Duration::from_secs(20),
                "chromedriver is not ready"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": chromium,
                "args": ["--headless=new", "--no-sandbox", "--disable-gpu",
                         "--disable-dev-shm-usage", format!("--window-size={width},{height}")],
            },
        }}});
        let v = request(port, "POST", "/session", Some(&caps)).expect("a session");
        let session = v["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session: {v}"))
            .to_owned();
        Self {
            driver: child,
            port,
            session,
        }
    }

    fn call(&self, method: &str, path: &str, body: Option<&Value>) -> Value {
        let p = format!("/session/{}{path}", self.session);
        let v = request(self.port, method, &p, body).unwrap_or_else(|e| panic!("{e}"));
        if let Some(e) = v["value"].get("error") {
            panic!("{method} {path}: {e}: {}", v["value"]["message"]);
        }
        v["value"].clone()
    }

    pub fn open(&self, url: &str) {
        self.call("POST", "/url", Some(&json!({ "url": url })));
    }

    /// Run a script in the page; its return value.
    pub fn eval(&self, script: &str) -> Value {
        self.call(
            "POST",
            "/execute/sync",
            Some(&json!({"script": script, "args": []})),
        )
    }

    /// Click the element a CSS selector finds (a real click: the browser
    /// dispatches it where the element is drawn).
    pub fn click(&self, css: &str) {
        let e = self.call(
            "POST",
            "/element",
            Some(&json!({"using": "css selector", "value": css})),
        );
        let id = e[ELEMENT].as_str().expect("element id").to_owned();
        self.call("POST", &format!("/element/{id}/click"), Some(&json!({})));
    }

    /// Wait until `script` returns true (within `secs`), else panic with
    /// what `explain` returns then.
    pub fn wait(&self, secs: f64, script: &str, explain: &str) {
        let t = Instant::now();
        loop {
            if self.eval(script) == json!(true) {
                return;
            }
            assert!(
                t.elapsed().as_secs_f64() < secs,
                "not within {secs} s: {script}; the page: {}",
                self.eval(explain)
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// A PNG of the viewport.
    pub fn screenshot(&self) -> Vec<u8> {
        let v = self.call("GET", "/screenshot", None);
        base64_decode(v.as_str().expect("base64"))
    }
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => Some(c - b'A'),
        b'a'..=b'z' => Some(c - b'a' + 26),
        b'0'..=b'9' => Some(c - b'0' + 52),
        b'+' => Some(62),
        b'/' => Some(63),
        _ => None,
    };
    let (mut out, mut acc, mut bits) = (Vec::new(), 0u32, 0);
    for c in s.bytes().filter_map(val) {
        acc = (acc << 6) | u32::from(c);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    out
}
