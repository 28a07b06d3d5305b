use super::*;
use dyad_deviation::robot_world_stiffness;
use dyad_proto::ToWire;

fn diag6(k: f64) -> Matrix6<f64> {
    Matrix6::identity() * k
}

/// The test robots' apparent mass: symmetric positive definite, not a Panda's (the logic
/// does not care).
fn test_lambda() -> Matrix6<f64> {
    Matrix6::from_fn(|i, j| if i == j { 3.0 + i as f64 } else { 0.1 })
}

/// A robot partner's state: Λ [`test_lambda`], nominal K_Px 500·I, own gains `own`·I,
/// applied `kp`·I.
fn robot(name: &str, own: f64, kp: f64, stamp: f64, seq: u64) -> (Id, PartnerState) {
    let id = Id::new(name).unwrap();
    let (rotation, grasp) = match name {
        "left" => (Matrix3::identity(), [0.5, 0.0, 0.5]),
        _ => (
            *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
                .matrix(),
            [0.8, 0.0, 0.5],
        ),
    };
    let lambda = test_lambda();
    let mut header = HeaderSource::new(id.clone()).next(stamp);
    header.seq = seq;
    let state = PartnerState {
        header,
        kind: PartnerKind::Robot,
        controller: "cartesian_computed_torque".into(),
        base_rotation: rotation.to_wire(),
        grasp_point: grasp,
        grasp_rotation: Matrix3::identity().to_wire(),
        apparent_mass: Some(lambda.to_wire()),
        kp: Some(diag6(kp).to_wire()),
        kd: None,
        own_kp: Some(diag6(own).to_wire()),
        nominal_kp: Some(diag6(500.0).to_wire()),
        stiffness: robot_world_stiffness(&lambda, &rotation, &diag6(kp)).to_wire(),
        stiffness_position: None,
        nominal_stiffness_position: None,
        external_wrench: None,
        pose_error: None,
        applied_command: None,
        envelope: None,
        planned_ramps: vec![],
        rejected: Default::default(),
        safe_hold: false,
        jacobian: None,
        torque_rate_limit: None,
        torque_rate_used: None,
        tank: None,
    };
    (id, state)
}

fn coordinator(policy: Policy) -> Coordinator {
    Coordinator::new(Id::new("coordinator").unwrap(), vec![], policy, 1)
}

/// Two robots at full strength, planning enabled, then the left one weakens to 250
/// (unannounced): what the logic publishes for the weakening, and its status after.
fn left_weakens(compensate: bool) -> (Coordinator, Outputs, TeamStatus) {
    let cfg = Policy {
        compensate,
        ..Policy::default()
    };
    let mut logic = coordinator(cfg);
    for (id, s) in [
        robot("left", 500.0, 500.0, 0.0, 0),
        robot("right", 500.0, 500.0, 0.0, 0),
    ] {
        logic.on_liveness(id.clone(), true);
        logic.on_state(id, s);
    }
    let out = logic.enable_planning();
    assert!(
        out.commands.is_empty(),
        "nothing to compensate at full strength"
    );
    // The trusted clock (the simulator's) runs on with the partners.
    logic.on_sim_time(0.1);
    let (id, s) = robot("left", 250.0, 250.0, 0.1, 1);
    let out = logic.on_state(id, s);
    let status = logic.status();
    (logic, out, status)
}

/// The person's state at stiffness `k`·I (N/m) stamped `t` (s), rested at 400 N/m.
fn person(k: f64, t: f64) -> (Id, PartnerState) {
    let id = Id::new("human").unwrap();
    let mut header = HeaderSource::new(id.clone()).next(t);
    header.seq = (t * 100.0).round() as u64;
    let rested = Matrix3::identity() * 400.0;
    let grasp = Vector3::new(0.6, 0.0, 0.5);
    let s = crate::human_state(header, &(Matrix3::identity() * k), &rested, &grasp);
    (id, s)
}

/// A person's estimate and a robot, planning enabled; then the estimate falls to 60 %
/// stamped `stamp` and is heard when the robot's clock is at `heard`: the ramp start
/// of the compensating command, with `lead` (s).
fn human_ramp_start(lead: f64, stamp: f64, heard: f64) -> f64 {
    let mut logic = coordinator(Policy {
        command_lead: lead,
        ..Policy::default()
    });
    let (hid, h0) = person(400.0, 0.0);
    let (rid, r0) = robot("left", 500.0, 500.0, 0.0, 0);
    for id in [&rid, &hid] {
        logic.on_liveness(id.clone(), true);
    }
    logic.on_state(rid.clone(), r0);
    logic.on_state(hid.clone(), h0);
    assert!(logic.enable_planning().commands.is_empty());
    // The robot runs ahead (lock-step: the person's process is not in the loop).
    logic.on_sim_time(heard);
    let (_, r1) = robot("left", 500.0, 500.0, heard, 1);
    logic.on_state(rid, r1);
    let out = logic.on_state(hid, person(240.0, stamp).1);
    assert_eq!(out.commands.len(), 1, "the robot stiffens for the person");
    out.commands[0].ramp_start
}

/// A human estimate's compensation starts `command_lead` after the estimate's stamp,
/// however late it was heard within the lead (what the offline runner decides, which
/// hears it at its stamp); once the lead has passed, `command_lead` after now.
#[test]
fn a_human_estimate_ramps_from_its_stamp_not_from_when_it_was_heard() {
    let on_time = human_ramp_start(0.2, 1.0, 1.0);
    let late = human_ramp_start(0.2, 1.0, 1.05);
    assert!((on_time - 1.2).abs() < 1e-12, "{on_time}");
    assert_eq!(late, on_time, "heard 50 ms later, within the 0.2 s lead");
    let past = human_ramp_start(0.01, 1.0, 1.05);
    assert!((past - 1.06).abs() < 1e-12, "lead passed: from now, {past}");
}

