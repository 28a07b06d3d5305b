//! What dyad's async tests share (a dev-dependency only): tracing into the test output,
//! waits that fail with what was awaited instead of hanging the suite, and the presence
//! of a stand-in coordinator (what an agent must see before it admits gain commands).

pub mod alloc;
pub mod mutate;

use std::future::Future;
use std::time::Duration;

/// Routes `tracing` into the test's captured output, filtered by `RUST_LOG` or else
/// `default_filter` (e.g. `"warn"`). Later calls in the same process do nothing.
pub fn init_tracing(default_filter: &str) {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter)),
        )
        .with_test_writer()
        .try_init();
}

/// `f`'s output, or a panic naming `what` if it takes longer than `limit`.
pub async fn within<F: Future>(what: &str, limit: Duration, f: F) -> F::Output {
    tokio::time::timeout(limit, f)
        .await
        .unwrap_or_else(|_| panic!("timed out after {limit:?}: {what}"))
}

/// A stand-in coordinator `coordinator` of `team` with `epoch`, as an agent must see it
/// before it admits commands of that epoch: its liveliness token (held by the returned
/// value) and its team status, every 50 ms while the session is open.
pub async fn coordinator_presence(
    session: &dyad_bus::Session,
    team: &dyad_proto::Id,
    epoch: u64,
) -> dyad_bus::LivelinessToken {
    let me = dyad_proto::Id::new("coordinator").unwrap_or_else(|r| panic!("{r}"));
    let token = dyad_bus::declare_alive(session, team, &me)
        .await
        .unwrap_or_else(|e| panic!("declaring the coordinator's token: {e}"));
    let publisher = dyad_bus::JsonPublisher::<dyad_proto::TeamStatus>::declare(
        session,
        dyad_proto::keys::team_status(team),
    )
    .await
    .unwrap_or_else(|e| panic!("declaring the team status publisher: {e}"));
    tokio::spawn(async move {
        let mut headers = dyad_proto::HeaderSource::new(me);
        loop {
            let status = dyad_proto::TeamStatus::without_partners(
                headers.next(0.0),
                epoch,
                dyad_proto::PredictionModel::Full,
            );
            if publisher.put(&status).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    token
}

/// Sends `signal` (`-STOP`, `-CONT`, `-TERM`, …) to process `pid` with `kill(1)`; panics
/// if it cannot: a test that stops a process to see what the others do.
pub fn signal(pid: u32, signal: &str) {
    let pid = pid.to_string();
    let status = std::process::Command::new("kill")
        .args([signal, &pid])
        .status()
        .unwrap_or_else(|e| panic!("kill {signal} {pid}: {e}"));
    assert!(status.success(), "kill {signal} {pid}: {status}");
}

/// Now in UNIX ms: an epoch as a coordinator starting now picks it.
pub fn epoch_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// The Python of the tests' virtual environment, `target/python-venv` under `root` (the
/// workspace: `env!("CARGO_MANIFEST_DIR")` of a test of the `dyad` package), with the
/// pinned `tests/python/requirements.txt` ([`python_venv`]).
pub fn python(root: &std::path::Path) -> std::path::PathBuf {
    python_venv(root, "python-venv", "tests/python/requirements.txt")
}

/// The Python of the virtual environment `target/<venv>` under `root`, made on first use
/// and brought up to the pinned `requirements` (relative to `root`) whenever that file
/// differs from the one last installed (a copy kept in the venv: pip's own "nothing to
/// do" takes 6–9 s): the project's own install step for its Python clients. One caller at
/// a time in a process, so that parallel tests do not run pip into a venv at once.
pub fn python_venv(root: &std::path::Path, venv: &str, requirements: &str) -> std::path::PathBuf {
    use std::process::Command;
    static INSTALLING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = INSTALLING
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let venv = root.join("target").join(venv);
    let python = venv.join("bin").join("python");
    let requirements = root.join(requirements);
    let wanted = std::fs::read_to_string(&requirements)
        .unwrap_or_else(|e| panic!("{}: {e}", requirements.display()));
    let stamp = venv.join("installed-requirements.txt");
    if python.exists() && std::fs::read_to_string(&stamp).is_ok_and(|had| had == wanted) {
        return python;
    }
    if !python.exists() {
        let made = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&venv)
            .status()
            .unwrap_or_else(|e| panic!("python3 -m venv: {e}"));
        assert!(made.success(), "python3 -m venv {}", venv.display());
    }
    eprintln!(
        "installing the tests' Python packages ({}) into {}",
        requirements.display(),
        venv.display()
    );
    let installed = Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "-r",
        ])
        .arg(&requirements)
        .status()
        .unwrap_or_else(|e| panic!("pip: {e}"));
    assert!(
        installed.success(),
        "pip install -r {}",
        requirements.display()
    );
    std::fs::write(&stamp, &wanted).unwrap_or_else(|e| panic!("{}: {e}", stamp.display()));
    python
}

/// Every thread of process `pid` as (name, policy, real-time priority): its `comm` and
/// fields 41 and 40 of /proc/PID/task/TID/stat (proc(5)), counted after the command name's
/// ')'. SCHED_FIFO is policy 1 (sched.h).
pub fn thread_scheduling(pid: u32) -> Vec<(String, u32, u32)> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap_or_else(|e| panic!("the threads of process {pid}: {e}"));
    tasks
        .filter_map(|t| {
            let dir = t.ok()?.path();
            let name = std::fs::read_to_string(dir.join("comm")).ok()?;
            let stat = std::fs::read_to_string(dir.join("stat")).ok()?;
            let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
            Some((
                name.trim_end().to_string(),
                fields.get(38)?.parse().ok()?,
                fields.get(37)?.parse().ok()?,
            ))
        })
        .collect()
}

/// A fresh directory under the system's temporary one, `<prefix>-<pid>`, removed (with
/// what the test left in it) however the test ends.
pub struct ScratchDir(pub std::path::PathBuf);

impl ScratchDir {
    /// Made empty: what an earlier run of the same name left is removed first.
    pub fn new(prefix: &str) -> ScratchDir {
        let dir = std::env::temp_dir().join(format!("{prefix}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        ScratchDir(dir)
    }

    pub fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A child process killed and reaped however the test that started it ends.
pub struct KillOnDrop(pub std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `value` as a number, or a panic naming `what`.
pub fn json_number(value: &serde_json::Value, what: &str) -> f64 {
    value
        .as_f64()
        .unwrap_or_else(|| panic!("{what} is not a number: {value}"))
}

/// `value` as an array of numbers, or a panic naming `what`.
pub fn json_numbers(value: &serde_json::Value, what: &str) -> Vec<f64> {
    value
        .as_array()
        .unwrap_or_else(|| panic!("{what} is not an array: {value}"))
        .iter()
        .map(|v| json_number(v, what))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_wait_returns_in_time_and_panics_past_its_limit() {
        assert_eq!(
            within("a ready value", Duration::from_secs(1), async { 7 }).await,
            7
        );
        let late = tokio::spawn(within(
            "a value that never comes",
            Duration::from_millis(10),
            std::future::pending::<()>(),
        ))
        .await;
        let panic = late.expect_err("it panicked").into_panic();
        let msg = panic.downcast_ref::<String>().expect("a message");
        assert!(msg.contains("a value that never comes"), "{msg}");
    }
}
