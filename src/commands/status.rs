//! `dyad status`: a live look at a running team from the observer's credential (read-only:
//! the access control lets it subscribe, never publish). It listens to the coordinator's
//! team status, the partners' states, the team's events and the simulator's status, and
//! shows per partner whether it is alive, its own and applied gains, its stiffness and
//! tank; for the team the predicted and measured deviation of the reference point, the
//! last compensation and its latency, and the standing alarms — refreshed in place until Ctrl-C
//! or SIGTERM, or once as JSON (`--json`).

use std::collections::{BTreeMap, VecDeque};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dyad_proto::keys::{self, Id};
use dyad_proto::messages::{
    Alarm, CommandRef, CompensationStatus, Event, EventKind, Mat6, PartnerKind, PartnerState,
    SimStatus, TankLevel, TeamStatus,
};
use dyad_proto::validate::RejectCounters;
use serde::Serialize;

use super::latency::Latencies;
use crate::error::CliError;
use crate::format::{emit, emit_json};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The team to watch (the `<team>` of its keys: a scenario's name, e.g. two-pandas).
    /// Without it, the first team whose coordinator is heard.
    #[arg(long)]
    team: Option<String>,
    /// The simulator's world whose measured deviation of the reference point to show
    /// (simulated runs; real arms have none).
    #[arg(long, default_value = "dyad")]
    world: String,
    /// The team's credentials (`dyad certs init DIR`, or the directory `dyad demo`
    /// prints): connect with its observer certificate, over mutual TLS. Without it (and
    /// without --zenoh) plain TCP, as `dyad demo --insecure` runs.
    #[arg(long, value_name = "DIR", conflicts_with = "zenoh")]
    certs: Option<PathBuf>,
    /// A Zenoh config file for the session instead, e.g. the `observer.json5` that
    /// `dyad certs init` or `dyad demo` writes.
    #[arg(long, value_name = "FILE")]
    zenoh: Option<PathBuf>,
    /// The hub's port on loopback (dyad demo's --port), or the router's with --router.
    #[arg(long, default_value_t = dyad_bus::DEFAULT_PORT)]
    port: u16,
    /// Connect as a client of the Zenoh router at HOST (the deployment across machines)
    /// instead of as a peer of the hub on loopback.
    #[arg(long, value_name = "HOST")]
    router: Option<String>,
    /// Print one snapshot as JSON and exit: once the coordinator's status and a state of
    /// every partner it lists have arrived (or --timeout has passed since the status).
    #[arg(long)]
    json: bool,
    /// Refresh period of the live view (s).
    #[arg(long, default_value_t = 0.5, value_name = "S")]
    interval: f64,
    /// How long to wait for the coordinator's first status before giving up (s).
    #[arg(long, default_value_t = 10.0, value_name = "S")]
    timeout: f64,
}

/// Events kept for the view, newest last.
const RECENT_EVENTS: usize = 6;

/// Everything heard so far; a [`Snapshot`] is made from it on demand.
#[derive(Default)]
pub struct Observed {
    team: Option<String>,
    status: Option<(TeamStatus, Instant)>,
    states: BTreeMap<String, (PartnerState, Instant)>,
    sim: Option<SimStatus>,
    events: VecDeque<Event>,
    last_compensation: Option<Event>,
    latency: Latencies,
}

/// One look at the team (the `--json` output).
#[derive(Debug, Serialize)]
pub struct Snapshot {
    pub team: String,
    pub coordinator: Option<CoordinatorView>,
    pub partners: Vec<PartnerView>,
    /// δ_o = K_team⁻¹ W_o, the coordinator's prediction for its reference wrench
    /// (world, `[δp; δθ]`, m, rad).
    pub predicted_deviation: Option<[f64; 6]>,
    /// The simulator's measured displacement of the reference point from its start pose
    /// (world, `[δp; δθ]`, m, rad); absent without a simulator.
    pub measured_deviation: Option<[f64; 6]>,
    /// K_team's diagonal at the reference point (world; N/m, N/rad, N·m/m, N·m/rad).
    pub team_stiffness_diagonal: Option<[f64; 6]>,
    pub compensation: Option<CompensationStatus>,
    pub last_compensation: Option<LastCompensation>,
    pub alarms: Vec<Alarm>,
    pub events: Vec<EventLine>,
}

