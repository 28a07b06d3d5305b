//! The networked system's speed, in one run on this machine (issue 4's benchmarks):
//!
//! 1. the raw Zenoh pub→sub hop on loopback (a partner state's bytes, one every 1 ms, as
//!    dyad's sessions are configured) and a raw round trip, for scale;
//! 2. the compensation latency of `dyad demo` in real time: from a partner's weakening
//!    being published to the compensating gains being applied by the other, over many
//!    unannounced weakenings (a generated variant of the reference scenario);
//! 3. the lock-step real-time factor of the two-Panda demo (the reference scenario);
//! 4. the ticks the simulator stepped with a repeated torque (no command in time) in the
//!    real-time secure demo, alone, with a Python reader of everything that is stopped
//!    (SIGSTOP) after a second, and with one too slow to keep up (5 ms per message): the
//!    robot link is point to point, so no reader of the team bus should change them.
//!
//! The compensation latency is split into the coordinator's and the agent's stages, each
//! timed in its own process (their events' `data.stages_us`), and the network's rest.
//!
//! Goals (issues 4, 11): latency p99 ≤ 1 ms and ≤ 3× the raw hop's p99, p50 ≤ 2× the
//! hop's p50; real-time factor ≥ 10 (issue 26: with the robot link off the bus);
//! repeated torques: longest run ≤ 5 ticks, no more with observers than without.
//! Run: `cargo bench --bench network` (`-- --weakenings N --lockstep-runs M` to change
//! the sample sizes; `-- --json` for machine-readable figures; `-- --insecure`,
//! `-- --router`, `-- --realtime-priority P` for the demos' other modes).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use dyad_bus::Qos;
use dyad_bus::probe::{self, percentile};
use serde_json::{Value, json};

type Error = Box<dyn std::error::Error + Send + Sync>;

const HOPS: usize = 2000;

struct Options {
    weakenings: usize,
    lockstep_runs: usize,
    json: bool,
    /// Run the demos with `--insecure` (plain TCP) instead of their secure default
    /// (mutual TLS over QUIC, access control), to compare the two.
    insecure: bool,
    /// Every service a client of a Zenoh router (`dyad demo --router`) instead of a peer
    /// of the coordinator.
    router: bool,
    /// The demos' team services under SCHED_FIFO at this priority (`dyad demo
    /// --realtime-priority`).
    realtime_priority: Option<u8>,
    /// Skip part 4 (the observers' runs).
    no_observers: bool,
}

const USAGE: &str = "cargo bench --bench network -- [--weakenings N] [--lockstep-runs N] [--json] [--insecure] [--no-observers] [--router] [--realtime-priority P]
  --weakenings         unannounced weakenings timed in the real-time demo (default 100)
  --lockstep-runs      lock-step demos whose real-time factor is measured (default 3)
  --json               one JSON document instead of the table
  --insecure           no TLS, no access control (default: mutual TLS over QUIC)
  --no-observers       part 4 alone, without the stopped and the slow Python reader
  --router             the services as clients of `dyad router` instead of peers
  --realtime-priority  the demos' services under SCHED_FIFO at P (`dyad demo --realtime-priority`)";

