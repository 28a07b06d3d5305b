//! The demo's children: their configuration files and credentials, starting them in
//! order and stopping them.

use super::*;

/// A child's `[zenoh]` table: its place in the deployment, over mutual TLS with the
/// credentials in `certs` when given (the child presents its own id's certificate).
fn zenoh_settings(
    deployment: &dyad_bus::Deployment,
    role: &dyad_certs::Role,
    certs: Option<&Path>,
) -> Result<dyad_bus::ZenohSettings, CliError> {
    let zenoh = deployment
        .settings(role)
        .ok_or_else(|| CliError::input(format!("the {} runs no session here", role.kind())))?;
    // TLS 1.3 over Zenoh's QUIC link (see `ZenohSettings::with_tls`).
    Ok(match certs {
        Some(dir) => zenoh.with_tls(dir, None),
        None => zenoh,
    })
}

/// A `[zenoh]` table for `role`.
fn zenoh_block(
    deployment: &dyad_bus::Deployment,
    role: &dyad_certs::Role,
    certs: Option<&Path>,
) -> Result<String, CliError> {
    #[derive(Serialize)]
    struct Block {
        zenoh: dyad_bus::ZenohSettings,
    }
    let zenoh = zenoh_settings(deployment, role, certs)?;
    toml::to_string(&Block { zenoh }).map_err(|e| CliError::input(format!("a zenoh config: {e}")))
}

/// The credentials of the run: `--certs DIR` (checked against the scenario's team), or a
/// fresh set in `dir/certs` whose roster is the scenario's; `None` with `--insecure`.
pub(super) fn credentials(
    args: &Args,
    scenario: &Scenario,
    team: &str,
    world: &str,
    dir: &Path,
) -> Result<Option<PathBuf>, CliError> {
    if args.insecure {
        tracing::warn!(
            "--insecure: plain TCP, no certificates, no access control — anyone who reaches the port can command the arms"
        );
        eprintln!(
            "dyad: warning: --insecure: plain TCP without certificates or access control; anyone who reaches 127.0.0.1:{} can command the arms' gains",
            args.port
        );
        return Ok(None);
    }
    let id = |s: &str| Id::new(s).map_err(|r| CliError::input(format!("{s:?}: {r}")));
    let partners: Vec<String> = scenario
        .file
        .robots
        .iter()
        .map(|r| r.name.clone())
        .chain(scenario.file.human.iter().map(|h| h.name.clone()))
        .collect();
    if let Some(certs) = &args.certs {
        let roster = dyad_certs::Roster::load(&certs.join(dyad_certs::ROSTER_FILE))?;
        let missing: Vec<&String> = partners
            .iter()
            .filter(|p| !roster.partners.iter().any(|r| r.as_str() == p.as_str()))
            .collect();
        if roster.team.as_str() != team || roster.world.as_str() != world || !missing.is_empty() {
            return Err(CliError::input(format!(
                "--certs {}: made for team {} (world {}, partners {:?}); this scenario needs team {team}, world {world}, partners {partners:?}",
                certs.display(),
                roster.team,
                roster.world,
                roster
                    .partners
                    .iter()
                    .map(|p| p.as_str())
                    .collect::<Vec<_>>()
            )));
        }
        return Ok(Some(
            std::path::absolute(certs).unwrap_or_else(|_| certs.clone()),
        ));
    }
    let certs = dir.join("certs");
    let roster = dyad_certs::Roster {
        team: Id::team(team).map_err(|r| CliError::input(r.to_string()))?,
        world: id(world)?,
        coordinator: id("coordinator")?,
        simulator: id(dyad_sim::SIM_ID)?,
        partners: partners.iter().map(|p| id(p)).collect::<Result<_, _>>()?,
    };
    let options = dyad_certs::InitOptions {
        roster,
        days: 1,
        ..dyad_certs::InitOptions::default()
    };
    dyad_certs::init(&certs, &options)?;
    dyad_bus::write_role_configs(&certs, &args.deployment())
        .map_err(|e| CliError::input(e.to_string()))?;
    Ok(Some(certs))
}