#[derive(Debug, Serialize)]
pub struct CoordinatorView {
    pub id: String,
    pub epoch: u64,
    /// Its last status's stamp (s, the team's clock).
    pub stamp: f64,
    /// Since its last status arrived here (s, wall clock).
    pub age: f64,
}

#[derive(Debug, Serialize)]
pub struct PartnerView {
    pub id: String,
    pub kind: Option<PartnerKind>,
    /// Its liveliness token is present (the coordinator's view).
    pub alive: bool,
    /// Its last state is older than the coordinator's max age.
    pub stale: bool,
    /// In its safe hold (missed control deadlines): applies no gain command.
    pub safe_hold: bool,
    pub controller: Option<String>,
    /// Since its last state arrived here (s, wall clock); absent if none heard.
    pub age: Option<f64>,
    /// The gains it chose itself and the ones it applies (K_Px, 1/s², base axes).
    pub own_kp: Option<Mat6>,
    pub kp: Option<Mat6>,
    /// K at the grasp point (world axes; N/m, N/rad, N·m/m, N·m/rad).
    pub stiffness: Option<Mat6>,
    pub tank: Option<TankLevel>,
    pub applied_command: Option<CommandRef>,
}

#[derive(Debug, Serialize)]
pub struct LastCompensation {
    /// The event's stamp (s, the team's clock).
    pub stamp: f64,
    pub message: String,
    /// From the arrival here of the state that caused it to the arrival of the first
    /// compensator state applying it (s); absent until both were heard.
    pub latency: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct EventLine {
    pub stamp: f64,
    pub kind: EventKind,
    pub partner: Option<String>,
    pub message: String,
}

impl Observed {
    /// Watching `team`, or the first team heard when `None`.
    pub fn new(team: Option<String>) -> Observed {
        Observed {
            team,
            ..Observed::default()
        }
    }

    /// A team status heard on `key`; another team's is ignored.
    pub fn on_status(&mut self, key: &str, status: TeamStatus, at: Instant) {
        let Ok(topic) = keys::Topic::parse(key) else {
            return;
        };
        let Some(team) = topic.team().map(|t| t.to_string()) else {
            return;
        };
        match &self.team {
            Some(t) if *t != team => return,
            Some(_) => {}
            None => self.team = Some(team),
        }
        self.status = Some((status, at));
    }

    pub fn on_state(&mut self, state: PartnerState, at: Instant) {
        let applied = state
            .applied_command
            .as_ref()
            .map(|c| (c.epoch, c.command_id));
        self.latency
            .on_state(&state.header.sender, state.header.seq, applied, at);
        self.states.insert(state.header.sender.clone(), (state, at));
    }

    pub fn on_sim(&mut self, status: SimStatus) {
        self.sim = Some(status);
    }

    pub fn on_event(&mut self, event: Event) {
        self.latency.on_event(&event);
        if event.kind == EventKind::Compensation {
            self.last_compensation = Some(event.clone());
        }
        self.events.push_back(event);
        while self.events.len() > RECENT_EVENTS {
            self.events.pop_front();
        }
    }

    /// The team heard, once known.
    pub fn team(&self) -> Option<&str> {
        self.team.as_deref()
    }

    /// A status arrived, and a state of every partner it lists.
    pub fn complete(&self) -> bool {
        self.status.as_ref().is_some_and(|(s, _)| {
            !s.partners.is_empty() && s.partners.iter().all(|p| self.states.contains_key(&p.id))
        })
    }

