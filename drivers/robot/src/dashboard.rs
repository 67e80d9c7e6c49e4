//! A minimal native client of UR's dashboard server (port 29999): one
//! command over its own connection, every step bounded. It needs neither
//! Python nor the RTDE link, so it is the path of last resort when those
//! are wedged: the `halt` escalation sends `stop` through it.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::Duration;

/// The dashboard's fixed port.
pub const PORT: u16 = 29999;

/// Longest line read from the server (bytes): a peer that never sends a
/// newline cannot make us buffer without end.
const MAX_LINE: u64 = 4096;

fn read_line(r: &mut impl BufRead) -> Result<String, String> {
    let mut line = String::new();
    let n = r
        .by_ref()
        .take(MAX_LINE)
        .read_line(&mut line)
        .map_err(|e| e.to_string())?;
    if n == 0 {
        return Err("the dashboard closed the connection".into());
    }
    Ok(line.trim_end().to_string())
}

/// Send one `command` to the dashboard at `host:port` and return its reply
/// line. Connecting, the greeting, the write and the reply are each bounded
/// by `timeout`.
pub fn command(host: &str, port: u16, command: &str, timeout: Duration) -> Result<String, String> {
    let addr: SocketAddr = (host, port)
        .to_socket_addrs()
        .map_err(|e| e.to_string())?
        .next()
        .ok_or("no address")?;
    let s = TcpStream::connect_timeout(&addr, timeout).map_err(|e| format!("dashboard: {e}"))?;
    s.set_read_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    s.set_write_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    let mut w = s.try_clone().map_err(|e| e.to_string())?;
    let mut r = BufReader::new(s);
    let greeting = read_line(&mut r)?;
    if !greeting.starts_with("Connected") {
        return Err(format!("unexpected dashboard greeting {greeting:?}"));
    }
    w.write_all(command.as_bytes())
        .and_then(|()| w.write_all(b"\n"))
        .map_err(|e| e.to_string())?;
    read_line(&mut r)
}