fn write(dir: &Path, name: &str, text: &str) -> Result<PathBuf, CliError> {
    let path = dir.join(name);
    std::fs::write(&path, text).map_err(|e| CliError::Write {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    Ok(path)
}

fn spawn(name: &str, args: &[&str], realtime: Realtime) -> Result<Role, CliError> {
    let exe = std::env::current_exe()
        .map_err(|e| CliError::input(format!("cannot find this executable: {e}")))?;
    let child = Command::new(exe)
        .args(args)
        .args(realtime.args())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| CliError::input(format!("cannot start the {name}: {e}")))?;
    Ok(Role {
        name: name.to_string(),
        child,
    })
}

/// Asks a child to stop (SIGTERM), the way Ctrl-C would.
fn terminate(role: &Role) {
    if let Some(pid) = role.child.id() {
        // SAFETY: kill(2) on a pid we spawned and still own; no memory is touched.
        unsafe {
            libc::kill(pid as libc::pid_t, libc::SIGTERM);
        }
    }
}

/// Stops every child, each given until `grace` from now to exit before it is killed.
pub(super) async fn stop_all(roles: &mut [Role], grace: Duration) -> Vec<(String, Option<i32>)> {
    for r in roles.iter() {
        terminate(r);
    }
    let deadline = tokio::time::Instant::now() + grace;
    let mut out = Vec::new();
    for r in roles.iter_mut() {
        let code = match tokio::time::timeout_at(deadline, r.child.wait()).await {
            Ok(Ok(status)) => status.code(),
            _ => {
                let _ = r.child.kill().await;
                None
            }
        };
        out.push((r.name.clone(), code));
    }
    out
}

/// A free FCI address for each of `robots`: robots[i] on 127.0.0.(2 + i), at a port the
/// kernel gives (free for TCP now; the simulator binds it moments later).
pub(super) fn arm_addresses(
    robots: &[dyad_scenario::file::RobotSpec],
) -> Result<BTreeMap<String, String>, CliError> {
    robots
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let host = format!("127.0.0.{}", 2 + i.min(250));
            let port = std::net::TcpListener::bind((host.as_str(), 0))
                .and_then(|l| l.local_addr())
                .map_err(|e| CliError::input(format!("no free FCI port on {host}: {e}")))?
                .port();
            Ok((r.name.clone(), format!("{host}:{port}")))
        })
        .collect()
}

fn as_id(s: &str) -> Result<Id, CliError> {
    Id::new(s).map_err(|r| CliError::input(format!("{s:?}: {r}")))
}

fn toml_of(what: &str, value: &impl Serialize) -> Result<String, CliError> {
    toml::to_string(value).map_err(|e| CliError::input(format!("{what}'s config: {e}")))
}

