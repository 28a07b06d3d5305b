//! What the demo reports: the predictions from the partners' states, the phases and
//! their excursions from the simulator's trace, and the text form.

use super::*;

/// δ_o predicted from what the partners publish, full form and the paper's (eq. (21)),
/// under the loads `dyad scenario run` predicts with (the object's weight, the loads, the
/// wrench steps: [`dyad_plant::Plant::load_wrench`]).
fn predict(
    states: &BTreeMap<String, PartnerView>,
    status: &SimStatus,
    scenario: &Scenario,
    t: f64,
) -> Option<([f64; 3], [f64; 3])> {
    // The team model at the current configuration (as `dyad scenario run`): o where it
    // is now, its start plus the measured displacement.
    let dev = status.reference_deviation?;
    let o = Vector3::from(status.reference_point?) + Vector3::new(dev[0], dev[1], dev[2]);
    // The frame now: the measured rotation after the start orientation (identity when an
    // older simulator does not send it).
    let r_start = status
        .reference_rotation
        .as_ref()
        .map_or_else(Matrix3::identity, Matrix3::from_wire);
    let r_o = Rotation3::new(Vector3::new(dev[3], dev[4], dev[5])).into_inner() * r_start;
    let team = dyad_decide::prediction::team(states.iter().map(|(n, s)| (n.as_str(), s)), o)
        .map_err(|e| tracing::warn!(error = %e, "no team prediction"))
        .ok()?;
    let plant = dyad_scenario::world::World::build(scenario)
        .map_err(|e| tracing::warn!(error = %e, "no plant for the loads"))
        .ok()?
        .plant;
    let w = plant.load_wrench(&r_o, &o, t);
    let full = team.deviation(&w).ok()?;
    let paper = team
        .deviation_paper(&w.fixed_rows::<3>(0).into_owned())
        .ok()?;
    Some(([full[0], full[1], full[2]], [paper.x, paper.y, paper.z]))
}

fn rows6(m: &Matrix6<f64>) -> Vec<Vec<f64>> {
    m.row_iter().map(|r| r.iter().copied().collect()).collect()
}