/// The left robot's state at full strength, stamped `t` (s).
fn left_at(t: f64) -> (Id, PartnerState) {
    robot("left", 500.0, 500.0, t, (t * 100.0).round() as u64)
}

/// A robot and a person at rest, planning enabled, both heard at 0.99 s.
fn robot_and_person() -> Coordinator {
    let mut logic = coordinator(Policy {
        command_lead: 0.2,
        ..Policy::default()
    });
    for (id, s) in [left_at(0.0), person(400.0, 0.0)] {
        logic.on_liveness(id.clone(), true);
        logic.on_state(id, s);
    }
    assert!(logic.enable_planning().commands.is_empty());
    for (id, s) in [left_at(0.99), person(400.0, 0.99)] {
        logic.on_state(id, s);
    }
    logic
}

/// A person's estimates that reach the coordinator ahead of the robot's states of the
/// same instants (a loaded host) neither postpone the plan nor change what it is made
/// from: the estimate that crossed the dead band is the plan's instant, as when the
/// states come in sim-time order (the offline runner), and the plan waits at most
/// SNAPSHOT_WAIT after it, however many estimates follow. (Each new estimate used to
/// restart the wait: a tiring person went uncompensated for up to a second.)
#[test]
fn later_estimates_neither_postpone_nor_change_an_unhurried_plan() {
    let estimate = |t: f64| 240.0 - 1000.0 * (t - 1.0);
    // In sim-time order: the estimate of 1.00 s, then the robot's state of 1.00 s.
    let mut logic = robot_and_person();
    let (h, s) = person(estimate(1.0), 1.0);
    assert!(
        logic.on_state(h, s).commands.is_empty(),
        "waits for the robot"
    );
    let (r, s) = left_at(1.0);
    let reference = logic.on_state(r, s).commands;
    assert_eq!(reference.len(), 1, "the robot stiffens for the person");
    // The estimates of 1.00 and 1.01 s first, then the robot's state: of 1.00 s, or of
    // 1.01 s when its state of 1.00 s never came (its agent published the newest when it
    // fell behind). Planned from the estimate of 1.00 s either way, not the one after.
    for robot_stamp in [1.0, 1.01] {
        let mut logic = robot_and_person();
        for t in [1.0, 1.01] {
            let (h, s) = person(estimate(t), t);
            assert!(logic.on_state(h, s).commands.is_empty(), "waits at {t} s");
        }
        let (r, s) = left_at(robot_stamp);
        let out = logic.on_state(r, s).commands;
        assert_eq!(out.len(), 1);
        assert_eq!(
            out[0].kp, reference[0].kp,
            "planned from the estimate of 1.00 s (the robot's state of {robot_stamp} s)"
        );
        assert_eq!(out[0].ramp_start, reference[0].ramp_start);
    }
    // The robot's state never comes: planned SNAPSHOT_WAIT after the first estimate,
    // from it, while the person's estimates keep coming every 10 ms.
    let mut logic = robot_and_person();
    let mut planned = None;
    for k in 0..=5 {
        let t = 1.0 + 0.01 * k as f64;
        let (h, s) = person(estimate(t), t);
        let out = logic.on_state(h, s).commands;
        if !out.is_empty() {
            planned = Some((t, out));
            break;
        }
    }
    let (t, out) = planned.expect("planned while the estimates kept coming");
    assert!(t <= 1.0 + SNAPSHOT_WAIT + 1e-9, "planned at {t} s");
    assert_eq!(out[0].kp, reference[0].kp, "from the estimate of 1.00 s");
    assert_eq!(out[0].ramp_start, reference[0].ramp_start);
}

/// Two robots, planning enabled, `lead` (s); the simulator's status says `heard`
/// before the left arm's unannounced weakening stamped 1 s arrives: the ramp start of
/// the compensating command (a linear one).
fn unannounced_ramp_start(lead: f64, heard: f64) -> f64 {
    let mut logic = planning_pair(Policy {
        command_lead: lead,
        ..Policy::default()
    });
    logic.on_sim_time(heard);
    let (id, s) = robot("left", 250.0, 250.0, 1.0, 1);
    let out = logic.on_state(id, s);
    assert_eq!(out.commands.len(), 1, "the right arm stiffens");
    assert_eq!(
        out.commands[0].ramp_shape,
        dyad_control::RampShape::Linear,
        "a step is answered by the shortest ramp the torque-rate budget allows"
    );
    out.commands[0].ramp_start
}

/// An unannounced weakening is answered `command_lead` after the causing state's
/// stamp, however far the simulator's clock ran ahead within the lead (the offline
/// runner hears it at its stamp); once the lead has passed, `command_lead` after now.
#[test]
fn an_unannounced_change_ramps_from_its_stamp_not_from_the_simulators_clock() {
    let on_time = unannounced_ramp_start(0.003, 1.0);
    assert!((on_time - 1.003).abs() < 1e-12, "{on_time}");
    let ahead = unannounced_ramp_start(0.003, 1.002);
    assert_eq!(ahead, on_time, "the clock 2 ms ahead, within the 3 ms lead");
    let past = unannounced_ramp_start(0.003, 1.01);
    assert!(
        (past - 1.013).abs() < 1e-12,
        "lead passed: from now, {past}"
    );
}

/// The left robot at own gains `own`·I stamped `t` (s), announcing a ramp of its own gains
/// to 250 1/s² from `start` (s) for `duration` (s).
fn ramping_left(own: f64, t: f64, seq: u64, start: f64, duration: f64) -> (Id, PartnerState) {
    let (left, mut s) = robot("left", own, own, t, seq);
    s.planned_ramps = vec![dyad_proto::messages::PlannedRamp {
        start,
        duration,
        target_kp: diag6(250.0).to_wire(),
        reason: "test".into(),
    }];
    (left, s)
}