    /// The view at `now`: the coordinator's partners first (in its order), then any
    /// partner heard that it does not list.
    pub fn snapshot(&self, now: Instant) -> Snapshot {
        let age = |at: &Instant| now.saturating_duration_since(*at).as_secs_f64();
        let status = self.status.as_ref().map(|(s, _)| s);
        let mut partners: Vec<PartnerView> = status
            .map(|s| {
                s.partners
                    .iter()
                    .map(|p| self.partner(&p.id, p.alive, p.stale, now))
                    .collect()
            })
            .unwrap_or_default();
        for id in self.states.keys() {
            if !partners.iter().any(|p| p.id == *id) {
                partners.push(self.partner(id, false, false, now));
            }
        }
        let last_compensation = self.last_compensation.as_ref().map(|e| LastCompensation {
            stamp: e.header.stamp,
            message: e.message.clone(),
            latency: self.latency.latencies.last().copied(),
        });
        Snapshot {
            team: self.team.clone().unwrap_or_default(),
            coordinator: self.status.as_ref().map(|(s, at)| CoordinatorView {
                id: s.header.sender.clone(),
                epoch: s.epoch,
                stamp: s.header.stamp,
                age: age(at),
            }),
            partners,
            predicted_deviation: status.map(|s| s.predicted_deviation),
            measured_deviation: self.sim.as_ref().and_then(|s| s.reference_deviation),
            team_stiffness_diagonal: status
                .map(|s| std::array::from_fn(|i| s.team_stiffness[i][i])),
            compensation: status.map(|s| s.compensation.clone()),
            last_compensation,
            alarms: status.map(|s| s.alarms.clone()).unwrap_or_default(),
            events: self
                .events
                .iter()
                .map(|e| EventLine {
                    stamp: e.header.stamp,
                    kind: e.kind,
                    partner: e.partner.clone(),
                    message: e.message.clone(),
                })
                .collect(),
        }
    }

