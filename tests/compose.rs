//! compose.yaml and config/ agree: every file named exists, every command is a real
//! `dyad` subcommand, every service config parses, the credentials compose makes are
//! the ones the shipped router config and the services' configs name. (No Docker engine
//! runs here.)

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn compose_commands_and_configs_exist() {
    let text = std::fs::read_to_string(root().join("compose.yaml")).expect("compose.yaml");
    let mut commands = 0;
    for line in text.lines().map(str::trim) {
        if let Some(list) = line.strip_prefix("command:") {
            let argv: Vec<String> = serde_json::from_str(list.trim()).expect("a JSON list command");
            if argv.first().map(String::as_str) != Some("dyad") {
                continue;
            }
            commands += 1;
            let sub = &argv[1];
            let help = Command::new(env!("CARGO_BIN_EXE_dyad"))
                .args([sub.as_str(), "--help"])
                .output()
                .expect("dyad runs");
            assert!(help.status.success(), "`dyad {sub}` is not a subcommand");
            let config = argv
                .iter()
                .position(|a| a == "--config")
                .map(|i| root().join(&argv[i + 1]))
                .expect("a --config");
            assert!(config.exists(), "{} is missing", config.display());
            load(sub, &config);
        }
        if let Some(volume) = line.strip_prefix("- ./") {
            let host = volume.split(':').next().expect("a host path");
            assert!(root().join(host).exists(), "{host} is missing");
        }
    }
    assert!(commands >= 4, "coordinator, two agents and the simulator");
    assert!(root().join("Dockerfile").exists());
}

/// Loads a service config; its id and zenoh settings.
fn load(sub: &str, path: &Path) -> (String, dyad_bus::ZenohSettings) {
    let ok = match sub {
        "coordinator" => dyad_coordinator::CoordinatorConfig::load(path)
            .map(|c| (c.id, c.zenoh))
            .map_err(|e| e.to_string()),
        "agent" => dyad_agent::AgentConfig::load(path)
            .map(|c| (c.id, c.zenoh))
            .map_err(|e| e.to_string()),
        "sim" => dyad_sim::SimConfig::load(path)
            .map(|c| (dyad_sim::SIM_ID.to_string(), c.zenoh))
            .map_err(|e| e.to_string()),
        "human" => dyad_human::HumanConfig::load(path)
            .map(|c| (c.id, c.zenoh))
            .map_err(|e| e.to_string()),
        other => Err(format!("unexpected role {other}")),
    };
    ok.unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// compose.yaml's `certs` service, run here with its directory in a temporary one: the
/// router and client files it writes are the shipped config/zenoh/router.json5 and
/// client.json5 (same roster, same rules, same paths in the containers), and every
/// compose service's config opens with those credentials as its own identity.
#[test]
fn compose_credentials_match_the_shipped_router_config() {
    let text = std::fs::read_to_string(root().join("compose.yaml")).expect("compose.yaml");
    let mount = "/etc/dyad/certs";
    let init = text
        .lines()
        .filter_map(|l| l.trim().strip_prefix("command:"))
        .filter_map(|l| serde_json::from_str::<Vec<String>>(l.trim()).ok())
        .filter(|argv| argv.first().map(String::as_str) == Some("sh"))
        .find_map(|argv| {
            argv.last()
                .and_then(|script| script.split("|| ").nth(1))
                .map(str::to_string)
        })
        .expect("the certs service's `dyad certs init`");
    let dir = std::env::temp_dir().join(format!("dyad-compose-certs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // `dyad certs init MOUNT …`: written here instead; `--paths-as MOUNT` keeps naming
    // the files as the containers see them.
    let mut argv: Vec<String> = init.split_whitespace().map(str::to_string).collect();
    assert_eq!(argv[..4], ["dyad", "certs", "init", mount], "{init}");
    argv[3] = dir.display().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_dyad"))
        .args(&argv[1..])
        .output()
        .expect("dyad runs");
    assert!(
        out.status.success(),
        "{init}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for (made, shipped) in [
        ("router.json5", "router.json5"),
        ("observer.json5", "client.json5"),
    ] {
        let made = std::fs::read_to_string(dir.join(made)).expect("written");
        let shipped_text =
            std::fs::read_to_string(root().join("config/zenoh").join(shipped)).expect("shipped");
        assert_eq!(
            made, shipped_text,
            "config/zenoh/{shipped} is not what compose's `dyad certs init` writes: regenerate it with `{init} ` into a scratch directory"
        );
    }
    // Every compose service: its identity is in the roster, its certificate valid, and
    // its client settings build (TLS, the client's access control) with these files.
    for line in text.lines().map(str::trim) {
        let Some(list) = line.strip_prefix("command:") else {
            continue;
        };
        let argv: Vec<String> = serde_json::from_str(list.trim()).expect("a JSON list command");
        if argv.first().map(String::as_str) != Some("dyad") {
            continue;
        }
        let config = argv
            .iter()
            .position(|a| a == "--config")
            .map(|i| root().join(&argv[i + 1]))
            .expect("a --config");
        let (id, mut zenoh) = load(&argv[1], &config);
        let tls = zenoh
            .tls
            .as_mut()
            .unwrap_or_else(|| panic!("{}: no [zenoh.tls]: compose runs secure", config.display()));
        assert_eq!(tls.certs, Path::new(mount), "{}", config.display());
        tls.certs = dir.clone();
        assert_eq!(zenoh.mode, dyad_bus::Mode::Client, "{}", config.display());
        let json = zenoh
            .to_json(Some(&id))
            .unwrap_or_else(|e| panic!("{}: {e}", config.display()));
        assert_eq!(
            json["access_control"]["subjects"][0]["id"], "router",
            "{json}"
        );
        assert!(
            json["connect"]["endpoints"][0]
                .as_str()
                .is_some_and(|e| e.starts_with("quic/router:")),
            "{json}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn shipped_service_configs_parse() {
    for (sub, dir) in [
        ("agent", "agents"),
        ("coordinator", "coordinator"),
        ("sim", "sim"),
        ("human", "human"),
    ] {
        for entry in std::fs::read_dir(root().join("config").join(dir)).expect("config dir") {
            let path = entry.expect("entry").path();
            if path.extension().is_some_and(|e| e == "toml") {
                load(sub, &path);
            }
        }
    }
    for f in ["peer.json5", "client.json5", "router.json5"] {
        dyad_bus::ZenohSettings::from_json5_file(root().join("config/zenoh").join(f)).expect(f);
    }
}