pub(super) fn text_report(r: &DemoReport) -> String {
    let dist = |a: &[f64; 3], b: &[f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let mut out = vec![format!(
        "demo {}: {:.1} s simulated in {:.1} s (real-time factor {:.1}), every role a process on loopback, {}",
        r.scenario,
        r.sim_time,
        r.wall_time,
        r.real_time_factor,
        if r.compensated {
            "compensated"
        } else {
            "without compensation (monitor-only coordinator)"
        }
    )];
    if r.interrupted {
        out.push(format!(
            "interrupted (Ctrl-C or SIGTERM) at sim time {:.2} s: what was measured until then",
            r.sim_time
        ));
    }
    out.push(format!(
        "{:>13}  {:^29}  {:^29}  {:>9} {:>10} {:>13}",
        "phase (s)",
        "measured δ_o (mm)",
        "predicted, full 6D (mm)",
        "err (µm)",
        "paper (µm)",
        "max exc. (µm)"
    ));
    for p in &r.phases {
        out.push(format!(
            "{:>5.2} – {:>5.2}  {}  {}  {:>9.3} {:>10.2} {:>13.3}",
            p.from,
            p.to,
            millimetres(&p.deviation),
            millimetres(&p.predicted),
            dist(&p.predicted, &p.deviation) * 1e6,
            dist(&p.predicted_paper, &p.deviation) * 1e6,
            p.max_excursion * 1e6
        ));
    }
    for e in &r.events {
        out.push(format!(
            "event at {:.2} s ({} gains, {}): the load moved at most {:.3} µm from where it was just before, until its phase ended",
            e.at,
            e.robot,
            if e.duration > 0.0 {
                format!("{:.2} s ramp", e.duration)
            } else {
                "step".to_string()
            },
            e.max_excursion * 1e6
        ));
    }
    for w in r.phases.windows(2) {
        out.push(format!(
            "the phase {:.2}–{:.2} s ends {:.3} µm from where the phase {:.2}–{:.2} s ended",
            w[1].from,
            w[1].to,
            dist(&w[0].deviation, &w[1].deviation) * 1e6,
            w[0].from,
            w[0].to
        ));
    }
    for (i, l) in r.compensation_latency_s.iter().enumerate() {
        out.push(format!(
            "compensation {}: {:.2} ms from the weakening to the applied gains",
            i + 1,
            l * 1e3
        ));
    }
    out.extend(r.arms.iter().map(arm_torque_line));
    out.extend(team_wait_line(&r.waited_for_team));
    out.join("\n")
}

/// A lock-step world's waits for its coordinator (the simulator's `waited_for_team`),
/// when it waited at all.
fn team_wait_line(w: &serde_json::Value) -> Option<String> {
    let ticks = w["ticks"].as_u64().filter(|t| *t > 0)?;
    let given_up = w["given_up"].as_u64().unwrap_or(0);
    Some(format!(
        "lock-step: {ticks} ticks waited for the coordinator (--follow-team), {:.2} s in all{}",
        w["wall_s"].as_f64().unwrap_or(f64::NAN),
        match given_up {
            0 => String::new(),
            n => format!("; its clock stopped and was given up {n} time(s)"),
        }
    ))
}

/// One arm's torques as the simulator stepped it, from its summary.
fn arm_torque_line(a: &serde_json::Value) -> String {
    let largest = |field: &str| {
        a[field]
            .as_array()
            .map(|v| v.iter().filter_map(|x| x.as_f64()).fold(0.0, f64::max))
            .unwrap_or(f64::NAN)
    };
    let limit = a["torque_rate_limit"]
        .as_array()
        .and_then(|v| v.iter().filter_map(|x| x.as_f64()).reduce(f64::min));
    let over = a["ticks_over_rate_limit"].as_u64().unwrap_or(0);
    format!(
        "{}: stepped with torque rates up to {:.0} N·m/s (limit {}), {} tick{} over it; largest |τ − g| {:.2} N·m",
        a["name"].as_str().unwrap_or("?"),
        largest("max_torque_rate"),
        limit.map_or("none".to_string(), |l| format!("{l:.0} N·m/s")),
        over,
        if over == 1 { "" } else { "s" },
        largest("max_torque"),
    )
}

/// The phase that ends at `end`: predicted from the partners as they were at the last
/// status before it (a phase is predicted with its own gains, not with those of the
/// event that ends it). Its deviation is the last status's until the trace gives the
/// mean of its end.
pub(super) fn phase_at(
    from: f64,
    end: f64,
    before: &BTreeMap<String, PartnerView>,
    last_status: Option<&SimStatus>,
    scenario: &Scenario,
) -> Phase {
    let (predicted, paper) = last_status
        .and_then(|ls| predict(before, ls, scenario, end - 1e-9))
        .unwrap_or(([f64::NAN; 3], [f64::NAN; 3]));
    let deviation = last_status
        .and_then(|ls| ls.reference_deviation)
        .map_or([f64::NAN; 3], |d| [d[0], d[1], d[2]]);
    Phase {
        from,
        to: end,
        deviation,
        predicted,
        predicted_paper: paper,
        gains: before
            .iter()
            .filter_map(|(k, s)| s.kp.as_ref().map(|kp| (k.clone(), rows6(kp))))
            .collect(),
        max_excursion: 0.0,
    }
}

/// The simulator's summary file, when it wrote one.
pub(super) fn sim_summary(path: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| tracing::warn!(file = %path.display(), error = %e, "no simulator summary"))
        .ok()?;
    serde_json::from_str(&text)
        .map_err(
            |e| tracing::warn!(file = %path.display(), error = %e, "unreadable simulator summary"),
        )
        .ok()
}