    fn partner(&self, id: &str, alive: bool, stale: bool, now: Instant) -> PartnerView {
        let heard = self.states.get(id);
        let s = heard.map(|(s, _)| s);
        PartnerView {
            id: id.to_string(),
            kind: s.map(|s| s.kind),
            alive,
            stale,
            safe_hold: s.is_some_and(|s| s.safe_hold),
            controller: s.map(|s| s.controller.clone()),
            age: heard.map(|(_, at)| now.saturating_duration_since(*at).as_secs_f64()),
            own_kp: s.and_then(|s| s.own_kp),
            kp: s.and_then(|s| s.kp),
            stiffness: s.map(|s| s.stiffness),
            tank: s.and_then(|s| s.tank),
            applied_command: s.and_then(|s| s.applied_command),
        }
    }
}

/// A 6×6 matrix's diagonal, translational and rotational halves apart, with a mark when
/// it has off-diagonal entries (compensated gains are full matrices).
fn diagonal(m: &Option<Mat6>) -> String {
    let Some(m) = m else {
        return "-".into();
    };
    let d: Vec<String> = (0..6).map(|i| format!("{:.0}", m[i][i])).collect();
    let off = (0..6).any(|i| (0..6).any(|j| i != j && m[i][j].abs() > 1e-9 * m[i][i].abs()));
    format!(
        "{} | {}{}",
        d[..3].join(" "),
        d[3..].join(" "),
        if off { " (full)" } else { "" }
    )
}

fn micrometres(v: &Option<[f64; 6]>) -> String {
    match v {
        Some(v) => format!("{:.3} {:.3} {:.3} µm", v[0] * 1e6, v[1] * 1e6, v[2] * 1e6),
        None => "-".into(),
    }
}

/// The terminal view of a snapshot.
pub fn render(s: &Snapshot) -> String {
    let mut out = String::new();
    match &s.coordinator {
        Some(c) => line(
            &mut out,
            format!(
                "team {}: coordinator {} (epoch {}), status at t = {:.3} s, {:.0} ms ago",
                s.team,
                c.id,
                c.epoch,
                c.stamp,
                c.age * 1e3
            ),
        ),
        None => line(&mut out, format!("team {}: no coordinator heard", s.team)),
    }
    let table = partner_table(s);
    line(&mut out, table.to_string());
    line(
        &mut out,
        format!(
            "reference point deviation: predicted {} (reference wrench), measured {}",
            micrometres(&s.predicted_deviation),
            micrometres(&s.measured_deviation)
        ),
    );
    compensation_lines(&mut out, s);
    alarm_and_event_lines(&mut out, s);
    out
}

/// One line of the view.
fn line(out: &mut String, text: String) {
    out.push_str(&text);
    out.push('\n');
}

/// The partners, a row each: link, gains, stiffness, tank and state age.
fn partner_table(s: &Snapshot) -> comfy_table::Table {
    let mut table = comfy_table::Table::new();
    table.load_preset(comfy_table::presets::UTF8_FULL_CONDENSED);
    table.set_header([
        "partner",
        "link",
        "K_Px own (1/s²)",
        "K_Px applied (1/s²)",
        "stiffness diag (N/m | N·m/rad)",
        "tank (J)",
        "state age",
    ]);
    for p in &s.partners {
        let link = match (p.alive, p.stale, p.safe_hold) {
            (_, _, true) => "SAFE HOLD",
            (true, false, _) => "alive",
            (true, true, _) => "stale",
            (false, _, _) => "lost",
        };
        let kind = match p.kind {
            Some(PartnerKind::Robot) => "robot",
            Some(PartnerKind::Human) => "human",
            None => "?",
        };
        table.add_row([
            format!("{} ({kind})", p.id),
            link.to_string(),
            diagonal(&p.own_kp),
            diagonal(&p.kp),
            diagonal(&p.stiffness),
            p.tank
                .map(|t| format!("{:.4} (min {:.4})", t.level, t.minimum))
                .unwrap_or_else(|| "-".into()),
            p.age
                .map(|a| format!("{:.0} ms", a * 1e3))
                .unwrap_or_else(|| "none heard".into()),
        ]);
    }
    table
}

/// The compensation in force and the last one made, with its latency.
fn compensation_lines(out: &mut String, s: &Snapshot) {
    if let Some(c) = &s.compensation {
        let mut text = if c.active {
            format!(
                "compensation: weakened {}; commanded {}; remaining deficit {:.3}",
                list(&c.weakened),
                list(&c.compensators),
                c.remaining_deficit_norm
            )
        } else {
            "compensation: none active".to_string()
        };
        if !c.binding_bounds.is_empty() {
            text.push_str(&format!(", bounded by {}", c.binding_bounds.join(", ")));
        }
        line(out, text);
    }
    if let Some(c) = &s.last_compensation {
        let latency = c
            .latency
            .map(|l| format!("{:.2} ms", l * 1e3))
            .unwrap_or_else(|| "not measured".into());
        line(
            out,
            format!(
                "last compensation at t = {:.3} s: {} (latency {latency})",
                c.stamp, c.message
            ),
        );
    }
}

/// The alarms raised, and the recent events.
fn alarm_and_event_lines(out: &mut String, s: &Snapshot) {
    if s.alarms.is_empty() {
        line(out, "alarms: none".into());
    } else {
        line(out, "alarms:".into());
        for a in &s.alarms {
            line(
                out,
                format!(
                    "  {:?}{} since t = {:.3} s: {}",
                    a.kind,
                    a.partner
                        .as_ref()
                        .map(|p| format!(" ({p})"))
                        .unwrap_or_default(),
                    a.since,
                    a.message
                ),
            );
        }
    }
    if !s.events.is_empty() {
        line(out, "recent events:".into());
        for e in &s.events {
            line(
                out,
                format!(
                    "  t = {:.3} s {:?}{}: {}",
                    e.stamp,
                    e.kind,
                    e.partner
                        .as_ref()
                        .map(|p| format!(" ({p})"))
                        .unwrap_or_default(),
                    e.message
                ),
            );
        }
    }
}

fn list(ids: &[String]) -> String {
    if ids.is_empty() {
        "none".into()
    } else {
        ids.join(", ")
    }
}

pub fn run(args: Args) -> Result<(), CliError> {
    super::services::init_logs_at("warn");
    if !(args.interval > 0.0 && args.interval.is_finite()) {
        return Err(CliError::input(
            "--interval must be a positive number of seconds",
        ));
    }
    if !(args.timeout > 0.0 && args.timeout.is_finite()) {
        return Err(CliError::input(
            "--timeout must be a positive number of seconds",
        ));
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| CliError::input(format!("cannot start the runtime: {e}")))?;
    rt.block_on(watch(args))
}

fn settings(args: &Args) -> dyad_bus::ZenohSettings {
    if let Some(file) = &args.zenoh {
        return dyad_bus::ZenohSettings {
            config_file: Some(file.clone()),
            ..dyad_bus::ZenohSettings::default()
        };
    }
    let settings = match &args.router {
        Some(host) => dyad_bus::ZenohSettings::client_of(host, args.port),
        None => dyad_bus::ZenohSettings::connect_to(args.port),
    };
    match &args.certs {
        Some(dir) => settings.with_tls(dir, Some(dyad_certs::OBSERVER.to_string())),
        None => settings,
    }
}

/// The subscriptions a watch reads.
struct Ears {
    _session: dyad_bus::Session,
    statuses: dyad_bus::TypedSubscriber<TeamStatus>,
    states: dyad_bus::TypedSubscriber<PartnerState>,
    events: dyad_bus::TypedSubscriber<Event>,
    sim: dyad_bus::TypedSubscriber<SimStatus>,
}

async fn listen(args: &Args) -> Result<Ears, CliError> {
    let bus = |e: dyad_bus::BusError| CliError::input(e.to_string());
    let session = dyad_bus::open(&settings(args)).await.map_err(bus)?;
    let as_id = |s: &str, what: &str| {
        Id::new(s.to_string()).map_err(|e| CliError::input(format!("--{what} {s:?}: {e}")))
    };
    let world = as_id(&args.world, "world")?;
    // Every team's status (`dyad/*/team`) when none is named; the partners' states and the
    // events of every team too, filtered by the team heard.
    let (status_key, states_key, events_key) = match &args.team {
        Some(t) => {
            let team =
                Id::team(t.clone()).map_err(|e| CliError::input(format!("--team {t:?}: {e}")))?;
            (
                keys::team_status(&team),
                keys::all_partner_states(&team),
                keys::events(&team),
            )
        }
        None => (
            "dyad/*/team".to_string(),
            "dyad/*/partner/*/state".to_string(),
            "dyad/*/events".to_string(),
        ),
    };
    let counters = Arc::new(RejectCounters::new());
    Ok(Ears {
        statuses: dyad_bus::subscribe(&session, &status_key, counters.clone())
            .await
            .map_err(bus)?,
        states: dyad_bus::subscribe(&session, &states_key, counters.clone())
            .await
            .map_err(bus)?,
        events: dyad_bus::subscribe(&session, &events_key, counters.clone())
            .await
            .map_err(bus)?,
        sim: dyad_bus::subscribe(&session, &keys::sim_status(&world), counters)
            .await
            .map_err(bus)?,
        _session: session,
    })
}

/// Whether a key belongs to the team watched (every key before one is known).
fn ours(observed: &Observed, key: &str) -> bool {
    match (observed.team(), keys::Topic::parse(key)) {
        (Some(team), Ok(topic)) => topic.team().is_some_and(|t| t.as_str() == team),
        (None, _) => true,
        (_, Err(_)) => false,
    }
}

async fn watch(args: Args) -> Result<(), CliError> {
    let mut ears = listen(&args).await?;
    let mut observed = Observed::new(args.team.clone());
    let started = Instant::now();
    let wait = Duration::from_secs_f64(args.timeout);
    let live = !args.json;
    let terminal = std::io::stdout().is_terminal();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(args.interval));
    let stop = super::services::stop_requested();
    tokio::pin!(stop);
    loop {
        tokio::select! {
            Some(r) = ears.statuses.recv() => observed.on_status(&r.key, r.msg, r.arrived),
            Some(r) = ears.states.recv() => {
                if ours(&observed, &r.key) {
                    observed.on_state(r.msg, r.arrived);
                }
            }
            Some(r) = ears.events.recv() => {
                if ours(&observed, &r.key) {
                    observed.on_event(r.msg);
                }
            }
            Some(r) = ears.sim.recv() => observed.on_sim(r.msg),
            _ = tick.tick() => {
                let heard = observed.status.as_ref().map(|(_, at)| *at);
                if heard.is_none() && started.elapsed() > wait {
                    return Err(CliError::input(no_status(&args)));
                }
                if live && heard.is_some() {
                    let view = render(&observed.snapshot(Instant::now()));
                    // In place on a terminal; one view after another into a file or pipe.
                    emit(&if terminal { format!("\x1b[H\x1b[2J{view}") } else { view });
                }
                if !live && heard.is_some_and(|at| observed.complete() || at.elapsed() > wait) {
                    return emit_json(&observed.snapshot(Instant::now()));
                }
            }
            _ = &mut stop => return Ok(()),
        }
    }
}

