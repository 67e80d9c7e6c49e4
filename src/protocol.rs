//! The operator protocol's requests (docs/protocol.md): one JSON object per
//! line, `{"cmd": "...", ...}`, optionally with `"id"` (echoed in the
//! reply) and `"token"`; a bare line `STOP` is a stop. Parsing is strict
//! (unknown commands and fields are errors) and pure; the daemon and
//! `pleura ctl` share it — except for a STOP, which is never refused for
//! its form: any object whose `cmd` is `stop` (in any case) is one, whatever
//! else it carries, and so is a bare `stop` line in any case.

use serde::{Deserialize, Serialize};

use crate::session::{Posture, Request};

/// A command of the protocol.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
// (Commands without arguments are empty struct variants: serde ignores
// unknown fields beside the tag of a unit variant, even with
// `deny_unknown_fields`.)
#[serde(tag = "cmd", rename_all = "snake_case", deny_unknown_fields)]
pub enum Command {
    Status {},
    Capture {
        posture: Posture,
    },
    Localize {
        posture: Posture,
    },
    Move {
        target: String,
        localization_id: String,
        /// Move on a target resting on a joint placed from one view only.
        #[serde(default)]
        confirm_single_view: bool,
    },
    Scan {
        localization_id: String,
        #[serde(default)]
        targets: Option<Vec<String>>,
        #[serde(default)]
        confirm_single_view: bool,
    },
    Pause {},
    Resume {},
    Skip {},
    Stop {},
    /// Freeze the arm now, the retract included.
    Halt {},
    Retract {},
    ClearFault {},
    Shutdown {},
}

impl Command {
    /// The session request it is, if any (`status` reads, it does not ask).
    #[must_use]
    pub fn request(&self) -> Option<Request> {
        Some(match self.clone() {
            Self::Status {} => return None,
            Self::Capture { posture } => Request::Capture { posture },
            Self::Localize { posture } => Request::Localize { posture },
            Self::Move {
                target,
                localization_id,
                confirm_single_view,
            } => Request::Move {
                target,
                localization_id,
                confirm_single_view,
            },
            Self::Scan {
                localization_id,
                targets,
                confirm_single_view,
            } => Request::Scan {
                localization_id,
                targets,
                confirm_single_view,
            },
            Self::Pause {} => Request::Pause,
            Self::Resume {} => Request::Resume,
            Self::Skip {} => Request::Skip,
            Self::Stop {} => Request::Stop,
            Self::Halt {} => Request::Halt,
            Self::Retract {} => Request::Retract,
            Self::ClearFault {} => Request::ClearFault,
            Self::Shutdown {} => Request::Shutdown,
        })
    }

    /// The command's name as written on the wire.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            Self::Status {} => "status",
            Self::Capture { .. } => "capture",
            Self::Localize { .. } => "localize",
            Self::Move { .. } => "move",
            Self::Scan { .. } => "scan",
            Self::Pause {} => "pause",
            Self::Resume {} => "resume",
            Self::Skip {} => "skip",
            Self::Stop {} => "stop",
            Self::Halt {} => "halt",
            Self::Retract {} => "retract",
            Self::ClearFault {} => "clear_fault",
            Self::Shutdown {} => "shutdown",
        }
    }
}

/// One parsed request line.
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    /// The client's request id, echoed in the reply.
    pub id: Option<serde_json::Value>,
    pub token: Option<String>,
    pub command: Command,
}

/// Why a line is not a request: the reply's `error.kind` and message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{kind}: {message}")]
pub struct LineError {
    pub kind: &'static str,
    pub message: String,
}

