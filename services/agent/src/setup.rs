//! The arm an agent runs, from its config's `[arm]` or its scenario: the model, the
//! controller and the in-process plant link.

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
    let agent = setup
        .agent_with(&arm.events, envelope, timing)
        .map_err(AgentError::ArmConfig)?;
    Ok((agent, 1.0 / arm.control_rate))
}

/// The arm an `[arm]` describes, checked against the agent's id.
fn arm_setup(arm: &AgentArm, id: &Id, urdf: Option<&str>) -> Result<ArmSetup, AgentError> {
    let invalid = AgentError::ArmConfig;
    if arm.robot.name != id.as_str() {
        return Err(invalid(ScenarioError::field(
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
        return Err(invalid(ScenarioError::field(
            &format!("arm.events[{i}].robot"),
            format!("{:?} is not this arm ({id})", e.robot),
        )));
    }
    if !(arm.control_rate.is_finite() && arm.control_rate > 0.0) {
        return Err(invalid(ScenarioError::field(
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

/// The arm of `config` (its `[arm]` or its scenario's robot) simulated in this process
/// for `duration` (s of robot clock) under `wrenches` on its end effector (see
/// [`link::ee_wrench`]).
pub fn plant_link(
    config: &AgentConfig,
    duration: f64,
    wrenches: Vec<dyad_plant::WrenchStep>,
) -> Result<PlantLink, AgentError> {
    let (id, ..) = config.check()?;
    let (setup, gravity, control_rate) = match (&config.arm, &config.scenario) {
        (Some(arm), None) => (arm_setup(arm, &id, None)?, arm.gravity, arm.control_rate),
        (None, Some(path)) => {
            let (setup, scenario) = scenario_setup(path, &id)?;
            (setup, scenario.file.gravity, scenario.file.control_rate)
        }
        _ => {
            return Err(AgentError::Config(
                "give exactly one of [arm] (the arm itself) and scenario (a file naming it)".into(),
            ));
        }
    };
    PlantLink::new(
        &setup,
        nalgebra::Vector3::from(gravity),
        1.0 / control_rate,
        duration,
        wrenches,
    )
    .map_err(AgentError::Config)
}

/// The robot named `id` in the scenario at `path`, and the scenario.
fn scenario_setup(path: &Path, id: &Id) -> Result<(ArmSetup, Scenario), AgentError> {
    let at = |source| AgentError::Scenario {
        path: path.to_path_buf(),
        source,
    };
    let scenario = Scenario::load(path).map_err(at)?;
    let World { arms, .. } = World::build(&scenario).map_err(at)?;
    let available: Vec<String> = arms.iter().map(|a| a.name.clone()).collect();
    let setup = arms
        .into_iter()
        .find(|a| a.name == id.as_str())
        .ok_or_else(|| AgentError::UnknownRobot {
            path: path.to_path_buf(),
            id: id.to_string(),
            available,
        })?;
    Ok((setup, scenario))
}

fn scenario_arm(
    path: &Path,
    envelope: Option<Envelope>,
    id: &Id,
    timing: AgentTiming,
) -> Result<(Arm, f64), AgentError> {
    let (setup, scenario) = scenario_setup(path, id)?;
    let arm = setup
        .agent(&scenario, timing, envelope)
        .map_err(|source| AgentError::Scenario {
            path: path.to_path_buf(),
            source,
        })?;
    Ok((arm, 1.0 / scenario.file.control_rate))
}
