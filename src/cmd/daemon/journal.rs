#![allow(clippy::doc_markdown)] // SQLite, WAL: prose here
//! The journal: an embedded SQLite database (rusqlite with its bundled
//! SQLite: no server, no system package) in WAL mode with
//! `synchronous=FULL`, written by one thread (`pleura-journal`). Records
//! come over a bounded channel; each batch is one transaction, and a
//! request's reply is sent by the writer only after the transaction that
//! holds its record has committed — an acknowledged request is on disk. On
//! open, a session a crash left `open` is marked `interrupted`.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use pleura::coord::hub::{Commit, Then};
use rusqlite::{params, Connection};
use serde_json::Value;

use super::hub::Reply;
use super::retention::{self, Policy, Pruned};

/// A record whose commit the session task waits for, and how it went.
pub type Committed = (Commit, Result<(), String>);

/// Records waiting for the writer.
pub const QUEUE: usize = 4096;
/// Above this many waiting, requests other than STOP are refused
/// (`journal_unavailable`): nothing is done that could not be recorded.
pub const HIGH_WATER: usize = QUEUE - 256;
/// Records one transaction takes at most.
const BATCH: usize = 256;

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS sessions (
    id INTEGER PRIMARY KEY,
    started_at REAL NOT NULL,
    ended_at REAL,
    status TEXT NOT NULL CHECK (status IN ('open', 'closed', 'interrupted')),
    pid INTEGER NOT NULL,
    version TEXT NOT NULL,
    exported_at REAL
);
CREATE TABLE IF NOT EXISTS records (
    id INTEGER PRIMARY KEY,
    session INTEGER NOT NULL REFERENCES sessions(id),
    at_s REAL NOT NULL,
    kind TEXT NOT NULL,
    body TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS records_by_session ON records (session, id);
";

enum Job {
    Record {
        at_s: f64,
        kind: String,
        body: String,
        then: Then<Reply>,
    },
    Close(f64),
    /// Retention at this time (the writer owns the database).
    Prune(f64),
}

/// Handle to the writer.
pub struct Journal {
    tx: SyncSender<Job>,
    waiting: Arc<AtomicUsize>,
    join: Option<JoinHandle<()>>,
    pub session: i64,
    /// Sessions found open at start (a crash) and marked interrupted.
    pub interrupted: Vec<i64>,
    /// Where localizations' frames are written (`pleura-capture/1`).
    pub captures: PathBuf,
    /// Why a write failed (the journal is then refused to every request
    /// but STOP, and the arm is stopped: hub.rs).
    failed: Arc<Mutex<Option<String>>>,
    /// Transactions committed so far: the writer's progress (the service
    /// watchdog needs it to move while records wait).
    commits: Arc<AtomicUsize>,
    /// What the start's retention removed.
    pub pruned_at_start: Pruned,
    /// Free space on the journal's file system, and its floors.
    disk: Mutex<Disk>,
    floors: (f64, f64),
    dir: PathBuf,
}

/// How much room the journal's file system has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DiskLevel {
    Ok,
    /// Below `warn_free_mb`: said, nothing refused.
    Low,
    /// Below `min_free_mb`: every request but STOP, HALT and retract refused.
    Critical,
}

#[derive(Debug, Clone, Copy)]
struct Disk {
    level: DiskLevel,
    free_mb: f64,
}

/// Open (or create) the database and its schema, in WAL mode with full
/// synchronisation.
pub fn connect(path: &Path) -> Result<Connection, String> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let c = Connection::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mode: String = c
        .query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))
        .map_err(|e| format!("{}: WAL: {e}", path.display()))?;
    if !mode.eq_ignore_ascii_case("wal") {
        return Err(format!(
            "{}: journal_mode is {mode}, not WAL",
            path.display()
        ));
    }
    c.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;")
        .and_then(|()| c.execute_batch(SCHEMA))
        .map_err(|e| format!("{}: {e}", path.display()))?;
    // Journals from before retention: when a session was exported.
    let has_exported: bool = c
        .query_row(
            "SELECT COUNT(*) FROM pragma_table_info('sessions') WHERE name = 'exported_at'",
            [],
            |r| r.get::<_, i64>(0),
        )
        .map_err(|e| format!("{}: {e}", path.display()))?
        > 0;
    if !has_exported {
        c.execute_batch("ALTER TABLE sessions ADD COLUMN exported_at REAL")
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    c.busy_timeout(std::time::Duration::from_secs(2))
        .map_err(|e| e.to_string())?;
    Ok(c)
}