/// Both robots at full strength, stamped and heard at `t` (s): nothing to command.
fn both_at_full_strength(logic: &mut Coordinator, t: f64) {
    logic.on_sim_time(t);
    for (id, s) in [
        robot("left", 500.0, 500.0, t, 1),
        robot("right", 500.0, 500.0, t, 1),
    ] {
        assert!(logic.on_state(id, s).commands.is_empty());
    }
}

/// Two robots, planning enabled, a 3 ms lead; the simulator's status says `heard`
/// before both arms' states stamped 1 s arrive (the right's first), the left's
/// announcing the ramp to 250 1/s² it began at 0.9 s (0.5 s long): the compensating
/// commands' ramp (start, end).
fn joined_ramp(heard: f64) -> (f64, f64) {
    let mut logic = planning_pair(Policy {
        command_lead: 0.003,
        ..Policy::default()
    });
    logic.on_sim_time(heard);
    let (right, s) = robot("right", 500.0, 500.0, 1.0, 1);
    assert!(logic.on_state(right, s).commands.is_empty());
    let (left, s) = ramping_left(400.0, 1.0, 1, 0.9, 0.5);
    let out = logic.on_state(left, s);
    assert!(!out.commands.is_empty(), "the team is compensated");
    // Every command joins the ramp alike.
    let ramps: Vec<(f64, f64)> = out
        .commands
        .iter()
        .map(|c| (c.ramp_start, c.ramp_start + c.ramp_duration))
        .collect();
    assert!(ramps.iter().all(|r| *r == ramps[0]), "{ramps:?}");
    assert!(
        out.commands
            .iter()
            .all(|c| c.ramp_shape == dyad_control::RampShape::Smooth),
        "a followed ramp is a smoothstep, as the partner's own"
    );
    ramps[0]
}

/// A ramp under way is joined `command_lead` after the announcing state's stamp,
/// however far the simulator's clock ran ahead within the lead, and ends with it.
#[test]
fn an_announced_ramp_under_way_is_joined_from_its_stamp() {
    let (start, end) = joined_ramp(1.0);
    assert!((start - 1.003).abs() < 1e-12, "{start}");
    assert!((end - 1.4).abs() < 1e-12, "{end}");
    assert_eq!(joined_ramp(1.002), (start, end), "the clock 2 ms ahead");
    let (late, end) = joined_ramp(1.01);
    assert!(
        (late - 1.013).abs() < 1e-12,
        "lead passed: from now, {late}"
    );
    assert!((end - 1.4).abs() < 1e-12, "{end}");
}

/// A ramp under way is joined `command_lead` (here 50 ms) from the stamp of the state
/// that first showed it, though the announcing arm's next state (10 ms on) comes before
/// its partner's of the first instant: the plan is made for that instant, as the offline
/// runner makes it (over the network it was once joined from the next state, 10 ms late:
/// 65.3 µm against 57.2 µm offline in two-pandas-unannounced-ramp, 2026-12-24).
#[test]
fn a_ramp_under_way_is_joined_from_the_state_that_first_showed_it() {
    let mut logic = planning_pair(Policy {
        command_lead: 0.05,
        ..Policy::default()
    });
    both_at_full_strength(&mut logic, 0.99);
    logic.on_sim_time(1.0);
    for (id, s) in [
        ramping_left(400.0, 1.0, 2, 0.9, 0.5),
        ramping_left(400.0, 1.01, 3, 0.9, 0.5),
    ] {
        assert!(
            logic.on_state(id, s).commands.is_empty(),
            "waits for the right"
        );
    }
    let (right, s) = robot("right", 500.0, 500.0, 1.0, 2);
    let out = logic.on_state(right, s);
    assert!(!out.commands.is_empty(), "the team is compensated");
    for c in &out.commands {
        assert!((c.ramp_start - 1.05).abs() < 1e-12, "{}", c.ramp_start);
        assert!((c.ramp_start + c.ramp_duration - 1.4).abs() < 1e-12);
    }
}

/// A state stamped before an announced step, heard after the simulator's clock passed
/// it (a loaded host), still shows the old own gains: the step is what they are heading
/// to, not an unannounced change back, so nothing is re-planned. (Judged at the
/// coordinator's clock, the ramp was forgotten, the old gains read as a recovery and the
/// new ones as a fresh weakening: two-pandas-weave's 5 s step went uncompensated over the
/// network until the re-plan took effect.)
#[test]
fn a_state_from_before_an_announced_step_heard_after_it_changes_no_plan() {
    let mut logic = planning_pair(Policy {
        command_lead: 0.2,
        ..Policy::default()
    });
    logic.on_sim_time(4.5);
    let (right, s) = robot("right", 500.0, 500.0, 4.5, 1);
    assert!(logic.on_state(right, s).commands.is_empty());
    let (left, s) = ramping_left(500.0, 4.5, 1, 5.0, 0.0);
    let out = logic.on_state(left, s);
    assert!(
        !out.commands.is_empty(),
        "the announced step is compensated"
    );
    assert!(
        out.commands
            .iter()
            .all(|c| (c.ramp_start - 5.0).abs() < 1e-12)
    );
    // The simulator's clock runs past the step before the arms' states of 4.99 s arrive.
    logic.on_sim_time(5.05);
    for (id, s) in [
        ramping_left(500.0, 4.99, 50, 5.0, 0.0),
        robot("right", 500.0, 500.0, 4.99, 50),
    ] {
        let out = logic.on_state(id.clone(), s);
        assert!(
            out.commands.is_empty(),
            "{id} at 4.99 s: {:?}",
            out.commands
        );
    }
    // After the step: the new own gains are those planned for.
    let (left, s) = robot("left", 250.0, 250.0, 5.0, 51);
    assert!(logic.on_state(left, s).commands.is_empty());
}

