//! `dyad demo`: the whole system on loopback — the simulator, the coordinator, a human
//! partner if the scenario has one and an agent per arm, each a child process of this
//! executable — run to the scenario's end, then a report of what the load did.
//!
//! The phases' mean deviations come from the simulator's `SimStatus` messages, which
//! arrive at a wall-clock rate; the excursions (per gain event and per phase) and the
//! per-sample trace come from the simulator's trace, written every
//! `dyad_scenario::measure::TRACE_PERIOD` of sim time, so a fast lockstep run is measured
//! as finely as `dyad scenario run`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dyad_decide::PartnerView;
use dyad_proto::FromWire;
use dyad_proto::keys::{self, Id};
use dyad_proto::messages::{Event, PartnerState, SimRunState, SimStatus};
use dyad_proto::validate::RejectCounters;
use dyad_scenario::Scenario;
use dyad_scenario::measure::{
    EventRecord, event_excursions, phase_boundaries, phase_excursions, phase_means,
};
use dyad_sim::trace::{TracePoint, read_trace};
use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3};
use serde::Serialize;
use tokio::process::{Child, Command};

use super::latency::Latencies;
use super::services::Realtime;
use crate::error::CliError;
use crate::format::{emit, emit_json, millimetres};

mod children;
mod report;

use children::*;
use report::*;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Scenario to play.
    #[arg(long, default_value = "config/scenarios/two-pandas.toml")]
    scenario: PathBuf,
    /// Step the simulator as fast as the processes allow (each tick waits for every
    /// arm's torque) instead of in real time.
    #[arg(long)]
    lockstep: bool,
    /// With `--lockstep`: step at most this many times faster than real time (the team's
    /// services answer in wall time; a faster world gives them more sim time to answer).
    #[arg(long, value_name = "FACTOR")]
    max_real_time_factor: Option<f64>,
    /// The simulator's stepping thread under SCHED_FIFO at PRIORITY (1–99; 0: ordinary;
    /// default 80), as an arm's controller runs (docs/decisions.md §Real-time priority).
    #[arg(long, value_name = "PRIORITY", value_parser = clap::value_parser!(u8).range(0..=99))]
    stepping_priority: Option<u8>,
    /// With `--lockstep`: step no further than S seconds of sim time past how far the
    /// coordinator has decided (its `dyad/<team>/clock`), so that the world waits for the
    /// team's answers; 0: it does not wait (default 0.03, at least 0.02).
    #[arg(long, value_name = "S", value_parser = follow_team)]
    follow_team: Option<f64>,
    /// Arm each agent's safe hold and the simulator's FCI rules (20 control ticks missed in
    /// a row, or a torque step over 1000 N·m/s between two commands it received, stop the
    /// arm's motion, as a Franka's FCI does). Off by default here: the
    /// simulator and the agents share one host without a real-time kernel, where a 20 ms
    /// scheduling gap happens that an arm's real-time control PC would not have (a
    /// lock-step run misses no tick).
    #[arg(long)]
    safe_hold: bool,
    /// Loopback port the coordinator listens on (the hub every process connects to).
    #[arg(long, default_value_t = dyad_bus::DEFAULT_PORT)]
    port: u16,
    /// Print the report as JSON: the phases of `dyad scenario run` (each with its
    /// max_excursion), events (per gain event, max_excursion), the trace (t, deviation,
    /// rotation every 5 ms of sim time) plus compensation_latency_s.
    #[arg(long)]
    json: bool,
    /// Run the coordinator monitor-only (compensate = false): it tracks the team and
    /// raises alarms but sends no gain commands, to see what the load does without
    /// compensation. A scenario with `[compensation] compensate = false` runs so anyway.
    #[arg(long)]
    no_compensation: bool,
    /// Leave the per-sample trace out of the JSON.
    #[arg(long)]
    no_trace: bool,
    /// Use the credentials in DIR (`dyad certs init DIR --team <the scenario's team>
    /// --partner …`) instead of a fresh set made for this run in a temporary directory.
    #[arg(long, value_name = "DIR", conflicts_with = "insecure")]
    certs: Option<PathBuf>,
    /// Plain TCP without certificates or access control, for debugging: anyone who
    /// reaches the port can command the arms' gains.
    #[arg(long)]
    insecure: bool,
    /// Every service a client of a Zenoh router (a `dyad router` child listening on
    /// --port) instead of a peer of the coordinator: the deployment across machines, on
    /// loopback. In the secure mode the router enforces the access control.
    #[arg(long)]
    router: bool,
    /// The coordinator's command lead (s; overrides the scenario's `[compensation]
    /// command_lead`): a compensation of an unannounced change takes effect this long
    /// after the state that caused it, so a command that arrives within it gives the same
    /// result however long the network took. `dyad scenario run --command-lead` models it
    /// offline.
    #[arg(long, value_name = "S")]
    command_lead: Option<f64>,
    /// Record the run to FILE.mcap for Foxglove (docs/usage.md §Recording a run): every message
    /// on the team's keys (`dyad/<team>/**`: both arms' partner states, gain commands,
    /// team status, events) and the simulator's status (the reference point's deviation),
    /// as JSON with JSON Schemas from the wire types, log time = receive time, publish
    /// time = `header.stamp` (sim time), plus the compensation latencies on
    /// `dyad-record/<team>/compensation_latency`. The demo records with the observer's
    /// credential (read-only, every team key) or, with --insecure, a plain session.
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
    /// Run every team service (router, coordinator, simulator, agents, person) with
    /// `--realtime-priority PRIORITY`: its threads under SCHED_FIFO at PRIORITY (1–99;
    /// needs CAP_SYS_NICE, see `dyad sim --help`); the demo too, whose window times the
    /// compensations by when their messages arrive (an ordinary process among real-time
    /// ones hears a weakened state late, and its latencies come out short).
    #[arg(long, value_name = "PRIORITY", value_parser = clap::value_parser!(u8).range(1..=99))]
    realtime_priority: Option<u8>,
}

