//! `pleura ctl`: the operator protocol's command-line client. Sends one
//! request, prints its reply, and for requests whose work goes on (`move`,
//! `scan`, `localize`, `capture`) prints the events as they come until the
//! session rests again. Exit: 0 done, 3 refused (`ok: false`, or the
//! approach ended otherwise than completed), 69 the daemon cannot be
//! reached or did not answer in time, 64 a bad command line.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use serde_json::{json, Map, Value};

use super::Failure;

/// sysexits `EX_UNAVAILABLE`.
pub const EXIT_UNAVAILABLE: u8 = 69;

#[derive(clap::Args)]
pub struct Args {
    /// The daemon's address.
    #[arg(long, default_value = "127.0.0.1:7878")]
    pub connect: String,
    /// The token, when the daemon requires one.
    #[arg(long)]
    pub token: Option<String>,
    /// Give up waiting after this long (s).
    #[arg(long, default_value_t = 120.0, value_parser = super::args::seconds)]
    pub timeout: f64,
    /// Print only the reply, not the events that follow it.
    #[arg(long)]
    pub quiet: bool,
    /// The command (`status`, `localize`, `move`, `scan`, `stop`, …).
    pub cmd: String,
    /// Its arguments as `key=value` (`posture=front`, `target=T1`,
    /// `localization_id=last`: the one the daemon holds,
    /// `targets=T1,T2`).
    pub params: Vec<String>,
}

fn unavailable(e: impl std::fmt::Display) -> Failure {
    Failure {
        error: anyhow::anyhow!("{e}"),
        code: EXIT_UNAVAILABLE,
    }
}

fn read_json(r: &mut BufReader<TcpStream>, deadline: Instant) -> Result<Value, Failure> {
    let mut line = String::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(unavailable("no answer in time"));
        }
        r.get_ref()
            .set_read_timeout(Some(left.min(Duration::from_millis(500))))
            .map_err(unavailable)?;
        match r.read_line(&mut line) {
            Ok(0) => return Err(unavailable("the daemon closed the connection")),
            Ok(_) => return serde_json::from_str(line.trim()).map_err(unavailable),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(unavailable(e)),
        }
    }
}

fn request(
    w: &mut TcpStream,
    r: &mut BufReader<TcpStream>,
    v: &Value,
    deadline: Instant,
) -> Result<Value, Failure> {
    w.write_all(format!("{v}\n").as_bytes())
        .map_err(unavailable)?;
    // Events may come before the reply: the reply is the line with our id.
    loop {
        let line = read_json(r, deadline)?;
        if line.get("id") == v.get("id") && line.get("event").is_none() {
            return Ok(line);
        }
    }
}

pub fn run(args: &Args) -> Result<u8, Failure> {
    let deadline = Instant::now() + Duration::from_secs_f64(args.timeout);
    let sock = TcpStream::connect(&args.connect)
        .map_err(|e| unavailable(format!("{}: {e}", args.connect)))?;
    let _ = sock.set_nodelay(true);
    let mut w = sock.try_clone().map_err(unavailable)?;
    let mut r = BufReader::new(sock);
    let mut req = Map::new();
    req.insert("cmd".into(), json!(args.cmd));
    req.insert("id".into(), json!(1));
    if let Some(t) = &args.token {
        req.insert("token".into(), json!(t));
    }
    for p in &args.params {
        let Some((k, v)) = p.split_once('=') else {
            return Err(Failure::config(anyhow::anyhow!(
                "{p:?}: arguments are key=value"
            )));
        };
        let value = match k {
            "targets" => json!(v.split(',').map(str::trim).collect::<Vec<_>>()),
            "localization_id" if v == "last" => {
                let mut q = json!({"cmd": "status", "id": 0});
                if let Some(t) = &args.token {
                    q["token"] = json!(t);
                }
                let s = request(&mut w, &mut r, &q, deadline)?;
                match s["localization_id"].as_str() {
                    Some(id) => json!(id),
                    None => {
                        return Err(Failure {
                            error: anyhow::anyhow!("the daemon holds no localization"),
                            code: crate::EXIT_REFUSED,
                        })
                    }
                }
            }
            _ => json!(v),
        };
        req.insert(k.into(), value);
    }
    if args.token.is_none() {
        req.remove("token");
    }
    let req = Value::Object(req);
    let reply = request(&mut w, &mut r, &req, deadline)?;
    println!("{reply}");
    if reply["ok"] != json!(true) {
        return Ok(crate::EXIT_REFUSED);
    }
    if args.quiet || !matches!(args.cmd.as_str(), "move" | "scan") {
        return Ok(0);
    }
    // Follow the approach until the session rests again.
    let mut outcome_ok = true;
    loop {
        let e = read_json(&mut r, deadline)?;
        if e.get("event").is_none() {
            continue;
        }
        if e["event"] == "force" {
            continue; // 10 Hz: not for the terminal
        }
        println!("{e}");
        if e["event"] == "finished" && e["outcome"] != "completed" {
            outcome_ok = false;
        }
        if e["event"] == "notice" && e["notice"] == "scan_done" {
            break;
        }
        if e["event"] == "state" {
            let s = e["state"].as_str().unwrap_or("");
            let scanning = args.cmd == "scan";
            if matches!(s, "Faulted" | "Stopped" | "Idle") || (!scanning && s == "Localized") {
                if s != "Localized" {
                    outcome_ok = false;
                }
                break;
            }
        }
    }
    Ok(if outcome_ok { 0 } else { crate::EXIT_REFUSED })
}