/// An announced change is planned from every partner's state of its instant: the
/// right's state stamped with the announcement may reach the coordinator after the
/// simulator's clock ran past SNAPSHOT_WAIT (a loaded host, a lock-step world), and the
/// plan waits for it — up to half the way to the ramp's start, then plans without it.
#[test]
fn an_announced_change_waits_for_every_partners_state_of_its_instant() {
    let announced = |logic: &mut Coordinator| {
        both_at_full_strength(logic, 0.49);
        logic.on_sim_time(0.5);
        let (left, s) = ramping_left(500.0, 0.5, 2, 1.0, 0.0);
        assert!(logic.on_state(left, s).commands.is_empty(), "waits");
        logic.on_sim_time(0.53);
        logic.tick().commands
    };
    let mut logic = planning_pair(Policy::default());
    assert!(announced(&mut logic).is_empty(), "still waits at 0.53 s");
    let (right, s) = robot("right", 500.0, 500.0, 0.5, 2);
    let out = logic.on_state(right, s);
    assert!(
        !out.commands.is_empty(),
        "planned once the right's state came"
    );
    assert!(out.commands.iter().all(|c| c.ramp_start == 1.0));
    // Never heard, and not stale for a second: planned without it halfway to the ramp.
    let patient = Policy {
        stale_after: 1.0,
        ..Policy::default()
    };
    let mut logic = planning_pair(patient.clone());
    assert!(announced(&mut logic).is_empty());
    logic.on_sim_time(0.74);
    assert!(logic.tick().commands.is_empty(), "waits until 0.75 s");
    logic.on_sim_time(0.76);
    assert!(!logic.tick().commands.is_empty(), "planned without it");
}

/// The left robot's state `(id, s)` with its apparent mass `factor` times the test's
/// (its stiffness to match).
fn heavier((id, mut s): (Id, PartnerState), factor: f64, kp: f64) -> (Id, PartnerState) {
    let lambda = test_lambda() * factor;
    s.apparent_mass = Some(lambda.to_wire());
    s.stiffness = robot_world_stiffness(&lambda, &Matrix3::identity(), &diag6(kp)).to_wire();
    (id, s)
}

/// The plan of an announced change is the same whatever order the partners' states of
/// its instant arrive in: the left announces off the 100 Hz grid (0.503 s), and its own
/// state of the plan's instant (0.51 s, the right's first after the announcement) may
/// come after the right's. Planned on the right's arrival, the left was planned from its
/// announcement, and the plan hung on the order (two-pandas-weave over the network: the
/// phase after the 1 s step 19.7 nm from the offline runner's, 2026-12-24).
#[test]
fn an_announced_plan_does_not_hang_on_the_order_of_arrival() {
    let plan = |left_first: bool| -> Vec<[f64; 6]> {
        let mut logic = planning_pair(Policy::default());
        both_at_full_strength(&mut logic, 0.49);
        logic.on_sim_time(0.505);
        let (left, s) = ramping_left(500.0, 0.503, 2, 1.0, 0.0);
        assert!(logic.on_state(left, s).commands.is_empty(), "waits");
        let left = heavier(ramping_left(500.0, 0.51, 3, 1.0, 0.0), 1.05, 500.0);
        let right = robot("right", 500.0, 500.0, 0.51, 2);
        let order = if left_first {
            [left, right]
        } else {
            [right, left]
        };
        logic.on_sim_time(0.512);
        let mut commands = Vec::new();
        for (id, s) in order {
            commands.extend(logic.on_state(id, s).commands);
        }
        assert_eq!(commands.len(), 2, "one plan: {commands:?}");
        commands
            .iter()
            .map(|c| std::array::from_fn(|i| c.kp[(i, i)]))
            .collect()
    };
    assert_eq!(plan(true), plan(false));
}

/// A restarted coordinator (epoch 2) that has heard only the compensated right arm
/// (running epoch 1's command) waits for the expected left arm instead of planning for
/// the right alone — which relaxes it to nominal — and then keeps its gains.
#[test]
fn a_restart_waits_for_the_expected_partners_before_it_plans() {
    let expected = vec![Id::new("left").unwrap(), Id::new("right").unwrap()];
    let mut logic = Coordinator::new(
        Id::new("coordinator").unwrap(),
        expected,
        Policy::default(),
        2,
    );
    let mut gate = StartGate::new(0.5, 10.0);
    let (id, mut right) = robot("right", 500.0, 500.0, 3.0, 0);
    // What the first coordinator's plan gave it (epoch 1), in the same team.
    let (_, first, _) = left_weakens(true);
    let kp = first.commands[0].kp;
    right.kp = Some(kp.to_wire());
    right.applied_command = Some(dyad_proto::messages::CommandRef {
        epoch: 1,
        command_id: 1,
    });
    logic.on_liveness(id.clone(), true);
    logic.on_state(id, right);
    assert_eq!(logic.inherited_compensation(), vec!["right".to_string()]);
    assert!(
        gate.poll(0.6, &mut logic).is_none(),
        "left not heard: no plan yet"
    );
    assert!(!gate.planning());
    let (id, left) = robot("left", 250.0, 250.0, 3.0, 0);
    logic.on_liveness(id.clone(), true);
    logic.on_state(id, left);
    let out = gate
        .poll(0.7, &mut logic)
        .expect("every expected partner heard: planning");
    assert!(
        out.commands
            .iter()
            .all(|c| c.target != "right" || c.kp == kp),
        "the right arm keeps its compensation: {:?}",
        out.commands
    );
}