/// `--follow-team`: [`dyad_sim::check_follow_team`].
fn follow_team(s: &str) -> Result<f64, String> {
    dyad_sim::check_follow_team(s.parse().map_err(|e| format!("{s:?}: {e}"))?)
}

impl Args {
    fn realtime(&self) -> Realtime {
        Realtime {
            realtime_priority: self.realtime_priority,
        }
    }

    /// How the demo's services reach each other: peers of the coordinator, or clients of
    /// a router (`--router`), on loopback at `--port`.
    fn deployment(&self) -> dyad_bus::Deployment {
        if self.router {
            dyad_bus::Deployment::loopback_router(self.port)
        } else {
            dyad_bus::Deployment::mesh(self.port)
        }
    }
}

/// One phase, as `dyad scenario run` reports it.
#[derive(Clone, Debug, Serialize)]
struct Phase {
    from: f64,
    to: f64,
    deviation: [f64; 3],
    predicted: [f64; 3],
    predicted_paper: [f64; 3],
    gains: BTreeMap<String, Vec<Vec<f64>>>,
    /// Largest ‖δ(t) − δ(from)‖ over the phase, from the simulator's trace (m): how far
    /// the load moved within it, also when no event happened (a human tiring).
    max_excursion: f64,
}

#[derive(Clone, Debug, Serialize)]
struct DemoReport {
    scenario: String,
    /// Whether the coordinator sent compensating gains (false: monitor-only, from
    /// `--no-compensation` or the scenario's `[compensation] compensate = false`).
    compensated: bool,
    phases: Vec<Phase>,
    /// Per gain event of the scenario: the largest ‖δ(t) − δ(before)‖ from the event to
    /// the end of its phase (m), as `dyad scenario run` reports it, from the trace.
    events: Vec<EventRecord>,
    /// Per compensation of a weakening: wall time from the arrival of the partner state
    /// that caused it to the arrival of a compensator's state reporting the command
    /// applied (s), both as the demo hears them ([`Latencies`](super::latency::Latencies)).
    compensation_latency_s: Vec<f64>,
    /// Where each timed compensation's latency went, when its coordinator and agent
    /// reported their stages (µs; [`dyad_record::Stages`]).
    compensation_stages_us: Vec<dyad_record::Stages>,
    /// Every plan the coordinator commanded, from its `compensation` and `relaxation`
    /// events: what `dyad scenario run` lists as its `compensations`.
    compensations: Vec<CompensationSeen>,
    sim_time: f64,
    /// From starting the first process to the simulator's end (s).
    wall_time: f64,
    /// Simulated time over wall time while the simulator stepped, start-up excluded: the
    /// simulator's summary's, else from its first running status to its last.
    real_time_factor: f64,
    /// The reference point's deviation every `TRACE_PERIOD` of sim time (s; m and rad,
    /// world axes), from the simulator; empty with `--no-trace`.
    trace: Vec<TracePoint>,
    /// Per arm, the torques the simulator stepped it with (τ − g over every tick: the
    /// largest torque and torque rate per joint against the robot file's limits, ticks
    /// over the rate limit), as `dyad scenario run` reports them: what a real arm would
    /// have received. Empty if the simulator wrote no summary.
    arms: Vec<serde_json::Value>,
    /// Per arm, ticks stepped with a repeated torque (none answered in time).
    repeated_torques: serde_json::Value,
    /// Lock-step: the ticks the world held back for the coordinator (`--follow-team`),
    /// the wall time that took (s), and how often it gave a stopped clock up.
    waited_for_team: serde_json::Value,
    /// Stopped by Ctrl-C or SIGTERM before its end: what was measured until then (the
    /// demo exits with status 130).
    interrupted: bool,
}