/// The last approach the journal holds a plan record of (`approach`,
/// written before its first command reached the arm), whichever session
/// wrote it: what a start judges the arm's pose against
/// ([`pleura::motion::resume`]). `None` for a journal without one, or
/// whose last record has no target geometry; an unreadable one is an
/// error (a start must not guess that the arm is clear).
pub fn last_approach(path: &Path) -> Result<Option<pleura::motion::resume::LastApproach>, String> {
    use nalgebra::{Matrix3, Point3, Vector3};
    let c = connect(path)?;
    let body: Option<String> = c
        .query_row(
            "SELECT body FROM records WHERE kind = 'approach' ORDER BY id DESC LIMIT 1",
            [],
            |r| r.get(0),
        )
        .map(Some)
        .or_else(|e| match e {
            rusqlite::Error::QueryReturnedNoRows => Ok(None),
            e => Err(e),
        })
        .map_err(|e| format!("{}: the last approach: {e}", path.display()))?;
    let Some(body) = body else {
        return Ok(None);
    };
    let v: Value = serde_json::from_str(&body)
        .map_err(|e| format!("{}: the last approach record: {e}", path.display()))?;
    let nums = |key: &str, n: usize| -> Option<Vec<f64>> {
        let a = v[key].as_array()?;
        let xs: Vec<f64> = a.iter().filter_map(Value::as_f64).collect();
        (xs.len() == n && a.len() == n).then_some(xs)
    };
    let (Some(p), Some(n), Some(r), Some(target)) = (
        nums("position_in_base", 3),
        nums("normal_in_base", 3),
        nums("base_from_tool", 9),
        v["target"].as_str(),
    ) else {
        return Ok(None);
    };
    Ok(Some(pleura::motion::resume::LastApproach {
        target: target.to_owned(),
        position_in_base: Point3::new(p[0], p[1], p[2]),
        normal_in_base: Vector3::new(n[0], n[1], n[2]),
        // nalgebra's storage (as the record was written): column-major.
        base_from_tool: Matrix3::from_column_slice(&r),
    }))
}

