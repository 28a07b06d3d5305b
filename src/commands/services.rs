//! The long-running roles: `dyad sim`, `agent`, `coordinator`, `human`. Each reads its
//! config, logs to stderr (RUST_LOG, default info), runs until its work ends or SIGINT /
//! SIGTERM asks it to stop, and prints a one-line summary on stdout.

use std::fmt::Debug;
use std::future::Future;
use std::path::PathBuf;

use tokio::sync::watch;

use crate::error::CliError;
use crate::format::emit;

/// The scheduling a service's threads run under.
#[derive(clap::Args, Debug, Clone, Copy, Default)]
pub struct Realtime {
    /// Run every thread of the service (its control loop, Zenoh's and tokio's) under
    /// SCHED_FIFO at this priority (1–99), as an arm's real-time control PC runs its
    /// loop, so that ordinary processes on the host do not delay its ticks and messages.
    /// Needs CAP_SYS_NICE (root has it) or an RLIMIT_RTPRIO of at least PRIORITY;
    /// without either the service refuses to start. For real-time runs: a lock-step run
    /// at this priority can take both cores from every ordinary process.
    #[arg(long, value_name = "PRIORITY", value_parser = clap::value_parser!(u8).range(1..=99))]
    pub realtime_priority: Option<u8>,
}

impl Realtime {
    /// The flag as the command line gives it, for a child started with the same.
    pub(crate) fn args(self) -> Vec<String> {
        self.realtime_priority
            .map(|p| vec!["--realtime-priority".into(), p.to_string()])
            .unwrap_or_default()
    }

    /// Puts the calling thread under SCHED_FIFO at the priority, if one is given; the
    /// threads it starts afterwards inherit it (sched(7)), so this runs before the
    /// runtime and the Zenoh session exist.
    pub(crate) fn enter(self) -> Result<(), CliError> {
        let Some(priority) = self.realtime_priority else {
            return Ok(());
        };
        let param = libc::sched_param {
            sched_priority: i32::from(priority),
        };
        // SAFETY: sched_setscheduler(2) on the calling thread (pid 0) with a valid,
        // initialised sched_param; no memory is retained.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc != 0 {
            let e = std::io::Error::last_os_error();
            return Err(CliError::input(format!(
                "cannot run at real-time priority {priority} (SCHED_FIFO): {e}; it needs \
                 CAP_SYS_NICE (root has it) or an RLIMIT_RTPRIO of at least {priority} \
                 (ulimit -r); or leave out --realtime-priority"
            )));
        }
        tracing::info!(priority, "every thread under SCHED_FIFO");
        Ok(())
    }
}

#[derive(clap::Args, Debug)]
pub struct SimArgs {
    /// Scenario to simulate (the defaults: world "dyad", team from the scenario's name,
    /// peer on loopback connecting to the hub on tcp/127.0.0.1:7447).
    #[arg(long, required_unless_present = "config")]
    scenario: Option<PathBuf>,
    /// A simulator config file (config/sim/*.toml) instead.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Lockstep: each tick waits for every arm's torque (deterministic, faster than real
    /// time); otherwise real time.
    #[arg(long)]
    lockstep: bool,
    /// Write the reference point's deviation to this CSV file (t,dx,dy,dz,drx,dry,drz;
    /// s, m, rad, world axes) every 5 ms of sim time; overrides the config's `trace`.
    #[arg(long, value_name = "FILE")]
    trace: Option<PathBuf>,
    /// Record what the simulator's session hears to FILE.mcap for Foxglove
    /// (docs/usage.md §Recording a run): every message on the team's keys (`dyad/<team>/**`: partner
    /// states, gain commands, team status, events) and the simulator's own status (the
    /// reference point's deviation), as JSON with JSON Schemas; log time = receive time,
    /// publish time = `header.stamp` (sim time). The 1 kHz joint states and torques are
    /// not recorded. Every role may subscribe to `dyad/**`, so the secure mode's access
    /// control hides nothing from it. Overrides the config's `record`.
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
    #[command(flatten)]
    realtime: Realtime,
}

