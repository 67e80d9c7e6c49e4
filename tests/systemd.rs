//! The systemd unit passes `systemd-analyze verify` (with the built binary
//! and the shipped configuration in place of the installed paths), has the
//! properties the service relies on, and the check itself can fail.

use std::path::Path;
use std::process::Command;

fn analyze() -> Option<&'static str> {
    let found = Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if found {
        return Some("systemd-analyze");
    }
    let ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "0" && v != "false");
    assert!(
        !ci,
        "systemd-analyze is missing under CI (scripts/setup.sh installs Debian's systemd)"
    );
    eprintln!("SKIPPED: systemd-analyze not found (Debian: apt install systemd)");
    None
}

fn unit() -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::fs::read_to_string(root.join("systemd/pleura.service"))
        .expect("unit")
        .replace(
            "/usr/bin/pleura --config /etc/pleura/pleura.toml",
            &format!(
                "{} --config {}",
                env!("CARGO_BIN_EXE_pleura"),
                root.join("config/pleura.toml").display()
            ),
        )
}

fn verify(text: &str, name: &str) -> std::process::Output {
    let dir = std::env::temp_dir().join(format!("pleura-unit-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let p = dir.join("pleura.service");
    std::fs::write(&p, text).expect("write");
    Command::new("systemd-analyze")
        .arg("verify")
        .arg(&p)
        .output()
        .expect("systemd-analyze runs")
}

#[test]
fn the_unit_verifies_and_says_what_the_service_relies_on() {
    let text = unit();
    for want in [
        "Type=notify",
        "NotifyAccess=main",
        "WatchdogSec=",
        "Restart=on-failure",
        "KillSignal=SIGTERM",
        "User=pleura",
        "StateDirectory=pleura",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "ReadWritePaths=/var/lib/pleura",
        "DeviceAllow=char-usb_device rw",
        "DevicePolicy=closed",
    ] {
        assert!(
            text.lines().any(|l| l.starts_with(want)),
            "the unit lacks {want}"
        );
    }
    let Some(_) = analyze() else { return };
    let out = verify(&text, "good");
    assert!(
        out.status.success() && out.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The check can fail: a misspelt key is reported, a missing binary fails.
    let out = verify(&text.replace("WatchdogSec=", "WatchdogSek="), "typo");
    assert!(!out.stderr.is_empty(), "a misspelt key passed unnoticed");
    let out = verify(
        &text.replace(env!("CARGO_BIN_EXE_pleura"), "/nonexistent/pleura"),
        "nobin",
    );
    assert!(!out.status.success());
}