/// Parse one request line (without its newline). The error carries the
/// line's id where it was readable, for the reply.
pub fn parse_line(line: &str) -> Result<Line, (LineError, Option<serde_json::Value>)> {
    let t = line.trim();
    let stop = |id: Option<serde_json::Value>| Line {
        id,
        token: None,
        command: Command::Stop {},
    };
    if t.eq_ignore_ascii_case("stop") {
        return Ok(stop(None));
    }
    let bad = |message: String, id: Option<serde_json::Value>| {
        (
            LineError {
                kind: "bad_request",
                message,
            },
            id,
        )
    };
    let mut v: serde_json::Value =
        serde_json::from_str(t).map_err(|e| bad(format!("not JSON: {e}"), None))?;
    let Some(obj) = v.as_object_mut() else {
        return Err(bad("a request is a JSON object".into(), None));
    };
    let is_stop = obj
        .get("cmd")
        .and_then(serde_json::Value::as_str)
        .is_some_and(|c| c.eq_ignore_ascii_case("stop"));
    if is_stop {
        // Never refused for its form: the id is echoed when it can be.
        let id = obj
            .remove("id")
            .filter(|i| i.is_string() || i.is_u64() || i.is_i64());
        return Ok(stop(id));
    }
    let id = obj.remove("id");
    if let Some(i) = &id {
        if !(i.is_string() || i.is_u64() || i.is_i64()) {
            return Err(bad("id must be a string or an integer".into(), None));
        }
    }
    let token = match obj.remove("token") {
        None => None,
        Some(serde_json::Value::String(s)) => Some(s),
        Some(_) => return Err(bad("token must be a string".into(), id)),
    };
    let command: Command = serde_json::from_value(v).map_err(|e| bad(e.to_string(), id.clone()))?;
    Ok(Line { id, token, command })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_parse_strictly_and_a_bare_stop_is_a_stop() {
        let l = parse_line(r#"{"cmd": "localize", "posture": "front", "id": 7}"#).expect("ok");
        assert_eq!(
            l.command,
            Command::Localize {
                posture: Posture::Front
            }
        );
        assert_eq!(l.id, Some(serde_json::json!(7)));
        let l = parse_line(r#"{"cmd":"move","target":"T1","localization_id":"L1","token":"t"}"#)
            .expect("ok");
        assert_eq!(l.token.as_deref(), Some("t"));
        assert_eq!(parse_line("STOP").expect("stop").command, Command::Stop {});
        assert_eq!(
            parse_line("  STOP \r").expect("stop").command,
            Command::Stop {}
        );
        let l = parse_line(r#"{"cmd":"scan","localization_id":"L1"}"#).expect("ok");
        assert_eq!(
            l.command,
            Command::Scan {
                localization_id: "L1".into(),
                targets: None,
                confirm_single_view: false
            }
        );
        for bad in [
            "",
            "stopp",
            "{",
            "[]",
            r#"{"cmd":"fly"}"#,
            r#"{"cmd":"status","extra":1}"#,
            r#"{"cmd":"localize","posture":"supine"}"#,
            r#"{"cmd":"localize"}"#,
            r#"{"cmd":"move","target":"T1"}"#,
            r#"{"cmd":"status","id":{"a":1}}"#,
            r#"{"cmd":"status","token":5}"#,
            r#"{"target":"T1"}"#,
        ] {
            let (e, _) = parse_line(bad).expect_err(bad);
            assert_eq!(e.kind, "bad_request", "{bad}");
        }
        // The id of a bad request is still echoed where it was readable.
        let (_, id) = parse_line(r#"{"cmd":"fly","id":"x"}"#).expect_err("bad");
        assert_eq!(id, Some(serde_json::json!("x")));
    }

    /// A STOP is never refused for its form (before, an id that was not an
    /// integer, a token of the wrong type or any extra field made
    /// `{"cmd":"stop",…}` a bad request: the STOP was lost).
    #[test]
    fn a_stop_with_anything_beside_it_is_still_a_stop() {
        for line in [
            r#"{"cmd":"stop","id":1.5}"#,
            r#"{"cmd":"stop","id":{"a":1}}"#,
            r#"{"cmd":"stop","token":5}"#,
            r#"{"cmd":"stop","extra":[1,2],"why":"patient coughed"}"#,
            r#"{"cmd":"STOP"}"#,
            r#"{"cmd":"Stop","id":"x"}"#,
            "stop",
            "Stop\r",
        ] {
            let l = parse_line(line).unwrap_or_else(|e| panic!("{line}: {e:?}"));
            assert_eq!(l.command, Command::Stop {}, "{line}");
        }
        assert_eq!(
            parse_line(r#"{"cmd":"stop","id":"x"}"#).expect("stop").id,
            Some(serde_json::json!("x"))
        );
        assert_eq!(
            parse_line(r#"{"cmd":"stop","id":1.5}"#).expect("stop").id,
            None
        );
        // Other commands stay strict.
        assert!(parse_line(r#"{"cmd":"halt","extra":1}"#).is_err());
        assert_eq!(
            parse_line(r#"{"cmd":"halt"}"#).expect("halt").command,
            Command::Halt {}
        );
        let l = parse_line(
            r#"{"cmd":"move","target":"T4","localization_id":"L1","confirm_single_view":true}"#,
        )
        .expect("move");
        assert_eq!(
            l.command.request(),
            Some(Request::Move {
                target: "T4".into(),
                localization_id: "L1".into(),
                confirm_single_view: true
            })
        );
    }

    #[test]
    fn every_command_but_status_is_a_session_request() {
        assert_eq!(Command::Status {}.request(), None);
        assert_eq!(Command::Stop {}.request(), Some(Request::Stop));
        assert_eq!(Command::ClearFault {}.name(), "clear_fault");
    }
}
