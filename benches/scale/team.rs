//! The synthetic team: n Pandas on a circle around the load, their envelopes per case,
//! and their states as the agents make them.

use super::*;

/// The reference scenario's file with its two Pandas replaced by `n` on a circle, each
/// with the envelope of `case`.
pub(super) fn team_scenario(n: usize, case: EnvelopeCase) -> Result<Scenario, Error> {
    let root = env!("CARGO_MANIFEST_DIR");
    let reference = std::fs::read_to_string(format!("{root}/config/scenarios/two-pandas.toml"))?;
    let mut file: toml::Table = toml::from_str(&reference)?;
    let template = file
        .get("robots")
        .and_then(|r| r.as_array())
        .and_then(|r| r.first())
        .cloned()
        .ok_or("the reference scenario has no robot")?;
    let robots: Vec<toml::Value> = (0..n)
        .map(|i| {
            let angle = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
            let mut r = template.clone();
            if let Some(t) = r.as_table_mut() {
                t.insert("name".into(), format!("arm{i}").into());
                t.insert(
                    "base_translation".into(),
                    toml::Value::Array(vec![
                        (0.65 * angle.cos()).into(),
                        (0.65 * angle.sin()).into(),
                        0.0.into(),
                    ]),
                );
                // Facing the centre.
                t.insert(
                    "base_rpy".into(),
                    toml::Value::Array(vec![
                        0.0.into(),
                        0.0.into(),
                        (angle + std::f64::consts::PI).into(),
                    ]),
                );
                if case == EnvelopeCase::Binding {
                    // Nominal 500 1/s²; the shares of the 250 lost (module docs).
                    let share = 1.0 / (n as f64 - 1.0);
                    let omega_sq = 500.0 * (1.0 + 0.35 * share); // 1/s²
                    t.insert("omega_max".into(), omega_sq.sqrt().into());
                    t.insert("kp_max".into(), (500.0 * (1.0 + 0.2 * share)).into());
                }
            }
            r
        })
        .collect();
    file.insert("robots".into(), toml::Value::Array(robots));
    file.remove("events");
    file.insert("name".into(), format!("scale-{n}").into());
    Ok(Scenario::parse(
        &toml::to_string(&file)?,
        Path::new(&format!("{root}/config/scenarios/scale.toml")),
    )?)
}

/// Each arm's state at rest at q0, stamped 0, as its agent publishes it.
pub(super) fn states(scenario: &Scenario) -> Result<Vec<(Id, PartnerState)>, Error> {
    let f = &scenario.file;
    let gravity = Vector3::from(f.gravity);
    let dir = scenario.source.parent().unwrap_or(Path::new("."));
    f.robots
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let arm =
                ArmSetup::from_spec(r, &gravity, f.control_rate, dir, &format!("robots[{i}]"))?;
            let both = dyad_decide::Arm::from_setup(
                &arm,
                &[],
                arm.envelope.clone(),
                AgentTiming::default(),
            )?;
            let mut snap = both.snapshot();
            let dyad_decide::Arm {
                mut agent,
                mut control,
            } = both;
            let still = DVector::zeros(arm.q0.len());
            let mut tau = DVector::zeros(arm.q0.len());
            let mut events = Vec::new();
            control.cycle(0.0, &arm.q0, &still, &mut tau, &mut events)?;
            control.snapshot(0, 0.0, &arm.q0, &still, &DVector::zeros(0), &tau, &mut snap);
            let header = agent.state_due(0.0, 0, true).ok_or("no state due")?;
            let view = agent.state(header, &snap).ok_or("no state after a cycle")?;
            let state = dyad_decide::wire::to_state(&view);
            Ok((Id::new(arm.name.clone())?, state))
        })
        .collect()
}

/// The state `s` re-stamped `t` (s) with its next sequence number, at `strength` times its
/// own gains (1: nominal, 0.5: the weakening), naming `applied` the last command it was
/// sent, as an agent does once it applies one (else the coordinator sends it again,
/// docs/decisions.md §Commands). Λ K_Px is linear in K_Px: so is K.
pub(super) fn at(
    s: &PartnerState,
    t: f64,
    seq: u64,
    strength: f64,
    applied: Option<CommandRef>,
) -> PartnerState {
    let mut s = s.clone();
    s.header.stamp = t;
    s.header.seq = seq;
    s.applied_command = applied;
    let scale = |m: &mut [[f64; 6]; 6]| m.iter_mut().flatten().for_each(|x| *x *= strength);
    for m in [&mut s.kp, &mut s.own_kp].into_iter().flatten() {
        scale(m);
    }
    scale(&mut s.stiffness);
    s
}