fn no_status(args: &Args) -> String {
    let whose = match &args.team {
        Some(t) => format!("team {t:?}'s coordinator (dyad/{t}/team)"),
        None => "any coordinator (dyad/*/team)".to_string(),
    };
    let how = match (&args.zenoh, &args.certs) {
        (Some(f), _) => format!("with the Zenoh config {}", f.display()),
        (None, Some(d)) => format!("as the observer of {} on port {}", d.display(), args.port),
        (None, None) => format!(
            "over plain TCP on port {} (a secure team needs --certs DIR, the directory \
             `dyad demo` prints)",
            args.port
        ),
    };
    format!(
        "no status from {whose} within {} s, connected {how}",
        args.timeout
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyad_proto::Header;
    use dyad_proto::messages::{PartnerSummary, PredictionModel};

    fn state(sender: &str, seq: u64, kp: f64, applied: Option<(u64, u64)>) -> PartnerState {
        let zero = [[0.0_f64; 6]; 6];
        let mut s: PartnerState = serde_json::from_value(serde_json::json!({
            "header": {"schema": dyad_proto::SCHEMA_VERSION, "sender": sender, "stamp": 1.0, "seq": seq},
            "kind": "robot",
            "controller": "cartesian_computed_torque",
            "base_rotation": [[1.0,0.0,0.0],[0.0,1.0,0.0],[0.0,0.0,1.0]],
            "grasp_point": [0.0, 0.0, 0.0],
            "grasp_rotation": [[1.0,0.0,0.0],[0.0,1.0,0.0],[0.0,0.0,1.0]],
            "stiffness": zero,
        }))
        .expect("a minimal state");
        let mut k = [[0.0; 6]; 6];
        for (i, row) in k.iter_mut().enumerate() {
            row[i] = kp;
        }
        s.kp = Some(k);
        s.own_kp = Some(k);
        s.applied_command = applied.map(|(epoch, command_id)| CommandRef { epoch, command_id });
        s
    }

    fn status(team_partners: &[&str], alive: bool) -> TeamStatus {
        let mut s = TeamStatus::without_partners(
            Header::new(&Id::new("coordinator").expect("id"), 2.0, 0),
            7,
            PredictionModel::Full,
        );
        s.partners = team_partners
            .iter()
            .map(|p| PartnerSummary {
                id: p.to_string(),
                kind: PartnerKind::Robot,
                alive,
                stale: false,
                last_stamp: Some(1.0),
            })
            .collect();
        s.predicted_deviation = [1e-6, -2e-6, 3e-6, 0.0, 0.0, 0.0];
        s
    }

    fn compensation(cause: (&str, u64), ids: &[u64]) -> Event {
        Event {
            header: Header::new(&Id::new("coordinator").expect("id"), 2.5, 3),
            kind: EventKind::Compensation,
            partner: None,
            message: "announced ramp: commanded right".into(),
            data: Some(serde_json::json!({
                "cause": {"partner": cause.0, "seq": cause.1}, "epoch": 7, "command_ids": ids,
            })),
        }
    }

    #[test]
    fn the_first_team_heard_is_watched_and_others_ignored() {
        let t = Instant::now();
        let mut o = Observed::new(None);
        o.on_status("dyad/two-pandas/team", status(&["left", "right"], true), t);
        assert_eq!(o.team(), Some("two-pandas"));
        o.on_status("dyad/other/team", status(&["a"], true), t);
        let s = o.snapshot(t);
        let ids: Vec<&str> = s.partners.iter().map(|p| p.id.as_str()).collect();
        assert_eq!(ids, ["left", "right"]);
        assert!(ours(&o, "dyad/two-pandas/partner/left/state"));
        assert!(!ours(&o, "dyad/other/partner/left/state"));
    }

    #[test]
    fn a_snapshot_shows_gains_and_the_compensation_with_its_latency() {
        let t = Instant::now();
        let ms = |k: u64| t + Duration::from_millis(k);
        let mut o = Observed::new(Some("two-pandas".into()));
        o.on_status(
            "dyad/two-pandas/team",
            status(&["left", "right"], true),
            ms(0),
        );
        assert!(!o.complete(), "no partner state yet");
        o.on_state(state("left", 41, 250.0, None), ms(10));
        o.on_event(compensation(("left", 41), &[5]));
        o.on_state(state("right", 40, 500.0, None), ms(11));
        assert!(o.complete());
        o.on_state(state("right", 41, 900.0, Some((7, 5))), ms(13));
        let s = o.snapshot(ms(20));
        let right = &s.partners[1];
        assert_eq!(right.kp.map(|k| k[0][0]), Some(900.0));
        assert!((right.age.expect("heard") - 0.007).abs() < 1e-9);
        let c = s.last_compensation.as_ref().expect("a compensation");
        assert!((c.latency.expect("matched") - 0.003).abs() < 1e-9);
        let text = render(&s);
        assert!(text.contains("900 900 900 | 900 900 900"), "{text}");
        assert!(text.contains("250 250 250"), "{text}");
        assert!(text.contains("latency 3.00 ms"), "{text}");
        assert!(text.contains("predicted 1.000 -2.000 3.000 µm"), "{text}");
        assert!(text.contains("measured -"), "no simulator heard: {text}");
    }

    #[test]
    fn a_lost_partner_and_one_the_coordinator_does_not_list_are_shown() {
        let t = Instant::now();
        let mut o = Observed::new(Some("two-pandas".into()));
        o.on_status("dyad/two-pandas/team", status(&["left"], false), t);
        let mut held = state("stranger", 0, 500.0, None);
        held.safe_hold = true;
        o.on_state(held, t);
        let s = o.snapshot(t);
        assert_eq!(s.partners.len(), 2);
        assert!(!s.partners[0].alive && s.partners[0].age.is_none());
        assert!(s.partners[1].safe_hold);
        let text = render(&s);
        assert!(
            text.contains("lost") && text.contains("SAFE HOLD"),
            "{text}"
        );
        assert!(text.contains("none heard"), "{text}");
    }
}
