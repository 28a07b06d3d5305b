//! Parts 2 and 3: `dyad coordinator` processes on loopback fed by synthetic partners,
//! one team or several on one router; their latency and CPU.

use super::*;

/// Part 2's coordinator config: the reference coordinator's, for team `team` with no sim
/// (UNIX time), listening on `port` — or, with `via_router`, a client of the router on
/// that port (part 3).
fn coordinator_config(
    dir: &Path,
    team: &str,
    port: u16,
    via_router: bool,
) -> Result<PathBuf, Error> {
    let root = env!("CARGO_MANIFEST_DIR");
    let text = std::fs::read_to_string(format!("{root}/config/coordinator/two-pandas.toml"))?;
    let mut c: toml::Table = toml::from_str(&text)?;
    c.insert("team".into(), team.into());
    c.insert("expected_partners".into(), toml::Value::Array(vec![]));
    c.remove("sim_world");
    if let Some(z) = c.get_mut("zenoh").and_then(|z| z.as_table_mut()) {
        let endpoint = toml::Value::Array(vec![format!("tcp/127.0.0.1:{port}").into()]);
        if via_router {
            z.insert("mode".into(), "client".into());
            z.insert("listen".into(), toml::Value::Array(vec![]));
            z.insert("connect".into(), endpoint);
        } else {
            z.insert("listen".into(), endpoint);
        }
    }
    let path = dir.join(format!("{team}.toml"));
    std::fs::write(&path, toml::to_string(&c)?)?;
    Ok(path)
}

/// The wrench box of config/coordinator/two-pandas.toml's policy (world, N and N·m), as
/// the daemon loads it.
pub(super) fn reference_wrench_box() -> Result<dyad_decide::WrenchBox, Error> {
    let root = env!("CARGO_MANIFEST_DIR");
    let path = format!("{root}/config/coordinator/two-pandas.toml");
    let c = dyad_coordinator::CoordinatorConfig::load(&path)?;
    Ok(c.policy
        .wrench_box
        .ok_or("no [policy.wrench_box] in the reference coordinator")?)
}

/// utime + stime of `pid` (s).
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The fields after the command name's closing parenthesis: utime and stime are the
    // 12th and 13th of them (proc(5): fields 14 and 15).
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Some(ticks / hz)
}

pub(super) struct NetFigures {
    pub(super) latencies: Vec<Duration>,
    pub(super) cpu_percent: f64,
}

/// Part 2: the daemon over loopback with `team`'s states published from here.
pub(super) async fn network_figures(
    team: &[(Id, PartnerState)],
    weakenings: usize,
    answer_within: Duration,
) -> Result<NetFigures, Error> {
    let dir =
        std::env::temp_dir().join(format!("dyad-scale-{}-{}", std::process::id(), team.len()));
    std::fs::create_dir_all(&dir)?;
    let name = format!("scale-{}", team.len());
    let port = dyad_bus::free_local_port()?;
    let config = coordinator_config(&dir, &name, port, false)?;
    let mut child = Command::new(env!("CARGO_BIN_EXE_dyad"))
        .args(["coordinator", "--config"])
        .arg(&config)
        .env(
            "RUST_LOG",
            std::env::var("DYAD_SCALE_LOG").unwrap_or_else(|_| "error".into()),
        )
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()?;
    let daemon = Daemon {
        name: &name,
        port,
        via_router: false,
        pid: child.id(),
    };
    let result = drive(team, weakenings, answer_within, daemon, Duration::ZERO).await;
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// Where a driver finds its team's daemon: the team's name, the port of the daemon (part
/// 2) or of the router it is a client of (part 3), and the daemon's pid (for its CPU).
pub(super) struct Daemon<'a> {
    name: &'a str,
    port: u16,
    via_router: bool,
    pid: u32,
}