/// A child process with its role name.
struct Role {
    name: String,
    child: Child,
}

pub fn run(args: Args) -> Result<(), CliError> {
    args.realtime().enter()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| CliError::input(format!("cannot start the runtime: {e}")))?;
    let mut report = rt.block_on(demo(&args))?;
    if args.json {
        if args.no_trace {
            report.trace.clear();
        }
        emit_json(&report)?;
    } else {
        emit(&text_report(&report));
    }
    if report.interrupted {
        // 128 + SIGINT: the shell's status of a command stopped by Ctrl-C.
        std::process::exit(130);
    }
    Ok(())
}

/// Where and as whom the demo's children run.
struct Setup<'a> {
    args: &'a Args,
    scenario: &'a Scenario,
    /// The scenario file, absolute.
    path: PathBuf,
    name: String,
    team: String,
    world: &'static str,
    /// The run's files (configs, trace, fresh credentials).
    dir: PathBuf,
    deployment: dyad_bus::Deployment,
    certs: Option<PathBuf>,
    compensate: bool,
    /// Where the simulator serves each robot (FCI, `host:port`): robots[i] on 127.0.0.(2
    /// + i), each its own address as each real arm has its own IP, at a port free now.
    arms: BTreeMap<String, String>,
}

/// The files the demo's children run from.
struct Configs {
    router: Option<PathBuf>,
    coordinator: PathBuf,
    sim: PathBuf,
    /// The simulator's trace in sim time: the phases and excursions are measured from it.
    trace: PathBuf,
    /// The simulator's summary at its end: the torques the arms were stepped with.
    summary: PathBuf,
    agents: Vec<(String, PathBuf)>,
    human: Option<PathBuf>,
}

/// What the demo listens to: its own window on the system.
struct Window {
    /// `--record`: on the window's session, started before the simulator.
    recording: Option<dyad_record::Recording>,
    session: dyad_bus::Session,
    states: dyad_bus::TypedSubscriber<PartnerState>,
    statuses: dyad_bus::TypedSubscriber<SimStatus>,
    events: dyad_bus::TypedSubscriber<Event>,
}