/// Without expected partners the gate plans at the end of the grace from what it has
/// heard: for the right arm alone, nobody is weak, and it is relaxed (the jolt the
/// expected list prevents; the coordinator warns of it).
#[test]
fn without_expected_partners_a_restart_plans_for_the_partners_heard() {
    let mut logic = Coordinator::new(
        Id::new("coordinator").unwrap(),
        vec![],
        Policy::default(),
        2,
    );
    let mut gate = StartGate::new(0.5, 10.0);
    let (id, mut right) = robot("right", 500.0, 500.0, 3.0, 0);
    right.kp = Some(diag6(900.0).to_wire());
    right.applied_command = Some(dyad_proto::messages::CommandRef {
        epoch: 1,
        command_id: 1,
    });
    logic.on_liveness(id.clone(), true);
    logic.on_state(id, right);
    let out = gate.poll(0.6, &mut logic).expect("grace over: planning");
    assert_eq!(out.commands.len(), 1, "{:?}", out.commands);
    assert_eq!(out.commands[0].kp, diag6(500.0), "relaxed to nominal");
}

#[test]
fn a_compensating_coordinator_commands_the_partner() {
    let (logic, out, status) = left_weakens(true);
    assert_eq!(out.commands.len(), 1);
    assert_eq!(out.commands[0].target, "right");
    assert!(out.commands[0].kp[(2, 2)] > 500.0, "the right arm stiffens");
    assert_eq!(logic.commands_sent, 1);
    assert!(status.compensation.active);
    assert_eq!(status.compensation.compensators, vec!["right".to_string()]);
    assert!(status.compensation.remaining_deficit_norm < 1e-6);
}

#[test]
fn a_monitor_only_coordinator_reports_the_weakening_and_commands_nothing() {
    let (mut logic, out, status) = left_weakens(false);
    assert!(out.commands.is_empty(), "{:?}", out.commands);
    assert_eq!(logic.commands_sent, 0);
    assert_eq!(logic.compensations, 0);
    assert!(
        out.events
            .iter()
            .any(|e| e.kind == EventKind::Weakening && e.partner.as_deref() == Some("left")),
        "{:?}",
        out.events
    );
    assert!(out.events.iter().all(|e| e.kind != EventKind::Compensation));
    let c = &status.compensation;
    assert_eq!(c.weakened, vec!["left".to_string()]);
    assert!(!c.active);
    assert!(c.compensators.is_empty());
    // The deficit stays open, and the load sags further under the reference wrench.
    assert!(
        c.remaining_deficit_norm > 100.0,
        "{}",
        c.remaining_deficit_norm
    );
    let growth = c.deviation_growth.expect("deviation growth");
    assert!(growth[2] < 0.0, "{growth:?}");
    assert!(status.predicted_deviation[2] < 0.0);
    assert!(status.alarms.is_empty(), "{:?}", status.alarms);
    // The left arm recovers: a recovery, still no command, nothing left open.
    logic.on_sim_time(0.2);
    let (id, s) = robot("left", 500.0, 500.0, 0.2, 2);
    let out = logic.on_state(id, s);
    assert!(out.commands.is_empty());
    assert!(out.events.iter().any(|e| e.kind == EventKind::Recovery));
    let c = logic.status().compensation;
    assert!(c.weakened.is_empty());
    assert_eq!(c.remaining_deficit_norm, 0.0);
}

/// The right arm is in its safe hold when the left one weakens: the plan does not
/// command it, and the left arm (a weakened partner may compensate within its
/// envelope) takes the compensation alone.
#[test]
fn a_partner_in_its_safe_hold_is_not_commanded() {
    let mut logic = coordinator(Policy::default());
    let (left, l) = robot("left", 500.0, 500.0, 0.0, 0);
    let (right, mut r) = robot("right", 500.0, 500.0, 0.0, 0);
    r.safe_hold = true;
    for (id, s) in [(left, l), (right, r.clone())] {
        logic.on_liveness(id.clone(), true);
        logic.on_state(id, s);
    }
    assert!(logic.enable_planning().commands.is_empty());
    logic.on_sim_time(0.1);
    let (right, mut r1) = robot("right", 500.0, 500.0, 0.1, 1);
    r1.safe_hold = true;
    logic.on_state(right, r1);
    let (id, s) = robot("left", 250.0, 250.0, 0.1, 1);
    let out = logic.on_state(id, s);
    assert!(
        out.commands.iter().all(|c| c.target != "right"),
        "{:?}",
        out.commands
    );
    assert_eq!(
        logic.status().compensation.compensators,
        vec!["left".to_string()]
    );
}

/// The left arm falls silent (its states stop; the right's go on). Held in the plan
/// by default: nothing is commanded. With `lost_robot = compensate` the right arm
/// stiffens for it, the left is never commanded, the status names it weakened; once
/// the left is heard again the right returns to its own gains.
#[test]
fn a_silent_robot_is_held_or_compensated_for_as_the_policy_says() {
    let silence = |lost_robot: LostRobot| {
        let mut logic = planning_pair(Policy {
            lost_robot,
            ..Policy::default()
        });
        // Past stale_after (0.1 s) the left's last state, at 0, is old.
        let commands = right_alone(&mut logic, 1..=3);
        (logic, commands)
    };
    let (_, held) = silence(LostRobot::Hold);
    assert!(held.is_empty(), "held in the plan: {held:?}");

    let (mut logic, sent) = silence(LostRobot::Compensate);
    assert!(!sent.is_empty(), "the right arm compensates");
    assert!(sent.iter().all(|c| c.target == "right"), "{sent:?}");
    let stiffer = sent[sent.len() - 1].kp;
    assert!(stiffer.trace() > 6.0 * 500.0 * 1.5, "{stiffer}");
    let status = logic.status();
    assert_eq!(status.compensation.weakened, vec!["left".to_string()]);
    assert_eq!(status.compensation.compensators, vec!["right".to_string()]);

    // The left is heard again, at full strength: the right relaxes to its own gains.
    logic.on_sim_time(0.2);
    let (left, l) = robot("left", 500.0, 500.0, 0.2, 1);
    let mut back = logic.on_state(left, l).commands;
    back.extend(logic.tick().commands);
    let relaxed = back
        .iter()
        .rev()
        .find(|c| c.target == "right")
        .map(|c| c.kp)
        .expect("a command back to the right's own gains");
    assert!((relaxed - diag6(500.0)).norm() < 1e-6 * 500.0, "{relaxed}");
    assert!(logic.status().compensation.weakened.is_empty());
}

