#![allow(clippy::doc_markdown)] // ur_rtde is prose here
//! `pleura bench-stop --daemon [--pages N]`: STOP through the whole daemon,
//! with and without N operator's pages streaming, in the same run.
//!
//! The fake UR controller runs in this process on loopback; `pleura daemon`
//! runs as a child on the replay capture, its arm the real ur_rtde driver
//! talking to that fake. Each trial localizes (front), moves to T1 and, a
//! pseudo-random 20–200 ms into the transit, sends STOP — alternately over
//! the TCP protocol (`{"cmd":"stop"}` on an open connection) and through the
//! page's `POST /api/stop` (on a connection opened before the clock
//! starts, as a browser's kept-alive one is). Measured from the write of the STOP to the moment the fake
//! controller executes the stopL (its 2 ms tick included; one clock, this
//! process's), and to the STOP's reply. The trials come in blocks that
//! alternate 0 and N pages; a page is an `/api/events` stream read to the
//! end of every event by its own thread, as a browser would. Prints
//! median / p90 / max per path and page count, in control cycles, and the
//! ratio N pages / 0 pages. Every wait is bounded.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{IpAddr, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use pleura::config::{KeypointSourceConfig, PleuraConfig, RobotDriver};
use pleura_robot::fake_ur::{FakeUr, FakeUrConfig};
use serde_json::{json, Value};

use super::Failure;

/// Trials per block of one page count (even: the two paths alternate).
const BLOCK: usize = 4;

fn fail(msg: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{msg}")
}

/// Events kept unread at most (the oldest go first).
const MAX_PENDING: usize = 10_000;

/// A protocol connection: requests with ids, events kept until read.
struct Client {
    w: TcpStream,
    r: BufReader<TcpStream>,
    next_id: u64,
    /// Events read while waiting for a reply, in order.
    pending: std::collections::VecDeque<Value>,
}

impl Client {
    fn connect(addr: &str) -> anyhow::Result<Self> {
        let s = TcpStream::connect(addr)?;
        s.set_nodelay(true)?;
        s.set_read_timeout(Some(Duration::from_secs(10)))?;
        Ok(Self {
            w: s.try_clone()?,
            r: BufReader::new(s),
            next_id: 0,
            pending: std::collections::VecDeque::new(),
        })
    }

    fn line(&mut self) -> anyhow::Result<Value> {
        let mut l = String::new();
        if self.r.read_line(&mut l)? == 0 {
            return Err(fail("the daemon closed the connection"));
        }
        Ok(serde_json::from_str(l.trim())?)
    }

    /// Send `cmd` with a fresh id; returns the id.
    fn send(&mut self, mut cmd: Value) -> anyhow::Result<String> {
        self.next_id += 1;
        let id = format!("b{}", self.next_id);
        cmd["id"] = json!(id);
        writeln!(self.w, "{cmd}")?;
        Ok(id)
    }

    /// The reply to `id` (events before it are kept for `until`).
    fn reply(&mut self, id: &str) -> anyhow::Result<Value> {
        let until = Instant::now() + Duration::from_secs(30);
        while Instant::now() < until {
            let v = self.line()?;
            if v.get("event").is_some() {
                if self.pending.len() == MAX_PENDING {
                    self.pending.pop_front();
                }
                self.pending.push_back(v);
            } else if v["id"] == json!(id) {
                return Ok(v);
            }
        }
        Err(fail(format!("no reply to {id} within 30 s")))
    }

    fn ask(&mut self, cmd: Value) -> anyhow::Result<Value> {
        let id = self.send(cmd)?;
        self.reply(&id)
    }

    /// The first event that satisfies `pred` (kept ones first), within
    /// `secs`; the events before it are dropped.
    fn until(&mut self, secs: f64, pred: impl Fn(&Value) -> bool) -> anyhow::Result<Value> {
        while let Some(v) = self.pending.pop_front() {
            if pred(&v) {
                return Ok(v);
            }
        }
        let until = Instant::now() + Duration::from_secs_f64(secs);
        while Instant::now() < until {
            let v = self.line()?;
            if v.get("event").is_some() && pred(&v) {
                return Ok(v);
            }
        }
        Err(fail(format!(
            "the awaited event did not come within {secs} s"
        )))
    }
}

/// One page: `GET /api/events` read by its own thread until told to stop.
struct Page {
    stop: Arc<AtomicBool>,
    events: Arc<AtomicU64>,
    lagged: Arc<AtomicU64>,
    thread: std::thread::JoinHandle<Result<(), String>>,
}

