//! Every rejection reason, each triggered by a crafted payload (or, for the reasons that
//! need the receiver's state, by the receiver-side check on a decoded one).

mod common;

use std::collections::BTreeSet;

use common::*;
use dyad_proto::*;
use serde_json::{Value, json};

/// Records which reasons the tests produced, so the last check can demand all of them.
struct Seen(BTreeSet<RejectReason>);

impl Seen {
    fn expect<T: Message>(&mut self, payload: &str, reason: RejectReason) {
        match decode::<T>(payload.as_bytes()) {
            Ok(_) => panic!("{} accepted, expected {reason}: {payload}", T::NAME),
            Err(r) => {
                assert_eq!(r.reason, reason, "{}: {r}\n{payload}", T::NAME);
                assert!(!r.detail.is_empty());
                self.0.insert(r.reason);
            }
        }
    }

    fn expect_err(&mut self, r: Result<(), Rejection>, reason: RejectReason) {
        let r = r.expect_err("accepted");
        assert_eq!(r.reason, reason, "{r}");
        self.0.insert(r.reason);
    }
}

/// `msg` as JSON, changed by `f`.
fn tweak<T: Message>(msg: &T, f: impl FnOnce(&mut Value)) -> String {
    let mut v = serde_json::to_value(msg).unwrap();
    f(&mut v);
    v.to_string()
}

fn mat6(m: &Mat6) -> Value {
    serde_json::to_value(m).unwrap()
}

