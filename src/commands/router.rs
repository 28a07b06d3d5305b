//! `dyad router --config FILE`: Zenoh's own router (the zenoh crate in router mode, what
//! `zenohd` runs) for services that are its clients, across machines or on one. In the
//! secure mode it presents the `router` certificate and enforces the team's access
//! control on what each client sends (`dyad certs init --router HOST` writes its
//! `router.json5`), so its clients need trust only it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use dyad_bus::{Mode, ZenohSettings};
use tokio::sync::watch;

use crate::error::CliError;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The router's config: a Zenoh file (`.json5`/`.json`/`.yaml`, e.g. the
    /// `router.json5` of `dyad certs init --router HOST`, or config/zenoh/router.json5),
    /// or a TOML file with a `[zenoh]` table as the other services take (`mode =
    /// "router"`, and `[zenoh.tls] certs = "DIR"` for the secure mode).
    #[arg(long)]
    config: PathBuf,
    #[command(flatten)]
    realtime: super::services::Realtime,
}

/// A TOML router config: only its zenoh settings.
#[derive(serde::Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct RouterToml {
    zenoh: ZenohSettings,
}

/// What the router did, printed when it stops.
#[derive(Debug)]
#[allow(dead_code)] // read through Debug
pub struct RouterSummary {
    uptime_s: f64,
}

fn settings(path: &Path) -> Result<ZenohSettings, CliError> {
    let is_toml = path.extension().is_some_and(|e| e == "toml");
    if !is_toml {
        return Ok(ZenohSettings {
            config_file: Some(path.to_path_buf()),
            ..ZenohSettings::default()
        });
    }
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
    let parsed: RouterToml =
        toml::from_str(&text).map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
    if parsed.zenoh.mode != Mode::Router {
        return Err(CliError::input(format!(
            "{}: zenoh.mode must be \"router\"",
            path.display()
        )));
    }
    Ok(parsed.zenoh)
}

pub fn run(args: Args) -> Result<(), CliError> {
    let settings = settings(&args.config)?;
    super::services::serve("router", args.realtime, |rx| serve(settings, rx))
}

async fn serve(
    settings: ZenohSettings,
    mut shutdown: watch::Receiver<bool>,
) -> Result<RouterSummary, String> {
    let config = settings
        .to_config_as(Some(dyad_certs::ROUTER))
        .map_err(|e| e.to_string())?;
    let mode = config.get_json("mode").unwrap_or_default();
    if mode.trim_matches('"') != "router" {
        return Err(format!("the zenoh config's mode is {mode}, not \"router\""));
    }
    let listen = config.get_json("listen/endpoints").unwrap_or_default();
    let secure = config
        .get_json("access_control/enabled")
        .is_ok_and(|v| v == "true");
    let started = Instant::now();
    let session = dyad_bus::open_config(config)
        .await
        .map_err(|e| e.to_string())?;
    tracing::info!(zid = %session.zid(), listen = %listen, access_control = secure, "router up");
    if !secure {
        tracing::warn!("no access control: the router forwards whatever any client sends");
    }
    while !*shutdown.borrow() {
        if shutdown.changed().await.is_err() {
            break;
        }
    }
    session.close().await.map_err(|e| e.to_string())?;
    Ok(RouterSummary {
        uptime_s: started.elapsed().as_secs_f64(),
    })
}