/// tests/hosts/ run B's case: the left arm weakened and compensated, then silent
/// (compensated for whole), then heard again, still weakened: the right arm returns
/// to the compensation of the weakening, not to its gains for a silent partner.
#[test]
fn a_weakened_robot_heard_again_gets_its_compensation_back() {
    let mut logic = planning_pair(Policy {
        lost_robot: LostRobot::Compensate,
        ..Policy::default()
    });
    let last_right = |commands: &[Command]| {
        commands
            .iter()
            .rev()
            .find(|c| c.target == "right")
            .map(|c| c.kp)
    };
    // The left weakens to 250 (unannounced) at 0.05.
    logic.on_sim_time(0.05);
    let (right, r) = robot("right", 500.0, 500.0, 0.05, 1);
    logic.on_state(right, r);
    let (left, l) = robot("left", 250.0, 250.0, 0.05, 1);
    let mut out = logic.on_state(left, l).commands;
    out.extend(logic.tick().commands);
    let for_weakening = last_right(&out).expect("the right compensates the weakening");
    // The left's team link is cut: its token vanishes, its states stop; the right's go
    // on.
    let mut silent = logic.on_liveness(Id::new("left").unwrap(), false).commands;
    silent.extend(right_alone(&mut logic, 2..=6));
    let for_silence = last_right(&silent).expect("the right compensates the silence");
    assert!(
        for_silence.trace() > for_weakening.trace() * 1.05,
        "{for_silence} vs {for_weakening}"
    );
    // The link is back: the left is heard again, still at 250, its state before its
    // token.
    let mut back = Vec::new();
    for k in 7..=9u64 {
        let t = 0.05 * k as f64;
        logic.on_sim_time(t);
        let (left, l) = robot("left", 250.0, 250.0, t, k);
        back.extend(logic.on_state(left.clone(), l).commands);
        if k == 7 {
            back.extend(logic.on_liveness(left, true).commands);
        }
        let (right, r) = robot("right", 500.0, 500.0, t, k);
        back.extend(logic.on_state(right, r).commands);
        back.extend(logic.tick().commands);
    }
    let returned = last_right(&back).expect("a command back to the weakening's compensation");
    assert!(
        (returned - for_weakening).norm() < 1e-6 * for_weakening.norm(),
        "{returned} vs {for_weakening}"
    );
}

/// Only the right arm is heard, at full strength, at t = 0.05 k s for each k of
/// `ticks` (the clock and a status tick with each): the commands that go out.
fn right_alone(logic: &mut Coordinator, ticks: std::ops::RangeInclusive<u64>) -> Vec<Command> {
    let mut commands = Vec::new();
    for k in ticks {
        let t = 0.05 * k as f64;
        logic.on_sim_time(t);
        let (right, r) = robot("right", 500.0, 500.0, t, k);
        commands.extend(logic.on_state(right, r).commands);
        commands.extend(logic.tick().commands);
    }
    commands
}

/// A team of two robots at full strength, planning, with the trusted clock at 0.
fn planning_pair(cfg: Policy) -> Coordinator {
    let mut logic = coordinator(cfg);
    logic.on_sim_time(0.0);
    for (id, s) in [
        robot("left", 500.0, 500.0, 0.0, 0),
        robot("right", 500.0, 500.0, 0.0, 0),
    ] {
        logic.on_liveness(id.clone(), true);
        logic.on_state(id, s);
    }
    assert!(logic.enable_planning().commands.is_empty());
    logic
}

#[test]
fn one_sender_cannot_push_the_clock_away_from_the_team() {
    let mut logic = planning_pair(Policy::default());
    // Far ahead of everybody else: refused outright.
    let left = Id::new("left").unwrap();
    let e = logic.admit_state(&left, 1e11).unwrap_err();
    assert_eq!(e.reason, dyad_proto::RejectReason::FromFuture);
    // Just inside the tolerance, again and again: the clock stays within half a
    // stale_after of the others, so the right arm's genuine states stay fresh.
    for k in 0..100 {
        let stamp = 0.01 * k as f64;
        logic.on_sim_time(stamp);
        let (id, s) = robot("right", 500.0, 500.0, stamp, k);
        logic.admit_state(&id, stamp).unwrap();
        logic.on_state(id, s);
        let forged = stamp + 0.99;
        logic.admit_state(&left, forged).unwrap();
        let (id, s) = robot("left", 500.0, 500.0, forged, 1000 + k);
        logic.on_state(id, s);
        assert!(
            logic.now() <= stamp + 0.05 + 1e-12,
            "{} at {stamp}",
            logic.now()
        );
        let right = Id::new("right").unwrap();
        assert!(logic.admit_state(&right, stamp).is_ok());
    }
    let out = logic.tick();
    assert!(
        !out.events
            .iter()
            .any(|e| e.kind == EventKind::Alarm && e.partner.as_deref() == Some("right")),
        "{:?}",
        out.events
    );
}

