#![allow(clippy::doc_markdown)] // SQLite: prose here
//! The journal's retention: a cell runs for months, and its journal must
//! not fill the disk. Pruned at the daemon's start, every `[journal]
//! prune_every_s` and by `pleura journal prune [--dry-run]`:
//!
//! 1. whole sessions (their records, their frames) that ended more than
//!    `keep_sessions_days` ago;
//! 2. the oldest whole sessions while the database's used pages exceed
//!    `keep_db_mb`;
//! 3. localizations' frames older than `keep_frames_days` (their records
//!    stay);
//! 4. the oldest frames while all of them exceed `max_frames_mb`.
//!
//! Never the session in progress (nor any session still `open`: a running
//! daemon's), never the newest localization's frames or a folder being
//! written (no record yet, modified in the last minute), and with `export_before_prune` never a session that
//! `pleura journal export` has not exported. A dry run reports what would
//! go and changes nothing (the deletions run in a transaction rolled back).
//! Free space on the journal's file system is read with statvfs(2):
//! below `warn_free_mb` a warning, below `min_free_mb` every request but
//! STOP, HALT and retract refused.

use std::path::Path;

use rusqlite::{params, Connection, Transaction};

/// What retention keeps (from `[journal]`).
#[derive(Debug, Clone, Copy)]
pub struct Policy {
    pub keep_sessions_s: f64,
    pub keep_frames_s: f64,
    pub max_frames_bytes: u64,
    pub keep_db_bytes: u64,
    pub export_before_prune: bool,
}

const MIB: f64 = 1_048_576.0;
/// A frame folder without its localization's record yet, modified this
/// recently, is being written (frames go first, the record after): kept.
const WRITING_S: f64 = 60.0;

impl Policy {
    #[must_use]
    pub fn of(c: &pleura::config::JournalConfig) -> Self {
        Self {
            keep_sessions_s: c.keep_sessions_days * 86_400.0,
            keep_frames_s: c.keep_frames_days * 86_400.0,
            max_frames_bytes: (c.max_frames_mb * MIB) as u64,
            keep_db_bytes: (c.keep_db_mb * MIB) as u64,
            export_before_prune: c.export_before_prune,
        }
    }
}

/// What a prune removed (or, dry, would remove).
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct Pruned {
    pub dry_run: bool,
    /// Whole sessions removed.
    pub sessions: Vec<i64>,
    /// Frame folders removed (localization ids).
    pub frames: Vec<String>,
    pub frames_bytes_freed: u64,
    pub frames_bytes_kept: u64,
    /// The database's used pages after (bytes).
    pub db_used_bytes: u64,
    /// Sessions past a limit kept because they are not exported
    /// (`export_before_prune`).
    pub kept_unexported: usize,
}

/// The database's used pages (bytes): what it holds, free pages not
/// counted (they are reused before the file grows).
pub fn db_used_bytes(c: &Connection) -> rusqlite::Result<u64> {
    let q = |p: &str| c.query_row(&format!("PRAGMA {p}"), [], |r| r.get::<_, i64>(0));
    let (size, count, free) = (q("page_size")?, q("page_count")?, q("freelist_count")?);
    Ok((size * (count - free)).max(0) as u64)
}

/// Free bytes for an unprivileged writer on the file system holding `dir`.
pub fn free_bytes(dir: &Path) -> Result<u64, String> {
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    let s = rustix::fs::statvfs(dir).map_err(|e| format!("{}: statvfs: {e}", dir.display()))?;
    Ok(s.f_bavail.saturating_mul(s.f_frsize))
}

/// The localization ids of a session's records.
fn localizations_of(t: &Transaction<'_>, session: i64) -> rusqlite::Result<Vec<String>> {
    let mut q = t.prepare(
        "SELECT json_extract(body, '$.localization_id') FROM records WHERE session = ?1 AND kind = 'localization'",
    )?;
    let ids = q.query_map(params![session], |r| r.get::<_, Option<String>>(0))?;
    Ok(ids.filter_map(|r| r.ok().flatten()).collect())
}

