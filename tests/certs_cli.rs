//! `dyad certs init` as an operator runs it: the files and their modes, the summary, and
//! a one-line refusal (exit code 2) when credentials already exist.

use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::process::{Command, Output};

fn dyad(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dyad"))
        .args(args)
        .output()
        .expect("the dyad binary runs")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dyad-certs-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn init_writes_credentials_and_refuses_to_overwrite_them() {
    let dir = temp_dir("init");
    let d = dir.to_str().unwrap();
    let out = dyad(&[
        "certs",
        "init",
        d,
        "--team",
        "lab",
        "--partner",
        "arm1",
        "--partner",
        "arm2",
        "--days",
        "30",
        "--san",
        "10.0.0.5",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for stem in [
        "ca",
        "coordinator",
        "sim",
        "arm1",
        "arm2",
        "observer",
        "router",
    ] {
        for (ext, private) in [("pem", false), ("key", true)] {
            let path = dir.join(format!("{stem}.{ext}"));
            let mode = std::fs::metadata(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
                .permissions()
                .mode()
                & 0o777;
            if private {
                assert_eq!(mode, 0o600, "{}", path.display());
            } else {
                assert_eq!(mode & 0o022, 0, "{}", path.display());
            }
        }
        if stem != "ca" {
            assert!(stdout.contains(&format!("CN={stem} ")), "{stdout}");
        }
    }
    assert!(dir.join("roster.json").exists());
    // Nothing for the default partners: the flags replaced them.
    assert!(!dir.join("left.pem").exists());
    assert!(stdout.contains("(30 days)"), "{stdout}");
    assert!(stdout.contains("10.0.0.5"), "{stdout}");
    assert!(stdout.contains("observer.*"), "{stdout}");

    let again = dyad(&["certs", "init", d]);
    assert_eq!(again.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("already exists"), "{stderr}");
    assert!(stderr.contains(d), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_is_one_line_and_exit_code_2() {
    let dir = temp_dir("bad");
    let d = dir.to_str().unwrap();
    for args in [
        vec!["certs", "init", d, "--partner", "observer"],
        vec!["certs", "init", d, "--partner", "a/b"],
        vec!["certs", "init", d, "--days", "0"],
        vec!["certs", "init", d, "--san", "not a host"],
    ] {
        let out = dyad(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(stderr.trim_end().lines().count(), 1, "{args:?}: {stderr}");
        assert!(!dir.exists(), "{args:?} wrote something");
    }
}

#[test]
fn help_explains_the_flags() {
    let out = dyad(&["certs", "init", "--help"]);
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for flag in [
        "--team",
        "--world",
        "--coordinator",
        "--partner",
        "--days",
        "--san",
    ] {
        assert!(help.contains(flag), "{flag} missing from:\n{help}");
    }
    assert!(
        help.contains("two-pandas") && help.contains("365"),
        "{help}"
    );
}