#[test]
fn a_team_whose_clock_jumps_together_is_admitted_again() {
    // No trusted clock: the partners' stamps are the only clock (the coordinator
    // stalled for 5 s of their time, say).
    let mut logic = coordinator(Policy::default());
    let admit = |logic: &mut Coordinator, name: &str, stamp: f64, seq: u64| {
        let (id, s) = robot(name, 500.0, 500.0, stamp, seq);
        let r = logic.admit_state(&id, stamp);
        if r.is_ok() {
            logic.on_state(id, s);
        }
        r.map_err(|e| e.reason)
    };
    assert_eq!(admit(&mut logic, "left", 1.0, 0), Ok(()));
    assert_eq!(admit(&mut logic, "right", 1.0, 0), Ok(()));
    // The first jumped state is ahead of everybody else's: refused, but claimed.
    assert_eq!(
        admit(&mut logic, "left", 6.0, 1),
        Err(dyad_proto::RejectReason::FromFuture)
    );
    // The other partner agrees with that claim: admitted, and then the first too.
    assert_eq!(admit(&mut logic, "right", 6.0, 1), Ok(()));
    assert_eq!(admit(&mut logic, "left", 6.01, 2), Ok(()));
    assert!((logic.now() - 6.01).abs() < 1e-12, "{}", logic.now());
    // One sender alone still cannot vouch for itself, however often it claims.
    for k in 0..10 {
        assert_eq!(
            admit(&mut logic, "left", 100.0 + k as f64, 3 + k),
            Err(dyad_proto::RejectReason::FromFuture)
        );
    }
    assert_eq!(admit(&mut logic, "right", 6.02, 2), Ok(()));
}

#[test]
fn an_oscillating_partner_is_held_not_followed() {
    let mut logic = planning_pair(Policy::default());
    let mut commands = 0;
    let mut flapping = 0;
    // The right arm applies each command it gets, by the next state.
    let mut applied = None;
    // Forged and genuine states alternating: 250, 500, 250, 500, … every 10 ms.
    for k in 1..=100_u64 {
        let t = 0.01 * k as f64;
        logic.on_sim_time(t);
        let kp = if k % 2 == 1 { 250.0 } else { 500.0 };
        let (id, s) = robot("left", kp, kp, t, k);
        let mut out = logic.on_state(id, s);
        let (rid, mut rs) = robot("right", 500.0, 500.0, t, k);
        rs.kp = logic.last_sent.get("right").map(ToWire::to_wire).or(rs.kp);
        rs.applied_command = applied;
        out.merge(logic.on_state(rid, rs));
        out.merge(logic.tick());
        commands += out.commands.len();
        if let Some(c) = out.commands.iter().rev().find(|c| c.target == "right") {
            applied = Some(dyad_proto::messages::CommandRef {
                epoch: c.epoch,
                command_id: c.command_id,
            });
        }
        for e in &out.events {
            if e.kind == EventKind::Flapping
                || (e.kind == EventKind::Alarm
                    && e.data.as_ref().is_some_and(|d| d["alarm"] == "flapping"))
            {
                flapping += 1;
            }
        }
    }
    // Six reversals make it flapping: a handful of commands, then none.
    assert_eq!(flapping, 1, "one flapping report");
    assert!(
        commands <= 8,
        "{commands} commands for 100 alternating states"
    );
    let status = logic.status();
    assert!(
        status.alarms.iter().any(|a| a.kind == AlarmKind::Flapping),
        "{:?}",
        status.alarms
    );
    // Steady again (a genuine weakening that stays): followed once the window passed.
    let mut sent = 0;
    for k in 101..=300_u64 {
        let t = 0.01 * k as f64;
        logic.on_sim_time(t);
        let (id, s) = robot("left", 250.0, 250.0, t, k);
        sent += logic.on_state(id, s).commands.len();
        sent += logic.tick().commands.len();
    }
    assert!(sent >= 1, "the steady weakening is compensated");
    assert!(
        !logic
            .status()
            .alarms
            .iter()
            .any(|a| a.kind == AlarmKind::Flapping),
        "the flapping alarm cleared"
    );
}

#[test]
fn commands_to_one_partner_are_capped_per_second() {
    let mut logic = planning_pair(Policy {
        max_commands_per_s: 5,
        flap_reversals: 1000,
        ..Policy::default()
    });
    let mut times = Vec::new();
    // A partner whose gains fall a little every 10 ms for 2 s: 200 re-plans due.
    for k in 1..=200_u64 {
        let t = 0.01 * k as f64;
        logic.on_sim_time(t);
        let kp = 500.0 - k as f64;
        let (id, s) = robot("left", kp, kp, t, k);
        let mut out = logic.on_state(id, s);
        out.merge(logic.tick());
        times.extend(out.commands.iter().map(|c| c.header.stamp));
    }
    for w in times.windows(6) {
        assert!(w[5] - w[0] >= 1.0 - 1e-9, "6 commands within 1 s: {w:?}");
    }
    assert!(times.len() >= 10, "{} commands", times.len());
}

/// A command whose target's states go on naming no command once it is due (refused, or
/// lost) is sent again, with a new id, from a new plan — [`RESEND_LIMIT`] times in a
/// row, then no more until the plan changes; a state that names it applied ends the wait.
#[test]
fn a_command_the_target_never_applies_is_sent_again() {
    let (mut logic, out, _) = left_weakens(true);
    let first = out.commands[0].clone();
    assert_eq!(first.target, "right");
    let due = first.ramp_start + NOT_APPLIED_AFTER;
    let mut seq = 1;
    let mut right_at = |logic: &mut Coordinator, t: f64, applied: Option<u64>| {
        seq += 1;
        logic.on_sim_time(t);
        let (id, mut s) = robot("right", 500.0, 500.0, t, seq);
        s.applied_command = applied.map(|command_id| dyad_proto::messages::CommandRef {
            epoch: 1,
            command_id,
        });
        logic.on_state(id, s)
    };
    // Before it is due, a state without it is no news.
    assert!(right_at(&mut logic, due - 0.05, None).commands.is_empty());
    let mut ids = vec![first.command_id];
    let mut t = due;
    for _ in 0..RESEND_LIMIT {
        let out = right_at(&mut logic, t, None);
        assert_eq!(
            out.commands.len(),
            1,
            "sent again at {t}: {:?}",
            out.commands
        );
        let again = &out.commands[0];
        assert_eq!(again.target, "right");
        assert!(
            !differs(&again.kp, &first.kp, 1e-6),
            "the same plan: {:?}",
            diagonal(&again.kp)
        );
        assert!(again.command_id > *ids.last().expect("an id"));
        ids.push(again.command_id);
        t = again.ramp_start + NOT_APPLIED_AFTER;
    }
    let out = right_at(&mut logic, t, None);
    assert!(
        out.commands.is_empty(),
        "{RESEND_LIMIT} times in a row, then not again: {:?}",
        out.commands
    );
    assert_eq!(logic.commands_sent, 1 + u64::from(RESEND_LIMIT));

    // Applied in time: never sent again.
    let (mut logic, out, _) = left_weakens(true);
    let first = &out.commands[0];
    let due = first.ramp_start + NOT_APPLIED_AFTER;
    let mut seq = 1;
    for t in [first.ramp_start, due, due + 0.5] {
        seq += 1;
        logic.on_sim_time(t);
        let (id, mut s) = robot("right", 500.0, 500.0, t, seq);
        s.kp = Some(first.kp.to_wire());
        s.applied_command = Some(dyad_proto::messages::CommandRef {
            epoch: 1,
            command_id: first.command_id,
        });
        assert!(logic.on_state(id, s).commands.is_empty(), "at {t}");
    }
}

