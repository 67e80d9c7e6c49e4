//! The Debian package installs and the service runs from it as the
//! unprivileged `pleura` user, with nothing from the builder's home or the
//! checkout: `dpkg -i` of the package scripts/package.sh built (the set-up
//! builds it), `pleura --version`, `pleura localize` of the packaged replay
//! capture, the packaged pose model through the packaged ONNX Runtime on
//! its views, the daemon started with
//! the installed unit's `ExecStart`, `Environment` and `WorkingDirectory`
//! through one replay cycle driven by `pleura ctl` (the arm: the fake UR
//! controller through the packaged `ur_rtde`), then `dpkg -r` and
//! `dpkg --purge`, which leave the journal.
//!
//! It installs a system package, so it runs only as root and only under CI
//! or with `PLEURA_TEST_PACKAGE=1` (it says so and skips otherwise); under
//! CI a missing package or user is a failure.

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

const UNIT: &str = "/lib/systemd/system/pleura.service";
const JOURNAL: &str = "/var/lib/pleura/pleura-journal.sqlite3";

fn wanted() -> bool {
    let asked = std::env::var_os("PLEURA_TEST_PACKAGE").is_some_and(|v| v == "1");
    if !(asked || common::under_ci()) {
        eprintln!("SKIPPED: installs the Debian package system-wide; set PLEURA_TEST_PACKAGE=1 (as root) to run it");
        return false;
    }
    let root = run(Command::new("id").arg("-u"));
    if String::from_utf8_lossy(&root.stdout).trim() != "0" {
        assert!(
            !common::under_ci(),
            "the package test needs root under CI (dpkg -i)"
        );
        eprintln!("SKIPPED: the package test needs root (dpkg -i)");
        return false;
    }
    true
}

fn run(c: &mut Command) -> Output {
    c.output()
        .unwrap_or_else(|e| panic!("{c:?} does not start: {e}"))
}

fn ok(c: &mut Command) -> String {
    let out = run(c);
    assert!(
        out.status.success(),
        "{c:?} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The newest package the set-up built.
fn package() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/debian");
    let mut debs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| {
            panic!(
                "{}: {e}; scripts/setup.sh builds the package (scripts/package.sh)",
                dir.display()
            )
        })
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == "deb")
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("pleura_"))
        })
        .collect();
    debs.sort_by_key(|p| std::fs::metadata(p).and_then(|m| m.modified()).ok());
    debs.pop().unwrap_or_else(|| {
        panic!(
            "no pleura_*.deb in {}; run scripts/package.sh",
            dir.display()
        )
    })
}

/// `[Service]`'s `key=` values of the installed unit, in order.
fn unit_values(unit: &str, key: &str) -> Vec<String> {
    unit.lines()
        .filter_map(|l| l.strip_prefix(key)?.strip_prefix('=').map(str::to_owned))
        .collect()
}

/// A command run as the pleura user with only the environment `env` (the
/// unit's, plus what the test adds), in `dir`.
fn as_pleura(env: &[(String, String)], dir: &str, argv: &[&str]) -> Command {
    let mut c = Command::new("runuser");
    c.args(["-u", "pleura", "--", "env", "-i"]);
    c.arg("PATH=/usr/bin:/bin");
    c.arg("HOME=/var/lib/pleura");
    for (k, v) in env {
        c.arg(format!("{k}={v}"));
    }
    c.args(argv).current_dir(dir);
    c
}

/// How many sessions the installed journal holds (0 before the first).
fn sessions(env: &[(String, String)], dir: &str) -> usize {
    if !Path::new(JOURNAL).exists() {
        return 0;
    }
    ok(&mut as_pleura(
        env,
        dir,
        &["/usr/bin/pleura", "journal", "--journal", JOURNAL, "list"],
    ))
    .lines()
    .filter(|l| l.trim_start().starts_with('{'))
    .count()
}