/// What the demo saw while the run lasted.
struct Watched {
    phases: Vec<Phase>,
    last_status: Option<SimStatus>,
    latency: Latencies,
    compensations: Vec<CompensationSeen>,
    /// The stepping's own pace: (wall, sim time) of the first and last running status.
    stepping: Option<(Instant, f64)>,
    stepped: Option<(Instant, f64)>,
    failure: Option<String>,
    /// Ctrl-C or SIGTERM ended the watch.
    interrupted: bool,
}

/// Listens until the simulator finished, a child exited early, or Ctrl-C: the partners'
/// states (for the predictions and the compensation latency), the events, and the
/// simulator's statuses, which close the phases.
async fn watch(
    window: &mut Window,
    roles: &mut [Role],
    scenario: &Scenario,
    boundaries: &[f64],
) -> Watched {
    let mut latest: BTreeMap<String, PartnerView> = BTreeMap::new();
    let mut before_boundary: BTreeMap<String, PartnerView> = BTreeMap::new();
    let mut w = Watched {
        phases: Vec::new(),
        last_status: None,
        latency: Latencies::default(),
        compensations: Vec::new(),
        stepping: None,
        stepped: None,
        failure: None,
        interrupted: false,
    };
    let mut phase_start = 0.0;
    // SIGTERM ends the demo like Ctrl-C: the children stopped, a recording finished.
    let stop = super::services::stop_requested();
    tokio::pin!(stop);
    loop {
        tokio::select! {
            _ = &mut stop => {
                w.interrupted = true;
                break;
            }
            Some(s) = window.states.recv() => {
                let msg = s.msg;
                let id = msg.header.sender.clone();
                let applied = msg.applied_command.as_ref().map(|c| (c.epoch, c.command_id));
                w.latency.on_state(&id, msg.header.seq, applied, s.arrived);
                latest.insert(id, dyad_decide::wire::from_state(&msg));
            }
            Some(e) = window.events.recv() => {
                w.compensations.extend(CompensationSeen::of(&e.msg));
                w.latency.on_event(&e.msg);
            }
            Some(s) = window.statuses.recv() => {
                let st = s.msg;
                let t = st.sim_time;
                if matches!(st.state, SimRunState::Running | SimRunState::Finished) {
                    let mark = (Instant::now(), t);
                    w.stepping.get_or_insert(mark);
                    w.stepped = Some(mark);
                }
                while let Some(&end) = boundaries.get(w.phases.len()).filter(|&&e| t + 1e-9 >= e) {
                    let p = phase_at(phase_start, end, &before_boundary, w.last_status.as_ref(), scenario);
                    w.phases.push(p);
                    phase_start = end;
                }
                let finished = st.state == SimRunState::Finished;
                if boundaries.get(w.phases.len()).is_some_and(|&e| t + 1e-9 < e) {
                    before_boundary = latest.clone();
                    w.last_status = Some(st);
                }
                if finished {
                    break;
                }
            }
            _ = tokio::time::sleep(Duration::from_millis(200)) => {
                for r in roles.iter_mut() {
                    if let Ok(Some(status)) = r.child.try_wait() {
                        w.failure = Some(format!("the {} exited early ({status})", r.name));
                    }
                }
                if w.failure.is_some() {
                    break;
                }
            }
        }
    }
    w
}