#[test]
fn every_reason_can_be_triggered() {
    let mut seen = Seen(BTreeSet::new());
    use RejectReason::*;

    // --- malformed: not JSON, wrong shapes, unknown fields and enum values ---
    seen.expect::<PartnerState>("", Malformed);
    seen.expect::<PartnerState>("{", Malformed);
    seen.expect::<PartnerState>("[1, 2, 3]", Malformed);
    seen.expect::<Event>("\u{1}garbage", Malformed);
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["kind"] = json!("cyborg")),
        Malformed,
    );
    seen.expect::<PartnerState>(&tweak(&robot_state(), |v| v["kind"] = json!(5)), Malformed);
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| {
            v.as_object_mut().unwrap().remove("stiffness");
        }),
        Malformed,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["stifness"] = json!(1)),
        Malformed,
    );
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["header"]["extra"] = json!(1)),
        Malformed,
    );
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["command_id"] = json!(-1)),
        Malformed,
    );
    // NaN is not JSON at all.
    seen.expect::<JointState>(
        &String::from_utf8(encode(&joint_state()))
            .unwrap()
            .replace("-4.1", "NaN"),
        Malformed,
    );
    // A null where a number must be (what a serialised NaN becomes).
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["kp"][0][0] = Value::Null),
        Malformed,
    );

    // --- schema ---
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["header"]["schema"] = json!(2)),
        Schema,
    );
    // Another schema is named as such even when its body would not parse here.
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| {
            v["header"]["schema"] = json!(0);
            v["kp"] = json!("elsewhere");
            v["new_field"] = json!(true);
        }),
        Schema,
    );

    // --- non_finite: 1e999 overflows f64 (JSON's ∞), in vectors, matrices, headers ---
    let joints = String::from_utf8(encode(&joint_state())).unwrap();
    assert!(joints.contains("-4.1"));
    seen.expect::<JointState>(&joints.replace("-4.1", "1e999"), NonFinite);
    seen.expect::<JointState>(&joints.replace("-4.1", "-1e999"), NonFinite);
    let state = String::from_utf8(encode(&robot_state())).unwrap();
    assert!(state.contains("\"stamp\":1.5"));
    seen.expect::<PartnerState>(
        &state.replace("\"stamp\":1.5", "\"stamp\":1e400"),
        NonFinite,
    );

    // --- out_of_bounds: huge but finite numbers, negative durations, bad bounds, text ---
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["kp"][0][0] = json!(1e300)),
        OutOfBounds,
    );
    seen.expect::<JointState>(
        &tweak(&joint_state(), |v| v["v"][2] = json!(-3e15)),
        OutOfBounds,
    );
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["ramp_duration"] = json!(-0.1)),
        OutOfBounds,
    );
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["header"]["stamp"] = json!(-1.0)),
        OutOfBounds,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| {
            v["envelope"]["kp_min"][2] = json!(2000.0);
        }),
        OutOfBounds,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["envelope"]["kp_min"][0] = json!(0.0)),
        OutOfBounds,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["envelope"]["max_rate"] = json!(0.0)),
        OutOfBounds,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| {
            v["envelope"]["grasp_stiffness_max"] =
                json!({"translational": 0.0, "rotational": 1000.0});
        }),
        OutOfBounds,
    );
    // The rates a ramp is planned against: limits > 0, the rate used ≥ 0, one per joint.
    let rates = |limit: Value, used: Value| {
        tweak(&robot_state(), |v| {
            v["torque_rate_limit"] = limit;
            v["torque_rate_used"] = used;
        })
    };
    seen.expect::<PartnerState>(&rates(json!([1000.0, 0.0]), json!([0.0, 0.0])), OutOfBounds);
    seen.expect::<PartnerState>(
        &rates(json!([1000.0, 1000.0]), json!([0.0, -1.0])),
        OutOfBounds,
    );
    seen.expect::<PartnerState>(
        &rates(json!([1000.0, 1000.0]), json!([0.0, 1.0, 2.0])),
        Dimension,
    );
    decode::<PartnerState>(rates(json!([1000.0, 1000.0]), json!([0.0, 650.5])).as_bytes())
        .expect("rates used within the limits' joints pass");
    seen.expect::<PartnerConfig>(
        &tweak(&partner_config(), |v| v["state_rate"] = json!(0.0)),
        OutOfBounds,
    );
    seen.expect::<Event>(
        &tweak(&event(), |v| v["message"] = json!("x".repeat(2000))),
        OutOfBounds,
    );
    seen.expect::<Event>(
        &tweak(&event(), |v| v["message"] = json!("bell\u{7}")),
        OutOfBounds,
    );
    seen.expect::<TeamStatus>(
        &tweak(&team_status(), |v| {
            v["polytope"]["extents"][0] = json!([0.004, -0.004]);
        }),
        OutOfBounds,
    );

    // --- dimension: wrong sizes of fixed arrays, unequal joint vectors, too many ---
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["grasp_point"] = json!([0.1, 0.2])),
        Dimension,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| {
            v["stiffness"].as_array_mut().unwrap().pop();
        }),
        Dimension,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| {
            v["apparent_mass"][3]
                .as_array_mut()
                .unwrap()
                .push(json!(0.0));
        }),
        Dimension,
    );
    seen.expect::<JointState>(
        &tweak(&joint_state(), |v| {
            v["v"].as_array_mut().unwrap().pop();
        }),
        Dimension,
    );
    seen.expect::<JointState>(
        &tweak(&joint_state(), |v| {
            v["q"] = json!([]);
            v["v"] = json!([]);
            v["tau_ext"] = json!([]);
        }),
        Dimension,
    );
    seen.expect::<JointState>(
        &tweak(&joint_state(), |v| v["tau_ext"] = json!(vec![0.0; 33])),
        Dimension,
    );
    seen.expect::<TeamStatus>(
        &tweak(&team_status(), |v| {
            v["polytope"]["vertices"][1] = json!([0.0, 0.1])
        }),
        Dimension,
    );
    seen.expect::<PartnerConfig>(
        &tweak(&partner_config(), |v| v["dof"] = json!(40)),
        Dimension,
    );
    let many: Vec<Value> = (0..65)
        .map(|i| json!({"id": format!("p{i}"), "kind": "robot", "alive": true, "stale": false}))
        .collect();
    seen.expect::<TeamStatus>(
        &tweak(&team_status(), |v| v["partners"] = json!(many)),
        Dimension,
    );

    // --- not_symmetric: Λ and springs must be symmetric ---
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["apparent_mass"][0][1] = json!(1.0)),
        NotSymmetric,
    );
    seen.expect::<PartnerState>(
        &tweak(&human_state(), |v| v["stiffness"][0][1] = json!(300.0)),
        NotSymmetric,
    );
    seen.expect::<HumanWrench>(
        &tweak(&human_wrench(), |v| {
            v["stiffness_truth"][2][0] = json!(50.0)
        }),
        NotSymmetric,
    );

    // --- not_positive: non-SPD Λ, gains with a negative or complex-negative eigenvalue ---
    let mut indefinite = lambda();
    indefinite[0][0] = -3.2;
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["apparent_mass"] = mat6(&indefinite)),
        NotPositive,
    );
    // Symmetric, positive diagonal, yet indefinite: [[1, 2], [2, 1]] has eigenvalue −1.
    let mut sneaky = lambda();
    sneaky[0][1] = 4.0;
    sneaky[1][0] = 4.0;
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["apparent_mass"] = mat6(&sneaky)),
        NotPositive,
    );
    let mut zero_mass = lambda();
    for row in zero_mass.iter_mut() {
        row[5] = 0.0;
    }
    zero_mass[5] = [0.0; 6];
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["apparent_mass"] = mat6(&zero_mass)),
        NotPositive,
    );
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["kp"][2][2] = json!(-5.0)),
        NotPositive,
    );
    // Rotation-like gain: eigenvalues −1 ± 10i, positive trace is not enough.
    let mut spiral = diag6(500.0);
    spiral[0] = [-1.0, -10.0, 0.0, 0.0, 0.0, 0.0];
    spiral[1] = [10.0, -1.0, 0.0, 0.0, 0.0, 0.0];
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["kp"] = mat6(&spiral)),
        NotPositive,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| {
            v["planned_ramps"][0]["target_kp"] = mat6(&diag6(0.0))
        }),
        NotPositive,
    );
    seen.expect::<PartnerState>(
        &tweak(&human_state(), |v| {
            v["stiffness_position"][1][1] = json!(-750.0)
        }),
        NotPositive,
    );
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| v["stiffness"] = mat6(&diag6(-1.0))),
        NotPositive,
    );

    // --- not_rotation ---
    seen.expect::<PartnerState>(
        &tweak(&robot_state(), |v| {
            v["base_rotation"] = json!([[1, 0, 0], [0, 1, 0], [0, 0, -1]]);
        }),
        NotRotation,
    );
    seen.expect::<PartnerConfig>(
        &tweak(&partner_config(), |v| {
            v["base_rotation"][0][0] = json!(-1.1)
        }),
        NotRotation,
    );

    // --- bad_id: wildcards, separators, empty, too long ---
    for bad in ["left/*", "*", "", "a$b", "who?", "#1", &"x".repeat(65)] {
        seen.expect::<PartnerState>(
            &tweak(&robot_state(), |v| v["header"]["sender"] = json!(bad)),
            BadId,
        );
    }
    seen.expect::<GainCommand>(
        &tweak(&gain_command(), |v| v["target"] = json!("right/gains")),
        BadId,
    );
    seen.expect::<TeamStatus>(
        &tweak(&team_status(), |v| {
            v["compensation"]["weakened"][0] = json!("**")
        }),
        BadId,
    );

    // --- too_large ---
    let huge = format!(
        "{{\"header\":{{\"schema\":1,\"sender\":\"x\",\"stamp\":0,\"seq\":0}},\"kind\":\"info\",\"message\":\"{}\"}}",
        "a".repeat(MAX_PAYLOAD_BYTES)
    );
    seen.expect::<Event>(&huge, TooLarge);

    // --- receiver-side checks, applied to a payload that decoded fine ---
    let cmd: GainCommand = decode(&encode(&gain_command())).unwrap();
    seen.expect_err(check_fresh(cmd.header.stamp, 10.0, 0.5), Stale);
    seen.expect_err(check_fresh(cmd.header.stamp, 1.0, 0.5), FromFuture);
    assert!(check_fresh(cmd.header.stamp, 1.6, 0.5).is_ok());
    seen.expect_err(check_target("left", &cmd.target), WrongTarget);
    assert!(check_target("right", &cmd.target).is_ok());
    let mut gate = CommandGate::new();
    assert!(gate.admit(cmd.epoch, cmd.command_id).is_ok());
    seen.expect_err(gate.admit(cmd.epoch, cmd.command_id), OldCommand);
    seen.expect_err(gate.admit(cmd.epoch - 1, cmd.command_id + 10), OldCommand);
    let team = id("lab");
    seen.expect_err(
        Topic::parse_in_team("dyad/other/partner/right/gains", &team).map(|_| ()),
        WrongTeam,
    );
    let key = "dyad/lab/partner/right/state";
    let topic = Topic::parse_in_team(key, &team).unwrap();
    let state: PartnerState = decode(&encode(&robot_state())).unwrap();
    seen.expect_err(
        check_sender(topic.id().unwrap().as_str(), &state.header.sender),
        WrongSender,
    );

    // Refused by the receiving service's state, not by anything proto can see: tested
    // where they are decided.
    let elsewhere = [
        // services/agent/src/admission.rs and tests/gains.rs (commands need the live
        // coordinator's epoch).
        NoCoordinator,
        // crates/bus/src/subscribe.rs (a key over its budget; latest-wins backlog).
        Flooding,
        Superseded,
        // crates/decide/src/agent.rs (an agent that missed its control deadlines) and
        // tests/multiprocess/failures.rs.
        SafeHold,
        // crates/decide/src/agent.rs (a commanded K_Px whose Λ K_Px is not symmetric: the
        // agent's Λ decides it).
        NotASpring,
    ];
    let missing: Vec<_> = RejectReason::ALL
        .iter()
        .filter(|r| !seen.0.contains(r) && !elsewhere.contains(r))
        .collect();
    assert!(missing.is_empty(), "never triggered: {missing:?}");
}