impl Setup<'_> {
    pub(super) fn zenoh(
        &self,
        role: &dyad_certs::Role,
    ) -> Result<dyad_bus::ZenohSettings, CliError> {
        zenoh_settings(&self.deployment, role, self.certs.as_deref())
    }

    /// The coordinator decides by the scenario's policy (the one `dyad scenario run`
    /// decides with), plans as soon as every partner is heard (a short grace, not the
    /// default 0.5 s: a lockstep run reaches its first announcement within half a second
    /// of wall time), and follows the simulator's clock (the one no partner sets).
    pub(super) fn coordinator(&self) -> Result<String, CliError> {
        let f = &self.scenario.file;
        let mut c = dyad_coordinator::CoordinatorConfig::new(self.team.clone());
        c.policy = f.compensation.clone();
        c.policy.compensate = self.compensate;
        c.sim_world = Some(self.world.to_string());
        c.grace = 0.05;
        c.expected_partners = f
            .robots
            .iter()
            .map(|r| r.name.clone())
            .chain(f.human.iter().map(|h| h.name.clone()))
            .collect();
        c.zenoh = self.zenoh(&dyad_certs::Role::Coordinator(as_id("coordinator")?))?;
        toml_of("the coordinator", &c)
    }

    pub(super) fn sim(&self, trace: &Path, summary: &Path) -> Result<String, CliError> {
        let mut c = dyad_sim::SimConfig::new(self.path.clone())
            .map_err(|e| CliError::input(e.to_string()))?;
        c.world = self.world.to_string();
        c.team = self.team.clone();
        c.lockstep = self.args.lockstep;
        c.max_real_time_factor = self.args.max_real_time_factor;
        c.stepping_priority = self.args.stepping_priority;
        c.follow_team = self.args.follow_team;
        // The FCI's stops — after 20 missed commands, and on a torque step between two
        // commands it received (after a missed one the next can be two ticks' change) —
        // with the agents' safe hold (`--safe-hold`).
        c.enforce_comm_constraints = self.args.safe_hold;
        c.enforce_torque_rate = self.args.safe_hold;
        c.status_rate = 100.0;
        c.trace = Some(trace.to_path_buf());
        c.summary = Some(summary.to_path_buf());
        c.arms = self
            .arms
            .iter()
            .map(|(name, listen)| {
                let link = dyad_sim::ArmLink {
                    listen: listen.clone(),
                    client: "127.0.0.1".into(),
                };
                (name.clone(), link)
            })
            .collect();
        c.zenoh = self.zenoh(&dyad_certs::Role::Simulator(as_id(dyad_sim::SIM_ID)?))?;
        toml_of("the simulator", &c)
    }

    /// An agent is configured with its arm alone (no scenario): what the agent of a real
    /// arm would be given.
    pub(super) fn agent(&self, r: &dyad_scenario::file::RobotSpec) -> Result<String, CliError> {
        let f = &self.scenario.file;
        let mut robot = r.clone();
        robot.robot = self.scenario.resolve_robot(&r.robot);
        let arm = dyad_agent::AgentArm {
            control_rate: f.control_rate,
            gravity: f.gravity,
            robot,
            events: f
                .events
                .iter()
                .filter(|e| e.robot == r.name)
                .cloned()
                .collect(),
        };
        let mut c = dyad_agent::AgentConfig::with_arm(self.team.clone(), arm);
        c.world = self.world.to_string();
        c.safe_hold = self.args.safe_hold;
        let address = self
            .arms
            .get(&r.name)
            .ok_or_else(|| CliError::input(format!("robot {:?} has no FCI address", r.name)))?;
        c.robot = dyad_agent::RobotLinkConfig::sim(address.clone());
        c.zenoh = self.zenoh(&dyad_certs::Role::Partner(as_id(&r.name)?))?;
        toml_of(&format!("the agent {}", r.name), &c)
    }

    pub(super) fn human(&self, name: &str) -> Result<String, CliError> {
        let c = dyad_human::HumanConfig {
            id: name.to_string(),
            team: self.team.clone(),
            world: self.world.to_string(),
            scenario: Some(self.path.clone()),
            zenoh: self.zenoh(&dyad_certs::Role::Partner(as_id(name)?))?,
            ..dyad_human::HumanConfig::default()
        };
        toml_of("the human", &c)
    }

    /// Writes every child's config, serialised from its typed settings.
    pub(super) fn write_configs(&self) -> Result<Configs, CliError> {
        let dir = &self.dir;
        let router = if self.args.router {
            let text = zenoh_block(
                &self.deployment,
                &dyad_certs::Role::Router,
                self.certs.as_deref(),
            )?;
            Some(write(dir, "router.toml", &text)?)
        } else {
            None
        };
        let trace = dir.join("trace.csv");
        let summary = dir.join("sim-summary.json");
        let mut agents = Vec::new();
        for r in &self.scenario.file.robots {
            let path = write(dir, &format!("agent-{}.toml", r.name), &self.agent(r)?)?;
            agents.push((r.name.clone(), path));
        }
        let human = match &self.scenario.file.human {
            Some(h) => Some(write(dir, "human.toml", &self.human(&h.name)?)?),
            None => None,
        };
        Ok(Configs {
            router,
            coordinator: write(dir, "coordinator.toml", &self.coordinator()?)?,
            sim: write(dir, "sim.toml", &self.sim(&trace, &summary)?)?,
            trace,
            summary,
            agents,
            human,
        })
    }

    /// Our own window on the system: a peer of the hub, or a client of the router, with
    /// the observer's credential in the secure mode.
    pub(super) async fn window(&self) -> Result<Window, CliError> {
        let port = self.args.port;
        let mut settings = if self.args.router {
            dyad_bus::ZenohSettings::client_of("127.0.0.1", port)
        } else {
            dyad_bus::ZenohSettings::connect_to(port)
        };
        if let Some(c) = &self.certs {
            settings = settings.with_tls(c, Some(dyad_certs::OBSERVER.to_string()));
        }
        let bus = |e: dyad_bus::BusError| CliError::input(e.to_string());
        let session = dyad_bus::open(&settings).await.map_err(bus)?;
        let team = Id::team(self.team.clone()).map_err(|e| CliError::input(e.to_string()))?;
        let world = as_id(self.world)?;
        let counters = Arc::new(RejectCounters::new());
        let states =
            dyad_bus::subscribe(&session, &keys::all_partner_states(&team), counters.clone())
                .await
                .map_err(bus)?;
        let statuses = dyad_bus::subscribe(&session, &keys::sim_status(&world), counters.clone())
            .await
            .map_err(bus)?;
        let events = dyad_bus::subscribe(&session, &keys::events(&team), counters)
            .await
            .map_err(bus)?;
        let recording = match &self.args.record {
            Some(path) => Some(
                dyad_record::Recording::start(
                    &session,
                    path,
                    &dyad_record::team_keys(&team, Some(&world)),
                    Some(&team),
                )
                .await
                .map_err(|e| CliError::input(e.to_string()))?,
            ),
            None => None,
        };
        Ok(Window {
            recording,
            session,
            states,
            statuses,
            events,
        })
    }
}