#[derive(clap::Args, Debug)]
pub struct CoordinatorArgs {
    /// The coordinator's config file (config/coordinator/*.toml).
    #[arg(long)]
    config: PathBuf,
    /// Record what the coordinator's session hears to FILE.mcap for Foxglove
    /// (docs/usage.md §Recording a run): every message on the team's keys (`dyad/<team>/**`: partner
    /// states, its own gain commands, team status and events) and, with `sim_world` in
    /// the config, the simulator's status (the reference point's deviation), as JSON with
    /// JSON Schemas; log time = receive time, publish time = `header.stamp`. Every role
    /// may subscribe to `dyad/**`, so the secure mode's access control hides nothing from
    /// it. Overrides the config's `record`.
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
    #[command(flatten)]
    realtime: Realtime,
}

#[derive(clap::Args, Debug)]
pub struct ConfigArgs {
    /// The service's config file (config/agents/*.toml, config/coordinator/*.toml,
    /// config/human/*.toml).
    #[arg(long)]
    config: PathBuf,
    #[command(flatten)]
    realtime: Realtime,
}

fn init_logs() {
    init_logs_at("info");
}

/// Logs to stderr at `level` unless `RUST_LOG` says otherwise.
pub(crate) fn init_logs_at(level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        // Zenoh's access control warns of "multiple network interfaces" on every QUIC
        // link; dyad's rules name certificates, never interfaces, so it does not apply.
        .unwrap_or_else(|_| {
            tracing_subscriber::EnvFilter::new(format!(
                "{level},zenoh::net::routing::interceptor::access_control=error"
            ))
        });
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Ctrl-C (SIGINT) or SIGTERM: how every long-running command is asked to stop.
pub(crate) async fn stop_requested() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
}

/// Runs a service future on a small runtime, with SIGINT/SIGTERM turned into its shutdown,
/// its threads under `realtime`'s scheduling.
pub(crate) fn serve<F, S, E>(
    name: &str,
    realtime: Realtime,
    body: impl FnOnce(watch::Receiver<bool>) -> F,
) -> Result<(), CliError>
where
    F: Future<Output = Result<S, E>>,
    S: Debug,
    E: std::fmt::Display,
{
    init_logs();
    realtime.enter()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| CliError::input(format!("cannot start the runtime: {e}")))?;
    rt.block_on(async {
        let (tx, rx) = watch::channel(false);
        tokio::spawn(async move {
            stop_requested().await;
            tracing::info!("stop requested");
            let _ = tx.send(true);
        });
        match body(rx).await {
            Ok(summary) => {
                emit(&format!("{name} done: {summary:?}"));
                Ok(())
            }
            Err(e) => Err(CliError::input(format!("{name}: {e}"))),
        }
    })
}

pub fn sim(args: SimArgs) -> Result<(), CliError> {
    let mut config = match (&args.config, &args.scenario) {
        (Some(c), _) => dyad_sim::SimConfig::load(c).map_err(|e| CliError::input(e.to_string()))?,
        (None, Some(s)) => {
            dyad_sim::SimConfig::new(s.clone()).map_err(|e| CliError::input(e.to_string()))?
        }
        (None, None) => return Err(CliError::input("give --scenario FILE or --config FILE")),
    };
    if let (Some(_), Some(s)) = (&args.config, &args.scenario) {
        config.scenario = s.clone();
    }
    if args.lockstep {
        config.lockstep = true;
    }
    if let Some(path) = args.trace {
        config.trace = Some(path);
    }
    if let Some(path) = args.record {
        config.record = Some(absolute(path));
    }
    serve("sim", args.realtime, |rx| dyad_sim::run(config, rx))
}

pub fn agent(args: ConfigArgs) -> Result<(), CliError> {
    let config =
        dyad_agent::AgentConfig::load(&args.config).map_err(|e| CliError::input(e.to_string()))?;
    serve("agent", args.realtime, |rx| dyad_agent::run(config, rx))
}

pub fn coordinator(args: CoordinatorArgs) -> Result<(), CliError> {
    let mut config = dyad_coordinator::CoordinatorConfig::load(&args.config)
        .map_err(|e| CliError::input(e.to_string()))?;
    if let Some(path) = args.record {
        config.record = Some(absolute(path));
    }
    serve("coordinator", args.realtime, |rx| {
        dyad_coordinator::run(config, rx)
    })
}

/// `path` against the working directory (a service may change directory later).
fn absolute(path: PathBuf) -> PathBuf {
    std::path::absolute(&path).unwrap_or(path)
}

pub fn human(args: ConfigArgs) -> Result<(), CliError> {
    let config =
        dyad_human::HumanConfig::load(&args.config).map_err(|e| CliError::input(e.to_string()))?;
    serve("human", args.realtime, |rx| dyad_human::run(config, rx))
}