#[test]
fn the_package_installs_and_the_service_runs_as_the_pleura_user() {
    if !wanted() {
        return;
    }
    let deb = package();
    ok(Command::new("dpkg").arg("-i").arg(&deb));

    // The binary finds its libraries in the package, nowhere else.
    let dynamic = ok(Command::new("readelf").args(["-d", "/usr/bin/pleura"]));
    assert!(
        dynamic.contains("[/usr/lib/pleura/lib]"),
        "RUNPATH is not the package's lib dir:\n{dynamic}"
    );
    let checkout = env!("CARGO_MANIFEST_DIR");
    let ldd = ok(Command::new("ldd").arg("/usr/bin/pleura"));
    for line in ldd.lines() {
        assert!(!line.contains("not found"), "{line}");
        assert!(
            !line.contains(checkout) && !line.contains("/root/") && !line.contains("/home/"),
            "a library from the builder's checkout or home: {line}"
        );
    }
    let passwd = ok(Command::new("getent").args(["passwd", "pleura"]));
    assert!(passwd.contains(":/var/lib/pleura:"), "{passwd}");

    let unit = std::fs::read_to_string(UNIT).expect("the installed unit");
    let exec = unit_values(&unit, "ExecStart");
    assert_eq!(exec.len(), 1, "{exec:?}");
    let exec: Vec<&str> = exec[0].split_whitespace().collect();
    assert_eq!(exec[0], "/usr/bin/pleura", "{exec:?}");
    let workdir = unit_values(&unit, "WorkingDirectory");
    assert_eq!(workdir, ["/var/lib/pleura"]);
    let mut env: Vec<(String, String)> = unit_values(&unit, "Environment")
        .iter()
        .map(|kv| {
            let (k, v) = kv.split_once('=').expect("KEY=value");
            (k.to_owned(), v.to_owned())
        })
        .collect();
    assert!(!env.is_empty(), "the unit sets PLEURA_LOG");

    let version = ok(&mut as_pleura(
        &env,
        &workdir[0],
        &["/usr/bin/pleura", "--version"],
    ));
    assert!(version.starts_with("pleura "), "{version}");

    // The packaged capture localized (its keypoints file, as the shipped
    // configuration's daemon does), and the packaged pose model run on its
    // views through the packaged ONNX Runtime: the synthetic render is no
    // photo, so the model answers "no person" (exit 3) with its presence
    // score — an answer only a loaded, running model gives (a model or
    // runtime that does not load is exit 64).
    let loc = ok(&mut as_pleura(
        &env,
        &workdir[0],
        &[
            "/usr/bin/pleura",
            "--config",
            "/etc/pleura/pleura.toml",
            "localize",
            "/usr/share/pleura/replay/torso-01",
            "--json",
        ],
    ));
    let v: serde_json::Value = serde_json::from_str(&loc).expect("localize --json");
    let targets = v["targets"].as_object().expect("targets");
    for t in ["T1", "T1L", "T2", "T2L", "T4", "T4L"] {
        assert!(targets.contains_key(t), "{t} not placed: {loc}");
    }
    let pose = run(&mut as_pleura(
        &env,
        &workdir[0],
        &[
            "/usr/bin/pleura",
            "--config",
            "/etc/pleura/pleura.toml",
            "pose",
            "/usr/share/pleura/replay/torso-01",
        ],
    ));
    let said = String::from_utf8_lossy(&pose.stderr);
    assert!(
        pose.status.code() == Some(3) && said.contains("pose presence 0.00"),
        "the packaged pose model did not run ({}):\n{said}",
        pose.status
    );

    let before = sessions(&env, &workdir[0]);

    // The daemon as the unit starts it: its command line, environment and
    // working directory. Added: ephemeral ports (nothing else may hold the
    // shipped ones) and the fake UR
    // controller on its own loopback address driven through the packaged
    // ur_rtde (the shipped configuration's simulator would not load it).
    env.extend(
        [
            ("PLEURA__SERVER__LISTEN", "127.0.0.1:0"),
            ("PLEURA__SERVER__HTTP_LISTEN", "127.0.0.1:0"),
            ("PLEURA__ROBOT__DRIVER", "fake-ur"),
            ("PLEURA__ROBOT__UR_RTDE__HOST", "127.0.0.190"),
        ]
        .map(|(k, v)| (k.to_owned(), v.to_owned())),
    );
    let mut daemon = as_pleura(&env, &workdir[0], &exec)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the daemon starts");
    let stderr = daemon.stderr.take().expect("stderr");
    let log = std::thread::spawn(move || {
        let mut s = String::new();
        for l in BufReader::new(stderr).lines().map_while(Result::ok) {
            s.push_str(&l);
            s.push('\n');
        }
        s
    });
    let mut lines = BufReader::new(daemon.stdout.take().expect("stdout")).lines();
    let addr = loop {
        let Some(Ok(l)) = lines.next() else {
            let _ = daemon.kill();
            panic!(
                "the daemon ended before listening:\n{}",
                log.join().unwrap_or_default()
            );
        };
        if let Some(a) = l.strip_prefix("pleura daemon: listening on ") {
            break a.to_owned();
        }
    };
    let drain = std::thread::spawn(move || lines.map_while(Result::ok).count());
    let mut said = String::new();
    for args in [
        vec!["localize", "posture=front"],
        vec!["move", "target=T1", "localization_id=last"],
        vec!["shutdown"],
    ] {
        let mut argv = vec!["/usr/bin/pleura", "ctl", "--connect", &addr];
        argv.extend(args);
        let out = run(&mut as_pleura(&env, &workdir[0], &argv));
        if !out.status.success() {
            let _ = daemon.kill();
            panic!(
                "{argv:?} failed ({}):\n{}\n{}\ndaemon:\n{}",
                out.status,
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr),
                log.join().unwrap_or_default()
            );
        }
        said.push_str(&String::from_utf8_lossy(&out.stdout));
    }
    let status = daemon.wait().expect("the daemon ends");
    drain.join().expect("stdout");
    let log = log.join().expect("stderr");
    assert!(status.success(), "the daemon exited {status}:\n{log}");
    assert!(said.contains("contact"), "no contact in the cycle:\n{said}");

    // The journal is the pleura user's, in the state directory.
    let owner = ok(Command::new("stat").args(["-c", "%U", JOURNAL]));
    assert_eq!(owner.trim(), "pleura");
    assert_eq!(
        sessions(&env, &workdir[0]),
        before + 1,
        "the cycle's session is not in the journal"
    );

    // Remove and purge: the program goes, the journal stays.
    ok(Command::new("dpkg").args(["-r", "pleura"]));
    assert!(!Path::new("/usr/bin/pleura").exists());
    assert!(Path::new(JOURNAL).is_file(), "dpkg -r removed the journal");
    assert!(
        Path::new("/etc/pleura/pleura.toml").is_file(),
        "dpkg -r removed the conffile"
    );
    ok(Command::new("dpkg").args(["--purge", "pleura"]));
    assert!(
        Path::new(JOURNAL).is_file(),
        "dpkg --purge removed the journal"
    );
    assert!(
        !Path::new("/etc/pleura/pleura.toml").exists(),
        "purge left the conffile"
    );
}
