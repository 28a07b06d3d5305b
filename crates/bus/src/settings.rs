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
    ///
    /// Off by default, and on for the services of a team (simulator, partners,
    /// coordinator, router: [`Deployment::settings`], the shipped service configs), never
    /// for an observer (`dyad status`, recordings, tests): on a low-latency link a peer
    /// that stops reading blocks every put to it in the caller, whatever its congestion
    /// control — a `dyad status` stopped with SIGSTOP froze both agents' control loops for
    /// 2.3 s (2310 ticks with a repeated torque) while it asked for low latency too; as a
    /// normal-transport peer, stopped the same way, the longest run was 79–137 ticks.
    /// (The coordinator keeps it: with the coordinator on the normal transport, its
    /// partners' states stopped reaching it after a 3 s stop.)
    pub low_latency: bool,
    /// A full zenoh JSON5 configuration. When set it is the whole configuration, and
    /// the fields above must keep their defaults (one source of truth).
    pub config_file: Option<PathBuf>,
    /// The secure mode: mutual TLS with the team's certificates and Zenoh's access
    /// control ([`Tls`]). Every endpoint must then be `quic/…` (TLS 1.3 over QUIC, what
    /// dyad uses) or `tls/…`: nothing listens on plain TCP.
    pub tls: Option<Tls>,
}

/// Where a service's credentials are (`dyad certs init DIR`) and whose they are.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tls {
    /// The credential directory: `ca.pem`, `roster.json`, `<identity>.pem` / `.key`.
    pub certs: PathBuf,
    /// Whose certificate this service presents: by default the service's own id (a
    /// service refuses to start with another's).
    #[serde(default)]
    pub identity: Option<String>,
}