impl Page {
    fn open(at: &str, token: &str) -> anyhow::Result<Self> {
        let mut s = TcpStream::connect(at)?;
        s.set_read_timeout(Some(Duration::from_millis(200)))?;
        let q = if token.is_empty() {
            String::new()
        } else {
            format!("?token={token}")
        };
        write!(
            s,
            "GET /api/events{q} HTTP/1.1\r\nHost: {at}\r\nAccept: text/event-stream\r\n\r\n"
        )?;
        let stop = Arc::new(AtomicBool::new(false));
        let events = Arc::new(AtomicU64::new(0));
        let lagged = Arc::new(AtomicU64::new(0));
        let (st, ev, lg) = (stop.clone(), events.clone(), lagged.clone());
        let thread = std::thread::spawn(move || -> Result<(), String> {
            let mut buf = [0u8; 16 * 1024];
            // The unfinished line; capped, as every read here is.
            let mut tail: Vec<u8> = Vec::new();
            let mut first = true;
            while !st.load(Ordering::Relaxed) {
                let n = match s.read(&mut buf) {
                    Ok(0) => return Err("the daemon closed the page's stream".into()),
                    Ok(n) => n,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                        ) =>
                    {
                        continue
                    }
                    Err(e) => return Err(e.to_string()),
                };
                tail.extend_from_slice(&buf[..n]);
                let mut start = 0;
                while let Some(k) = tail[start..].iter().position(|&b| b == b'\n') {
                    let line = &tail[start..start + k];
                    if first {
                        if !line.starts_with(b"HTTP/1.1 200") {
                            return Err(format!(
                                "the page was refused: {}",
                                String::from_utf8_lossy(line).trim()
                            ));
                        }
                        first = false;
                    }
                    if line.starts_with(b"data:") {
                        ev.fetch_add(1, Ordering::Relaxed);
                    }
                    if line.starts_with(b"event: lagged") || line.starts_with(b"event:lagged") {
                        lg.fetch_add(1, Ordering::Relaxed);
                    }
                    start += k + 1;
                }
                tail.drain(..start);
                if tail.len() > 1 << 20 {
                    return Err("a line of over 1 MiB on the page's stream".into());
                }
            }
            Ok(())
        });
        Ok(Self {
            stop,
            events,
            lagged,
            thread,
        })
    }

    /// Stop reading; (events, lagged notices) it saw.
    fn close(self) -> anyhow::Result<(u64, u64)> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .join()
            .map_err(|_| fail("a page's reader panicked"))?
            .map_err(fail)?;
        Ok((
            self.events.load(Ordering::Relaxed),
            self.lagged.load(Ordering::Relaxed),
        ))
    }
}

/// `POST /api/stop` on a connection opened before the clock starts (as a
/// browser's kept-alive one is; the server may close an idle one).
struct PageStop {
    s: BufReader<TcpStream>,
    at: String,
}

impl PageStop {
    fn connect(at: &str) -> anyhow::Result<Self> {
        let s = TcpStream::connect(at)?;
        s.set_nodelay(true)?;
        s.set_read_timeout(Some(Duration::from_secs(5)))?;
        Ok(Self {
            s: BufReader::new(s),
            at: at.to_owned(),
        })
    }

    fn send(&mut self) -> anyhow::Result<()> {
        let body = "{}";
        write!(
            self.s.get_mut(),
            "POST /api/stop HTTP/1.1\r\nHost: {}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            self.at,
            body.len()
        )?;
        Ok(())
    }

    /// The response's status line and JSON body.
    fn response(&mut self) -> anyhow::Result<(String, Value)> {
        let mut status = String::new();
        self.s.read_line(&mut status)?;
        let mut len = None;
        loop {
            let mut h = String::new();
            if self.s.read_line(&mut h)? == 0 {
                return Err(fail("the page's connection closed mid-response"));
            }
            let h = h.trim();
            if h.is_empty() {
                break;
            }
            if let Some((k, v)) = h.split_once(':') {
                if k.eq_ignore_ascii_case("content-length") {
                    len = v.trim().parse::<usize>().ok();
                }
            }
        }
        let len = len
            .filter(|&n| n <= 64 * 1024)
            .ok_or_else(|| fail("/api/stop answered without a bounded Content-Length"))?;
        let mut body = vec![0; len];
        self.s.read_exact(&mut body)?;
        Ok((status.trim().to_owned(), serde_json::from_slice(&body)?))
    }
}

#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Via {
    Tcp,
    Page,
}

impl Via {
    fn name(self) -> &'static str {
        match self {
            Self::Tcp => "TCP {\"cmd\":\"stop\"}",
            Self::Page => "page POST /api/stop",
        }
    }
}

struct Trial {
    pages: usize,
    via: Via,
    /// STOP written → the fake executes the stopL (ms).
    to_arm_ms: f64,
    /// STOP written → its reply read (ms).
    reply_ms: f64,
}

fn q(v: &[f64], p: f64) -> f64 {
    v[((v.len() - 1) as f64 * p).round() as usize]
}