#[test]
fn valid_edge_cases_pass() {
    // A human spring is only semidefinite (rotational block zero): fine.
    assert!(human_state().validate().is_ok());
    // A compensated, non-symmetric gain: fine.
    let mut s = robot_state();
    s.kp = Some(full_kp());
    assert!(s.validate().is_ok());
    // Λ K_Px with anisotropic K_Px is not symmetric, and still a valid robot stiffness.
    let kp = [
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 100.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
    ];
    let l = {
        let mut l = diag6(1.0);
        l[0][1] = 0.9;
        l[1][0] = 0.9;
        l
    };
    let mut k = [[0.0; 6]; 6];
    for i in 0..6 {
        for j in 0..6 {
            k[i][j] = (0..6).map(|m| l[i][m] * kp[m][j]).sum();
        }
    }
    s.apparent_mass = Some(l);
    s.kp = Some(kp);
    s.stiffness = k;
    assert!(s.validate().is_ok(), "{:?}", s.validate());
    // Rotations printed with six digits pass.
    let mut c = partner_config();
    let (sn, cs) = (0.5_f64.sin(), 0.5_f64.cos());
    let r6 = |x: f64| (x * 1e6).round() / 1e6;
    c.base_rotation = [
        [r6(cs), r6(-sn), 0.0],
        [r6(sn), r6(cs), 0.0],
        [0.0, 0.0, 1.0],
    ];
    assert!(c.validate().is_ok());
    // Event data may be any JSON.
    let e = tweak(&event(), |v| v["data"] = json!([null, "x", {"a": [1, 2]}]));
    assert!(decode::<Event>(e.as_bytes()).is_ok());
}