pub(super) async fn drive(
    team: &[(Id, PartnerState)],
    weakenings: usize,
    answer_within: Duration,
    daemon: Daemon<'_>,
    offset: Duration,
) -> Result<NetFigures, Error> {
    let Daemon {
        name,
        port,
        via_router,
        pid,
    } = daemon;
    // Part 2 a peer of the daemon; part 3 (an offset) a client of the router, as the
    // daemons are.
    let settings = if via_router {
        dyad_bus::ZenohSettings::client_of("127.0.0.1", port)
    } else {
        dyad_bus::ZenohSettings::connect_to(port)
    };
    // Stand-ins for partners: linked as partners are (low_latency).
    let settings = dyad_bus::ZenohSettings {
        low_latency: true,
        ..settings
    };
    let session = dyad_bus::open(&settings).await?;
    let t = Id::team(name.to_string())?;
    let mut commands = dyad_bus::subscribe::<GainCommand>(
        &session,
        &keys::all_partner_gains(&t),
        Arc::new(RejectCounters::new()),
    )
    .await?;
    let mut tokens = Vec::new();
    let mut publishers = Vec::new();
    for (id, _) in team {
        tokens.push(dyad_bus::declare_token(&session, &keys::alive(&t, id)).await?);
        publishers.push(
            dyad_bus::JsonPublisher::<PartnerState>::declare(&session, keys::partner_state(&t, id))
                .await?,
        );
    }
    // Until the coordinator is linked and planning (its grace): states at 100 Hz.
    let mut seq = 0u64;
    // Every partner's state now; the first at `strength0`; each naming the last command
    // it was sent applied.
    let publish_all = async |strength0: f64,
                             seq: u64,
                             applied: &BTreeMap<String, CommandRef>|
           -> Result<(), Error> {
        let now = dyad_proto::unix_now();
        for (i, ((id, s), p)) in team.iter().zip(&publishers).enumerate() {
            let strength = if i == 0 { strength0 } else { 1.0 };
            let applied = applied.get(id.as_str()).copied();
            p.put(&at(s, now, seq, strength, applied)).await?;
        }
        Ok(())
    };
    let mut applied = BTreeMap::new();
    let warm = Instant::now() + Duration::from_secs(3) + offset;
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    while Instant::now() < warm {
        tick.tick().await;
        seq += 1;
        publish_all(1.0, seq, &applied).await?;
    }
    while let Some(c) = commands.try_recv() {
        applied.insert(c.msg.target.clone(), c.msg.reference());
    }
    let cpu0 = cpu_seconds(pid).ok_or("the coordinator's /proc stat")?;
    let wall0 = Instant::now();
    let mut latencies = Vec::new();
    let budget = wall0 + NET_BUDGET;
    for k in 0..2 * weakenings {
        if k >= 4 && k % 2 == 0 && Instant::now() > budget {
            break;
        }
        let strength = if k % 2 == 0 { 0.5 } else { 1.0 };
        // The change, then states at 100 Hz until it is answered and 1 s has passed
        // (past the flapping window), at most `answer_within`.
        seq += 1;
        let sent = Instant::now();
        publish_all(strength, seq, &applied).await?;
        let mut answered = None;
        let settle = sent + Duration::from_secs(1);
        let until = sent + answer_within;
        while Instant::now() < until && (answered.is_none() || Instant::now() < settle) {
            tokio::select! {
                Some(c) = commands.recv() => {
                    answered.get_or_insert(c.arrived);
                    applied.insert(c.msg.target.clone(), c.msg.reference());
                }
                _ = tick.tick() => {
                    seq += 1;
                    publish_all(strength, seq, &applied).await?;
                }
            }
        }
        let answered = answered.ok_or(format!("no gain command for change {k}"))?;
        if strength == 0.5 {
            latencies.push(answered.saturating_duration_since(sent));
        }
    }
    let cpu = cpu_seconds(pid).ok_or("the coordinator's /proc stat")? - cpu0;
    drop(tokens);
    Ok(NetFigures {
        latencies,
        cpu_percent: 100.0 * cpu / wall0.elapsed().as_secs_f64(),
    })
}

/// Part 3: `teams` teams of `pair` on one bus (see the module's comment); each team's
/// figures, the first team's first.
pub(super) async fn teams_figures(
    pair: &[(Id, PartnerState)],
    teams: usize,
    weakenings: usize,
    answer_within: Duration,
) -> Result<Vec<NetFigures>, Error> {
    let dir = std::env::temp_dir().join(format!("dyad-scale-{}-teams-{teams}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let port = dyad_bus::free_local_port()?;
    let router = dir.join("router.toml");
    std::fs::write(
        &router,
        format!("[zenoh]\nmode = \"router\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\nconnect = []\n"),
    )?;
    let log = || std::env::var("DYAD_SCALE_LOG").unwrap_or_else(|_| "error".into());
    let spawn = |args: &[&std::ffi::OsStr]| {
        Command::new(env!("CARGO_BIN_EXE_dyad"))
            .args(args)
            .env("RUST_LOG", log())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
    };
    let mut children = vec![spawn(&[
        "router".as_ref(),
        "--config".as_ref(),
        router.as_os_str(),
    ])?];
    // The router is up once a session can connect to it.
    let up = Instant::now();
    loop {
        let client = dyad_bus::ZenohSettings::client_of("127.0.0.1", port);
        if dyad_bus::open(&client).await.is_ok() {
            break;
        }
        if up.elapsed() > Duration::from_secs(10) {
            return Err("the router did not come up".into());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut drivers = tokio::task::JoinSet::new();
    for k in 0..teams {
        let name = format!("scale-team-{k}");
        let config = coordinator_config(&dir, &name, port, true)?;
        let child = spawn(&[
            "coordinator".as_ref(),
            "--config".as_ref(),
            config.as_os_str(),
        ])?;
        let pid = child.id();
        children.push(child);
        let pair = pair.to_vec();
        // The teams' weaken/recover cycles (≥ 1 s each) spread over a second.
        let offset = Duration::from_secs_f64(k as f64 / teams as f64);
        drivers.spawn(async move {
            let daemon = Daemon {
                name: &name,
                port,
                via_router: true,
                pid,
            };
            let figures = drive(&pair, weakenings, answer_within, daemon, offset).await;
            (k, figures)
        });
    }
    let mut figures: Vec<(usize, NetFigures)> = Vec::new();
    let mut failure = None;
    while let Some(joined) = drivers.join_next().await {
        match joined {
            Ok((k, Ok(f))) => figures.push((k, f)),
            Ok((k, Err(e))) => failure = Some(format!("team {k}: {e}")),
            Err(e) => failure = Some(format!("a team's driver: {e}")),
        }
    }
    for c in &mut children {
        let _ = c.kill();
        let _ = c.wait();
    }
    let _ = std::fs::remove_dir_all(&dir);
    if let Some(f) = failure {
        return Err(f.into());
    }
    figures.sort_by_key(|(k, _)| *k);
    Ok(figures.into_iter().map(|(_, f)| f).collect())
}
