//! `pleura ctl`: the operator protocol's command-line client. Sends one
//! request, prints its reply, and for requests whose work goes on (`move`,
//! `scan`, `localize`, `capture`) prints the events as they come until the
//! session rests again. Exit: 0 done, 3 refused (`ok: false`, or the
//! approach ended otherwise than completed), 69 the daemon cannot be
//! reached or did not answer in time, 64 a bad command line.

use std::fmt::Write as _;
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
    /// Print the protocol's JSON lines as they come instead of text.
    #[arg(long)]
    pub json: bool,
    /// The command (`status`, `localize`, `move`, `scan`, `stop`, …).
    pub cmd: String,
    /// Its arguments as `key=value` (`posture=front`, `target=T1`,
    /// `localization_id=last`: the one the daemon holds,
    /// `targets=T1,T2`, `confirm_single_view=true`).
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

/// Send `v`; its reply, and the events that came before it.
fn request_with_events(
    w: &mut TcpStream,
    r: &mut BufReader<TcpStream>,
    v: &Value,
    deadline: Instant,
) -> Result<(Value, Vec<Value>), Failure> {
    w.write_all(format!("{v}\n").as_bytes())
        .map_err(unavailable)?;
    // Events may come before the reply: the reply is the line with our id.
    let mut before = Vec::new();
    loop {
        let line = read_json(r, deadline)?;
        if line.get("event").is_some() {
            before.push(line);
        } else if line.get("id") == v.get("id") {
            return Ok((line, before));
        }
    }
}

fn request(
    w: &mut TcpStream,
    r: &mut BufReader<TcpStream>,
    v: &Value,
    deadline: Instant,
) -> Result<Value, Failure> {
    request_with_events(w, r, v, deadline).map(|(reply, _)| reply)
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
            "confirm_single_view" => match v {
                "true" => json!(true),
                "false" => json!(false),
                _ => {
                    return Err(Failure::config(anyhow::anyhow!(
                        "confirm_single_view={v:?}: true or false"
                    )))
                }
            },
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
    let (reply, mut early) = request_with_events(&mut w, &mut r, &req, deadline)?;
    if args.json {
        println!("{reply}");
    } else {
        println!("{}", describe_reply(&args.cmd, &reply));
    }
    if reply["ok"] != json!(true) {
        return Ok(crate::EXIT_REFUSED);
    }
    if args.quiet || !matches!(args.cmd.as_str(), "move" | "scan") {
        return Ok(0);
    }
    // Follow the approach until the session rests again.
    let mut outcome_ok = true;
    // The events that came before the reply, in order, then the rest.
    early.reverse();
    loop {
        let e = match early.pop() {
            Some(e) => e,
            None => read_json(&mut r, deadline)?,
        };
        if e.get("event").is_none() {
            continue;
        }
        if e["event"] == "force" {
            continue; // 10 Hz: not for the terminal
        }
        if args.json {
            println!("{e}");
        } else if let Some(t) = describe_event(&e) {
            println!("{t}");
        }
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

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

/// A reply as a line of text.
fn describe_reply(cmd: &str, v: &Value) -> String {
    if v["ok"] != json!(true) {
        return format!(
            "refused ({}): {}",
            v["error"]["kind"].as_str().unwrap_or("?"),
            v["error"]["message"].as_str().unwrap_or("")
        );
    }
    if cmd == "localize" {
        let mut s = format!(
            "localization {}",
            v["localization_id"].as_str().unwrap_or("?")
        );
        if let Some(t) = v["targets"].as_object() {
            for (name, t) in t {
                let p = &t["position_in_base"];
                if t["usable"] == json!(true) {
                    let _ = write!(
                        s,
                        "\n  {name:<4} ok  at ({:+.3}, {:+.3}, {:+.3}) m",
                        f(&p[0]),
                        f(&p[1]),
                        f(&p[2])
                    );
                } else {
                    let why: Vec<String> = t["refusals"]
                        .as_array()
                        .map(|a| {
                            a.iter()
                                .map(|r| r["kind"].as_str().unwrap_or("?").to_owned())
                                .collect()
                        })
                        .unwrap_or_default();
                    let _ = write!(s, "\n  {name:<4} refused: {}", why.join(", "));
                }
            }
        }
        return s;
    }
    let mut s = format!("ok: {}", v["state"].as_str().unwrap_or("?"));
    if let Some(t) = v["target"].as_str() {
        let _ = write!(s, " ({t})");
    }
    if let Some(id) = v["localization_id"].as_str() {
        let _ = write!(s, ", localization {id}");
    }
    s
}

/// An event as a line of text (force samples are left out).
fn describe_event(e: &Value) -> Option<String> {
    let s = |k: &str| e[k].as_str().unwrap_or("").to_owned();
    Some(match e["event"].as_str()? {
        "state" => {
            let t = e["target"]
                .as_str()
                .map(|t| format!(" ({t})"))
                .unwrap_or_default();
            let r = e["reason"]
                .as_str()
                .map(|r| format!(": {r}"))
                .unwrap_or_default();
            format!("state  {}{t}{r}", s("state"))
        }
        "phase" => format!("phase  {}", s("phase")),
        "contact" => format!(
            "contact at {:.1} N after {:.1} mm ({})",
            f(&e["force_n"]),
            f(&e["travel_m"]) * 1e3,
            s("detected_by")
        ),
        "finished" => format!("finished: {}", s("outcome")),
        "fault" => format!("FAULT: {}", s("reason")),
        "warning" => format!("warning: {}", s("message")),
        "notice" => format!("notice {}: {}", s("notice"), e),
        "force" => return None,
        "command" => {
            let at = e["pose"].as_array().map_or_else(String::new, |p| {
                let c = |i: usize| p.get(i).and_then(Value::as_f64).unwrap_or(f64::NAN);
                format!(" to ({:+.3}, {:+.3}, {:+.3}) m", c(0), c(1), c(2))
            });
            let kind = e["move"]
                .as_str()
                .map(|k| format!(" {k}"))
                .unwrap_or_default();
            let v = e["speed_mps"]
                .as_f64()
                .map(|v| format!(" at {:.0} mm/s", v * 1e3))
                .unwrap_or_default();
            format!("arm    {}{kind}{at}{v}", s("command"))
        }
        other => format!("{other}: {e}"),
    })
}