/// Starts the children: the router and the coordinator, our window, then the simulator
/// — it waits for its arms, announcing itself; once its status reaches us the link is up
/// and no phase can be missed — then the partners.
pub(super) async fn start(
    setup: &Setup<'_>,
    configs: &Configs,
) -> Result<(Vec<Role>, Window), CliError> {
    let config = |p: &Path| p.display().to_string();
    let rt = setup.args.realtime();
    let mut roles = Vec::new();
    if let Some(router) = &configs.router {
        roles.push(spawn(
            "router",
            &["router", "--config", &config(router)],
            rt,
        )?);
    }
    roles.push(spawn(
        "coordinator",
        &["coordinator", "--config", &config(&configs.coordinator)],
        rt,
    )?);
    let mut window = setup.window().await?;
    roles.push(spawn(
        "simulator",
        &["sim", "--config", &config(&configs.sim)],
        rt,
    )?);
    if !matches!(
        tokio::time::timeout(Duration::from_secs(20), window.statuses.recv()).await,
        Ok(Some(_))
    ) {
        stop_all(&mut roles, Duration::from_secs(5)).await;
        return Err(CliError::input(
            "demo failed: no status from the simulator within 20 s",
        ));
    }
    for (id, path) in &configs.agents {
        roles.push(spawn(
            &format!("agent {id}"),
            &["agent", "--config", &config(path)],
            rt,
        )?);
    }
    if let Some(h) = &configs.human {
        roles.push(spawn("human", &["human", "--config", &config(h)], rt)?);
    }
    Ok((roles, window))
}