#[test]
fn rejections_display_reason_and_detail() {
    let r = decode::<GainCommand>(
        tweak(&gain_command(), |v| v["ramp_duration"] = json!(-2.0)).as_bytes(),
    )
    .unwrap_err();
    let s = r.to_string();
    assert!(s.starts_with("out_of_bounds: "), "{s}");
    assert!(s.contains("ramp_duration"), "{s}");
    let r = decode::<PartnerState>(
        tweak(&robot_state(), |v| v["apparent_mass"][2][4] = json!(7.0)).as_bytes(),
    )
    .unwrap_err();
    assert!(r.detail.contains("apparent_mass"), "{r}");
}

#[test]
fn messages_must_match_their_keys() {
    let team = id("lab");
    let (left, right, w) = (id("left"), id("right"), id("w1"));
    // A state names its sender, a command its target, simulator messages their arm/world.
    assert!(check_key(&keys::partner_state(&team, &left), &robot_state()).is_ok());
    assert_eq!(
        check_key(&keys::partner_state(&team, &right), &robot_state())
            .unwrap_err()
            .reason,
        RejectReason::WrongSender
    );
    assert!(check_key(&keys::partner_gains(&team, &right), &gain_command()).is_ok());
    assert_eq!(
        check_key(&keys::partner_gains(&team, &left), &gain_command())
            .unwrap_err()
            .reason,
        RejectReason::WrongSender
    );
    assert!(check_key(&keys::joint_state(&w, &left), &joint_state()).is_ok());
    assert!(check_key(&keys::joint_state(&w, &right), &joint_state()).is_err());
    assert!(check_key(&keys::human_wrench(&w, &id("alice")), &human_wrench()).is_ok());
    assert!(check_key(&keys::sim_status(&id("two_pandas")), &sim_status()).is_ok());
    assert!(check_key(&keys::sim_status(&w), &sim_status()).is_err());
    assert!(
        check_key(
            &keys::query_partner_config(&team, &right),
            &partner_config()
        )
        .is_ok()
    );
    // Team-wide messages name nobody.
    assert!(check_key(&keys::team_status(&team), &team_status()).is_ok());
    assert!(check_key(&keys::events(&team), &event()).is_ok());
    // Not a dyad key at all.
    assert_eq!(
        check_key("somewhere/else", &event()).unwrap_err().reason,
        RejectReason::Malformed
    );
}

/// A compensating gain of the reference scenario (full, non-symmetric, entries to 2e4, an
/// indefinite symmetric part) is a valid gain: eigenvalue checks must converge on it.
#[test]
fn a_compensated_full_gain_is_accepted() {
    let kp: [[f64; 6]; 6] = [
        [998.9, -3.2, 237.9, 393.8, -3033.3, -4062.2],
        [-192.8, 819.3, -119.6, -4615.0, 2148.1, 59372.4],
        [1203.3, 4.9, 1419.9, 588.0, -14725.1, -2476.4],
        [-3.4, -4.1, -7.2, 1009.3, 53.4, -3397.4],
        [-459.0, -2.2, -358.5, -203.9, 6368.3, 678.3],
        [-69.2, 113.5, -42.4, -1691.4, 769.6, 22016.7],
    ];
    let cmd = GainCommand {
        kp,
        ..gain_command()
    };
    assert!(cmd.validate().is_ok(), "{:?}", cmd.validate());
}
