//! The daemon under test: a `pleura daemon` on a free port with its own
//! copy of the project's capture as its replay camera, and a protocol
//! client written from docs/protocol.md.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

pub struct Daemon {
    pub child: Child,
    pub addr: String,
    /// The operator's page (`http://…/`).
    pub page: String,
    pub dir: PathBuf,
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read dir") {
        let e = e.expect("entry");
        std::fs::copy(e.path(), to.join(e.file_name())).expect("copy");
    }
}

impl Daemon {
    /// A daemon on a free port, its replay camera a private copy of the
    /// project's capture; `extra` is appended to its configuration.
    pub fn start(name: &str, extra: &[(&str, &str)]) -> Self {
        let dir = std::env::temp_dir().join(format!("pleura-daemon-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let replay = dir.join("camera");
        copy_dir(&super::common::sim_fixture("torso-01"), &replay);
        let cfg = dir.join("cell.toml");
        let mut sections: Vec<(String, String)> = vec![
            (
                "server".into(),
                "listen = \"127.0.0.1:0\"\nhttp_listen = \"127.0.0.1:0\"\n".into(),
            ),
            (
                "daemon".into(),
                format!("replay_front = {:?}\n", replay.to_string_lossy()),
            ),
            (
                "journal".into(),
                // The disk floor off: a test's outcome must not depend on
                // the host's free space (the floor's own test sets it).
                format!(
                    "path = {:?}\nwarn_free_mb = 0.0\nmin_free_mb = 0.0\n",
                    dir.join("journal.sqlite3").to_string_lossy()
                ),
            ),
            ("motion.approach".into(), "hold_s = 0.3\n".into()),
        ];
        for (table, lines) in extra {
            match sections.iter_mut().find(|(t, _)| t == table) {
                Some((_, body)) => {
                    // A key set again replaces the default's line.
                    for l in lines.lines() {
                        if let Some((k, _)) = l.split_once('=') {
                            let k = k.trim();
                            let kept: Vec<&str> = body
                                .lines()
                                .filter(|b| b.split_once('=').is_none_or(|(bk, _)| bk.trim() != k))
                                .collect();
                            *body = kept
                                .iter()
                                .map(|b| format!("{b}\n"))
                                .collect::<Vec<_>>()
                                .concat();
                        }
                    }
                    body.push_str(lines);
                    body.push('\n');
                }
                None => sections.push(((*table).into(), format!("{lines}\n"))),
            }
        }
        let mut text = String::new();
        for (t, b) in &sections {
            text.push('[');
            text.push_str(t);
            text.push_str("]\n");
            text.push_str(b);
        }
        std::fs::write(&cfg, text).expect("config");
        Self::spawn(dir)
    }

    /// Start the daemon on the configuration in `dir` (again).
    pub fn spawn(dir: PathBuf) -> Self {
        Self::spawn_env(dir, &[])
    }

    pub fn spawn_env(dir: PathBuf, env: &[(&str, &str)]) -> Self {
        let cfg = dir.join("cell.toml");
        let mut child = Command::new(env!("CARGO_BIN_EXE_pleura"))
            .envs(env.iter().copied())
            .arg("--config")
            .arg(&cfg)
            .arg("daemon")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("daemon starts");
        let mut out = BufReader::new(child.stdout.take().expect("stdout"));
        // The daemon's first two lines: where it listens, where its page is.
        let mut after = |prefix: &str| {
            let mut line = String::new();
            out.read_line(&mut line).expect("a start-up line");
            line.trim()
                .strip_prefix(prefix)
                .unwrap_or_else(|| panic!("{prefix:?}: {line:?}"))
                .to_owned()
        };
        let addr = after("pleura daemon: listening on ");
        let page = after("pleura daemon: page on ");
        Self {
            child,
            addr,
            page,
            dir,
        }
    }

    /// `pleura journal --journal <this daemon's journal> <args…>`: its
    /// standard output (the command must succeed).
    pub fn journal(&self, args: &[&str]) -> String {
        let db = self.dir.join("journal.sqlite3");
        let out = Command::new(env!("CARGO_BIN_EXE_pleura"))
            .args(["journal", "--journal", db.to_str().expect("utf-8")])
            .args(args)
            .output()
            .expect("pleura journal");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    pub fn client(&self) -> Client {
        Client::connect(&self.addr)
    }

    /// Shift the replayed patient's depth (mm, towards the cameras when
    /// negative) in both views: the body moved.
    pub fn shift_patient(&self, mm: i32) {
        for cam in ["cam0", "cam1"] {
            let p = self.dir.join("camera").join(format!("{cam}_depth.png"));
            let mut img = image::open(&p).expect("depth").into_luma16();
            for px in img.pixels_mut() {
                if px.0[0] != 0 {
                    px.0[0] = (i32::from(px.0[0]) + mm).clamp(1, 65_535) as u16;
                }
            }
            img.save(&p).expect("save");
        }
    }
}

pub struct Client {
    pub w: TcpStream,
    pub r: BufReader<TcpStream>,
    pub next_id: u64,
    /// Every event seen, in order.
    pub log: Vec<Value>,
    /// Events before this index were consumed by `until`.
    pub cursor: usize,
}

impl Client {
    pub fn connect(addr: &str) -> Self {
        let s = TcpStream::connect(addr).expect("connect");
        s.set_nodelay(true).expect("nodelay");
        s.set_read_timeout(Some(Duration::from_secs(60)))
            .expect("timeout");
        Self {
            w: s.try_clone().expect("clone"),
            r: BufReader::new(s),
            next_id: 100,
            log: Vec::new(),
            cursor: 0,
        }
    }

    pub fn line(&mut self) -> Value {
        let mut l = String::new();
        let n = self.r.read_line(&mut l).expect("read");
        assert!(n > 0, "the daemon closed the connection");
        serde_json::from_str(l.trim()).unwrap_or_else(|e| panic!("{l:?}: {e}"))
    }

    /// The next line that is not an event (events are logged).
    pub fn reply(&mut self) -> Value {
        loop {
            let l = self.line();
            if l.get("event").is_some() {
                self.log.push(l);
            } else {
                return l;
            }
        }
    }

    pub fn send_raw(&mut self, text: &str) {
        self.w.write_all(text.as_bytes()).expect("send");
        self.w.write_all(b"\n").expect("send");
    }

    /// Send a request and return its reply (events before it are logged).
    pub fn ask(&mut self, mut v: Value) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        v["id"] = json!(id);
        self.send_raw(&v.to_string());
        self.reply_to(id)
    }

    /// Wait for the reply carrying `id` (events are logged, other replies
    /// dropped).
    pub fn reply_to(&mut self, id: u64) -> Value {
        loop {
            let l = self.line();
            if l.get("event").is_some() {
                self.log.push(l);
            } else if l["id"] == json!(id) {
                return l;
            }
        }
    }

    /// The first event after the cursor that satisfies `f` (read within
    /// `secs`); the cursor moves past it.
    pub fn until(&mut self, secs: f64, f: impl Fn(&Value) -> bool) -> Value {
        if let Some(i) = self.log[self.cursor..].iter().position(&f) {
            self.cursor += i + 1;
            return self.log[self.cursor - 1].clone();
        }
        self.cursor = self.log.len();
        let t = Instant::now();
        loop {
            assert!(
                t.elapsed().as_secs_f64() < secs,
                "no such event within {secs} s"
            );
            let l = self.line();
            if l.get("event").is_some() {
                self.log.push(l.clone());
                self.cursor = self.log.len();
                if f(&l) {
                    return l;
                }
            }
        }
    }

    /// Read every event until none has come for `quiet_s` (at most
    /// `max_s` in all), then ask `status`: its reply comes after every
    /// event sent before it on this connection, so the log then holds all
    /// the daemon said up to a quiet point. For "nothing moves" checks: a
    /// log that fills only while a test reads it sees nothing new.
    pub fn settle(&mut self, quiet_s: f64, max_s: f64) -> Value {
        let sock = self.r.get_ref().try_clone().expect("clone");
        sock.set_read_timeout(Some(Duration::from_millis(50)))
            .expect("timeout");
        let t = Instant::now();
        let mut quiet_since = Instant::now();
        let mut l = String::new();
        loop {
            assert!(
                t.elapsed().as_secs_f64() < max_s,
                "the daemon was never quiet for {quiet_s} s within {max_s} s"
            );
            match self.r.read_line(&mut l) {
                Ok(0) => panic!("the daemon closed the connection"),
                Ok(_) => {
                    let v: Value =
                        serde_json::from_str(l.trim()).unwrap_or_else(|e| panic!("{l:?}: {e}"));
                    assert!(v.get("event").is_some(), "a reply nobody asked for: {v}");
                    self.log.push(v);
                    l.clear();
                    quiet_since = Instant::now();
                }
                // A timeout keeps what was read of a line in `l`.
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    if l.is_empty() && quiet_since.elapsed().as_secs_f64() >= quiet_s {
                        break;
                    }
                }
                Err(e) => panic!("read: {e}"),
            }
        }
        sock.set_read_timeout(Some(Duration::from_secs(60)))
            .expect("timeout");
        self.ask(json!({"cmd": "status"}))
    }

    /// Events logged that set the arm moving: a `command` event for a
    /// linear move or a contact search, or a `phase` an approach entered.
    pub fn motions(&self) -> Vec<&Value> {
        self.log
            .iter()
            .filter(|e| {
                (e["event"] == "command"
                    && matches!(e["command"].as_str(), Some("linear" | "contact")))
                    || e["event"] == "phase"
            })
            .collect()
    }

    /// The state events logged since index `from`.
    pub fn states_since(&self, from: usize) -> Vec<String> {
        self.log[from..]
            .iter()
            .filter(|e| e["event"] == "state")
            .map(|e| e["state"].as_str().unwrap_or("").to_owned())
            .collect()
    }

    pub fn localize(&mut self) -> String {
        let r = self.ask(json!({"cmd": "localize", "posture": "front"}));
        assert_eq!(r["ok"], true, "{r}");
        r["localization_id"].as_str().expect("id").to_owned()
    }
}

pub fn state_is(s: &'static str) -> impl Fn(&Value) -> bool {
    move |e: &Value| e["event"] == "state" && e["state"] == s
}