/// What the simulator's summary adds to the report: the torques each arm was stepped
/// with, the repeated torques, the lock-step waits, and the stepping's pace. That pace
/// (its sim time over its stepping's wall time) is exact; the one from the statuses'
/// arrival times here is not: over a lock-step run's few tenths of a second, a status
/// delivered late put it anywhere from 5 to 470 (2026-12-24).
pub(super) fn merge_summary(r: &mut DemoReport, summary: &serde_json::Value) {
    r.arms = summary["arms"].as_array().cloned().unwrap_or_default();
    r.repeated_torques = summary["repeated_torques"].clone();
    r.waited_for_team = summary["waited_for_team"].clone();
    if let Some(f) = summary["real_time_factor"]
        .as_f64()
        .filter(|f| f.is_finite() && *f > 0.0)
    {
        r.real_time_factor = f;
    }
}

/// The report: each phase's deviation and excursion, and each event's, from the
/// simulator's sim-time trace (as offline: the statuses come at a wall-clock rate).
/// A plan the coordinator commanded, from its `compensation` or `relaxation` event, in
/// the fields the offline runner's `compensations` give it.
#[derive(Clone, Debug, Serialize)]
pub(super) struct CompensationSeen {
    /// The coordinator's clock when it planned (s, sim time).
    at: f64,
    /// Nothing was weak: the compensators go back to their nominal gains.
    relaxation: bool,
    targets: Vec<String>,
    ramp_start: Option<f64>,
    ramp_duration: Option<f64>,
    remaining_deficit_norm: Option<f64>,
}

