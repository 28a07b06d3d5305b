//! The arm an agent runs, from its config's `[arm]` or its scenario: the model and the
//! controller.

use super::*;

/// The arm's agent and its control period (s), from the config's `[arm]` or scenario.
pub(super) fn build_arm(
    config: &AgentConfig,
    id: &Id,
    urdf: Option<&str>,
) -> Result<(Arm, f64), AgentError> {
    let timing = AgentTiming {
        state_rate: config.state_rate,
        announce_lead: config.announce_lead,
        command_max_age: config.command_max_age,
        max_missed_ticks: config.safe_hold.then_some(config.max_missed_ticks),
    };
    match (&config.arm, &config.scenario) {
        (Some(arm), None) => arm_of(arm, config.envelope.clone(), id, timing, urdf),
        (None, Some(path)) => scenario_arm(path, config.envelope.clone(), id, timing),
        _ => Err(AgentError::Config(
            "give exactly one of [arm] (the arm itself) and scenario (a file naming it)".into(),
        )),
    }
}

fn arm_of(
    arm: &AgentArm,
    envelope: Option<Envelope>,
    id: &Id,
    timing: AgentTiming,
    urdf: Option<&str>,
) -> Result<(Arm, f64), AgentError> {
    let setup = arm_setup(arm, id, urdf)?;
    let envelope = envelope.unwrap_or_else(|| setup.envelope.clone());
    let agent =
        Arm::from_setup(&setup, &arm.events, envelope, timing).map_err(AgentError::ArmConfig)?;
    Ok((agent, 1.0 / arm.control_rate))
}

/// The arm an `[arm]` describes, checked against the agent's id.
fn arm_setup(arm: &AgentArm, id: &Id, urdf: Option<&str>) -> Result<ArmSetup, AgentError> {
    let invalid = AgentError::ArmConfig;
    if arm.robot.name != id.as_str() {
        return Err(invalid(SpecError::field(
            "arm.robot.name",
            format!("{:?} is not the agent's id {id}", arm.robot.name),
        )));
    }
    if let Some((i, e)) = arm
        .events
        .iter()
        .enumerate()
        .find(|(_, e)| e.robot != id.as_str())
    {
        return Err(invalid(SpecError::field(
            &format!("arm.events[{i}].robot"),
            format!("{:?} is not this arm ({id})", e.robot),
        )));
    }
    if !(arm.control_rate.is_finite() && arm.control_rate > 0.0) {
        return Err(invalid(SpecError::field(
            "arm.control_rate",
            format!("{} Hz must be > 0", arm.control_rate),
        )));
    }
    let gravity = nalgebra::Vector3::from(arm.gravity);
    ArmSetup::from_spec_with_urdf(
        &arm.robot,
        &gravity,
        arm.control_rate,
        Path::new("."),
        "arm.robot",
        urdf,
    )
    .map_err(invalid)
}

/// The arm `config` describes (its `[arm]` or its scenario's robot), its gravity (m/s²,
/// world) and control rate (Hz): what a robot link simulating it needs.
pub fn arm_setup_of(config: &AgentConfig) -> Result<(ArmSetup, [f64; 3], f64), AgentError> {
    let (id, ..) = config.check()?;
    match (&config.arm, &config.scenario) {
        (Some(arm), None) => Ok((arm_setup(arm, &id, None)?, arm.gravity, arm.control_rate)),
        (None, Some(path)) => {
            let (setup, arms) = scenario_setup(path, &id)?;
            Ok((setup, arms.gravity, arms.control_rate))
        }
        _ => Err(AgentError::Config(
            "give exactly one of [arm] (the arm itself) and scenario (a file naming it)".into(),
        )),
    }
}

/// The robot named `id` in the scenario at `path`, and the scenario's arms.
fn scenario_setup(path: &Path, id: &Id) -> Result<(ArmSetup, ArmsFile), AgentError> {
    let at = |source| AgentError::Scenario {
        path: path.to_path_buf(),
        source,
    };
    let file = ArmsFile::load(path).map_err(at)?;
    let arms = file.setups().map_err(at)?;
    let available: Vec<String> = arms.iter().map(|a| a.name.clone()).collect();
    let setup = arms
        .into_iter()
        .find(|a| a.name == id.as_str())
        .ok_or_else(|| AgentError::UnknownRobot {
            path: path.to_path_buf(),
            id: id.to_string(),
            available,
        })?;
    Ok((setup, file))
}

fn scenario_arm(
    path: &Path,
    envelope: Option<Envelope>,
    id: &Id,
    timing: AgentTiming,
) -> Result<(Arm, f64), AgentError> {
    let (setup, file) = scenario_setup(path, id)?;
    let envelope = envelope.unwrap_or_else(|| setup.envelope.clone());
    let arm = Arm::from_setup(&setup, &file.events, envelope, timing).map_err(|source| {
        AgentError::Scenario {
            path: path.to_path_buf(),
            source,
        }
    })?;
    Ok((arm, 1.0 / file.control_rate))
}
