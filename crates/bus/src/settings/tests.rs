use super::*;

#[test]
fn a_free_local_port_is_free_for_tcp_and_udp() {
    let port = free_local_port().unwrap();
    std::net::TcpListener::bind(("127.0.0.1", port)).expect("free for TCP");
    std::net::UdpSocket::bind(("127.0.0.1", port)).expect("free for UDP");
}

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
        serde_json::from_str(r#"{"mode": "client", "connect": ["tcp/127.0.0.1:9000"]}"#).unwrap();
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
fn low_latency_is_off_unless_asked_for() {
    let c = ZenohSettings::default().to_config().unwrap();
    assert_eq!(c.get_json("transport/unicast/lowlatency").unwrap(), "false");
    assert_eq!(c.get_json("transport/unicast/qos/enabled").unwrap(), "true");
    let s: ZenohSettings = serde_json::from_str(r#"{"low_latency": true}"#).unwrap();
    let c = s.to_config().unwrap();
    assert_eq!(c.get_json("transport/unicast/lowlatency").unwrap(), "true");
    assert_eq!(
        c.get_json("transport/unicast/qos/enabled").unwrap(),
        "false"
    );
}

/// Every team service asks for low-latency links, in both deployments, and the
/// observer does not: an observer that stops reading must not block their puts.
#[test]
fn the_observer_alone_keeps_the_normal_transport() {
    use dyad_certs::Role;
    let id = |s: &str| dyad_proto::Id::new(s).unwrap();
    for deployment in [Deployment::mesh(7447), Deployment::loopback_router(7447)] {
        for (role, wanted) in [
            (Role::Simulator(id("sim")), true),
            (Role::Partner(id("left")), true),
            (Role::Router, true),
            (Role::Coordinator(id("coordinator")), true),
            (Role::Observer, false),
        ] {
            if let Some(s) = deployment.settings(&role) {
                assert_eq!(s.low_latency, wanted, "{role:?} in {deployment:?}");
            }
        }
    }
}

/// Outside the kernel's ephemeral range, where no socket bound to port 0 can take it.
#[test]
fn a_free_local_port_is_below_the_ephemeral_range() {
    let port = free_local_port().unwrap();
    assert!(FIXED_PORTS.contains(&port), "{port}");
    assert!(port < ephemeral_low(), "{port}");
}

fn temp(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dyad-bus-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn the_secure_mode_checks_the_credentials_before_a_session() {
    let dir = temp("secure");
    dyad_certs::init(&dir, &dyad_certs::InitOptions::default()).unwrap();
    let secure = ZenohSettings::connect_to(7447).with_tls(&dir, None);
    // Plain endpoints become QUIC ones, and the TLS and ACL blocks are there.
    let c = secure.to_config_as(Some("left")).unwrap();
    assert!(
        c.get_json("connect/endpoints")
            .unwrap()
            .contains("quic/127.0.0.1:7447")
    );
    assert!(
        c.get_json("access_control/enabled")
            .unwrap()
            .contains("true")
    );
    assert!(
        c.get_json("transport/link/tls/connect_certificate")
            .unwrap()
            .contains("left.pem")
    );
    // Whose certificate: the service's own, and one of the team.
    let e = secure.to_config_as(None).unwrap_err().to_string();
    assert!(e.contains("tls.identity"), "{e}");
    let e = secure
        .to_config_as(Some("stranger"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no role \"stranger\""), "{e}");
    let mine = ZenohSettings::connect_to(7447).with_tls(&dir, Some("left".into()));
    let e = mine.to_config_as(Some("right")).unwrap_err().to_string();
    assert!(e.contains("not this service's id"), "{e}");
    // A missing key refuses to start, naming the file.
    std::fs::remove_file(dir.join("right.key")).unwrap();
    let e = secure.to_config_as(Some("right")).unwrap_err().to_string();
    assert!(e.contains("right.key"), "{e}");
    // A plain endpoint in the secure mode is refused.
    let plain = ZenohSettings {
        connect: vec!["tcp/127.0.0.1:7447".into()],
        ..secure.clone()
    };
    let e = plain.to_config_as(Some("left")).unwrap_err().to_string();
    assert!(e.contains("plain TCP"), "{e}");
    // Another team's CA: the same identity from a second set is not issued by ours.
    let other = temp("other");
    dyad_certs::init(&other, &dyad_certs::InitOptions::default()).unwrap();
    std::fs::copy(other.join("left.pem"), dir.join("left.pem")).unwrap();
    std::fs::copy(other.join("left.key"), dir.join("left.key")).unwrap();
    let e = secure.to_config_as(Some("left")).unwrap_err().to_string();
    assert!(e.contains("left.pem") && e.contains("not issued by"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&other);
}

#[test]
fn role_files_open_as_they_are_written() {
    let dir = temp("roles");
    dyad_certs::init(&dir, &dyad_certs::InitOptions::default()).unwrap();
    let written = write_role_configs(&dir, &Deployment::mesh(7500)).unwrap();
    let names: Vec<String> = written
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "coordinator.json5",
            "sim.json5",
            "left.json5",
            "right.json5",
            "observer.json5"
        ]
    );
    for path in &written {
        let c = ZenohSettings::from_json5_file(path).unwrap();
        assert!(
            c.get_json("transport/link/tls/enable_mtls")
                .unwrap()
                .contains("true")
        );
    }
    let coordinator = ZenohSettings::from_json5_file(&written[0]).unwrap();
    assert!(
        coordinator
            .get_json("listen/endpoints")
            .unwrap()
            .contains("quic/127.0.0.1:7500")
    );
    // Written once: a second call refuses to overwrite.
    assert!(write_role_configs(&dir, &Deployment::mesh(7500)).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn router_deployment_files_make_clients_of_a_router_that_enforces_the_rules() {
    let dir = temp("router-roles");
    dyad_certs::init(&dir, &dyad_certs::InitOptions::default()).unwrap();
    let deployment = Deployment {
        listen: "0.0.0.0".into(),
        router: Some("router".into()),
        paths_as: Some("/etc/dyad/certs".into()),
        ..Deployment::mesh(7501)
    };
    let written = write_role_configs(&dir, &deployment).unwrap();
    assert_eq!(written.len(), 6, "{written:?}");
    let c = ZenohSettings::from_json5_file(dir.join("router.json5")).unwrap();
    assert_eq!(c.get_json("mode").unwrap(), "\"router\"");
    assert!(
        c.get_json("listen/endpoints")
            .unwrap()
            .contains("quic/0.0.0.0:7501")
    );
    // The router holds the role table: left may put only its own state.
    let acl = c.get_json("access_control").unwrap();
    assert!(
        acl.contains("partner-left-put") && acl.contains("\"deny\""),
        "{acl}"
    );
    assert!(
        c.get_json("transport/link/tls/root_ca_certificate")
            .unwrap()
            .contains("/etc/dyad/certs/ca.pem")
    );
    // A client connects to the router by name and accepts only what it forwards.
    let c = ZenohSettings::from_json5_file(dir.join("left.json5")).unwrap();
    assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
    assert!(
        c.get_json("connect/endpoints")
            .unwrap()
            .contains("quic/router:7501")
    );
    let acl = c.get_json("access_control").unwrap();
    assert!(
        acl.contains("from-router") && !acl.contains("partner-left-put"),
        "{acl}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
