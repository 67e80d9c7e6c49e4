//! Who owns the arm: one process at a time drives a controller. The daemon
//! and `calibrate run` each take an exclusive lock (`File::try_lock`,
//! `flock(2)`) on the arm's lock
//! file before they connect (`[robot] lock_dir`, one file per controller
//! address) and hold it while they live; the kernel releases it when the
//! process ends, however it ends (crash-only: nothing stale to clean up).
//! The holder writes who it is into the file, so the one refused can say
//! who holds the arm.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

/// The lock, held while this value lives.
#[derive(Debug)]
pub struct ArmLock {
    _file: File,
    pub path: PathBuf,
}

/// Where the locks live: `[robot] lock_dir`, else systemd's
/// `$RUNTIME_DIRECTORY` (the unit's `RuntimeDirectory=pleura`, kept across
/// restarts), else `/run/pleura` where it exists or can be made, else
/// `pleura` in the temporary directory (a user's machine without root: the
/// daemon and `calibrate run` of one user still share it).
#[must_use]
pub fn lock_dir(configured: &str) -> PathBuf {
    if !configured.is_empty() {
        return PathBuf::from(configured);
    }
    if let Some(d) = std::env::var_os("RUNTIME_DIRECTORY").and_then(|v| {
        // systemd may list several, colon-separated: the first is ours.
        v.to_str()
            .and_then(|s| s.split(':').next())
            .filter(|s| !s.is_empty())
            .map(PathBuf::from)
    }) {
        return d;
    }
    let run = PathBuf::from("/run/pleura");
    if run.is_dir() || std::fs::create_dir_all(&run).is_ok() {
        return run;
    }
    std::env::temp_dir().join("pleura")
}

/// The lock file of the controller at `address`.
#[must_use]
pub fn lock_path(dir: &Path, address: &str) -> PathBuf {
    let safe: String = address
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    dir.join(format!("arm-{safe}.lock"))
}

/// Take the arm at `address` for `who`, or say who holds it.
pub fn acquire(dir: &Path, address: &str, who: &str) -> Result<ArmLock, String> {
    if !dir.is_dir() {
        std::fs::create_dir_all(dir).map_err(|e| {
            format!(
                "[robot] lock_dir: cannot create {} for the arm's lock ({e}); run as the pleura user, or set lock_dir",
                dir.display()
            )
        })?;
    }
    let path = lock_path(dir, address);
    // Read-write to record who holds it; read-only is enough to lock a file
    // another user made (the daemon's, from an operator's shell).
    let (mut file, writable) = match OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o644)
        .open(&path)
    {
        Ok(f) => (f, true),
        Err(e) => match File::open(&path) {
            Ok(f) => (f, false),
            Err(_) => {
                return Err(format!(
                    "[robot] lock_dir: cannot open the arm's lock {} ({e}); run as the pleura user, or set lock_dir",
                    path.display()
                ))
            }
        },
    };
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = holder.trim();
            return Err(format!(
                "the arm at {address} is in use by {}: one process drives it at a time (lock {})",
                if holder.is_empty() {
                    "another process"
                } else {
                    holder
                },
                path.display()
            ));
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(format!("locking {}: {e}", path.display()));
        }
    }
    if writable {
        let _ = file.set_len(0);
        let _ = file.rewind();
        let _ = write!(file, "pid {} ({who})", std::process::id());
        let _ = file.flush();
    }
    Ok(ArmLock { _file: file, path })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("pleura-armlock-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn one_holder_at_a_time_and_the_refused_one_is_told_who() {
        let d = dir("one");
        let a = acquire(&d, "127.0.0.9", "pleura daemon").expect("first");
        // flock is per open file: a second open in this process conflicts
        // as another process's would.
        let e = acquire(&d, "127.0.0.9", "pleura calibrate run").expect_err("held");
        assert!(
            e.contains(&format!("pid {} (pleura daemon)", std::process::id())),
            "{e}"
        );
        // Another arm is another lock.
        let _b = acquire(&d, "127.0.0.10", "pleura calibrate run").expect("another arm");
        // Released with its holder.
        drop(a);
        let _c = acquire(&d, "127.0.0.9", "pleura calibrate run").expect("released");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn an_address_cannot_escape_the_lock_directory() {
        let p = lock_path(Path::new("/run/pleura"), "../../etc/x y");
        assert_eq!(p, Path::new("/run/pleura/arm-.._.._etc_x_y.lock"));
        assert_eq!(p.parent(), Some(Path::new("/run/pleura")));
    }
}
