//! Zenoh configuration blocks built from a roster: `transport.link.tls` (who we are,
//! whom we trust) and `access_control` (what each identity may do on the bus).
//!
//! Zenoh's access control (1.10) decides per link, by the common name of the certificate
//! the remote end presented, and only on messages that cross that link: each session
//! checks what it *receives* (ingress) and what it *sends* (egress). With
//! `default_permission: "deny"` both directions are enforced, so the blocks allow every
//! egress to team identities explicitly and restrict ingress by role.

use std::path::Path;

use dyad_proto::{Id, keys};
use serde_json::{Value, json};

use crate::{IdentityPaths, ROUTER, Role, Roster};

/// How the services reach each other, which decides who enforces [`access_control`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Topology {
    /// Every service is a Zenoh peer linked to the others directly; each session enforces
    /// the role table on what it receives from each link.
    Mesh,
    /// Every service is a client of one zenohd router; the router enforces the role table
    /// on what each client sends, and the clients trust the router
    /// ([`client_access_control`]).
    Router,
}

/// Every message kind of Zenoh's ACL (zenoh-config `AclMessage`).
const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

/// What every role, the observer included, may do: listen, ask, watch liveliness.
const READ_MESSAGES: [&str; 4] = [
    "declare_subscriber",
    "declare_liveliness_subscriber",
    "liveliness_query",
    "query",
];

/// `dyad/**`: every dyad key, the only namespace the bus is for.
fn all_dyad_keys() -> String {
    format!("{}/**", keys::ROOT)
}

/// `dyad/sim/<world>/alive`: the simulator's token, outside the team's namespace.
fn sim_alive(world: &dyad_proto::Id) -> String {
    format!("{}/{}/{world}/alive", keys::ROOT, keys::SIM)
}

fn rule(id: String, messages: &[&str], key_exprs: Vec<String>, flow: &str) -> Value {
    json!({
        "id": id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": key_exprs,
    })
}

fn policy(id: String, rules: Vec<String>, subjects: Vec<String>) -> Value {
    json!({ "id": id, "rules": rules, "subjects": subjects })
}

/// The subject of a role: exactly the certificates with its common name. Named after the
/// common name, which the roster keeps unique.
fn subject(role: &Role) -> Value {
    json!({ "id": role.common_name(), "cert_common_names": [role.common_name()] })
}

/// The `access_control` block enforcing who may do what on the bus (default deny):
///
/// - every role, the observer included: subscribe, query, watch liveliness on `dyad/**`;
/// - the coordinator only: put gains, the team status and clock, its liveliness token, serve
///   the team query;
/// - each partner only: put its own state and torque, its own token, serve its own config;
/// - the simulator only: put joint states, human wrenches and its status, its token;
/// - coordinator, partners and simulator: put events;
/// - nothing else: no delete by anyone, and the observer may not put, declare tokens or
///   queryables.
///
/// In a [`Topology::Mesh`] each peer uses it; in a [`Topology::Router`] the router does
/// (the table is the same: what differs is which session holds it).
pub fn access_control(roster: &Roster, topology: Topology) -> Value {
    // Same table in both topologies; the match keeps a future difference a compile error.
    match topology {
        Topology::Mesh | Topology::Router => {}
    }
    let team = &roster.team;
    let roles = roster.roles();
    let cn = |r: &Role| r.common_name().to_owned();
    let everyone: Vec<String> = roles.iter().map(cn).collect();
    let coordinator = Role::Coordinator(roster.coordinator.clone());
    let simulator = Role::Simulator(roster.simulator.clone());

    let mut rules = team_rules(roster);
    let mut policies = vec![
        policy("read".into(), vec!["read".into()], everyone.clone()),
        policy("send".into(), vec!["send".into()], everyone.clone()),
        policy(
            "coordinator".into(),
            vec![
                "coordinator-put".into(),
                "coordinator-token".into(),
                "coordinator-serve".into(),
            ],
            vec![cn(&coordinator)],
        ),
        policy(
            "simulator".into(),
            vec!["simulator-put".into(), "simulator-token".into()],
            vec![cn(&simulator)],
        ),
    ];
    let mut publishers = vec![cn(&coordinator), cn(&simulator)];
    for p in &roster.partners {
        let (own_rules, own_policy) = partner_rules(team, p);
        rules.extend(own_rules);
        policies.push(own_policy);
        publishers.push(p.to_string());
    }
    policies.push(policy("events".into(), vec!["events".into()], publishers));

    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": roles.iter().map(subject).collect::<Vec<_>>(),
        "policies": policies,
    })
}

