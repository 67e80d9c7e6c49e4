//! The operator's STOP while `calibrate run` drives the arm: the run listens
//! on the protocol's address (`[server] listen`, where `pleura ctl` and a
//! panic button send STOP to the daemon — which cannot be driving this arm:
//! the run holds its lock). A `STOP` line or `{"cmd":"stop",…}` stops the
//! arm within a control cycle (the run's interrupt); every other request
//! is refused, typed, and a connection that speaks HTTP is closed. Lines
//! and connections are bounded as the daemon bounds them.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

const MAX_LINE: u64 = 64 * 1024;
const MAX_CLIENTS: usize = 8;

/// Listen on `addr`; `stop` is called (from a listener thread) for every
/// STOP. Returns the address bound.
pub fn listen(
    addr: &str,
    stop: impl Fn(&str) + Send + Sync + 'static,
) -> Result<SocketAddr, String> {
    let l = TcpListener::bind(addr).map_err(|e| {
        format!(
            "[server] listen = {addr:?}: the run's STOP cannot listen there ({e}); stop what holds it, or set another address"
        )
    })?;
    let bound = l.local_addr().map_err(|e| e.to_string())?;
    let stop = Arc::new(stop);
    let clients = Arc::new(AtomicUsize::new(0));
    std::thread::Builder::new()
        .name("calibrate-stop".into())
        .spawn(move || {
            for s in l.incoming().flatten() {
                let (stop, clients) = (stop.clone(), clients.clone());
                // Past the limit a client still gets its first line read for
                // a STOP, on a thread of its own with a short timeout: the
                // accept loop never waits on a client.
                let past_limit = clients.fetch_add(1, Ordering::SeqCst) >= MAX_CLIENTS;
                let _ = std::thread::Builder::new()
                    .name("calibrate-stop-client".into())
                    .spawn(move || {
                        serve(s, &*stop, past_limit);
                        clients.fetch_sub(1, Ordering::SeqCst);
                    });
            }
        })
        .map_err(|e| e.to_string())?;
    Ok(bound)
}

fn serve(s: TcpStream, stop: &(dyn Fn(&str) + Send + Sync), first_line_only: bool) {
    let peer = s
        .peer_addr()
        .map_or_else(|_| "?".to_owned(), |a| a.to_string());
    let _ = s.set_read_timeout(Some(std::time::Duration::from_secs(if first_line_only {
        2
    } else {
        300
    })));
    let Ok(mut w) = s.try_clone() else { return };
    let mut r = BufReader::new(s);
    loop {
        let mut line = String::new();
        match (&mut r).take(MAX_LINE).read_line(&mut line) {
            Ok(0) | Err(_) => return,
            Ok(_) => {}
        }
        let text = line.trim();
        let first = text.split_whitespace().next().unwrap_or("");
        if [
            "GET", "POST", "PUT", "HEAD", "OPTIONS", "DELETE", "PATCH", "CONNECT",
        ]
        .contains(&first)
            && text.contains("HTTP/")
        {
            return;
        }
        let v: Option<serde_json::Value> = serde_json::from_str(text).ok();
        let id = v.as_ref().and_then(|v| v.get("id").cloned());
        let is_stop =
            text.eq_ignore_ascii_case("stop") || v.as_ref().is_some_and(|v| v["cmd"] == "stop");
        let mut reply = if is_stop {
            stop(&peer);
            serde_json::json!({"ok": true, "state": "Stopped",
                "note": "calibrate run: the arm is being stopped; the run ends"})
        } else {
            serde_json::json!({"ok": false, "error": {"kind": "busy",
                "message": "a calibration holds the arm: only STOP is served"}})
        };
        if let Some(id) = id {
            reply["id"] = id;
        }
        if w.write_all(format!("{reply}\n").as_bytes()).is_err() || first_line_only {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    fn ask(addr: SocketAddr, line: &str) -> Option<serde_json::Value> {
        let s = TcpStream::connect(addr).expect("connect");
        s.set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .expect("timeout");
        let mut w = s.try_clone().expect("clone");
        w.write_all(format!("{line}\n").as_bytes()).expect("send");
        let mut r = BufReader::new(s);
        let mut l = String::new();
        match r.read_line(&mut l) {
            Ok(n) if n > 0 => Some(serde_json::from_str(l.trim()).expect("json")),
            _ => None,
        }
    }

    #[test]
    fn only_stop_is_served_and_http_is_closed() {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let s2 = seen.clone();
        let addr = listen("127.0.0.1:0", move |peer| {
            s2.lock().expect("lock").push(peer.to_owned());
        })
        .expect("listens");
        let r = ask(addr, r#"{"cmd":"move","target":"T1","id":7}"#).expect("reply");
        assert_eq!(
            (r["ok"].clone(), r["error"]["kind"].clone(), r["id"].clone()),
            (
                serde_json::json!(false),
                serde_json::json!("busy"),
                serde_json::json!(7)
            )
        );
        assert!(seen.lock().expect("lock").is_empty(), "a move is no STOP");
        assert!(
            ask(addr, "POST /api/command HTTP/1.1").is_none(),
            "HTTP is closed"
        );
        assert!(seen.lock().expect("lock").is_empty());
        let r = ask(addr, "STOP").expect("reply");
        assert_eq!(r["ok"], true);
        let r = ask(addr, r#"{"cmd":"stop","id":"p","extra":1}"#).expect("reply");
        assert_eq!(
            (r["ok"].clone(), r["id"].clone()),
            (serde_json::json!(true), serde_json::json!("p"))
        );
        assert_eq!(seen.lock().expect("lock").len(), 2);
    }

    /// Clients that connect and say nothing — the limit's worth and more —
    /// do not keep a STOP out.
    #[test]
    fn idle_clients_past_the_limit_do_not_block_a_stop() {
        let seen = Arc::new(Mutex::new(0usize));
        let s2 = seen.clone();
        let addr = listen("127.0.0.1:0", move |_| {
            *s2.lock().expect("lock") += 1;
        })
        .expect("listens");
        let idle: Vec<TcpStream> = (0..MAX_CLIENTS + 4)
            .map(|_| TcpStream::connect(addr).expect("connect"))
            .collect();
        let t = std::time::Instant::now();
        let r = ask(addr, "STOP").expect("reply");
        assert_eq!(r["ok"], true);
        assert!(
            t.elapsed() < std::time::Duration::from_secs(1),
            "{:?}",
            t.elapsed()
        );
        assert_eq!(*seen.lock().expect("lock"), 1);
        drop(idle);
    }
}