impl CompensationSeen {
    /// `e`'s plan; `None` for any other event.
    pub(super) fn of(e: &dyad_proto::messages::Event) -> Option<Self> {
        use dyad_proto::messages::EventKind;
        let relaxation = match e.kind {
            EventKind::Compensation => false,
            EventKind::Relaxation => true,
            _ => return None,
        };
        let field = |k: &str| e.data.as_ref().and_then(|d| d.get(k));
        let number = |k: &str| field(k).and_then(serde_json::Value::as_f64);
        let targets = field("targets")
            .and_then(serde_json::Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|t| t.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default();
        Some(Self {
            at: e.header.stamp,
            relaxation,
            targets,
            ramp_start: number("ramp_start"),
            ramp_duration: number("ramp_duration"),
            remaining_deficit_norm: number("remaining_deficit_norm"),
        })
    }
}

pub(super) fn report(
    setup: &Setup<'_>,
    watched: Watched,
    trace: Vec<TracePoint>,
    boundaries: &[f64],
    wall_time: f64,
) -> DemoReport {
    let Watched {
        mut phases,
        last_status,
        latency,
        compensations,
        stepping,
        stepped,
        ..
    } = watched;
    let samples: Vec<(f64, [f64; 3])> = trace.iter().map(|p| (p.t, p.deviation)).collect();
    let events = event_excursions(&setup.scenario.file.events, boundaries, &samples);
    for ((p, e), mean) in phases
        .iter_mut()
        .zip(phase_excursions(boundaries, &samples))
        .zip(phase_means(boundaries, &samples))
    {
        p.max_excursion = e;
        if let Some(m) = mean {
            p.deviation = m;
        }
    }
    let sim_time = setup.scenario.file.duration.min(
        last_status
            .as_ref()
            .map_or(0.0, |s| s.sim_time + 1.0 / 100.0),
    );
    let real_time_factor = match (stepping, stepped) {
        (Some((w0, t0)), Some((w1, t1))) if w1 > w0 && t1 > t0 => {
            (t1 - t0) / (w1 - w0).as_secs_f64()
        }
        _ => sim_time / wall_time.max(1e-9),
    };
    DemoReport {
        scenario: setup.name.clone(),
        compensated: setup.compensate,
        phases,
        events,
        compensation_stages_us: latency.stages(),
        compensation_latency_s: latency.latencies,
        compensations,
        sim_time,
        wall_time,
        real_time_factor,
        arms: Vec::new(),
        repeated_torques: serde_json::Value::Null,
        waited_for_team: serde_json::Value::Null,
        interrupted: false,
        trace,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `compensation` event's plan is kept in the runner's fields; a `relaxation` is
    /// marked so; any other event is not a plan.
    #[test]
    fn the_coordinators_plans_are_kept_from_its_events() {
        use dyad_proto::messages::{Event, EventKind, Header};
        let coordinator = Id::new("coordinator").expect("an id");
        let event = |kind, data| Event {
            header: Header::new(&coordinator, 1.5, 3),
            kind,
            partner: None,
            message: String::new(),
            data,
        };
        let data = serde_json::json!({
            "targets": ["left", "right"], "ramp_start": 2.0, "ramp_duration": 0.0092,
            "remaining_deficit_norm": 8.141,
        });
        let seen = CompensationSeen::of(&event(EventKind::Compensation, Some(data.clone())))
            .expect("a plan");
        assert_eq!(seen.at, 1.5);
        assert!(!seen.relaxation);
        assert_eq!(seen.targets, ["left", "right"]);
        assert_eq!(seen.ramp_start, Some(2.0));
        assert_eq!(seen.ramp_duration, Some(0.0092));
        assert_eq!(seen.remaining_deficit_norm, Some(8.141));
        let relaxed = CompensationSeen::of(&event(EventKind::Relaxation, Some(data.clone())));
        assert!(relaxed.is_some_and(|r| r.relaxation));
        assert!(CompensationSeen::of(&event(EventKind::CommandApplied, Some(data))).is_none());
    }

    /// The waits are said when the world waited, with the giving up when it happened,
    /// and not at all in real time (no summary field) or when it never waited.
    #[test]
    fn a_lockstep_world_says_what_waiting_for_its_team_cost() {
        let none = serde_json::json!({"ticks": 0, "wall_s": 0.0, "given_up": 0});
        assert_eq!(team_wait_line(&none), None);
        assert_eq!(team_wait_line(&serde_json::Value::Null), None);
        let waited = serde_json::json!({"ticks": 241, "wall_s": 0.16, "given_up": 0});
        assert_eq!(
            team_wait_line(&waited).as_deref(),
            Some("lock-step: 241 ticks waited for the coordinator (--follow-team), 0.16 s in all")
        );
        let gave_up = serde_json::json!({"ticks": 9, "wall_s": 0.92, "given_up": 1});
        assert!(
            team_wait_line(&gave_up)
                .is_some_and(|l| l.ends_with("its clock stopped and was given up 1 time(s)"))
        );
    }

    /// The simulator's own pace replaces the statuses' estimate; a summary without one
    /// (or with none measured, 0) leaves the estimate.
    #[test]
    fn the_pace_is_the_simulators_own() {
        let mut r = DemoReport {
            scenario: "two-pandas".into(),
            compensated: true,
            phases: Vec::new(),
            events: Vec::new(),
            compensation_latency_s: Vec::new(),
            compensations: Vec::new(),
            compensation_stages_us: Vec::new(),
            sim_time: 4.0,
            wall_time: 2.0,
            real_time_factor: 472.1,
            trace: Vec::new(),
            arms: Vec::new(),
            repeated_torques: serde_json::Value::Null,
            waited_for_team: serde_json::Value::Null,
            interrupted: false,
        };
        let summary = serde_json::json!({
            "real_time_factor": 7.9,
            "waited_for_team": {"ticks": 189, "wall_s": 0.16, "given_up": 0},
            "repeated_torques": {"left": {"total": 0, "longest_run": 0}},
            "arms": [{"name": "left"}],
        });
        merge_summary(&mut r, &summary);
        assert_eq!(r.real_time_factor, 7.9);
        assert_eq!(r.waited_for_team["ticks"], 189);
        assert_eq!(r.arms.len(), 1);
        r.real_time_factor = 3.0;
        merge_summary(&mut r, &serde_json::json!({"real_time_factor": 0.0}));
        assert_eq!(
            r.real_time_factor, 3.0,
            "no pace measured: the estimate stays"
        );
        merge_summary(&mut r, &serde_json::json!({}));
        assert_eq!(r.real_time_factor, 3.0);
    }
}