/// The rules of the team's fixed roles: everyone reads and sends, the coordinator puts
/// gains, the status and the clock, the simulator its messages, and the events.
fn team_rules(roster: &Roster) -> Vec<Value> {
    let (team, world) = (&roster.team, &roster.world);
    vec![
        rule(
            "read".into(),
            &READ_MESSAGES,
            vec![all_dyad_keys()],
            "ingress",
        ),
        // Default deny also closes egress: send every dyad message to team identities
        // (and to nobody else: a link to a stranger gets nothing).
        rule(
            "send".into(),
            &ALL_MESSAGES,
            vec![all_dyad_keys()],
            "egress",
        ),
        rule(
            "coordinator-put".into(),
            &["put"],
            vec![
                keys::all_partner_gains(team),
                keys::team_status(team),
                keys::team_clock(team),
            ],
            "ingress",
        ),
        rule(
            "coordinator-token".into(),
            &["liveliness_token"],
            vec![keys::alive(team, &roster.coordinator)],
            "ingress",
        ),
        rule(
            "coordinator-serve".into(),
            &["declare_queryable", "reply"],
            vec![keys::query_team(team)],
            "ingress",
        ),
        rule(
            "simulator-put".into(),
            &["put"],
            vec![
                format!("{}/{}/{world}/arm/*/joint_state", keys::ROOT, keys::SIM),
                format!("{}/{}/{world}/human/*/wrench", keys::ROOT, keys::SIM),
                keys::sim_status(world),
            ],
            "ingress",
        ),
        rule(
            "simulator-token".into(),
            &["liveliness_token"],
            vec![sim_alive(world)],
            "ingress",
        ),
        rule(
            "events".into(),
            &["put"],
            vec![keys::events(team)],
            "ingress",
        ),
    ]
}

/// A partner's rules (put its own state, its token, serve its own config) and the
/// policy granting them to it alone.
fn partner_rules(team: &Id, p: &Id) -> (Vec<Value>, Value) {
    let prefix = format!("partner-{p}");
    let rules = vec![
        rule(
            format!("{prefix}-put"),
            &["put"],
            vec![keys::partner_state(team, p)],
            "ingress",
        ),
        rule(
            format!("{prefix}-token"),
            &["liveliness_token"],
            vec![keys::alive(team, p)],
            "ingress",
        ),
        rule(
            format!("{prefix}-serve"),
            &["declare_queryable", "reply"],
            vec![keys::query_partner_config(team, p)],
            "ingress",
        ),
    ];
    let grant = policy(
        prefix.clone(),
        vec![
            format!("{prefix}-put"),
            format!("{prefix}-token"),
            format!("{prefix}-serve"),
        ],
        vec![p.to_string()],
    );
    (rules, grant)
}

/// The `access_control` block of a client in a [`Topology::Router`] deployment: it
/// accepts everything from, and sends everything to, the router's identity only (the
/// router already enforced [`access_control`] on what it forwards), and nothing from
/// any other link.
pub fn client_access_control(_roster: &Roster) -> Value {
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": [
            rule("from-router".into(), &ALL_MESSAGES, vec!["**".into()], "ingress"),
            rule("to-router".into(), &ALL_MESSAGES, vec!["**".into()], "egress"),
        ],
        "subjects": [subject(&Role::Router)],
        "policies": [policy(
            "router".into(),
            vec!["from-router".into(), "to-router".into()],
            vec![ROUTER.into()],
        )],
    })
}

