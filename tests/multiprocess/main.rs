//! The networked system as users run it: real `dyad` processes on loopback (Zenoh peers,
//! multicast scouting off, explicit endpoints), compared with the physics.

use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dyad_testkit::KillOnDrop;
use serde_json::Value;

mod agreement;
mod failures;
mod lockstep;
mod network;
mod priority;
mod refusals;
mod restart;
mod rig;

use rig::Rig;

/// One system at a time: several of them on 2 cores would make the timing assertions
/// (an alarm within 200 ms) measure the machine's load instead of the system.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn dyad() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dyad"));
    // The services' log filter: warnings, unless DYAD_TEST_LOG asks for more (a failure
    // to look into).
    let log = std::env::var("DYAD_TEST_LOG").unwrap_or_else(|_| "warn".to_string());
    c.stdin(Stdio::null()).env("RUST_LOG", log);
    c
}

fn scenario(name: &str) -> String {
    format!("{}/config/scenarios/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// `dyad demo --lockstep --json` of scenario `name`, with `extra` arguments
/// (`--no-compensation`, `--no-trace`, `--max-real-time-factor F`).
fn demo(name: &str, extra: &[&str]) -> Value {
    let port = dyad_bus::free_local_port().expect("a free port");
    // The robot link off the bus, a lock-step world runs 8–18× real time: at most 2× here
    // unless `extra` says, so that the coordinator's and the human service's tens of
    // milliseconds of wall time stay within the command lead of sim time.
    let pace: &[&str] = if extra.contains(&"--max-real-time-factor") {
        &[]
    } else {
        &["--max-real-time-factor", "2"]
    };
    let out = dyad()
        .args(["demo", "--lockstep"])
        .args(pace)
        .args([
            "--json",
            "--port",
            &port.to_string(),
            "--scenario",
            &scenario(name),
        ])
        .args(extra)
        .stderr(Stdio::inherit())
        .output()
        .expect("dyad demo runs");
    assert!(out.status.success(), "demo {name} {extra:?} failed");
    serde_json::from_slice(&out.stdout).expect("the demo prints JSON")
}

/// The simulator's trace in a demo report: (t, δ) every 5 ms of sim time (s, m).
fn trace(r: &Value) -> Vec<(f64, [f64; 3])> {
    r["trace"]
        .as_array()
        .expect("trace")
        .iter()
        .map(|s| (s["t"].as_f64().unwrap_or(f64::NAN), vec3(&s["deviation"])))
        .collect()
}

fn norm(v: [f64; 3]) -> f64 {
    dist(v, [0.0; 3])
}

fn vec3(v: &Value) -> [f64; 3] {
    [0, 1, 2].map(|k| v[k].as_f64().unwrap_or(f64::NAN))
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Starts `dyad <role> --config <config>`, killed when dropped.
fn spawn(role: &str, config: &str) -> KillOnDrop {
    KillOnDrop(
        dyad()
            .args([role, "--config", config])
            .spawn()
            .unwrap_or_else(|e| panic!("dyad {role} --config {config}: {e}")),
    )
}

/// Ctrl-C on `dyad demo`, as a terminal sends it (SIGINT to the whole process group: the
/// demo and every role it started): it stops, reports what it measured until then
/// (`interrupted`, the phases so far) and exits with 130, the shell's status of a command
/// stopped by Ctrl-C, leaving no role behind. How fast it goes is printed, not judged.
#[test]
fn ctrl_c_stops_the_demo_with_what_it_measured() {
    let _one = serial();
    let port = dyad_bus::free_local_port().expect("a free port");
    let mut child = dyad()
        .args(["demo", "--json", "--no-trace", "--port", &port.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0)
        .spawn()
        .expect("dyad demo starts");
    let pgid = child.id() as libc::pid_t;
    // Well into the run: the reference scenario weakens at 2 s of its 4.
    std::thread::sleep(Duration::from_secs(4));
    assert!(
        child.try_wait().expect("try_wait").is_none(),
        "the demo ended before it was interrupted"
    );
    let sent = Instant::now();
    // SAFETY: kill(2) on the process group this test made; no memory is touched.
    unsafe {
        libc::kill(-pgid, libc::SIGINT);
    }
    let out = child.wait_with_output().expect("the demo ends");
    let took = sent.elapsed();
    println!("the demo ended {:.3} s after Ctrl-C", took.as_secs_f64());
    assert_eq!(
        out.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).expect("the report, in JSON");
    assert_eq!(r["interrupted"], true);
    let sim_time = r["sim_time"].as_f64().expect("sim_time");
    assert!(sim_time > 0.1 && sim_time < 4.0, "sim time {sim_time}");
    assert!(
        !r["phases"].as_array().expect("phases").is_empty(),
        "the phases measured until the interruption"
    );
    // No role outlives it: its process group is empty.
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: signal 0 only checks whether any process of the group exists.
    let alive = unsafe { libc::kill(-pgid, 0) } == 0;
    assert!(!alive, "a role of the demo is still running");
}