fn delete_session(t: &Transaction<'_>, session: i64) -> rusqlite::Result<Vec<String>> {
    let locs = localizations_of(t, session)?;
    t.execute("DELETE FROM records WHERE session = ?1", params![session])?;
    t.execute("DELETE FROM sessions WHERE id = ?1", params![session])?;
    Ok(locs)
}

/// A frame folder: its localization id, bytes, when it was taken (the
/// localization's record, else the folder's modification time) and when
/// it was last written.
struct Folder {
    id: String,
    bytes: u64,
    at_s: f64,
    modified_s: f64,
    /// Its localization's record is in the journal (the folder is whole).
    recorded: bool,
}

fn unix_s(t: std::time::SystemTime) -> f64 {
    t.duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn folders(c: &Connection, captures: &Path) -> Result<Vec<Folder>, String> {
    let Ok(dir) = std::fs::read_dir(captures) else {
        return Ok(Vec::new());
    };
    let mut taken = std::collections::HashMap::new();
    {
        let mut q = c
            .prepare(
                "SELECT json_extract(body, '$.localization_id'), at_s FROM records WHERE kind = 'localization'",
            )
            .map_err(|e| e.to_string())?;
        let rows = q
            .query_map([], |r| {
                Ok((r.get::<_, Option<String>>(0)?, r.get::<_, f64>(1)?))
            })
            .map_err(|e| e.to_string())?;
        for (id, at) in rows.filter_map(Result::ok) {
            if let Some(id) = id {
                taken.insert(id, at);
            }
        }
    }
    let mut out = Vec::new();
    for e in dir.filter_map(Result::ok) {
        let Ok(id) = e.file_name().into_string() else {
            continue;
        };
        let Ok(meta) = e.metadata() else { continue };
        if !meta.is_dir() {
            continue;
        }
        let mut bytes = 0;
        let mut modified_s = meta.modified().map_or(0.0, unix_s);
        if let Ok(files) = std::fs::read_dir(e.path()) {
            for f in files.filter_map(Result::ok) {
                if let Ok(m) = f.metadata() {
                    bytes += m.len();
                    modified_s = modified_s.max(m.modified().map_or(0.0, unix_s));
                }
            }
        }
        let recorded = taken.get(&id).copied();
        out.push(Folder {
            id,
            bytes,
            at_s: recorded.unwrap_or(modified_s),
            modified_s,
            recorded: recorded.is_some(),
        });
    }
    out.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    Ok(out)
}

/// Prune the journal at `c` and its frames under `captures` by `policy`
/// at `now_s`; `current` is the running session (never pruned; any
/// session still `open` is not either).
pub fn prune(
    c: &mut Connection,
    captures: &Path,
    policy: &Policy,
    now_s: f64,
    current: Option<i64>,
    dry_run: bool,
) -> Result<Pruned, String> {
    let db = |e: rusqlite::Error| e.to_string();
    let mut out = Pruned {
        dry_run,
        ..Pruned::default()
    };
    let mut gone_frames: Vec<String> = Vec::new();
    let t = c.transaction().map_err(db)?;
    let candidates: Vec<(i64, f64, bool)> = {
        let mut q = t
            .prepare(
                "SELECT id, COALESCE(ended_at, started_at), exported_at IS NOT NULL FROM sessions WHERE status != 'open' AND id != ?1 ORDER BY id",
            )
            .map_err(db)?;
        let rows = q
            .query_map(params![current.unwrap_or(-1)], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })
            .map_err(db)?;
        rows.collect::<rusqlite::Result<_>>().map_err(db)?
    };
    let mut left = Vec::new();
    for (id, ended, exported) in candidates {
        let old = ended < now_s - policy.keep_sessions_s;
        if policy.export_before_prune && !exported {
            if old {
                out.kept_unexported += 1;
            }
            continue;
        }
        if old {
            gone_frames.extend(delete_session(&t, id).map_err(db)?);
            out.sessions.push(id);
        } else {
            left.push(id);
        }
    }
    // The oldest whole sessions while the database holds too much.
    let mut left = left.into_iter();
    while db_used_bytes(&t).map_err(db)? > policy.keep_db_bytes {
        let Some(id) = left.next() else { break };
        gone_frames.extend(delete_session(&t, id).map_err(db)?);
        out.sessions.push(id);
    }
    out.db_used_bytes = db_used_bytes(&t).map_err(db)?;
    // The frames: those of removed sessions, then by age, then by size.
    let all = folders(&t, captures)?;
    let newest = all.last().map(|f| f.id.clone());
    let kept = |f: &Folder| {
        Some(&f.id) == newest.as_ref() || (!f.recorded && f.modified_s > now_s - WRITING_S)
    };
    let mut total: u64 = all.iter().map(|f| f.bytes).sum();
    let remove = |f: &Folder, total: &mut u64, out: &mut Pruned| {
        *total -= f.bytes;
        out.frames_bytes_freed += f.bytes;
        out.frames.push(f.id.clone());
    };
    let mut rest = Vec::new();
    for f in all {
        let of_gone = gone_frames.contains(&f.id);
        let old = f.at_s < now_s - policy.keep_frames_s;
        // A pruned session's frames go with it (none can be written now).
        if of_gone || (old && !kept(&f)) {
            remove(&f, &mut total, &mut out);
        } else {
            rest.push(f);
        }
    }
    for f in &rest {
        if total <= policy.max_frames_bytes {
            break;
        }
        if !kept(f) {
            remove(f, &mut total, &mut out);
        }
    }
    out.frames_bytes_kept = total;
    if dry_run {
        t.rollback().map_err(db)?;
        return Ok(out);
    }
    t.commit().map_err(db)?;
    for id in &out.frames {
        let p = captures.join(id);
        if let Err(e) = std::fs::remove_dir_all(&p) {
            tracing::warn!("journal retention: {}: {e}", p.display());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy() -> Policy {
        Policy {
            keep_sessions_s: 10.0 * 86_400.0,
            keep_frames_s: 5.0 * 86_400.0,
            max_frames_bytes: 10_000,
            keep_db_bytes: 1 << 30,
            export_before_prune: false,
        }
    }

    /// A journal of `n` closed sessions a day apart (ending day i), each
    /// with one localization whose frames are `bytes` bytes, and an open
    /// one (the running daemon's).
    fn journal(dir: &Path, n: i64, bytes: usize, now: f64) -> Connection {
        let _ = std::fs::remove_dir_all(dir);
        std::fs::create_dir_all(dir.join("c")).expect("dir");
        let c = super::super::journal::connect(&dir.join("j.sqlite3")).expect("journal");
        for i in 0..n {
            let at = now - (n - i) as f64 * 86_400.0;
            c.execute(
                "INSERT INTO sessions (id, started_at, ended_at, status, pid, version) VALUES (?1, ?2, ?3, 'closed', 1, 'x')",
                params![i + 1, at - 100.0, at],
            )
            .expect("session");
            let lid = format!("loc-{}", i + 1);
            c.execute(
                "INSERT INTO records (session, at_s, kind, body) VALUES (?1, ?2, 'localization', ?3)",
                params![i + 1, at - 50.0, format!("{{\"localization_id\": \"{lid}\"}}")],
            )
            .expect("record");
            std::fs::create_dir_all(dir.join("c").join(&lid)).expect("frames");
            std::fs::write(
                dir.join("c").join(&lid).join("cam0_color.png"),
                vec![0u8; bytes],
            )
            .expect("frame");
        }
        c.execute(
            "INSERT INTO sessions (id, started_at, status, pid, version) VALUES (?1, ?2, 'open', 2, 'x')",
            params![n + 1, now - 10.0],
        )
        .expect("open session");
        c
    }

    fn ids(c: &Connection) -> Vec<i64> {
        c.prepare("SELECT id FROM sessions ORDER BY id")
            .and_then(|mut q| q.query_map([], |r| r.get(0))?.collect())
            .expect("ids")
    }

    #[test]
    fn old_sessions_and_frames_go_the_running_session_and_the_newest_frames_stay() {
        let now = 2_000_000_000.0;
        let dir = std::env::temp_dir().join(format!("pleura-retention-{}", std::process::id()));
        let mut c = journal(&dir, 14, 1_000, now);
        let captures = dir.join("c");
        // Dry: nothing changes, what would go is said.
        let dry = prune(&mut c, &captures, &policy(), now, Some(15), true).expect("dry");
        assert_eq!(ids(&c).len(), 15);
        assert!(captures.join("loc-1").is_dir());
        // Sessions that ended 14..=11 days ago: older than 10 days.
        assert_eq!(dry.sessions, [1, 2, 3, 4]);
        let p = prune(&mut c, &captures, &policy(), now, Some(15), false).expect("prune");
        assert_eq!(p.sessions, dry.sessions);
        assert_eq!(p.frames, dry.frames);
        assert_eq!(ids(&c), (5..=15).collect::<Vec<i64>>());
        // Frames older than 5 days go, their records stay: sessions
        // 5..=10's frames (taken 10..=5 days and a minute ago); 11..=14's
        // stay (4..=1 days).
        for i in 1..=10 {
            assert!(!captures.join(format!("loc-{i}")).exists(), "loc-{i}");
        }
        for i in 11..=14 {
            assert!(captures.join(format!("loc-{i}")).is_dir(), "loc-{i}");
        }
        let records: i64 = c
            .query_row(
                "SELECT COUNT(*) FROM records WHERE kind = 'localization'",
                [],
                |r| r.get(0),
            )
            .expect("count");
        assert_eq!(records, 10, "the frames' records stay");
        assert_eq!(p.frames_bytes_kept, 4_000);
        // By size: 1.5 frames' worth kept, the oldest go first until it
        // fits, the newest never.
        let small = Policy {
            max_frames_bytes: 1_500,
            ..policy()
        };
        let p = prune(&mut c, &captures, &small, now, Some(15), false).expect("prune");
        assert_eq!(p.frames, ["loc-11", "loc-12", "loc-13"]);
        let p = prune(
            &mut c,
            &captures,
            &Policy {
                max_frames_bytes: 0,
                ..policy()
            },
            now,
            Some(15),
            false,
        )
        .expect("prune");
        assert!(
            p.frames.is_empty(),
            "the newest localization's frames stay: {p:?}"
        );
        assert!(captures.join("loc-14").is_dir());
        // By the database's size: the oldest whole sessions first, never
        // the open one.
        let tiny = Policy {
            keep_db_bytes: 0,
            ..policy()
        };
        let p = prune(&mut c, &captures, &tiny, now, Some(15), false).expect("prune");
        assert_eq!(p.sessions, (5..=14).collect::<Vec<i64>>());
        assert_eq!(ids(&c), [15]);
    }

    #[test]
    fn with_export_before_prune_only_exported_sessions_go() {
        let now = 2_000_000_000.0;
        let dir = std::env::temp_dir().join(format!("pleura-retention-x-{}", std::process::id()));
        let mut c = journal(&dir, 5, 10, now);
        c.execute("UPDATE sessions SET exported_at = 1.0 WHERE id = 2", [])
            .expect("export");
        let p = Policy {
            keep_sessions_s: 0.0,
            export_before_prune: true,
            ..policy()
        };
        let out = prune(&mut c, &dir.join("c"), &p, now, None, false).expect("prune");
        assert_eq!(out.sessions, [2]);
        assert_eq!(out.kept_unexported, 4);
        assert_eq!(ids(&c), [1, 3, 4, 5, 6]);
    }

    #[test]
    fn free_space_is_read_from_the_file_system() {
        let free = free_bytes(&std::env::temp_dir()).expect("statvfs");
        assert!(free > 0);
        assert!(free_bytes(Path::new("/no/such/dir")).is_err());
    }
}