impl Journal {
    /// Open the journal at `path`, mark sessions left open as interrupted,
    /// and begin a new session.
    pub fn open(
        path: &Path,
        now_s: f64,
        cfg: &pleura::config::JournalConfig,
        committed: tokio::sync::mpsc::Sender<Committed>,
    ) -> Result<Self, String> {
        let max_size_mb = cfg.max_size_mb;
        let mut c = connect(path)?;
        // Bounded: past this size every write fails (SQLITE_FULL), which the
        // daemon treats as a journal failure.
        let page: f64 = c
            .query_row("PRAGMA page_size", [], |r| r.get(0))
            .map_err(|e| e.to_string())?;
        let pages = (max_size_mb * 1_048_576.0 / page).ceil().max(1.0) as u64;
        let _: i64 = c
            .query_row(&format!("PRAGMA max_page_count = {pages}"), [], |r| {
                r.get(0)
            })
            .map_err(|e| format!("{}: max_page_count: {e}", path.display()))?;
        let tx_ = c.transaction().map_err(|e| e.to_string())?;
        let interrupted: Vec<i64> = {
            let mut q = tx_
                .prepare("SELECT id FROM sessions WHERE status = 'open'")
                .map_err(|e| e.to_string())?;
            q.query_map([], |r| r.get(0))
                .and_then(Iterator::collect)
                .map_err(|e| e.to_string())?
        };
        tx_.execute(
            "UPDATE sessions SET status = 'interrupted' WHERE status = 'open'",
            [],
        )
        .map_err(|e| e.to_string())?;
        tx_.execute(
            "INSERT INTO sessions (started_at, status, pid, version) VALUES (?1, 'open', ?2, ?3)",
            params![now_s, std::process::id(), env!("CARGO_PKG_VERSION")],
        )
        .map_err(|e| e.to_string())?;
        let session = tx_.last_insert_rowid();
        tx_.commit().map_err(|e| e.to_string())?;
        let mut captures = path.as_os_str().to_owned();
        captures.push(".captures");
        let captures = PathBuf::from(captures);
        // Retention first: a journal that filled its disk while the daemon
        // was down makes room before anything is asked of it.
        let policy = Policy::of(cfg);
        let pruned_at_start =
            retention::prune(&mut c, &captures, &policy, now_s, Some(session), false)
                .map_err(|e| format!("{}: retention: {e}", path.display()))?;
        let (tx, rx) = sync_channel(QUEUE);
        let waiting = Arc::new(AtomicUsize::new(0));
        let w2 = waiting.clone();
        let failed = Arc::new(Mutex::new(None));
        let f2 = failed.clone();
        let commits = Arc::new(AtomicUsize::new(0));
        let c2 = commits.clone();
        let join = std::thread::Builder::new()
            .name("pleura-journal".into())
            .spawn({
                let captures = captures.clone();
                move || {
                    write(
                        c,
                        session,
                        &rx,
                        &Progress {
                            waiting: &w2,
                            failed: &f2,
                            commits: &c2,
                            committed: &committed,
                        },
                        &captures,
                        &policy,
                    );
                }
            })
            .map_err(|e| format!("cannot start the journal thread: {e}"))?;
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
        let j = Self {
            tx,
            waiting,
            join: Some(join),
            session,
            interrupted,
            captures,
            failed,
            commits,
            pruned_at_start,
            disk: Mutex::new(Disk {
                level: DiskLevel::Ok,
                free_mb: f64::INFINITY,
            }),
            floors: (cfg.warn_free_mb, cfg.min_free_mb),
            dir,
        };
        Ok(j)
    }

    /// Run retention now, on the writer (its result journaled as a
    /// `retention` record). Never blocks; a full queue skips this round.
    pub fn prune(&self, now_s: f64) {
        if self.push(Job::Prune(now_s)).is_err() {
            tracing::warn!("journal queue full: retention skipped this round");
        }
    }

    /// Read the free space again; the new level and its event when it
    /// changed. An unreadable file system counts as critical.
    pub fn check_disk(&self) -> Option<(DiskLevel, Value)> {
        let (warn, min) = self.floors;
        let (free_mb, why) = match retention::free_bytes(&self.dir) {
            Ok(b) => (b as f64 / 1_048_576.0, None),
            Err(e) => (0.0, Some(e)),
        };
        let level = if free_mb < min || why.is_some() {
            DiskLevel::Critical
        } else if free_mb < warn {
            DiskLevel::Low
        } else {
            DiskLevel::Ok
        };
        let mut d = self
            .disk
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let changed = d.level != level;
        *d = Disk { level, free_mb };
        drop(d);
        changed.then(|| {
            (
                level,
                serde_json::json!({
                    "event": "disk",
                    "level": level,
                    "free_mb": free_mb.floor(),
                    "warning": self.disk_warning(),
                    "error": why,
                }),
            )
        })
    }

    /// The free-space warning, when below a floor.
    pub fn disk_warning(&self) -> Option<String> {
        let d = *self
            .disk
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let (warn, min) = self.floors;
        match d.level {
            DiskLevel::Ok => None,
            DiskLevel::Low => Some(format!(
                "journal disk low: {:.0} MiB free, below warn_free_mb = {warn:.0}; at {min:.0} MiB every request but STOP, halt and retract is refused (pleura journal prune; export and free space)",
                d.free_mb
            )),
            DiskLevel::Critical => Some(format!(
                "journal disk critical: {:.0} MiB free, below min_free_mb = {min:.0}: every request but STOP, halt and retract is refused until space is freed",
                d.free_mb
            )),
        }
    }