pub fn run(args: &super::bench_stop::Args, cfg: &PleuraConfig) -> Result<u8, Failure> {
    let host = IpAddr::V4(args.host);
    let fake = FakeUr::start(&FakeUrConfig {
        host,
        start_pose: cfg.robot.sim.start_pose,
        faults: cfg.robot.sim.faults.clone(),
        ..FakeUrConfig::default()
    })
    .map_err(|e| Failure::other(fail(format!("fake controller on {host}: {e}"))))?;
    let dir = std::env::temp_dir().join(format!("pleura-bench-stop-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(Failure::other)?;
    let mut dcfg = cfg.clone();
    dcfg.robot.driver = RobotDriver::UrRtde;
    dcfg.robot.ur_rtde.host = host.to_string();
    if let Some(v) = &args.ur_venv {
        dcfg.robot.ur_rtde.venv.clone_from(v);
    }
    if let Some(c) = &args.capture {
        let c = std::fs::canonicalize(c)
            .map_err(|e| Failure::data(anyhow::anyhow!("{}: {e}", c.display())))?;
        dcfg.daemon.replay_front = c.to_string_lossy().into_owned();
    }
    dcfg.daemon.keypoints = KeypointSourceConfig::File;
    dcfg.server.listen = "127.0.0.1:0".into();
    dcfg.server.http_listen = "127.0.0.1:0".into();
    dcfg.server.max_pages = dcfg.server.max_pages.max(args.pages as usize + 2);
    dcfg.server.max_requests_per_s = 1000.0;
    dcfg.journal.path = dir.join("journal.sqlite3").to_string_lossy().into_owned();
    let mut d = super::bench_daemon::spawn(&dcfg, &dir)?;
    let result = trials(args, &dcfg, &d, &fake);
    if let Ok(mut c) = Client::connect(&d.addr) {
        let _ = c.send(json!({"cmd": "shutdown"}));
    }
    let until = Instant::now() + Duration::from_secs(15);
    while d.child.try_wait().ok().flatten().is_none() && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = d.child.kill();
    let _ = d.child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    let (trials, streamed) = result.map_err(Failure::other)?;
    report(
        args,
        &trials,
        &streamed,
        1e3 / cfg.robot.ur_rtde.frequency_hz,
    );
    Ok(0)
}

/// Per block of pages: (pages, events seen by the least-fed page, lagged notices).
type Streamed = Vec<(usize, u64, u64)>;

fn trials(
    args: &super::bench_stop::Args,
    cfg: &PleuraConfig,
    d: &super::bench_daemon::Spawned,
    fake: &FakeUr,
) -> anyhow::Result<(Vec<Trial>, Streamed)> {
    let at = d
        .page
        .clone()
        .ok_or_else(|| fail("the daemon serves no page"))?;
    let mut c = Client::connect(&d.addr)?;
    let mut out = Vec::new();
    let mut streamed = Vec::new();
    let mut seed = 0x9e37_79b9_u64;
    let total = 2 * args.runs as usize;
    let mut i = 0;
    let mut block: u32 = 0;
    while i < total {
        let pages_now = if block.is_multiple_of(2) {
            0
        } else {
            args.pages as usize
        };
        let pages = (0..pages_now)
            .map(|_| Page::open(&at, &cfg.server.token))
            .collect::<Result<Vec<_>, _>>()
            .context("opening the pages")?;
        for _ in 0..BLOCK.min(total - i) {
            let via = if i.is_multiple_of(2) {
                Via::Tcp
            } else {
                Via::Page
            };
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            let t = trial(&mut c, &at, fake, via, 20 + seed % 180).with_context(|| {
                format!(
                    "trial {} ({pages_now} pages, STOP by {})",
                    i + 1,
                    via.name()
                )
            })?;
            out.push(Trial {
                pages: pages_now,
                ..t
            });
            i += 1;
        }
        if !pages.is_empty() {
            let mut least = u64::MAX;
            let mut lagged = 0;
            for p in pages {
                let (e, l) = p.close().context("a page's stream")?;
                least = least.min(e);
                lagged += l;
            }
            streamed.push((pages_now, least, lagged));
        }
        block += 1;
    }
    Ok((out, streamed))
}

/// Localize, move to T1, STOP `delay_ms` into the transit by `via`.
fn trial(
    c: &mut Client,
    page_at: &str,
    fake: &FakeUr,
    via: Via,
    delay_ms: u64,
) -> anyhow::Result<Trial> {
    let r = c
        .ask(json!({"cmd": "localize", "posture": "front"}))
        .context("localize")?;
    if r["ok"] != json!(true) {
        return Err(fail(format!("localize refused: {r}")));
    }
    let id = r["localization_id"].clone();
    let r = c
        .ask(json!({"cmd": "move", "target": "T1", "localization_id": id}))
        .context("move")?;
    if r["ok"] != json!(true) {
        return Err(fail(format!("move refused: {r}")));
    }
    c.until(30.0, |e| e["event"] == "phase" && e["phase"] == "transit")
        .context("waiting for the transit")?;
    std::thread::sleep(Duration::from_millis(delay_ms));
    let mut page_stop = match via {
        Via::Page => Some(PageStop::connect(page_at).context("connecting to the page")?),
        Via::Tcp => None,
    };
    let before = fake.snapshot().commands.len();
    let t0 = Instant::now();
    let reply_ms = match via {
        Via::Tcp => {
            let id = c.send(json!({"cmd": "stop"})).context("sending STOP")?;
            let r = c.reply(&id).context("STOP's reply")?;
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            if r["ok"] != json!(true) {
                return Err(fail(format!("STOP refused: {r}")));
            }
            ms
        }
        Via::Page => {
            let page_stop = page_stop.as_mut().expect("connected above");
            page_stop.send().context("POST /api/stop")?;
            let (status, body) = page_stop.response().context("/api/stop's response")?;
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            if !status.starts_with("HTTP/1.1 200") || body["ok"] != json!(true) {
                return Err(fail(format!("/api/stop: {status} {body}")));
            }
            ms
        }
    };
    if !fake.wait_for(Duration::from_secs(2), |s| {
        s.commands[before..].iter().any(|c| c.starts_with("stopL"))
    }) {
        return Err(fail("the fake never executed the stopL"));
    }
    let s = fake.snapshot();
    let k = (before..s.commands.len())
        .find(|&k| s.commands[k].starts_with("stopL"))
        .unwrap_or(before);
    let to_arm_ms = s.command_instants[k]
        .saturating_duration_since(t0)
        .as_secs_f64()
        * 1e3;
    let e = c
        .until(10.0, |e| e["event"] == "finished")
        .context("waiting for the move's end")?;
    if e["outcome"] != "stopped" {
        return Err(fail(format!("the move did not end stopped: {e}")));
    }
    Ok(Trial {
        pages: 0,
        via,
        to_arm_ms,
        reply_ms,
    })
}

fn report(args: &super::bench_stop::Args, trials: &[Trial], streamed: &Streamed, cycle_ms: f64) {
    println!(
        "STOP through the daemon (ur_rtde → fake UR controller, loopback), {} trials per page count, blocks of {BLOCK} alternating 0 and {} pages:",
        args.runs, args.pages
    );
    let mut medians = std::collections::BTreeMap::new();
    for via in [Via::Tcp, Via::Page] {
        for pages in [0, args.pages as usize] {
            let sel: Vec<&Trial> = trials
                .iter()
                .filter(|t| t.via == via && t.pages == pages)
                .collect();
            if sel.is_empty() {
                continue;
            }
            let mut arm: Vec<f64> = sel.iter().map(|t| t.to_arm_ms).collect();
            let mut rep: Vec<f64> = sel.iter().map(|t| t.reply_ms).collect();
            arm.sort_by(f64::total_cmp);
            rep.sort_by(f64::total_cmp);
            println!(
                "  {:<22} {pages:>2} pages  to the arm: median {:.2} ms, p90 {:.2} ms, max {:.2} ms = {:.2} / {:.2} / {:.2} cycles;  reply: median {:.2} ms, max {:.2} ms  (n = {})",
                via.name(),
                q(&arm, 0.5),
                q(&arm, 0.9),
                q(&arm, 1.0),
                q(&arm, 0.5) / cycle_ms,
                q(&arm, 0.9) / cycle_ms,
                q(&arm, 1.0) / cycle_ms,
                q(&rep, 0.5),
                q(&rep, 1.0),
                sel.len()
            );
            medians.insert((via, pages), q(&arm, 0.5));
        }
    }
    if args.pages > 0 {
        for via in [Via::Tcp, Via::Page] {
            if let (Some(a), Some(b)) = (
                medians.get(&(via, 0)),
                medians.get(&(via, args.pages as usize)),
            ) {
                println!(
                    "  ratio {} pages / 0 pages, {} (median to the arm): {:.2}",
                    args.pages,
                    via.name(),
                    b / a
                );
            }
        }
        let least = streamed.iter().map(|s| s.1).min().unwrap_or(0);
        let lagged: u64 = streamed.iter().map(|s| s.2).sum();
        println!(
            "  pages streamed: every page of every block saw ≥ {least} events; lagged notices: {lagged}"
        );
    }
    println!(
        "  goal: ≤ 1 control cycle ({cycle_ms:.0} ms) from the STOP to the arm, unchanged with {} pages",
        args.pages
    );
}
