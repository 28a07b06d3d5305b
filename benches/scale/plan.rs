//! Part 1: the coordinator's state machine timed in this process.

use super::*;

#[derive(Default)]
pub(super) struct PlanFigures {
    pub(super) compensation: Vec<Duration>,
    pub(super) relaxation: Vec<Duration>,
    pub(super) status: Vec<Duration>,
    pub(super) status_bytes: usize,
    pub(super) commands: usize,
    /// The bounds that stopped the compensation (`CompensationStatus.binding_bounds`).
    pub(super) binding: Vec<String>,
}

/// Part 1: the state machine alone.
pub(super) fn plan_figures(
    policy: &Policy,
    team: &[(Id, PartnerState)],
    plans: usize,
) -> Result<PlanFigures, Error> {
    let mut logic = Coordinator::new(Id::new("coordinator")?, vec![], policy.clone(), 1);
    for (id, s) in team {
        logic.on_liveness(id.clone(), true);
        logic.on_state(id.clone(), s.clone());
    }
    let out = logic.enable_planning();
    if !out.commands.is_empty() {
        return Err("the coordinator commanded a team at full strength".into());
    }
    let mut f = PlanFigures::default();
    let (weak_id, weak) = &team[0];
    // The last command each partner was sent: its states name it applied, as an agent's
    // do (else the coordinator sends it again, docs/decisions.md §Commands).
    let mut applied: BTreeMap<String, CommandRef> = BTreeMap::new();
    let note = |out: &Outputs, applied: &mut BTreeMap<String, CommandRef>| {
        for c in &out.commands {
            applied.insert(c.target.clone(), c.reference());
        }
    };
    let budget = Instant::now() + PLAN_BUDGET;
    for k in 0..plans {
        if k >= 4 && Instant::now() > budget {
            break;
        }
        // 2 s apart: past the flapping window (1 s), every plan a fresh one.
        let t = 1.0 + 2.0 * k as f64;
        let seq = 1 + 2 * k as u64;
        let before = if k % 2 == 0 { 1.0 } else { 0.5 };
        logic.on_sim_time(t);
        let state = |id: &Id, s, seq, strength, applied: &BTreeMap<String, CommandRef>| {
            at(s, t, seq, strength, applied.get(id.as_str()).copied())
        };
        // Everyone fresh at t (the changing partner first, as it was) …
        let out = logic.on_state(weak_id.clone(), state(weak_id, weak, seq, before, &applied));
        note(&out, &mut applied);
        for (id, s) in &team[1..] {
            let out = logic.on_state(id.clone(), state(id, s, seq, 1.0, &applied));
            note(&out, &mut applied);
        }
        // … then the change.
        let change = state(weak_id, weak, seq + 1, 1.5 - before, &applied);
        let started = Instant::now();
        let out = logic.on_state(weak_id.clone(), change);
        let took = started.elapsed();
        note(&out, &mut applied);
        if out.commands.is_empty() {
            return Err(format!("no commands for change {k} with {} partners", team.len()).into());
        }
        f.commands = f.commands.max(out.commands.len());
        if before == 1.0 {
            &mut f.compensation
        } else {
            &mut f.relaxation
        }
        .push(took);
        let started = Instant::now();
        let status = logic.status();
        f.status.push(started.elapsed());
        if before == 1.0 {
            f.status_bytes = f.status_bytes.max(serde_json::to_vec(&status)?.len());
            f.binding = status.compensation.binding_bounds.clone();
        }
    }
    Ok(f)
}

/// The `p`-th percentile of `d` (µs).
pub(super) fn us(d: &[Duration], p: f64) -> f64 {
    percentile(d, p).map_or(f64::NAN, |d| d.as_secs_f64() * 1e6)
}
