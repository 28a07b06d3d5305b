//! End to end over real Zenoh TLS on loopback: sessions configured with `tls_block` and
//! `access_control(Mesh)` link only with holders of the team CA's certificates, and let
//! each identity do only what its role allows.
//!
//! `RUST_LOG=zenoh=debug` shows zenoh's side (handshake refusals, ACL decisions).

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use dyad_certs::{
    IdentityPaths, InitOptions, Role, Roster, Topology, access_control, client_access_control,
    init, tls_block,
};
use dyad_proto::{Id, keys};
use serde_json::{Value, json};
use zenoh::Wait;

const TEAM: &str = "two-pandas";
/// How long a message that should not arrive is waited for.
const QUIET: Duration = Duration::from_millis(1200);
/// How long a link or a message that should arrive may take.
const PATIENCE: Duration = Duration::from_secs(10);

fn id(s: &str) -> Id {
    Id::new(s).unwrap()
}

fn left() -> Role {
    Role::Partner(id("left"))
}

fn coordinator() -> Role {
    Role::Coordinator(id("coordinator"))
}

fn gains_key() -> String {
    keys::partner_gains(&id(TEAM), &id("left"))
}

/// A fresh credentials directory of the reference roster.
fn credentials(name: &str, options: InitOptions) -> PathBuf {
    static N: AtomicU32 = AtomicU32::new(0);
    let dir = std::env::temp_dir().join(format!(
        "dyad-certs-e2e-{name}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    init(&dir, &options).unwrap();
    dir
}

/// A port free on `ip` right now (bound, read, released).
fn free_port(ip: &str) -> u16 {
    TcpListener::bind((ip, 0))
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// How a test session presents itself.
enum Tls<'a> {
    /// `tls_block` of a credential: mutual TLS.
    Identity(&'a IdentityPaths),
    /// Trusts the CA but presents no certificate.
    Anonymous(&'a Path),
    /// No TLS configuration at all (for tcp links).
    None,
}

/// A peer session: multicast scouting off, listening and connecting where told.
async fn open(
    tls: Tls<'_>,
    acl: Option<Value>,
    listen: &[String],
    connect: &[String],
) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    let mut set = |key: &str, value: Value| {
        config
            .insert_json5(key, &value.to_string())
            .unwrap_or_else(|e| panic!("{key} = {value}: {e}"));
    };
    set("mode", json!("peer"));
    set("scouting/multicast/enabled", json!(false));
    set("listen/endpoints", json!(listen));
    set("connect/endpoints", json!(connect));
    // Peers keep retrying a refused link in the background (zenoh's peer defaults), so
    // a refused session is retried, and refused again, during the test.
    match tls {
        Tls::Identity(paths) => set("transport/link/tls", tls_block(paths)),
        Tls::Anonymous(ca) => set(
            "transport/link/tls",
            json!({
                "root_ca_certificate": ca.to_string_lossy(),
                "enable_mtls": false,
                "verify_name_on_connect": true,
            }),
        ),
        Tls::None => {}
    }
    if let Some(acl) = acl {
        set("access_control", acl);
    }
    zenoh::open(config).await.unwrap()
}

/// Waits until `session` has `n` peers; the time it took, or `None` after `within`.
async fn linked(session: &zenoh::Session, n: usize, within: Duration) -> Option<Duration> {
    let start = Instant::now();
    while start.elapsed() < within {
        if session.info().peers_zid().await.count() >= n {
            return Some(start.elapsed());
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    None
}

type Subscriber =
    zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// Puts `payload` on `key` every 100 ms until `sub` receives it or `within` passes: a
/// subscriber's declaration needs a moment to reach the publisher after the link is up.
async fn delivered(
    from: &zenoh::Session,
    key: &str,
    payload: &str,
    sub: &Subscriber,
    within: Duration,
) -> Option<Duration> {
    let start = Instant::now();
    while start.elapsed() < within {
        from.put(key, payload).await.unwrap();
        if let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_millis(100), sub.recv_async()).await
        {
            assert_eq!(sample.key_expr().as_str(), key);
            assert_eq!(sample.payload().try_to_string().unwrap(), payload);
            return Some(start.elapsed());
        }
    }
    None
}

/// Whatever `sub` has received by now.
fn drain(sub: &Subscriber) -> Vec<String> {
    let mut got = Vec::new();
    while let Ok(Some(sample)) = sub.try_recv() {
        got.push(format!(
            "{} on {}",
            sample.payload().try_to_string().unwrap(),
            sample.key_expr()
        ));
    }
    got
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_acl_admit_the_coordinator_only() {
    admit_the_coordinator_only("tls").await;
}

/// The same over Zenoh's QUIC link (TLS 1.3 with the same `transport.link.tls` block),
/// which dyad's secure mode uses: its certificates' common names are the ACL's subjects
/// too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quic_and_acl_admit_the_coordinator_only() {
    admit_the_coordinator_only("quic").await;
}

async fn admit_the_coordinator_only(link: &str) {
    zenoh::try_init_log_from_env();
    let ours = credentials("ours", InitOptions::default());
    let theirs = credentials("theirs", InitOptions::default());
    let roster = Roster::default();
    let acl = || Some(access_control(&roster, Topology::Mesh));
    let port = free_port("127.0.0.1");
    let at = vec![format!("{link}/127.0.0.1:{port}")];

    let left_paths = IdentityPaths::in_dir(&ours, &left());
    let left_session = open(Tls::Identity(&left_paths), acl(), &at, &[]).await;
    let gains = left_session.declare_subscriber(gains_key()).await.unwrap();

    // (1) The coordinator's identity: linked, and its gains arrive.
    let started = Instant::now();
    let coord_paths = IdentityPaths::in_dir(&ours, &coordinator());
    let coord = open(Tls::Identity(&coord_paths), acl(), &[], &at).await;
    let link = linked(&coord, 1, PATIENCE)
        .await
        .expect("coordinator never linked");
    let took = delivered(&coord, &gains_key(), "from coordinator", &gains, PATIENCE)
        .await
        .expect("the coordinator's gains never reached left");
    eprintln!(
        "coordinator: open+link {:?} (link {link:?} after open), first put delivered {took:?} after link",
        started.elapsed() - took
    );

    // (2) The observer's identity: linked, may listen (left's state reaches it), but its
    // gains are dropped by left's ingress check.
    let observer_paths = IdentityPaths::in_dir(&ours, &Role::Observer);
    let observer = open(Tls::Identity(&observer_paths), acl(), &[], &at).await;
    let link = linked(&observer, 1, PATIENCE)
        .await
        .expect("observer never linked");
    eprintln!("observer: linked {link:?} after open");
    let state_key = keys::partner_state(&id(TEAM), &id("left"));
    let watch = observer.declare_subscriber(&state_key).await.unwrap();
    delivered(&left_session, &state_key, "left state", &watch, PATIENCE)
        .await
        .expect("the observer may subscribe, yet left's state never reached it");
    let start = Instant::now();
    while start.elapsed() < QUIET {
        observer.put(gains_key(), "from observer").await.unwrap();
        observer.delete(gains_key()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(
        drain(&gains),
        Vec::<String>::new(),
        "the observer's gains got through"
    );

    // (3) The same role from another CA: no link, nothing arrives.
    let foreign_paths = IdentityPaths::in_dir(&theirs, &coordinator());
    let foreign = open(Tls::Identity(&foreign_paths), acl(), &[], &at).await;
    // (4) No certificate at all: over TLS trusting our CA, and over plain tcp.
    let anonymous = open(Tls::Anonymous(&left_paths.ca), None, &[], &at).await;
    let plain = open(Tls::None, None, &[], &[format!("tcp/127.0.0.1:{port}")]).await;
    let start = Instant::now();
    while start.elapsed() < QUIET {
        for (session, who) in [
            (&foreign, "foreign"),
            (&anonymous, "anonymous"),
            (&plain, "tcp"),
        ] {
            session
                .put(gains_key(), format!("from {who}"))
                .await
                .unwrap();
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for (session, who) in [
        (&foreign, "foreign"),
        (&anonymous, "anonymous"),
        (&plain, "tcp"),
    ] {
        assert_eq!(
            session.info().peers_zid().await.count(),
            0,
            "the {who} session got a link"
        );
    }
    // Left still has exactly the coordinator and the observer.
    assert_eq!(left_session.info().peers_zid().await.count(), 2);
    assert_eq!(drain(&gains), Vec::<String>::new());
    // And the coordinator still gets through afterwards.
    delivered(&coord, &gains_key(), "again", &gains, PATIENCE)
        .await
        .expect("the coordinator's link broke");

    for s in [foreign, anonymous, plain, observer, coord, left_session] {
        s.close().await.unwrap();
    }
    let _ = std::fs::remove_dir_all(&ours);
    let _ = std::fs::remove_dir_all(&theirs);
}

/// Liveliness tokens and queryables are checked too: the observer cannot pose as a
/// partner, neither with a token nor with a queryable.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_and_queryables_follow_the_roles() {
    zenoh::try_init_log_from_env();
    let dir = credentials("roles", InitOptions::default());
    let roster = Roster::default();
    let acl = || Some(access_control(&roster, Topology::Mesh));
    let team = id(TEAM);
    let port = free_port("127.0.0.1");
    let at = vec![format!("tls/127.0.0.1:{port}")];

    let coord_paths = IdentityPaths::in_dir(&dir, &coordinator());
    let coord = open(Tls::Identity(&coord_paths), acl(), &at, &[]).await;
    let left_paths = IdentityPaths::in_dir(&dir, &left());
    let left_session = open(Tls::Identity(&left_paths), acl(), &[], &at).await;
    let observer_paths = IdentityPaths::in_dir(&dir, &Role::Observer);
    let observer = open(Tls::Identity(&observer_paths), acl(), &[], &at).await;
    linked(&coord, 2, PATIENCE).await.expect("not both linked");

    // Left's own token and config; the observer pretends to be right.
    let _left_alive = left_session
        .liveliness()
        .declare_token(keys::alive(&team, &id("left")))
        .await
        .unwrap();
    let _fake_alive = observer
        .liveliness()
        .declare_token(keys::alive(&team, &id("right")))
        .await
        .unwrap();
    let serve = |session: &zenoh::Session, partner: &str, answer: &'static str| {
        let key = keys::query_partner_config(&team, &id(partner));
        session
            .declare_queryable(key.clone())
            .callback(move |query| {
                query.reply(key.clone(), answer).wait().unwrap();
            })
            .wait()
            .unwrap()
    };
    let _left_config = serve(&left_session, "left", "left config");
    let _fake_config = serve(&observer, "right", "fake right config");

    // Whatever the coordinator can see after the declarations had time to spread.
    tokio::time::sleep(QUIET).await;
    let mut alive = Vec::new();
    let replies = coord
        .liveliness()
        .get(keys::all_alive(&team))
        .await
        .unwrap();
    while let Ok(reply) = replies.recv_async().await {
        alive.push(reply.result().unwrap().key_expr().to_string());
    }
    assert_eq!(alive, [keys::alive(&team, &id("left"))]);

    let mut answers = Vec::new();
    let replies = coord
        .get(keys::query_all_partner_configs(&team))
        .await
        .unwrap();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            answers.push(sample.payload().try_to_string().unwrap().into_owned());
        }
    }
    assert_eq!(answers, ["left config"]);

    // The observer may still ask (queries are reading): the coordinator's team status.
    // (Not left's config: left and the observer are linked only to the coordinator, and
    // peers do not route for one another.)
    let team_key = keys::query_team(&team);
    let answer_key = team_key.clone();
    let _team = coord
        .declare_queryable(team_key.clone())
        .callback(move |query| query.reply(answer_key.clone(), "team").wait().unwrap())
        .await
        .unwrap();
    // Asked until answered: the queryable's declaration takes a moment to reach the observer.
    let start = Instant::now();
    let answer = loop {
        let replies = observer.get(&team_key).await.unwrap();
        if let Ok(reply) = replies.recv_async().await {
            break reply
                .result()
                .unwrap()
                .payload()
                .try_to_string()
                .unwrap()
                .into_owned();
        }
        assert!(start.elapsed() < PATIENCE, "the observer got no answer");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(answer, "team");

    for s in [observer, left_session, coord] {
        s.close().await.unwrap();
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `verify_name_on_connect`: a server is accepted only at an address its certificate
/// names — `127.0.0.1` and `localhost` always, others with `--san`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_name_is_checked_against_the_sans() {
    zenoh::try_init_log_from_env();
    let plain = credentials("names", InitOptions::default());
    let with_san = credentials(
        "names-san",
        InitOptions {
            extra_sans: vec!["127.0.0.2".into()],
            ..InitOptions::default()
        },
    );
    let roster = Roster::default();
    let acl = || Some(access_control(&roster, Topology::Mesh));
    for (dir, host, listen_ip, expect_link) in [
        (&plain, "localhost", "127.0.0.1", true),
        (&plain, "127.0.0.2", "127.0.0.2", false),
        (&with_san, "127.0.0.2", "127.0.0.2", true),
    ] {
        let port = free_port(listen_ip);
        let left_paths = IdentityPaths::in_dir(dir, &left());
        let server = open(
            Tls::Identity(&left_paths),
            acl(),
            &[format!("tls/{listen_ip}:{port}")],
            &[],
        )
        .await;
        let coord_paths = IdentityPaths::in_dir(dir, &coordinator());
        let client = open(
            Tls::Identity(&coord_paths),
            acl(),
            &[],
            &[format!("tls/{host}:{port}")],
        )
        .await;
        let within = if expect_link { PATIENCE } else { QUIET };
        let link = linked(&client, 1, within).await;
        assert_eq!(
            link.is_some(),
            expect_link,
            "connecting to {host} (listening on {listen_ip}) with SANs of {}",
            dir.display()
        );
        eprintln!("{host} → {listen_ip}: link {link:?}");
        client.close().await.unwrap();
        server.close().await.unwrap();
    }
    let _ = std::fs::remove_dir_all(&plain);
    let _ = std::fs::remove_dir_all(&with_san);
}

/// The router topology's client block is a valid zenoh config, and a client holding it
/// accepts nothing from a peer that is not the router.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_block_trusts_only_the_router() {
    zenoh::try_init_log_from_env();
    let dir = credentials("client", InitOptions::default());
    let roster = Roster::default();
    let port = free_port("127.0.0.1");
    let at = vec![format!("tls/127.0.0.1:{port}")];
    let left_paths = IdentityPaths::in_dir(&dir, &left());
    let left_session = open(
        Tls::Identity(&left_paths),
        Some(client_access_control(&roster)),
        &at,
        &[],
    )
    .await;
    let gains = left_session.declare_subscriber(gains_key()).await.unwrap();
    // The coordinator, linked directly rather than through the router: refused.
    let coord_paths = IdentityPaths::in_dir(&dir, &coordinator());
    let coord = open(Tls::Identity(&coord_paths), None, &[], &at).await;
    linked(&coord, 1, PATIENCE).await.expect("not linked");
    assert!(
        delivered(&coord, &gains_key(), "direct", &gains, QUIET)
            .await
            .is_none()
    );
    // The router's identity (a peer here, standing in for zenohd): accepted.
    let router_paths = IdentityPaths::in_dir(&dir, &Role::Router);
    let router = open(Tls::Identity(&router_paths), None, &[], &at).await;
    linked(&router, 1, PATIENCE)
        .await
        .expect("router not linked");
    delivered(&router, &gains_key(), "via router", &gains, PATIENCE)
        .await
        .expect("the router's put never arrived");
    for s in [router, coord, left_session] {
        s.close().await.unwrap();
    }
    let _ = std::fs::remove_dir_all(&dir);
}