impl Default for ZenohSettings {
    fn default() -> ZenohSettings {
        ZenohSettings {
            mode: Mode::Peer,
            listen: vec![loopback_endpoint(0)],
            connect: vec![loopback_endpoint(DEFAULT_PORT)],
            multicast_scouting: false,
            gossip: true,
            low_latency: false,
            config_file: None,
            tls: None,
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

    /// A client of the router (or hub) at `tcp/<host>:<port>`: it listens nowhere.
    pub fn client_of(host: &str, port: u16) -> ZenohSettings {
        ZenohSettings {
            mode: Mode::Client,
            listen: vec![],
            connect: vec![format!("tcp/{host}:{port}")],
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

    /// The same settings over mutual TLS with the credentials in `certs`: every `tcp/`
    /// endpoint becomes `quic/` (same address, the UDP port of that number). Zenoh's QUIC
    /// link is TLS 1.3 configured by the same `transport.link.tls` block; its TLS-over-TCP
    /// link (`tls/`, also accepted) lost messages of a 1 kHz lock-step loop in our runs
    /// (proto/README.md, *Security*).
    pub fn with_tls(mut self, certs: impl Into<PathBuf>, identity: Option<String>) -> Self {
        let to_tls = |e: &String| match e.strip_prefix("tcp/") {
            Some(rest) => format!("quic/{rest}"),
            None => e.clone(),
        };
        self.listen = self.listen.iter().map(to_tls).collect();
        self.connect = self.connect.iter().map(to_tls).collect();
        self.tls = Some(Tls {
            certs: certs.into(),
            identity,
        });
        self
    }

    /// The zenoh configuration these settings describe (for a service with no id of its
    /// own: in the secure mode `tls.identity` must then be set).
    pub fn to_config(&self) -> Result<zenoh::Config, BusError> {
        self.to_config_as(None)
    }

    /// The zenoh configuration of service `id`: in the secure mode its credentials are
    /// checked first (present, valid now, from the team's CA, its own).
    pub fn to_config_as(&self, id: Option<&str>) -> Result<zenoh::Config, BusError> {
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
            let config = ZenohSettings::from_json5_file(path)?;
            check_file_credentials(path, &config)?;
            return Ok(config);
        }
        let tree = self.to_json(id)?;
        zenoh::Config::from_json5(&tree.to_string()).map_err(|source| BusError::Config {
            what: "the configuration built from the settings".into(),
            source,
        })
    }

    /// The configuration as a JSON tree (what [`ZenohSettings::to_config_as`] gives zenoh,
    /// and what `dyad certs init` writes as each role's JSON5 file). Each setting is
    /// checked by zenoh itself, so a bad one is reported with its key.
    pub fn to_json(&self, id: Option<&str>) -> Result<serde_json::Value, BusError> {
        // Not over a `tls/` link: zenoh 1.10's TLS-over-TCP link sometimes holds a message
        // (a lock-step demo's torque of tick k never reached the simulator while both
        // waited: 2 runs in 8 with the low-latency transport, 5 in 6 without). The secure
        // mode uses the QUIC link instead (`with_tls`), which kept every message.
        let low_latency = self.low_latency
            && !self
                .listen
                .iter()
                .chain(&self.connect)
                .any(|e| e.starts_with("tls/"));
        let mut pairs: Vec<(&str, serde_json::Value)> = vec![
            ("mode", serde_json::json!(self.mode.as_str())),
            ("listen/endpoints", serde_json::json!(self.listen)),
            ("connect/endpoints", serde_json::json!(self.connect)),
            (
                "scouting/multicast/enabled",
                serde_json::json!(self.multicast_scouting),
            ),
            ("scouting/gossip/enabled", serde_json::json!(self.gossip)),
            // Two peers that learn of each other at once must not both connect: the two
            // opens refuse each other and leave them with no link at all (seen with the
            // low-latency transport when two agents start together). Only the one with
            // the greater id connects; on loopback each can reach the other.
            (
                "scouting/gossip/autoconnect_strategy",
                serde_json::json!({ "peer": { "to_peer": "greater-zid" } }),
            ),
            (
                "transport/unicast/lowlatency",
                serde_json::json!(low_latency),
            ),
            (
                "transport/unicast/qos/enabled",
                serde_json::json!(!low_latency),
            ),
        ];
        if self.mode == Mode::Client {
            // A client has its router or nothing: wait for it a while (a service may
            // start before its router), then fail with the endpoint named, rather than
            // zenoh's default of one attempt.
            pairs.push((
                "connect/timeout_ms",
                serde_json::json!(CLIENT_CONNECT_TIMEOUT_MS),
            ));
        }
        if let Some(tls) = &self.tls {
            let (tls_block, acl) = secure_blocks(tls, id, self.mode)?;
            if let Some(plain) = self
                .listen
                .iter()
                .chain(&self.connect)
                .find(|e| !e.starts_with("tls/") && !e.starts_with("quic/"))
            {
                return Err(BusError::Config {
                    what: format!("endpoint {plain:?} in the secure mode"),
                    source: "every endpoint must be quic/… or tls/… (nothing listens on plain TCP)"
                        .into(),
                });
            }
            pairs.push(("transport/link/tls", tls_block));
            if let Some(acl) = acl {
                pairs.push(("access_control", acl));
            }
        }
        checked_tree(pairs)
    }
}

/// The TLS and access-control blocks of a secure session, after checking the
/// credentials of the identity it presents.
fn secure_blocks(
    tls: &Tls,
    id: Option<&str>,
    mode: Mode,
) -> Result<(serde_json::Value, Option<serde_json::Value>), BusError> {
    let identity = match (&tls.identity, id) {
        (Some(i), Some(id)) if i != id => {
            return Err(BusError::Credentials(format!(
                "tls.identity {i:?} is not this service's id {id:?}: a service presents its own certificate"
            )));
        }
        (Some(i), _) => i.as_str(),
        (None, Some(id)) => id,
        (None, None) => {
            return Err(BusError::Credentials(
                "tls.identity must name whose certificate to present".into(),
            ));
        }
    };
    let roster_path = tls.certs.join(dyad_certs::ROSTER_FILE);
    let roster =
        dyad_certs::Roster::load(&roster_path).map_err(|e| BusError::Credentials(e.to_string()))?;
    let role = roster
        .roles()
        .into_iter()
        .find(|r| r.common_name() == identity)
        .ok_or_else(|| {
            BusError::Credentials(format!(
                "{}: no role {identity:?} in the team {} (it has {})",
                roster_path.display(),
                roster.team,
                roster
                    .roles()
                    .iter()
                    .map(|r| r.common_name().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?;
    let paths = dyad_certs::IdentityPaths::in_dir(&absolute(&tls.certs), &role);
    dyad_certs::check_identity_as(&paths, &role, std::time::SystemTime::now())
        .map_err(|e| BusError::Credentials(e.to_string()))?;
    // Who enforces the role table: each peer of a mesh on what its links bring; the
    // router for its clients, which then take only what the router forwards. The
    // observer only reads: its own session guards nothing.
    let acl = match (&role, mode) {
        (dyad_certs::Role::Observer, _) => None,
        (_, Mode::Peer) => Some(dyad_certs::access_control(
            &roster,
            dyad_certs::Topology::Mesh,
        )),
        (_, Mode::Router) => Some(dyad_certs::access_control(
            &roster,
            dyad_certs::Topology::Router,
        )),
        (_, Mode::Client) => Some(dyad_certs::client_access_control(&roster)),
    };
    Ok((dyad_certs::tls_block(&paths), acl))
}

/// How long a client keeps trying to reach its router when it opens (ms).
const CLIENT_CONNECT_TIMEOUT_MS: i64 = 30_000;

/// How the per-role Zenoh files of [`write_role_configs`] join the services.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Deployment {
    /// The port of the hub (the coordinator, in a mesh) or of the router.
    pub port: u16,
    /// The address the hub or the router listens on (default loopback; `0.0.0.0` for a
    /// router in a container).
    pub listen: String,
    /// `Some(host)`: every service is a client of a Zenoh router reached at `host`, which
    /// enforces the access control (`router.json5` is written too). `None`: the services
    /// are peers of the coordinator on loopback, each enforcing it.
    pub router: Option<String>,
    /// Where the files name the credentials: `Some(mount)` writes `mount/<file>` for each
    /// (the directory as a container sees it); `None`, the directory's own absolute path.
    pub paths_as: Option<PathBuf>,
}

impl Deployment {
    /// Peers of the coordinator on `quic/127.0.0.1:<port>`.
    pub fn mesh(port: u16) -> Deployment {
        Deployment {
            port,
            listen: "127.0.0.1".into(),
            router: None,
            paths_as: None,
        }
    }

    /// Clients of a router on `quic/127.0.0.1:<port>`.
    pub fn loopback_router(port: u16) -> Deployment {
        Deployment {
            router: Some("127.0.0.1".into()),
            ..Deployment::mesh(port)
        }
    }

    /// The zenoh settings of `role` (before TLS), or `None` for a role that runs no
    /// session in this deployment (the router of a mesh).
    pub fn settings(&self, role: &dyad_certs::Role) -> Option<ZenohSettings> {
        let listen = vec![format!("tcp/{}:{}", self.listen, self.port)];
        let client = |host: &str| ZenohSettings::client_of(host, self.port);
        let settings = match (&self.router, role) {
            (None, dyad_certs::Role::Router) => return None,
            (None, dyad_certs::Role::Coordinator(_)) => ZenohSettings {
                listen,
                connect: vec![],
                ..ZenohSettings::default()
            },
            (None, dyad_certs::Role::Observer) => client("127.0.0.1"),
            (None, _) => ZenohSettings::connect_to(self.port),
            (Some(_), dyad_certs::Role::Router) => ZenohSettings {
                mode: Mode::Router,
                listen,
                connect: vec![],
                ..ZenohSettings::default()
            },
            (Some(host), _) => client(host),
        };
        // Every role that publishes for the team; an observer only reads, and on the
        // normal transport it cannot block their puts by not reading (low_latency).
        let low_latency = *role != dyad_certs::Role::Observer;
        Some(ZenohSettings {
            low_latency,
            ..settings
        })
    }
}

/// Writes `DIR/<role>.json5` for every role of the credentials in `dir` that runs a
/// session in `deployment`: the zenoh configuration of that role — mutual TLS with its
/// certificate, the access control its place in the deployment calls for, its
/// endpoints — which `zenoh.Config.from_file` opens in Python, `zenohd -c` opens for the
/// router, and a dyad service's `[zenoh] config_file` can name. Refuses to overwrite a
/// file.
pub fn write_role_configs(dir: &Path, deployment: &Deployment) -> Result<Vec<PathBuf>, BusError> {
    let dir = absolute(dir);
    let roster_path = dir.join(dyad_certs::ROSTER_FILE);
    let roster =
        dyad_certs::Roster::load(&roster_path).map_err(|e| BusError::Credentials(e.to_string()))?;
    let port = deployment.port;
    let mut written = Vec::new();
    for role in roster.roles() {
        let Some(settings) = deployment.settings(&role) else {
            continue;
        };
        let cn = role.common_name().to_string();
        let mut tree = settings
            .with_tls(&dir, Some(cn.clone()))
            .to_json(Some(&cn))?;
        if let (Some(mount), Some(block)) = (
            &deployment.paths_as,
            tree.pointer_mut("/transport/link/tls")
                .and_then(serde_json::Value::as_object_mut),
        ) {
            for value in block.values_mut() {
                let moved = value
                    .as_str()
                    .and_then(|v| Path::new(v).strip_prefix(&dir).ok())
                    .map(|file| mount.join(file).to_string_lossy().into_owned());
                if let Some(moved) = moved {
                    *value = serde_json::Value::String(moved);
                }
            }
        }
        let path = dir.join(format!("{}.json5", role.file_stem()));
        let place = match (&deployment.router, &role) {
            (Some(_), dyad_certs::Role::Router) => format!(
                "enforced here for every client; listening on quic/{}:{port}",
                deployment.listen
            ),
            (Some(host), _) => format!("the router at {host}:{port}, which enforces it"),
            (None, _) => format!("the hub (the coordinator) on port {port}"),
        };
        let guard = if role == dyad_certs::Role::Observer {
            "no access control of its own (it only reads)"
        } else {
            "the team's access control"
        };
        let text = format!(
            "// The zenoh configuration of {} {cn:?} of team {} (written by `dyad certs init`):\n// mutual TLS with {cn}.pem, {guard}, {place}.\n{}\n",
            role.kind(),
            roster.team,
            serde_json::to_string_pretty(&tree)
                .map_err(|e| BusError::Credentials(e.to_string()))?
        );
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| BusError::Credentials(format!("{}: {e}", path.display())))?;
        std::io::Write::write_all(&mut file, text.as_bytes())
            .map_err(|e| BusError::Credentials(format!("{}: {e}", path.display())))?;
        written.push(path);
    }
    Ok(written)
}

/// A zenoh file that configures TLS: its certificate, key and CA are checked as the
/// secure mode's are (present, valid now, the certificate from that CA, the key its own).
fn check_file_credentials(path: &Path, config: &zenoh::Config) -> Result<(), BusError> {
    let get = |key: &str| -> Option<PathBuf> {
        let v = config.get_json(&format!("transport/link/tls/{key}")).ok()?;
        serde_json::from_str::<Option<String>>(&v)
            .ok()
            .flatten()
            .map(PathBuf::from)
    };
    let (Some(ca), Some(cert), Some(key)) = (
        get("root_ca_certificate"),
        get("connect_certificate").or_else(|| get("listen_certificate")),
        get("connect_private_key").or_else(|| get("listen_private_key")),
    ) else {
        return Ok(());
    };
    dyad_certs::check_identity(
        &dyad_certs::IdentityPaths { ca, cert, key },
        std::time::SystemTime::now(),
    )
    .map(|_| ())
    .map_err(|e| BusError::Credentials(format!("{} names {e}", path.display())))
}

/// `p` made absolute against the working directory (zenoh opens the files later, maybe
/// from another directory).
fn absolute(p: &Path) -> PathBuf {
    if p.is_absolute() {
        return p.to_path_buf();
    }
    std::env::current_dir()
        .map(|d| d.join(p))
        .unwrap_or_else(|_| p.to_path_buf())
}

/// Opens a session with these settings.
pub async fn open(settings: &ZenohSettings) -> Result<zenoh::Session, BusError> {
    open_config(settings.to_config()?).await
}

/// How long a service waits for its session to close when it stops: zenoh's default
/// (10 s) waits for every link's graceful end, and a stopping service must be gone within
/// a second of Ctrl-C.
pub const CLOSE_TIMEOUT: std::time::Duration = std::time::Duration::from_millis(300);

/// Closes `session` within [`CLOSE_TIMEOUT`]; what went wrong is logged, not returned (the
/// service ends either way).
pub async fn close(session: &zenoh::Session) {
    match tokio::time::timeout(CLOSE_TIMEOUT, session.close()).await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::warn!(error = %e, "closing the zenoh session"),
        Err(_) => tracing::warn!(
            timeout_s = CLOSE_TIMEOUT.as_secs_f64(),
            "the zenoh session did not close in time"
        ),
    }
}

/// Opens the session of service `id` (in the secure mode, with its own certificate).
pub async fn open_as(settings: &ZenohSettings, id: &str) -> Result<zenoh::Session, BusError> {
    if let Some(tls) = &settings.tls {
        tracing::info!(identity = id, certs = %tls.certs.display(), "secure mode: mutual TLS and access control");
    }
    open_config(settings.to_config_as(Some(id))?).await
}

/// Opens a session with a ready zenoh configuration.
pub async fn open_config(config: zenoh::Config) -> Result<zenoh::Session, BusError> {
    zenoh::open(config).await.map_err(BusError::Open)
}

/// A port on 127.0.0.1 free for both TCP and UDP (bound, released): for tests and the
/// demo, which pick the hub's port at run time. Both, because the secure transport is
/// QUIC (UDP) and the insecure one TCP: a port free for TCP alone was once still held
/// for UDP, and the coordinator's QUIC listener failed with "address in use". Below the
/// kernel's ephemeral range (`ip_local_port_range`, 32768–60999 by default): a port from
/// that range is what the kernel hands every socket bound to port 0 (a client's QUIC
/// endpoint, an FCI link), and one did take the probed port before the coordinator bound
/// it in a full test run. Only another explicit pick can take it now.
pub fn free_local_port() -> Result<u16, BusError> {
    let (low, high) = (FIXED_PORTS.start, ephemeral_low().min(FIXED_PORTS.end));
    let span = u32::from(high.saturating_sub(low)).max(1);
    // A start that differs between processes picking at once.
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos())
        ^ std::process::id().wrapping_mul(2_654_435_761);
    let mut last = None;
    for k in 0..64u32 {
        let port = low + ((seed.wrapping_add(k.wrapping_mul(7919))) % span) as u16;
        let tcp = std::net::TcpListener::bind(("127.0.0.1", port));
        let udp = std::net::UdpSocket::bind(("127.0.0.1", port));
        match (tcp, udp) {
            (Ok(_), Ok(_)) => return Ok(port),
            (Err(e), _) | (_, Err(e)) => last = Some(e),
        }
    }
    Err(BusError::Io(last.unwrap_or_else(|| {
        std::io::Error::other("no port free for both TCP and UDP")
    })))
}

/// Where [`free_local_port`] picks: above the registered services' usual ports, below
/// the default ephemeral range.
const FIXED_PORTS: std::ops::Range<u16> = 20000..32768;

/// The low end of the kernel's ephemeral port range (Linux's default when it cannot be
/// read).
fn ephemeral_low() -> u16 {
    std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .filter(|low: &u16| *low > FIXED_PORTS.start)
        .unwrap_or(FIXED_PORTS.end)
}

/// The settings as one JSON tree, `a/b/c` keys nested; each value first checked by
/// Zenoh against its schema, so an error names the key.
fn checked_tree(pairs: Vec<(&str, serde_json::Value)>) -> Result<serde_json::Value, BusError> {
    let mut config = zenoh::Config::default();
    let mut tree = serde_json::json!({});
    for (key, value) in pairs {
        // Zenoh checks each value against its schema, so an error names the key.
        config
            .insert_json5(key, &value.to_string())
            .map_err(|source| BusError::Config {
                what: format!("{key} = {value}"),
                source,
            })?;
        let mut node = &mut tree;
        let parts: Vec<&str> = key.split('/').collect();
        for part in &parts[..parts.len() - 1] {
            node = node
                .as_object_mut()
                .map(|o| o.entry(part.to_string()).or_insert(serde_json::json!({})))
                .ok_or_else(|| BusError::Config {
                    what: key.to_string(),
                    source: "clashes with another setting".into(),
                })?;
        }
        if let (Some(o), Some(last)) = (node.as_object_mut(), parts.last()) {
            o.insert(last.to_string(), value);
        }
    }
    Ok(tree)
}

#[cfg(test)]
mod tests;
