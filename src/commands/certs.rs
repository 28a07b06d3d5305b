//! `dyad certs init DIR`: the team's CA and one certificate per role, for Zenoh's mutual
//! TLS and access control ("Trust on the bus").

use std::path::{Path, PathBuf};

use dyad_certs::{CredentialSet, DEFAULT_DAYS, InitOptions, Role, Roster, format_utc};
use dyad_proto::Id;

use crate::error::CliError;

#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Create a team CA and one certificate per role in DIR: the coordinator, the
    /// simulator, each partner, a read-only observer and a router. Each certificate's
    /// common name is the service's id, which Zenoh's access control matches. Refuses to
    /// touch a directory that already holds any of these files.
    Init(InitArgs),
}

#[derive(clap::Args, Debug)]
pub struct InitArgs {
    /// Directory to write into (created if absent): ca.pem, ca.key, roster.json and
    /// <id>.pem + <id>.key per role. Private keys are created with mode 0600.
    dir: PathBuf,
    /// The team's name: the `dyad/<team>/…` keys the certificates are allowed on, and
    /// the certificates' organisation ("dyad <team>").
    #[arg(long, default_value = "two-pandas", value_name = "T")]
    team: String,
    /// The simulated world's name: the `dyad/sim/<world>/…` keys of the simulator and
    /// of the arms' torques.
    #[arg(long, default_value = "dyad", value_name = "W")]
    world: String,
    /// The coordinator's id: the common name of its certificate, the only one allowed
    /// to send gain commands.
    #[arg(long, default_value = "coordinator", value_name = "ID")]
    coordinator: String,
    /// The simulator's id: the common name of its certificate.
    #[arg(long, default_value = "sim", value_name = "ID")]
    simulator: String,
    /// A partner's id (arm agent or human service), repeated for each partner; each may
    /// publish only its own state, torque, token and config. Default: left and right.
    #[arg(long = "partner", value_name = "ID")]
    partners: Vec<String>,
    /// Validity of the CA and the certificates, in days from now.
    #[arg(long, default_value_t = DEFAULT_DAYS, value_name = "N")]
    days: u32,
    /// An extra subject alternative name for every certificate, repeated as needed: a
    /// host name or an IP address the services are reached at. `localhost` and
    /// 127.0.0.1 are always included; Zenoh checks the name it connects to against them.
    #[arg(long = "san", value_name = "NAME")]
    sans: Vec<String>,
    /// The hub's port in the per-role Zenoh files (`<id>.json5`): the coordinator (or,
    /// with --router, the router) listens on quic/<--listen>:PORT (UDP), the others
    /// connect there.
    #[arg(long, default_value_t = dyad_bus::DEFAULT_PORT, value_name = "PORT")]
    port: u16,
    /// Every service a client of a Zenoh router reached at HOST (`dyad router --config
    /// DIR/router.json5`, or zenohd -c): the router enforces the access control, the
    /// clients accept only what it forwards. Also writes router.json5. Without it the
    /// services are peers of the coordinator on loopback, each enforcing it. The router's
    /// certificate must carry HOST (it does for localhost and 127.0.0.1; else --san HOST).
    #[arg(long, value_name = "HOST")]
    router: Option<String>,
    /// The address the coordinator (or the router) listens on in its Zenoh file: 0.0.0.0
    /// for a router in a container.
    #[arg(long, default_value = "127.0.0.1", value_name = "ADDR")]
    listen: String,
    /// Name the credentials in the Zenoh files as MOUNT/<file> instead of DIR's own path:
    /// where DIR will be mounted in the containers that use them (compose.yaml mounts
    /// its credentials at /etc/dyad/certs).
    #[arg(long, value_name = "MOUNT")]
    paths_as: Option<PathBuf>,
}

pub fn run(command: Command) -> Result<(), CliError> {
    match command {
        Command::Init(args) => init(args),
    }
}

fn init(args: InitArgs) -> Result<(), CliError> {
    let id = |what: &str, s: &str| {
        Id::new(s).map_err(|r| CliError::input(format!("--{what} {s:?}: {}", r.detail)))
    };
    let partners = if args.partners.is_empty() {
        Roster::default().partners
    } else {
        args.partners
            .iter()
            .map(|p| id("partner", p))
            .collect::<Result<_, _>>()?
    };
    let roster = Roster {
        team: id("team", &args.team)?,
        world: id("world", &args.world)?,
        coordinator: id("coordinator", &args.coordinator)?,
        simulator: id("simulator", &args.simulator)?,
        partners,
    };
    let options = InitOptions {
        roster,
        days: args.days,
        extra_sans: args.sans.clone(),
        valid_from: None,
    };
    let set = dyad_certs::init(&args.dir, &options)?;
    let deployment = dyad_bus::Deployment {
        port: args.port,
        listen: args.listen.clone(),
        router: args.router.clone(),
        paths_as: args.paths_as.clone(),
    };
    let configs = dyad_bus::write_role_configs(&args.dir, &deployment)
        .map_err(|e| CliError::input(e.to_string()))?;
    print!("{}", summary(&set, &options));
    let place = match &args.router {
        Some(host) => format!(
            "clients of the router at quic/{host}:{}, which enforces access control",
            args.port
        ),
        None => format!(
            "peers enforcing access control, hub on quic/{}:{}",
            args.listen, args.port
        ),
    };
    println!(
        "zenoh configurations (mutual TLS over QUIC; {place}): {}",
        configs
            .iter()
            .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

/// What `init` wrote, for the operator: one line per role (CN and files), the validity,
/// and where the observer's credential is. Extend here when more files are written.
fn summary(set: &CredentialSet, options: &InitOptions) -> String {
    let dir = std::path::absolute(&set.dir).unwrap_or_else(|_| set.dir.clone());
    let name = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let roster = &set.roster;
    let mut out = format!(
        "wrote credentials of team {} (world {}) to {}\n",
        roster.team,
        roster.world,
        dir.display()
    );
    out.push_str(&format!(
        "  {:<12} {:<22} {}, {}  (keep ca.key off the robots)\n",
        "CA",
        format!("CN=dyad {} CA", roster.team),
        name(&set.ca_cert),
        name(&set.ca_key)
    ));
    for c in &set.credentials {
        out.push_str(&format!(
            "  {:<12} {:<22} {}, {}\n",
            c.role.kind(),
            format!("CN={}", c.common_name),
            name(&c.paths.cert),
            name(&c.paths.key)
        ));
    }
    out.push_str(&format!(
        "  {:<12} {:<22} {}\n",
        "roster",
        "",
        name(&set.roster_file)
    ));
    out.push_str(&format!(
        "valid from {} to {} ({} days)\n",
        format_utc(set.not_before),
        format_utc(set.not_after),
        options.days
    ));
    let mut sans = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    sans.extend(options.extra_sans.iter().map(|s| s.trim().to_string()));
    sans.dedup();
    out.push_str(&format!("subject alternative names: {}\n", sans.join(", ")));
    let observer = dyad_certs::IdentityPaths::in_dir(&dir, &Role::Observer);
    out.push_str(&format!(
        "the observer's credential (may subscribe and query, never publish) is {}.*\n",
        observer.cert.with_extension("").display()
    ));
    out
}