    /// The free space and its level, for `status`.
    pub fn disk_status(&self) -> Value {
        let d = *self
            .disk
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        serde_json::json!({
            "level": d.level,
            "free_mb": if d.free_mb.is_finite() { Some(d.free_mb.floor()) } else { None },
            "warning": self.disk_warning(),
        })
    }

    /// Below the hard floor: why requests are refused.
    pub fn disk_critical(&self) -> Option<String> {
        let critical = self
            .disk
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .level
            == DiskLevel::Critical;
        if critical {
            self.disk_warning()
        } else {
            None
        }
    }

    /// The writer's progress: transactions committed, records waiting.
    pub fn progress(&self) -> (usize, usize) {
        (
            self.commits.load(Ordering::SeqCst),
            self.waiting.load(Ordering::SeqCst),
        )
    }

    /// Why the journal could not be written, once it could not.
    pub fn failed(&self) -> Option<String> {
        self.failed
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// The writer thread runs (its heartbeat for the service watchdog).
    pub fn alive(&self) -> bool {
        self.join.as_ref().is_some_and(|j| !j.is_finished())
    }

    /// There is room for a request's record.
    pub fn has_room(&self) -> bool {
        self.waiting.load(Ordering::SeqCst) < HIGH_WATER
    }

    fn push(&self, job: Job) -> Result<(), Job> {
        self.waiting.fetch_add(1, Ordering::SeqCst);
        self.tx.try_send(job).map_err(|e| {
            self.waiting.fetch_sub(1, Ordering::SeqCst);
            match e {
                std::sync::mpsc::TrySendError::Full(j)
                | std::sync::mpsc::TrySendError::Disconnected(j) => j,
            }
        })
    }

    /// Record something (never blocks; a full queue drops it and says so
    /// in the log).
    pub fn record(&self, at_s: f64, kind: &str, body: &Value) {
        self.record_then(at_s, kind, body, Then::Nothing);
    }

    /// Record something and, once it has committed, do `then`: send a
    /// reply, or tell the session task (a plan waits for it). A journal
    /// that cannot take it answers `journal_unavailable` for a reply, and
    /// says the record failed for a commit; a plain record is dropped
    /// (logged). Never blocks.
    pub fn record_then(&self, at_s: f64, kind: &str, body: &Value, then: Then<Reply>) {
        let job = Job::Record {
            at_s,
            kind: kind.to_owned(),
            body: body.to_string(),
            then,
        };
        let Err(Job::Record { then, .. }) = self.push(job) else {
            return;
        };
        match then {
            Then::Nothing => tracing::error!(kind, "journal queue full: a record was dropped"),
            Then::Reply(reply, _) => {
                let _ = reply.send(pleura::coord::hub::error(
                    "journal_unavailable",
                    "the journal cannot take the record",
                ));
            }
            Then::Commit(c) => tracing::error!(
                kind,
                ?c,
                "journal queue full: a record the arm waits for was dropped (it will not move)"
            ),
        }
    }

    /// Close the session and wait for every record to be written.
    pub fn close(mut self, now_s: f64) {
        let _ = self.tx.send(Job::Close(now_s));
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

/// What the writer reports through.
struct Progress<'a> {
    waiting: &'a AtomicUsize,
    failed: &'a Mutex<Option<String>>,
    commits: &'a AtomicUsize,
    committed: &'a tokio::sync::mpsc::Sender<Committed>,
}

fn write(
    mut c: Connection,
    session: i64,
    rx: &Receiver<Job>,
    p: &Progress<'_>,
    captures: &Path,
    policy: &Policy,
) {
    let mut closed = None;
    while closed.is_none() {
        let Ok(first) = rx.recv() else { break };
        let mut batch = vec![first];
        while batch.len() < BATCH {
            match rx.try_recv() {
                Ok(j) => batch.push(j),
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        let n = batch.len();
        // Every reply is taken first: a failing insert still answers
        // (journal_unavailable) for itself and the rest of the batch.
        let mut replies = Vec::new();
        let mut commits = Vec::new();
        for job in &mut batch {
            if let Job::Record { then, .. } = job {
                match std::mem::replace(then, Then::Nothing) {
                    Then::Nothing => {}
                    Then::Reply(r, v) => replies.push((r, v)),
                    Then::Commit(c) => commits.push(c),
                }
            }
        }
        // Retention first, in its own transaction (a failure is logged and
        // journaled, never the records' failure).
        let mut pruned = Vec::new();
        for job in &batch {
            if let Job::Prune(at) = job {
                let r = retention::prune(&mut c, captures, policy, *at, Some(session), false);
                match &r {
                    Ok(x) if !x.sessions.is_empty() || !x.frames.is_empty() => tracing::info!(
                        sessions = x.sessions.len(),
                        frames = x.frames.len(),
                        freed_mib = x.frames_bytes_freed / 1_048_576,
                        "journal retention pruned"
                    ),
                    Ok(_) => {}
                    Err(e) => tracing::error!("journal retention failed: {e}"),
                }
                pruned.push((*at, r));
            }
        }
        let r = (|| -> rusqlite::Result<()> {
            let t = c.transaction()?;
            {
                let mut ins = t.prepare_cached(
                    "INSERT INTO records (session, at_s, kind, body) VALUES (?1, ?2, ?3, ?4)",
                )?;
                for job in &batch {
                    match job {
                        Job::Record {
                            at_s, kind, body, ..
                        } => {
                            ins.execute(params![session, at_s, kind, body])?;
                        }
                        Job::Close(at) => closed = Some(*at),
                        Job::Prune(_) => {}
                    }
                }
                for (at, r) in &pruned {
                    let body = match r {
                        Ok(x) => serde_json::to_value(x).unwrap_or_default(),
                        Err(e) => serde_json::json!({"error": e}),
                    };
                    ins.execute(params![session, at, "retention", body.to_string()])?;
                }
            }
            if let Some(at) = closed {
                t.execute(
                    "UPDATE sessions SET status = 'closed', ended_at = ?1 WHERE id = ?2",
                    params![at, session],
                )?;
            }
            t.commit()
        })();
        p.waiting.fetch_sub(n, Ordering::SeqCst);
        match r {
            Ok(()) => {
                p.commits.fetch_add(1, Ordering::SeqCst);
                for (reply, v) in replies {
                    let _ = reply.send(v);
                }
                for c in commits {
                    // The session task never waits on this thread: a
                    // moment's wait here cannot deadlock.
                    let _ = p.committed.blocking_send((c, Ok(())));
                }
            }
            Err(e) => {
                tracing::error!("journal write failed: {e}");
                p.failed
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .get_or_insert_with(|| e.to_string());
                for (reply, _) in replies {
                    let _ = reply.send(pleura::coord::hub::error(
                        "journal_unavailable",
                        &format!("the record could not be written: {e}"),
                    ));
                }
                for c in commits {
                    let _ = p
                        .committed
                        .blocking_send((c, Err(format!("the record could not be written: {e}"))));
                }
            }
        }
    }
}

/// `pleura journal`: read the daemon's journal.
#[derive(clap::Args)]
pub struct Args {
    /// The database (default: `[journal] path`).
    #[arg(long)]
    pub journal: Option<PathBuf>,
    #[command(subcommand)]
    pub what: What,
}

#[derive(clap::Subcommand)]
pub enum What {
    /// One line per session: id, start, end, status, records.
    List,
    /// A session's records as JSON lines (`--kind` keeps one kind).
    Show {
        session: i64,
        #[arg(long)]
        kind: Option<String>,
    },
    /// A session as one JSON document (and marked exported: with
    /// `[journal] export_before_prune` only exported sessions are pruned).
    Export {
        session: i64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Apply `[journal]` retention now (as the daemon does at start and
    /// every `prune_every_s`): never a session still open. `--dry-run`
    /// says what would go and changes nothing. Prints one JSON object.
    Prune {
        #[arg(long)]
        dry_run: bool,
    },
}

fn open_read(path: &Path) -> Result<Connection, crate::cmd::Failure> {
    if !path.is_file() {
        return Err(crate::cmd::Failure::data(anyhow::anyhow!(
            "no journal at {}",
            path.display()
        )));
    }
    Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .map_err(|e| crate::cmd::Failure::data(anyhow::anyhow!("{}: {e}", path.display())))
}

fn records(c: &Connection, session: i64, kind: Option<&str>) -> rusqlite::Result<Vec<Value>> {
    let mut q = c.prepare(
        "SELECT id, at_s, kind, body FROM records WHERE session = ?1 AND (?2 IS NULL OR kind = ?2) ORDER BY id",
    )?;
    let rows = q.query_map(params![session, kind], |r| {
        let body: String = r.get(3)?;
        Ok(serde_json::json!({
            "record": r.get::<_, i64>(0)?,
            "at_s": r.get::<_, f64>(1)?,
            "kind": r.get::<_, String>(2)?,
            "body": serde_json::from_str::<Value>(&body).unwrap_or(Value::String(body)),
        }))
    })?;
    rows.collect()
}

fn session_row(c: &Connection, id: i64) -> rusqlite::Result<Option<Value>> {
    let mut q = c.prepare(
        "SELECT id, started_at, ended_at, status, pid, version, (SELECT COUNT(*) FROM records WHERE session = sessions.id) FROM sessions WHERE id = ?1",
    )?;
    let mut rows = q.query_map(params![id], |r| {
        Ok(serde_json::json!({
            "session": r.get::<_, i64>(0)?,
            "started_at": r.get::<_, f64>(1)?,
            "ended_at": r.get::<_, Option<f64>>(2)?,
            "status": r.get::<_, String>(3)?,
            "pid": r.get::<_, i64>(4)?,
            "version": r.get::<_, String>(5)?,
            "records": r.get::<_, i64>(6)?,
        }))
    })?;
    let Some(mut row) = rows.next().transpose()? else {
        return Ok(None);
    };
    // The last record it holds: for a session a crash interrupted, where
    // its record ends (what was queued after it at the crash is missing,
    // recognisably: nothing acknowledged comes after an acknowledged
    // record).
    row["last_record"] = c
        .query_row(
            "SELECT id, kind, at_s FROM records WHERE session = ?1 ORDER BY id DESC LIMIT 1",
            params![id],
            |r| {
                Ok(serde_json::json!({
                    "record": r.get::<_, i64>(0)?,
                    "kind": r.get::<_, String>(1)?,
                    "at_s": r.get::<_, f64>(2)?,
                }))
            },
        )
        .map_or_else(
            |e| match e {
                rusqlite::Error::QueryReturnedNoRows => Ok(Value::Null),
                e => Err(e),
            },
            Ok,
        )?;
    Ok(Some(row))
}

/// The last `sessions` sessions (newest first), each with its last
/// localizations (id, time, capture folder, the targets placed and usable)
/// and the files of each capture folder under `captures`: the operator's
/// page's journal panel. Read-only: the writer is never waited for.
pub fn recent(path: &Path, captures: &Path, sessions: usize) -> Result<Vec<Value>, String> {
    let c = Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let db = |e: rusqlite::Error| format!("{}: {e}", path.display());
    let ids: Vec<i64> = c
        .prepare("SELECT id FROM sessions ORDER BY id DESC LIMIT ?1")
        .and_then(|mut q| {
            q.query_map(params![sessions as i64], |r| r.get(0))?
                .collect()
        })
        .map_err(db)?;
    let mut out = Vec::new();
    for id in ids {
        let Some(mut s) = session_row(&c, id).map_err(db)? else {
            continue;
        };
        let locs: Vec<(f64, String)> = c
            .prepare(
                "SELECT at_s, body FROM records WHERE session = ?1 AND kind = 'localization' ORDER BY id DESC LIMIT 20",
            )
            .and_then(|mut q| q.query_map(params![id], |r| Ok((r.get(0)?, r.get(1)?)))?.collect())
            .map_err(db)?;
        let locs: Vec<Value> = locs
            .into_iter()
            .filter_map(|(at_s, body)| {
                let b: Value = serde_json::from_str(&body).ok()?;
                let lid = b["localization_id"].as_str()?.to_owned();
                let targets = b["targets"].as_object().map_or(0, serde_json::Map::len);
                let usable = b["targets"]
                    .as_object()
                    .map_or(0, |t| t.values().filter(|t| t["usable"] == true).count());
                let mut files: Vec<String> = std::fs::read_dir(captures.join(&lid))
                    .map(|d| {
                        d.filter_map(Result::ok)
                            .filter_map(|e| e.file_name().into_string().ok())
                            .take(64)
                            .collect()
                    })
                    .unwrap_or_default();
                files.sort();
                Some(serde_json::json!({
                    "localization_id": lid, "at_s": at_s, "targets": targets,
                    "usable": usable, "files": files,
                }))
            })
            .collect();
        s["localizations"] = Value::Array(locs);
        out.push(s);
    }
    Ok(out)
}

pub fn run(args: &Args, cfg: &pleura::config::PleuraConfig) -> Result<u8, crate::cmd::Failure> {
    use crate::cmd::Failure;
    let path = args
        .journal
        .clone()
        .unwrap_or_else(|| PathBuf::from(&cfg.journal.path));
    let c = open_read(&path)?;
    let db = |e: rusqlite::Error| Failure::data(anyhow::anyhow!("{}: {e}", path.display()));
    match &args.what {
        What::List => {
            let ids: Vec<i64> = c
                .prepare("SELECT id FROM sessions ORDER BY id")
                .and_then(|mut q| q.query_map([], |r| r.get(0))?.collect())
                .map_err(db)?;
            for id in ids {
                if let Some(s) = session_row(&c, id).map_err(db)? {
                    println!("{s}");
                }
            }
            Ok(0)
        }
        What::Show { session, kind } => {
            if session_row(&c, *session).map_err(db)?.is_none() {
                return Err(Failure::data(anyhow::anyhow!("no session {session}")));
            }
            for r in records(&c, *session, kind.as_deref()).map_err(db)? {
                println!("{r}");
            }
            Ok(0)
        }
        What::Export { session, out } => {
            let Some(s) = session_row(&c, *session).map_err(db)? else {
                return Err(Failure::data(anyhow::anyhow!("no session {session}")));
            };
            let doc = serde_json::json!({
                "format": "pleura-journal-export/1",
                "session": s,
                "records": records(&c, *session, None).map_err(db)?,
            });
            std::fs::write(
                out,
                serde_json::to_string_pretty(&doc).map_err(Failure::other)?,
            )
            .map_err(|e| Failure::other(anyhow::anyhow!("{}: {e}", out.display())))?;
            // Written: the session may now be pruned under
            // export_before_prune.
            drop(c);
            let w = connect(&path).map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
            w.execute(
                "UPDATE sessions SET exported_at = ?1 WHERE id = ?2",
                params![super::cell::now_s(), session],
            )
            .map_err(db)?;
            Ok(0)
        }
        What::Prune { dry_run } => {
            drop(c);
            let mut w = connect(&path).map_err(|e| Failure::other(anyhow::anyhow!(e)))?;
            let mut captures = path.as_os_str().to_owned();
            captures.push(".captures");
            let p = retention::prune(
                &mut w,
                Path::new(&captures),
                &Policy::of(&cfg.journal),
                super::cell::now_s(),
                None,
                *dry_run,
            )
            .map_err(|e| Failure::other(anyhow::anyhow!("{}: {e}", path.display())))?;
            println!("{}", serde_json::to_string(&p).map_err(Failure::other)?);
            Ok(0)
        }
    }
}
