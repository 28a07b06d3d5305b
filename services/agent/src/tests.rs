use super::*;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The shipped agent configs describe their arms on their own (no scenario), exactly
/// as the scenario the simulator plays has them, and build the same agent as the
/// scenario would.
#[test]
fn shipped_agent_configs_describe_the_simulated_arms() {
    let path = root().join("config/scenarios/two-pandas.toml");
    let scenario = ArmsFile::load(&path).expect("the scenario's arms");
    for file in [
        "config/agents/left.toml",
        "config/agents/right.toml",
        "config/compose/agent-left.toml",
        "config/compose/agent-right.toml",
    ] {
        let config = AgentConfig::load(root().join(file)).expect(file);
        let id = Id::new(config.id.clone()).expect("id");
        let arm = config.arm.as_ref().expect("an [arm]");
        assert!(config.scenario.is_none(), "{file}");
        let robot = scenario
            .robots
            .iter()
            .find(|r| r.name == config.id)
            .expect("the scenario's robot");
        assert_eq!(&arm.robot, robot, "{file}");
        let events: Vec<&EventSpec> = scenario
            .events
            .iter()
            .filter(|e| e.robot == config.id)
            .collect();
        assert_eq!(arm.events.iter().collect::<Vec<_>>(), events, "{file}");
        assert_eq!(arm.control_rate, scenario.control_rate);
        assert_eq!(arm.gravity, scenario.gravity);
        let (agent, period) = build_arm(&config, &id, None).expect("the agent");
        let mut from_scenario = config.clone();
        from_scenario.arm = None;
        from_scenario.scenario = Some(path.clone());
        let (twin, twin_period) = build_arm(&from_scenario, &id, None).expect("the twin");
        assert_eq!(agent.agent.config(), twin.agent.config(), "{file}");
        assert_eq!(agent.agent.own_event_count(), twin.agent.own_event_count());
        assert_eq!(period, twin_period);
    }
}

/// A bad `[arm]` is refused naming the field; so is a config with both or neither of
/// `[arm]` and `scenario`.
#[test]
fn bad_arm_configs_name_the_field() {
    let config = AgentConfig::load(root().join("config/agents/left.toml")).expect("left");
    let id = Id::new("left").expect("id");
    let error = |c: &AgentConfig| match build_arm(c, &id, None) {
        Ok(_) => String::new(),
        Err(e) => e.to_string(),
    };
    let mut wrong_name = config.clone();
    if let Some(a) = &mut wrong_name.arm {
        a.robot.name = "right".into();
    }
    assert!(error(&wrong_name).contains("arm.robot.name"));
    let mut foreign_event = config.clone();
    if let Some(a) = &mut foreign_event.arm {
        a.events[0].robot = "right".into();
    }
    assert!(error(&foreign_event).contains("arm.events[0].robot"));
    let mut bad_q0 = config.clone();
    if let Some(a) = &mut bad_q0.arm {
        a.robot.q0.pop();
    }
    assert!(
        error(&bad_q0).contains("arm.robot.q0"),
        "{}",
        error(&bad_q0)
    );
    let mut both = config.clone();
    both.scenario = Some(root().join("config/scenarios/two-pandas.toml"));
    assert!(error(&both).contains("exactly one"));
    let mut neither = config;
    neither.arm = None;
    assert!(error(&neither).contains("exactly one"));
}