/// `heard` holds at the start of a command its live target has not yet named applied
/// (a lock-step world waits for the command's hop too), and moves on once it has.
#[test]
fn heard_holds_at_a_command_not_yet_applied() {
    let (mut logic, out, _) = left_weakens(true);
    assert!(!out.commands.is_empty(), "a compensation");
    let start = out
        .commands
        .iter()
        .map(|c| c.ramp_start)
        .fold(f64::INFINITY, f64::min);
    let sent = |target: &str| {
        out.commands
            .iter()
            .find(|c| c.target == target)
            .map(Command::reference)
    };
    let both_at = |logic: &mut Coordinator, t: f64, seq: u64, named: bool| {
        logic.on_sim_time(t);
        for (name, k) in [("left", 250.0), ("right", 500.0)] {
            let (id, mut s) = robot(name, k, k, t, seq);
            if named {
                s.applied_command = sent(name);
            }
            assert!(logic.on_state(id, s).commands.is_empty(), "{name} at {t}");
        }
    };
    both_at(&mut logic, 0.15, 2, false);
    assert!(start < 0.15);
    assert_eq!(logic.heard(), Some(start), "held at the commands' start");
    both_at(&mut logic, 0.16, 3, true);
    assert_eq!(logic.heard(), Some(0.16), "applied: the newest states");
}

/// How far the coordinator has decided (its `TeamClock`): the oldest of the live
/// partners' newest states — a robot while alive, however late; a person only while
/// fresh; a partner gone does not hold it back.
#[test]
fn heard_is_the_oldest_live_partners_newest_state() {
    let mut logic = coordinator(Policy::default());
    assert_eq!(logic.heard(), None, "nothing heard");
    for (id, s) in [
        robot("left", 500.0, 500.0, 0.10, 1),
        robot("right", 500.0, 500.0, 0.12, 1),
    ] {
        logic.on_liveness(id.clone(), true);
        logic.on_state(id, s);
    }
    assert_eq!(logic.heard(), Some(0.10));
    let (id, s) = robot("left", 500.0, 500.0, 0.13, 2);
    logic.on_state(id, s);
    assert_eq!(logic.heard(), Some(0.12));
    // Right gone: left alone.
    logic.on_liveness(Id::new("right").unwrap(), false);
    assert_eq!(logic.heard(), Some(0.13));
    // Back, and silent while left and the simulator's clock run on past stale_after: an
    // alive robot holds the clock (the simulator gives a stopped one up).
    logic.on_liveness(Id::new("right").unwrap(), true);
    assert_eq!(logic.heard(), Some(0.12));
    let late = 0.13 + Policy::default().stale_after + 0.05;
    logic.on_sim_time(late);
    let (id, s) = robot("left", 500.0, 500.0, late, 3);
    logic.on_state(id, s);
    assert_eq!(
        logic.heard(),
        Some(0.12),
        "an alive robot late is waited for"
    );
    // Its late states, refused as stale, still move the clock on.
    let (id, s) = robot("right", 500.0, 500.0, 0.14, 2);
    logic.on_state(id, s);
    assert_eq!(logic.heard(), Some(0.14));
    // Gone: left alone.
    logic.on_liveness(Id::new("right").unwrap(), false);
    assert_eq!(logic.heard(), Some(late));
    // A person's estimate counts only while fresh.
    let (id, s) = person(400.0, late - 0.01);
    logic.on_liveness(id.clone(), true);
    logic.on_state(id, s);
    assert_eq!(logic.heard(), Some(late - 0.01));
    let later = late + Policy::default().stale_after + 0.05;
    logic.on_sim_time(later);
    let (id, s) = robot("left", 500.0, 500.0, later, 4);
    logic.on_state(id, s);
    assert_eq!(
        logic.heard(),
        Some(later),
        "a stale estimate does not hold it"
    );

    // Expected partners: no clock until every one has sent a state.
    let expected = vec![Id::new("left").unwrap(), Id::new("right").unwrap()];
    let mut logic = Coordinator::new(
        Id::new("coordinator").unwrap(),
        expected,
        Policy::default(),
        1,
    );
    let (id, s) = robot("left", 500.0, 500.0, 0.10, 1);
    logic.on_liveness(id.clone(), true);
    logic.on_state(id, s);
    assert_eq!(logic.heard(), None, "right expected, not heard yet");
    let (id, s) = robot("right", 500.0, 500.0, 0.11, 1);
    logic.on_liveness(id.clone(), true);
    logic.on_state(id, s);
    assert_eq!(logic.heard(), Some(0.10));
}
