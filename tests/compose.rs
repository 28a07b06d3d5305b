//! compose.yaml and config/ agree: every file named exists, every command is a real
//! `dyad` subcommand, every service config parses. (No Docker engine runs here.)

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

fn load(sub: &str, path: &Path) {
    let ok = match sub {
        "coordinator" => dyad_coordinator::CoordinatorConfig::load(path)
            .map(|_| ())
            .map_err(|e| e.to_string()),
        "agent" => dyad_agent::AgentConfig::load(path)
            .map(|_| ())
            .map_err(|e| e.to_string()),
        "sim" => dyad_sim::SimConfig::load(path)
            .map(|_| ())
            .map_err(|e| e.to_string()),
        "human" => dyad_human::HumanConfig::load(path)
            .map(|_| ())
            .map_err(|e| e.to_string()),
        other => Err(format!("unexpected role {other}")),
    };
    assert!(ok.is_ok(), "{}: {:?}", path.display(), ok);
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