/// Zenoh's `transport.link.tls` object for an identity: mutual TLS with the same
/// certificate for listening and connecting, the team CA as root, the server's name
/// checked against its certificate, and links closed when a certificate expires.
///
/// Paths are made absolute, since Zenoh resolves them against its own working directory.
pub fn tls_block(paths: &IdentityPaths) -> Value {
    let abs = |p: &Path| {
        std::path::absolute(p)
            .unwrap_or_else(|_| p.to_owned())
            .to_string_lossy()
            .into_owned()
    };
    json!({
        "root_ca_certificate": abs(&paths.ca),
        "listen_certificate": abs(&paths.cert),
        "listen_private_key": abs(&paths.key),
        "connect_certificate": abs(&paths.cert),
        "connect_private_key": abs(&paths.key),
        "enable_mtls": true,
        "verify_name_on_connect": true,
        // Not `close_link_on_expiration`: zenoh 1.10.2 then panics ("handle should be
        // set", zenoh-link-commons tls.rs) when such a link closes twice, as peers'
        // links do when a process exits. Expiry is checked at start instead.
        "close_link_on_expiration": false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rules (with their policies' subjects) that allow `message` on a key including
    /// `key` for ingress — what zenoh evaluates, reimplemented on literal keys only.
    fn allowed_subjects(block: &Value, message: &str, key: &str) -> Vec<String> {
        let rules: Vec<&Value> = block["rules"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| {
                r["flows"].as_array().unwrap().contains(&json!("ingress"))
                    && r["messages"].as_array().unwrap().contains(&json!(message))
                    && r["key_exprs"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .any(|k| includes(k.as_str().unwrap(), key))
            })
            .collect();
        let mut subjects: Vec<String> = Vec::new();
        for p in block["policies"].as_array().unwrap() {
            let hits = p["rules"]
                .as_array()
                .unwrap()
                .iter()
                .any(|id| rules.iter().any(|r| &r["id"] == id));
            if hits {
                for s in p["subjects"].as_array().unwrap() {
                    subjects.push(s.as_str().unwrap().to_owned());
                }
            }
        }
        subjects.sort();
        subjects.dedup();
        subjects
    }

    /// Whether key expression `pattern` (with `*` and a trailing `**`) includes `key`.
    fn includes(pattern: &str, key: &str) -> bool {
        let (p, k): (Vec<&str>, Vec<&str>) =
            (pattern.split('/').collect(), key.split('/').collect());
        if p.last() == Some(&"**") {
            return k.len() >= p.len() - 1
                && p[..p.len() - 1]
                    .iter()
                    .zip(&k)
                    .all(|(a, b)| *a == "*" || a == b);
        }
        p.len() == k.len() && p.iter().zip(&k).all(|(a, b)| *a == "*" || a == b)
    }

    fn roster() -> Roster {
        Roster::default()
    }

    #[test]
    fn the_block_is_a_zenoh_config() {
        for topology in [Topology::Mesh, Topology::Router] {
            let block = access_control(&roster(), topology);
            let mut config = zenoh::Config::default();
            config
                .insert_json5("access_control", &block.to_string())
                .unwrap();
        }
        let mut config = zenoh::Config::default();
        config
            .insert_json5(
                "access_control",
                &client_access_control(&roster()).to_string(),
            )
            .unwrap();
        let paths = IdentityPaths::in_dir(Path::new("creds"), &Role::Observer);
        config
            .insert_json5("transport/link/tls", &tls_block(&paths).to_string())
            .unwrap();
        let tls = &tls_block(&paths);
        assert!(Path::new(tls["root_ca_certificate"].as_str().unwrap()).is_absolute());
        assert!(
            tls["connect_private_key"]
                .as_str()
                .unwrap()
                .ends_with("creds/observer.key")
        );
    }

    #[test]
    fn only_the_coordinator_may_send_gains() {
        let block = access_control(&roster(), Topology::Mesh);
        let gain_rules: Vec<&Value> = block["rules"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| {
                r["messages"].as_array().unwrap().contains(&json!("put"))
                    && r["flows"].as_array().unwrap().contains(&json!("ingress"))
                    && r["key_exprs"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .any(|k| k.as_str().unwrap().ends_with("/gains"))
            })
            .collect();
        assert_eq!(gain_rules.len(), 1, "{gain_rules:?}");
        let policies: Vec<&Value> = block["policies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|p| {
                p["rules"]
                    .as_array()
                    .unwrap()
                    .contains(&gain_rules[0]["id"])
            })
            .collect();
        assert_eq!(policies.len(), 1);
        let subjects = policies[0]["subjects"].as_array().unwrap();
        assert_eq!(subjects.len(), 1);
        let subject = block["subjects"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["id"] == subjects[0])
            .unwrap();
        assert_eq!(subject["cert_common_names"], json!(["coordinator"]));
        for p in ["left", "right"] {
            assert_eq!(
                allowed_subjects(&block, "put", &format!("dyad/two-pandas/partner/{p}/gains")),
                ["coordinator"]
            );
        }
    }

    #[test]
    fn each_identity_may_do_what_its_role_needs_and_no_more() {
        let block = access_control(&roster(), Topology::Mesh);
        let all = ["coordinator", "left", "observer", "right", "router", "sim"];
        let t = "dyad/two-pandas";
        let expect = [
            ("put", format!("{t}/partner/left/state"), vec!["left"]),
            // No torque crosses the team bus (the robot link is the FCI): nobody may put one.
            ("put", "dyad/sim/dyad/arm/right/torque".into(), vec![]),
            (
                "put",
                "dyad/sim/dyad/arm/left/joint_state".into(),
                vec!["sim"],
            ),
            ("put", "dyad/sim/dyad/human/h/wrench".into(), vec!["sim"]),
            ("put", "dyad/sim/dyad/status".into(), vec!["sim"]),
            ("put", format!("{t}/team"), vec!["coordinator"]),
            (
                "put",
                format!("{t}/events"),
                vec!["coordinator", "left", "right", "sim"],
            ),
            ("liveliness_token", format!("{t}/alive/left"), vec!["left"]),
            (
                "liveliness_token",
                format!("{t}/alive/coordinator"),
                vec!["coordinator"],
            ),
            (
                "liveliness_token",
                "dyad/sim/dyad/alive".into(),
                vec!["sim"],
            ),
            (
                "declare_queryable",
                format!("{t}/query/team"),
                vec!["coordinator"],
            ),
            (
                "reply",
                format!("{t}/query/partner/right/config"),
                vec!["right"],
            ),
            (
                "declare_subscriber",
                format!("{t}/partner/left/gains"),
                all.to_vec(),
            ),
            ("query", format!("{t}/query/team"), all.to_vec()),
            ("liveliness_query", format!("{t}/alive/left"), all.to_vec()),
            ("delete", format!("{t}/partner/left/state"), vec![]),
            ("put", "other/key".into(), vec![]),
            ("declare_subscriber", "other/key".into(), vec![]),
        ];
        for (message, key, subjects) in expect {
            assert_eq!(
                allowed_subjects(&block, message, &key),
                subjects,
                "{message} on {key}"
            );
        }
        // The observer appears in no rule that lets it publish or declare.
        for message in [
            "put",
            "delete",
            "liveliness_token",
            "declare_queryable",
            "reply",
        ] {
            for key in ["dyad/two-pandas/events", "dyad/two-pandas/alive/observer"] {
                assert!(!allowed_subjects(&block, message, key).contains(&"observer".into()));
            }
        }
    }

    #[test]
    fn clients_of_a_router_trust_the_router_only() {
        let block = client_access_control(&roster());
        assert_eq!(
            block["subjects"],
            json!([{ "id": "router", "cert_common_names": ["router"] }])
        );
        for message in ALL_MESSAGES {
            assert_eq!(
                allowed_subjects(&block, message, "dyad/anything"),
                ["router"]
            );
        }
    }
}