async fn demo(args: &Args) -> Result<DemoReport, CliError> {
    let mut scenario = Scenario::load(&args.scenario)?;
    super::scenario::override_lead(&mut scenario, args.command_lead)?;
    let path = std::fs::canonicalize(&args.scenario)
        .map_err(|e| CliError::input(format!("{}: {e}", args.scenario.display())))?;
    let name = scenario.file.name.clone().unwrap_or_else(|| "dyad".into());
    let team = keys::sanitize_id(&name);
    let world = "dyad";
    let dir = std::env::temp_dir().join(format!("dyad-demo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| CliError::Write {
        path: dir.display().to_string(),
        message: e.to_string(),
    })?;
    let certs = credentials(args, &scenario, &team, world, &dir)?;
    if let Some(c) = &certs {
        announce_certs(args, c);
    }
    let setup = Setup {
        args,
        scenario: &scenario,
        path,
        compensate: !args.no_compensation && scenario.file.compensation.compensate,
        name,
        team,
        world,
        dir,
        deployment: args.deployment(),
        certs,
        arms: arm_addresses(&scenario.file.robots)?,
    };
    let configs = setup.write_configs()?;
    let started = Instant::now();
    let (mut roles, mut window) = start(&setup, &configs).await?;
    let boundaries = phase_boundaries(&scenario.file);
    let watched = watch(&mut window, &mut roles, &scenario, &boundaries).await;
    let wall_time = started.elapsed().as_secs_f64();
    let interrupted = watched.interrupted;
    // Interrupted, every child got the signal too: within a second, or killed.
    let grace = if interrupted {
        Duration::from_millis(700)
    } else {
        Duration::from_secs(5)
    };
    let codes = stop_all(&mut roles, grace).await;
    // Every child has stopped: nothing more to record.
    let recorded = finish_recording(&mut window).await;
    dyad_bus::close(&window.session).await;
    // The simulator flushed its trace before announcing `finished` (or, stopped, before
    // it exited), and has exited.
    let trace = match (&watched.failure, interrupted) {
        (None, false) => Some(read_trace(&configs.trace)),
        (None, true) => read_trace(&configs.trace).ok().map(Ok),
        (Some(_), _) => None,
    };
    let summary = sim_summary(&configs.summary);
    let _ = std::fs::remove_dir_all(&setup.dir);
    check_ended(&watched.failure, &codes, interrupted, recorded)?;
    let trace = trace
        .transpose()
        .map_err(|e| CliError::input(format!("demo failed: {e}")))?
        .unwrap_or_default();
    let mut r = report(&setup, watched, trace, &boundaries, wall_time);
    r.interrupted = interrupted;
    if let Some(s) = summary {
        merge_summary(&mut r, &s);
    }
    Ok(r)
}

/// Where the observer's config is, and how to watch the secured team.
fn announce_certs(args: &Args, c: &Path) {
    eprintln!(
        "dyad: every role on mutual TLS with access control; the observer's zenoh config is {} (watch the team: dyad status --certs {}{} --port {})",
        c.join("observer.json5").display(),
        c.display(),
        if args.router {
            " --router 127.0.0.1"
        } else {
            ""
        },
        args.port
    );
}

/// Stops the recording, if any (every child has stopped: nothing more to record), and
/// says what it wrote.
async fn finish_recording(
    window: &mut Window,
) -> Option<Result<dyad_record::RecordSummary, dyad_record::RecordError>> {
    let recorded = match window.recording.take() {
        Some(r) => Some(r.finish().await),
        None => None,
    };
    match &recorded {
        Some(Ok(s)) => eprintln!(
            "dyad: recorded {} messages on {} topics over {:.1} s ({} bytes) to {}",
            s.messages,
            s.topics.len(),
            s.duration_s,
            s.bytes,
            s.path.display()
        ),
        Some(Err(e)) => eprintln!("dyad: error: {e}"),
        None => {}
    }
    recorded
}

/// Whether the run ended well: no failure seen, every child exited cleanly (unless
/// interrupted), the recording written.
fn check_ended(
    failure: &Option<String>,
    codes: &[(String, Option<i32>)],
    interrupted: bool,
    recorded: Option<Result<dyad_record::RecordSummary, dyad_record::RecordError>>,
) -> Result<(), CliError> {
    if let Some(why) = failure {
        return Err(CliError::input(format!("demo failed: {why}")));
    }
    let bad: Vec<String> = codes
        .iter()
        .filter(|_| !interrupted)
        .filter(|(_, c)| !matches!(c, Some(0) | Some(143) | None))
        .map(|(n, c)| format!("{n} exited with {c:?}"))
        .collect();
    if !bad.is_empty() {
        return Err(CliError::input(format!("demo failed: {}", bad.join(", "))));
    }
    if let Some(Err(e)) = recorded {
        return Err(CliError::input(e.to_string()));
    }
    Ok(())
}