fn options() -> Result<Options, Error> {
    let mut o = Options {
        weakenings: 100,
        lockstep_runs: 3,
        json: false,
        insecure: false,
        router: false,
        realtime_priority: None,
        no_observers: false,
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--weakenings" => o.weakenings = args.next().ok_or("--weakenings N")?.parse()?,
            "--lockstep-runs" => {
                o.lockstep_runs = args.next().ok_or("--lockstep-runs N")?.parse()?
            }
            "--json" => o.json = true,
            "--insecure" => o.insecure = true,
            "--no-observers" => o.no_observers = true,
            "--router" => o.router = true,
            "--realtime-priority" => {
                o.realtime_priority =
                    Some(args.next().ok_or("--realtime-priority PRIORITY")?.parse()?)
            }
            "--help" | "-h" => {
                println!("{USAGE}");
                std::process::exit(0);
            }
            // cargo bench passes --bench.
            "--bench" => {}
            other => return Err(format!("unknown argument {other:?}\n{USAGE}").into()),
        }
    }
    if o.weakenings == 0 || o.lockstep_runs == 0 {
        return Err("--weakenings and --lockstep-runs must be at least 1".into());
    }
    Ok(o)
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The reference scenario with its one announced step replaced by `n` unannounced
/// weakenings of the left arm (500 → 250 1/s²), each recovered 0.2 s later, 0.4 s apart
/// from 0.8 s on: every weakening is detected from the published state, not announced.
/// Five reversals a second: slower than the coordinator's flapping limit (six within a
/// second), which would hold its plan rather than follow a faster oscillation.
fn weakening_scenario(n: usize, dir: &Path) -> Result<PathBuf, Error> {
    let path = root().join("config/scenarios/two-pandas.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut table: toml::Table = toml::from_str(&text)?;
    let first = 0.8;
    let spacing = 0.4;
    let mut events = Vec::with_capacity(2 * n);
    for i in 0..n {
        let at = first + spacing * i as f64;
        for (t, kp) in [(at, 250.0), (at + spacing / 2.0, 500.0)] {
            let mut e = toml::Table::new();
            e.insert("at".into(), toml::Value::Float((t * 1e4).round() / 1e4));
            e.insert("robot".into(), "left".into());
            e.insert("kp".into(), toml::Value::Float(kp));
            e.insert("duration".into(), toml::Value::Float(0.0));
            e.insert("announced".into(), toml::Value::Boolean(false));
            events.push(toml::Value::Table(e));
        }
    }
    table.insert("events".into(), toml::Value::Array(events));
    table.insert(
        "duration".into(),
        toml::Value::Float(first + spacing * n as f64 + 0.2),
    );
    table.insert("name".into(), "two-pandas-weakenings".into());
    let out = dir.join("two-pandas-weakenings.toml");
    std::fs::write(&out, toml::to_string(&table)?)?;
    Ok(out)
}

/// Runs `dyad demo --json` with `extra` arguments; its report.
fn demo(o: &Options, extra: &[&str]) -> Result<Value, Error> {
    demo_logged(o, extra, "warn")
}

/// [`demo`] with its services' log filter `log`.
fn demo_logged(o: &Options, extra: &[&str], log: &str) -> Result<Value, Error> {
    let port = dyad_bus::free_local_port()?.to_string();
    let security: &[&str] = if o.insecure { &["--insecure"] } else { &[] };
    let realtime = o
        .realtime_priority
        .map(|p| ["--realtime-priority".to_string(), p.to_string()]);
    let out = Command::new(env!("CARGO_BIN_EXE_dyad"))
        .args(["demo", "--json", "--port", &port])
        .args(security)
        .args(o.router.then_some("--router"))
        .args(realtime.iter().flatten())
        .args(extra)
        .current_dir(root())
        .env("RUST_LOG", log)
        .stdin(Stdio::null())
        .stderr(Stdio::inherit())
        .output()?;
    if !out.status.success() {
        return Err(format!("dyad demo {extra:?} failed ({})", out.status).into());
    }
    Ok(serde_json::from_slice(&out.stdout)?)
}

/// One `dyad demo --lockstep --no-trace` with `extra` arguments: its real-time factor, said
/// with whether the weakening was compensated.
fn lockstep_run(o: &Options, say: &dyn Fn(&str), extra: &[&str], log: &str) -> Result<f64, Error> {
    let args: Vec<&str> = ["--lockstep", "--no-trace"]
        .into_iter()
        .chain(extra.iter().copied())
        .collect();
    let r = demo_logged(o, &args, log)?;
    let f = r["real_time_factor"]
        .as_f64()
        .ok_or("the demo report has no real_time_factor")?;
    let answered = r["compensation_latency_s"].as_array().map_or(0, Vec::len);
    say(&format!(
        "  {:.1} s simulated in {:.2} s: real-time factor {f:.2}; {answered} compensation(s) answered",
        r["sim_time"].as_f64().unwrap_or(f64::NAN),
        r["wall_time"].as_f64().unwrap_or(f64::NAN)
    ));
    Ok(f)
}

/// A reader of the demo's team bus: `observer_load.py` with the observer's credential.
enum Reader {
    None,
    /// Stopped (SIGSTOP) after it has read for a second.
    Stopped,
    /// Spending this long on each message (s).
    Slow(f64),
}

impl Reader {
    fn name(&self) -> String {
        match self {
            Reader::None => "no observer".into(),
            Reader::Stopped => "a stopped observer".into(),
            Reader::Slow(s) => format!("a slow observer ({:.0} ms per message)", s * 1e3),
        }
    }
}

/// The reference scenario in real time with our credentials and `reader` beside it; the
/// simulator's repeated torques per arm (total, longest run).
fn observed_demo(
    python: &Path,
    certs: &Path,
    port: u16,
    reader: &Reader,
) -> Result<Vec<(String, u64, u64)>, Error> {
    let demo = Command::new(env!("CARGO_BIN_EXE_dyad"))
        .args(["demo", "--json", "--no-trace", "--port", &port.to_string()])
        .arg("--certs")
        .arg(certs)
        .current_dir(root())
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?;
    let script = root().join("tests/python/observer_load.py");
    let mut child = match reader {
        Reader::None => None,
        Reader::Stopped | Reader::Slow(_) => {
            let mut c = Command::new(python);
            c.arg(&script).arg(certs.join("observer.json5")).arg("30");
            if let Reader::Slow(s) = reader {
                c.args(["--slow", &s.to_string()]);
            }
            Some(c.stdin(Stdio::null()).stdout(Stdio::null()).spawn()?)
        }
    };
    if let (Reader::Stopped, Some(c)) = (reader, &child) {
        std::thread::sleep(Duration::from_secs(1));
        // SAFETY: kill(2) on a child we spawned and still own; no memory is touched.
        unsafe {
            libc::kill(c.id() as libc::pid_t, libc::SIGSTOP);
        }
    }
    let out = demo.wait_with_output();
    if let Some(c) = child.as_mut() {
        let _ = c.kill();
        let _ = c.wait();
    }
    let out = out?;
    if !out.status.success() {
        return Err(format!("dyad demo beside {} failed ({})", reader.name(), out.status).into());
    }
    let report: Value = serde_json::from_slice(&out.stdout)?;
    let repeated = report["repeated_torques"]
        .as_object()
        .ok_or("the demo report has no repeated_torques")?;
    Ok(repeated
        .iter()
        .map(|(arm, r)| {
            (
                arm.clone(),
                r["total"].as_u64().unwrap_or(0),
                r["longest_run"].as_u64().unwrap_or(0),
            )
        })
        .collect())
}

/// Part 4: the repeated torques alone and beside each reader; the figures as JSON.
fn observers(say: &dyn Fn(&str), dir: &Path) -> Result<Value, Error> {
    let python = dyad_testkit::python(&root());
    let certs = dir.join("certs");
    dyad_certs::init(&certs, &dyad_certs::InitOptions::default())?;
    let port = dyad_bus::free_local_port()?;
    dyad_bus::write_role_configs(&certs, &dyad_bus::Deployment::mesh(port))?;
    say(
        "repeated torques: dyad demo in real time (secure), the reference scenario, beside a Python reader of dyad/** …",
    );
    let mut rows = Vec::new();
    for reader in [Reader::None, Reader::Stopped, Reader::Slow(0.005)] {
        let arms = observed_demo(&python, &certs, port, &reader)?;
        let text: Vec<String> = arms
            .iter()
            .map(|(a, total, longest)| format!("{a} {total} (longest run {longest})"))
            .collect();
        say(&format!("  {:<40} {}", reader.name(), text.join(", ")));
        rows.push(json!({
            "reader": reader.name(),
            "arms": arms.iter().map(|(a, t, l)| json!({"arm": a, "total": t, "longest_run": l})).collect::<Vec<_>>(),
        }));
    }
    Ok(Value::Array(rows))
}

fn us(d: Option<Duration>) -> f64 {
    d.map_or(f64::NAN, |d| d.as_secs_f64() * 1e6)
}

fn summary(name: &str, samples: &[Duration]) -> Value {
    json!({
        "name": name,
        "n": samples.len(),
        "p50_us": us(percentile(samples, 50.0)),
        "p90_us": us(percentile(samples, 90.0)),
        "p99_us": us(percentile(samples, 99.0)),
        "max_us": us(percentile(samples, 100.0)),
    })
}

fn line(v: &Value) -> String {
    format!(
        "{:<24} n={:<5} p50 {:>8.1} µs   p90 {:>8.1} µs   p99 {:>8.1} µs   max {:>8.1} µs",
        v["name"].as_str().unwrap_or("?"),
        v["n"],
        v["p50_us"].as_f64().unwrap_or(f64::NAN),
        v["p90_us"].as_f64().unwrap_or(f64::NAN),
        v["p99_us"].as_f64().unwrap_or(f64::NAN),
        v["max_us"].as_f64().unwrap_or(f64::NAN),
    )
}

#[tokio::main(flavor = "multi_thread")]
async fn main() {
    if let Err(e) = run().await {
        eprintln!("network bench failed: {e}");
        std::process::exit(1);
    }
}

async fn run() -> Result<(), Error> {
    let o = options()?;
    let say = |s: &str| {
        if !o.json {
            println!("{s}");
        }
    };
    // A partner state's size on the wire (~2.4 kB of JSON).
    let payload = vec![b'0'; 2400];
    say(&format!(
        "network bench: raw hop ({HOPS} × {} B, 1 kHz) and round trip on tcp/127.0.0.1 …",
        payload.len()
    ));
    let hops = probe::hop(HOPS, Duration::from_millis(1), &payload, Qos::State).await?;
    let trips = probe::round_trip(HOPS, &payload, Qos::Command).await?;
    let hop = summary("raw hop", &hops);
    let trip = summary("raw round trip", &trips);
    say(&line(&hop));
    say(&line(&trip));

    let dir = std::env::temp_dir().join(format!("dyad-bench-network-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let scenario = weakening_scenario(o.weakenings, &dir)?;
    say(&format!(
        "compensation latency: dyad demo in real time, {} unannounced weakenings …",
        o.weakenings
    ));
    say(match (o.insecure, o.router) {
        (true, false) => "  (--insecure: plain TCP, no access control, peers)",
        (false, false) => {
            "  (secure: mutual TLS over QUIC, access control on every session, peers)"
        }
        (true, true) => "  (--insecure --router: plain TCP, every service a client of a router)",
        (false, true) => {
            "  (secure --router: mutual TLS over QUIC, every service a client of a router that enforces access control)"
        }
    });
    if let Some(p) = o.realtime_priority {
        say(&format!(
            "  (team services under SCHED_FIFO at priority {p}: --realtime-priority)"
        ));
    }
    let report = demo(
        &o,
        &["--no-trace", "--scenario", &scenario.display().to_string()],
    )?;
    let latencies: Vec<Duration> = report["compensation_latency_s"]
        .as_array()
        .ok_or("the demo report has no compensation_latency_s")?
        .iter()
        .filter_map(Value::as_f64)
        .map(Duration::from_secs_f64)
        .collect();
    let latency = summary("compensation latency", &latencies);
    say(&line(&latency));
    // Where it went: the coordinator's and the agent's stages, timed in their processes
    // (data.stages_us of their events), and the rest, the two hops between them.
    let rows = report["compensation_stages_us"]
        .as_array()
        .ok_or("the demo report has no compensation_stages_us")?;
    say(&format!(
        "  stages of the {} compensations both processes reported:",
        rows.len()
    ));
    let mut stages = Vec::new();
    for stage in dyad_record::Stages::NAMES {
        let samples: Vec<Duration> = rows
            .iter()
            .filter_map(|r| r[stage].as_f64())
            .map(|us| Duration::from_secs_f64(us.max(0.0) * 1e-6))
            .collect();
        let s = summary(stage, &samples);
        say(&format!("  {}", line(&s)));
        stages.push(s);
    }
    if latencies.len() < o.weakenings {
        say(&format!(
            "  ({} of {} weakenings were answered)",
            latencies.len(),
            o.weakenings
        ));
    }

    say(&format!(
        "lock-step real-time factor: dyad demo --lockstep, reference scenario × {} …",
        o.lockstep_runs
    ));
    let mut rtf = Vec::new();
    for _ in 0..o.lockstep_runs {
        rtf.push(lockstep_run(&o, &say, &[], "warn")?);
    }
    rtf.sort_by(f64::total_cmp);
    let rtf_median = rtf[rtf.len() / 2];
    // The robot links' own capacity: a world that does not wait for its team, which then
    // falls behind (docs/decisions.md §Real-time priority; its services' warnings of
    // stale states and commands are left out).
    say(&format!(
        "  … and with --follow-team 0 (the robot links alone; the team falls behind) × {} …",
        o.lockstep_runs
    ));
    let mut rtf_free = Vec::new();
    for _ in 0..o.lockstep_runs {
        rtf_free.push(lockstep_run(&o, &say, &["--follow-team", "0"], "error")?);
    }
    rtf_free.sort_by(f64::total_cmp);
    let rtf_free_median = rtf_free[rtf_free.len() / 2];

    let observed = if o.no_observers {
        Value::Null
    } else {
        observers(&say, &dir)?
    };
    // Over the three runs: the longest run of repeats, and whether a reader added any.
    let runs = observed.as_array().cloned().unwrap_or_default();
    let totals: Vec<u64> = runs
        .iter()
        .map(|r| {
            r["arms"]
                .as_array()
                .map_or(0, |a| a.iter().filter_map(|x| x["total"].as_u64()).sum())
        })
        .collect();
    let longest = runs
        .iter()
        .flat_map(|r| r["arms"].as_array().cloned().unwrap_or_default())
        .filter_map(|x| x["longest_run"].as_u64())
        .max();

    let p99 = latency["p99_us"].as_f64().unwrap_or(f64::NAN);
    let p50 = latency["p50_us"].as_f64().unwrap_or(f64::NAN);
    let hop99 = hop["p99_us"].as_f64().unwrap_or(f64::NAN);
    let hop50 = hop["p50_us"].as_f64().unwrap_or(f64::NAN);
    let goals = json!({
        "latency_p99_le_1ms": p99 <= 1000.0,
        "latency_p99_le_3x_hop_p99": p99 <= 3.0 * hop99,
        "latency_p50_le_2x_hop_p50": p50 <= 2.0 * hop50,
        "real_time_factor_ge_10": rtf_median >= 10.0,
        "repeated_longest_run_le_5": longest.map(|l| l <= 5),
        "no_more_repeats_with_observers": totals.first().map(|alone| totals.iter().all(|t| t <= alone)),
    });
    if o.json {
        println!(
            "{}",
            json!({
                "raw_hop": hop, "raw_round_trip": trip, "compensation_latency": latency,
                "compensation_stages": stages,
                "lockstep_real_time_factor": rtf, "lockstep_real_time_factor_median": rtf_median,
                "lockstep_unfollowed_real_time_factor": rtf_free,
                "lockstep_unfollowed_real_time_factor_median": rtf_free_median,
                "realtime_priority": o.realtime_priority, "repeated_torques": observed, "goals": goals,
            })
        );
    } else {
        let mark = |b: bool| if b { "met" } else { "NOT met" };
        println!(
            "goals: latency p99 {:.0} µs ≤ 1000 µs: {}; ≤ 3× hop p99 ({:.0} µs): {}; p50 {:.0} µs ≤ 2× hop p50 ({:.0} µs): {}; real-time factor {rtf_median:.2} ≥ 10: {} ({rtf_free_median:.2} not waiting for the team)",
            p99,
            mark(goals["latency_p99_le_1ms"] == true),
            3.0 * hop99,
            mark(goals["latency_p99_le_3x_hop_p99"] == true),
            p50,
            2.0 * hop50,
            mark(goals["latency_p50_le_2x_hop_p50"] == true),
            mark(goals["real_time_factor_ge_10"] == true),
        );
        if let Some(l) = longest {
            println!(
                "goals: repeated torques' longest run {l} ≤ 5 ticks: {}; no more repeats with observers than without (totals {totals:?}): {}",
                mark(goals["repeated_longest_run_le_5"] == true),
                mark(goals["no_more_repeats_with_observers"] == true),
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
