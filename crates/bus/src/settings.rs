//! How a dyad service joins the Zenoh network: a small, serde-readable settings block
//! with loopback defaults, or a full zenoh JSON5 file for anything it does not cover.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::BusError;

/// The port the default settings connect to: where the hub (the coordinator, the demo,
/// or a `zenohd`) listens. Zenoh's usual port.
pub const DEFAULT_PORT: u16 = 7447;

/// `tcp/127.0.0.1:<port>`: dyad's endpoints stay on loopback unless configured otherwise.
pub fn loopback_endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Zenoh's node roles.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Talks directly to other peers (dyad's embedded default).
    #[default]
    Peer,
    /// Talks through one router only.
    Client,
    /// Routes for others (what `zenohd` is).
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// The `[zenoh]` block of a service's TOML config.
///
/// Defaults: peer mode, listen on an ephemeral loopback port, connect to the hub on
/// `tcp/127.0.0.1:7447`, multicast scouting off (no UDP traffic leaves loopback, and no
/// stray session on the LAN joins), gossip on (peers that reach the hub learn of each
/// other and connect directly: peers do not forward for one another).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohSettings {
    pub mode: Mode,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447` (`:0` = any free port).
    pub listen: Vec<String>,
    /// Endpoints to connect to. A peer whose endpoint is not up yet retries in the
    /// background (1 s, then up to 4 s apart).
    pub connect: Vec<String>,
    /// UDP multicast discovery. Off: it would reach beyond loopback.
    pub multicast_scouting: bool,
    /// Gossip discovery through the peers already connected.
    pub gossip: bool,
    /// Zenoh's low-latency transport: a put is written to the socket by the caller, with
    /// no batching queue and no transmit thread in between (a loopback round trip of
    /// ~105 µs instead of ~145 µs on a 2-core machine). It replaces QoS priorities, so it
    /// turns QoS off; a link is low-latency only if both ends ask for it (others still
    /// connect, with the normal transport). Messages must fit one batch (64 kB).
    pub low_latency: bool,
    /// A full zenoh JSON5 configuration. When set it is the whole configuration, and
    /// the fields above must keep their defaults (one source of truth).
    pub config_file: Option<PathBuf>,
}

impl Default for ZenohSettings {
    fn default() -> ZenohSettings {
        ZenohSettings {
            mode: Mode::Peer,
            listen: vec![loopback_endpoint(0)],
            connect: vec![loopback_endpoint(DEFAULT_PORT)],
            multicast_scouting: false,
            gossip: true,
            low_latency: true,
            config_file: None,
        }
    }
}

impl ZenohSettings {
    /// A hub: listens on `tcp/127.0.0.1:<port>`, connects nowhere.
    pub fn listen_on(port: u16) -> ZenohSettings {
        ZenohSettings {
            listen: vec![loopback_endpoint(port)],
            connect: vec![],
            ..ZenohSettings::default()
        }
    }

    /// A spoke: connects to the hub on `tcp/127.0.0.1:<port>`, listens on a free port.
    pub fn connect_to(port: u16) -> ZenohSettings {
        ZenohSettings {
            connect: vec![loopback_endpoint(port)],
            ..ZenohSettings::default()
        }
    }

    /// Loads a full zenoh configuration file (JSON5, JSON or YAML by extension).
    pub fn from_json5_file(path: impl AsRef<Path>) -> Result<zenoh::Config, BusError> {
        let path = path.as_ref();
        zenoh::Config::from_file(path).map_err(|source| BusError::ConfigFile {
            path: path.to_path_buf(),
            source,
        })
    }

    /// The zenoh configuration these settings describe.
    pub fn to_config(&self) -> Result<zenoh::Config, BusError> {
        if let Some(path) = &self.config_file {
            let rest = ZenohSettings {
                config_file: None,
                ..self.clone()
            };
            if rest != ZenohSettings::default() {
                return Err(BusError::Config {
                    what: format!(
                        "config_file {} is set together with other zenoh settings; put them in the file",
                        path.display()
                    ),
                    source: "conflicting settings".into(),
                });
            }
            return ZenohSettings::from_json5_file(path);
        }
        let mut config = zenoh::Config::default();
        for (key, value) in [
            ("mode", to_json(&self.mode.as_str())),
            ("listen/endpoints", to_json(&self.listen)),
            ("connect/endpoints", to_json(&self.connect)),
            (
                "scouting/multicast/enabled",
                to_json(&self.multicast_scouting),
            ),
            ("scouting/gossip/enabled", to_json(&self.gossip)),
            // Two peers that learn of each other at once must not both connect: the two
            // opens refuse each other and leave them with no link at all (seen with the
            // low-latency transport when two agents start together). Only the one with
            // the greater id connects; on loopback each can reach the other.
            (
                "scouting/gossip/autoconnect_strategy",
                r#"{ peer: { to_peer: "greater-zid" } }"#.to_string(),
            ),
            ("transport/unicast/lowlatency", to_json(&self.low_latency)),
            ("transport/unicast/qos/enabled", to_json(&!self.low_latency)),
        ] {
            config
                .insert_json5(key, &value)
                .map_err(|source| BusError::Config {
                    what: format!("{key} = {value}"),
                    source,
                })?;
        }
        Ok(config)
    }
}

/// Opens a session with these settings.
pub async fn open(settings: &ZenohSettings) -> Result<zenoh::Session, BusError> {
    open_config(settings.to_config()?).await
}

/// Opens a session with a ready zenoh configuration.
pub async fn open_config(config: zenoh::Config) -> Result<zenoh::Session, BusError> {
    zenoh::open(config).await.map_err(BusError::Open)
}

/// A free TCP port on 127.0.0.1 (bound, read, released): for tests and the demo, which
/// pick the hub's port at run time. Another process could take it in between; on
/// loopback in a test that is rare enough.
pub fn free_local_port() -> Result<u16, BusError> {
    let listener = std::net::TcpListener::bind(("127.0.0.1", 0)).map_err(BusError::Io)?;
    Ok(listener.local_addr().map_err(BusError::Io)?.port())
}

/// JSON of the strings, lists and booleans settings hold (which cannot fail to serialise).
fn to_json<T: Serialize + ?Sized>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_loopback_peer_without_multicast() {
        let s = ZenohSettings::default();
        assert_eq!(s.mode, Mode::Peer);
        assert!(!s.multicast_scouting);
        assert!(s.listen.iter().all(|e| e.starts_with("tcp/127.0.0.1:")));
        assert!(s.connect.iter().all(|e| e.starts_with("tcp/127.0.0.1:")));
        let c = s.to_config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert!(
            c.get_json("listen/endpoints")
                .unwrap()
                .contains("tcp/127.0.0.1:0")
        );
    }

    #[test]
    fn settings_read_from_toml_like_json() {
        // Services read this block from TOML; serde sees the same shape from JSON.
        let s: ZenohSettings =
            serde_json::from_str(r#"{"mode": "client", "connect": ["tcp/127.0.0.1:9000"]}"#)
                .unwrap();
        assert_eq!(s.mode, Mode::Client);
        assert_eq!(s.connect, vec!["tcp/127.0.0.1:9000".to_string()]);
        assert_eq!(s.listen, ZenohSettings::default().listen);
        assert!(serde_json::from_str::<ZenohSettings>(r#"{"mdoe": "peer"}"#).is_err());
    }

    #[test]
    fn bad_endpoints_are_config_errors() {
        let s = ZenohSettings {
            listen: vec!["not an endpoint".into()],
            ..ZenohSettings::default()
        };
        let e = s.to_config().unwrap_err();
        assert!(matches!(e, BusError::Config { .. }), "{e}");
        assert!(e.to_string().contains("listen/endpoints"), "{e}");
    }

    #[test]
    fn config_file_is_loaded_and_exclusive() {
        let dir = std::env::temp_dir().join(format!("dyad-bus-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("z.json5");
        std::fs::write(
            &path,
            r#"{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] },
                 scouting: { multicast: { enabled: false } } }"#,
        )
        .unwrap();
        let s = ZenohSettings {
            config_file: Some(path.clone()),
            ..ZenohSettings::default()
        };
        let c = s.to_config().unwrap();
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        let both = ZenohSettings {
            config_file: Some(path.clone()),
            gossip: false,
            ..ZenohSettings::default()
        };
        assert!(matches!(
            both.to_config().unwrap_err(),
            BusError::Config { .. }
        ));
        let missing = ZenohSettings::from_json5_file(dir.join("nope.json5")).unwrap_err();
        assert!(matches!(missing, BusError::ConfigFile { .. }), "{missing}");
        std::fs::write(&path, "{ mode: ").unwrap();
        assert!(ZenohSettings::from_json5_file(&path).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_shipped_peer_file_is_the_embedded_default() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/zenoh/peer.json5");
        let file = ZenohSettings::from_json5_file(path).unwrap();
        let ours = ZenohSettings::connect_to(DEFAULT_PORT).to_config().unwrap();
        for key in [
            "mode",
            "listen/endpoints",
            "connect/endpoints",
            "scouting/multicast/enabled",
            "scouting/gossip/enabled",
            "scouting/gossip/autoconnect_strategy",
            "transport/unicast/lowlatency",
            "transport/unicast/qos/enabled",
        ] {
            assert_eq!(
                file.get_json(key).unwrap(),
                ours.get_json(key).unwrap(),
                "{key}"
            );
        }
    }

    #[test]
    fn low_latency_can_be_turned_off() {
        let s: ZenohSettings = serde_json::from_str(r#"{"low_latency": false}"#).unwrap();
        let c = s.to_config().unwrap();
        assert_eq!(c.get_json("transport/unicast/lowlatency").unwrap(), "false");
        assert_eq!(c.get_json("transport/unicast/qos/enabled").unwrap(), "true");
    }

    #[test]
    fn free_port_is_nonzero() {
        assert_ne!(free_local_port().unwrap(), 0);
    }
}
