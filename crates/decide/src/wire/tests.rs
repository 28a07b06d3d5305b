use super::*;
use dyad_proto::{HeaderSource, Id};

fn diag6(k: f64) -> dyad_proto::Mat6 {
    Matrix6::from_diagonal_element(k).to_wire()
}

/// What an agent with entries in [100, 1500] (±400 off the diagonal), ramping at most
/// 2000 /s² per s, publishes.
fn envelope() -> GainEnvelope {
    let env = Envelope::new([100.0; 6], [1500.0; 6], 400.0, Some(2000.0)).expect("envelope");
    to_envelope(&env)
}

/// A robot's state with every optional field there (from a person's, made a robot's).
fn robot_state() -> PartnerState {
    let header = HeaderSource::new(Id::new("left").expect("id")).next(1.5);
    let eye = Matrix3::identity();
    let mut s = crate::human_state(header, &eye, &eye, &Vector3::new(0.47, 0.0, 0.59));
    let lambda = Matrix6::from_fn(|i, j| if i == j { 3.0 } else { 0.01 * (i + j) as f64 });
    s.kind = PartnerKind::Robot;
    s.controller = "cartesian_computed_torque".into();
    s.grasp_rotation = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
    s.apparent_mass = Some(lambda.to_wire());
    s.kp = Some(Matrix6::from_fn(|i, j| 750.0 + (7 * i + j) as f64 * 0.1).to_wire());
    (s.kd, s.own_kp, s.nominal_kp) = (Some(diag6(44.72)), Some(diag6(500.0)), Some(diag6(500.0)));
    s.stiffness = (lambda * 500.0).to_wire();
    s.external_wrench = Some([0.1, -0.05, -9.78, 0.02, 0.3, 0.0]);
    s.pose_error = Some([1e-4, 0.0, 6.1e-3, 0.0, -1.2e-3, 0.0]);
    s.applied_command = Some(CommandRef {
        epoch: 7,
        command_id: 3,
    });
    s.envelope = Some(envelope());
    s.planned_ramps = vec![PlannedRamp {
        start: 2.0,
        duration: 0.5,
        target_kp: diag6(250.0),
        reason: "weakens".into(),
    }];
    s.safe_hold = true;
    s.jacobian = Some(vec![[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [0.5; 6]]);
    s.torque_rate_limit = Some(vec![1000.0, 1000.0]);
    s.tank = Some(TankLevel {
        level: 2.0,
        minimum: 0.5,
    });
    s
}

/// A state and a command cross the edge both ways unchanged; the Jacobian's wire columns
/// are its columns.
#[test]
fn states_and_commands_cross_the_edge_exactly() {
    let wire = robot_state();
    let view = from_state(&wire);
    assert_eq!(view.jacobian.as_ref().map(|j| j[(2, 0)]), Some(3.0));
    assert_eq!(view.kp.map(|k| k[(1, 4)]), Some(wire.kp.expect("kp")[1][4]));
    assert_eq!(to_state(&view), wire);
    let cmd = GainCommand {
        header: HeaderSource::new(Id::new("coordinator").expect("id")).next(2.0),
        target: "left".into(),
        command_id: 4,
        epoch: 7,
        kp: wire.kp.expect("kp"),
        ramp_start: 2.0,
        ramp_duration: 0.5,
        ramp_shape: Default::default(),
        reason: "compensate right".into(),
    };
    assert_eq!(to_command(&from_command(&cmd)), cmd);
    let linear = GainCommand {
        ramp_shape: dyad_proto::RampShape::Linear,
        ..cmd
    };
    assert_eq!(
        from_command(&linear).ramp_shape,
        dyad_control::RampShape::Linear
    );
    assert_eq!(to_command(&from_command(&linear)), linear);
}

/// The wire envelope as the agent enforces it and the planner bounds with it.
#[test]
fn envelope_from_the_wire_decides() {
    let wire = envelope();
    let env = from_envelope(&wire);
    let m = |k: &dyad_proto::Mat6| Matrix6::from_wire(k);
    assert!(env.contains(&m(&diag6(500.0)), 0.0));
    assert_eq!(
        env.violation(&m(&diag6(2000.0)), 0.0),
        Some((0, 0, 2000.0, 100.0, 1500.0))
    );
    let mut k = diag6(500.0);
    k[0][3] = -401.0;
    assert_eq!(
        env.violation(&m(&k), 0.0),
        Some((0, 3, -401.0, -400.0, 400.0))
    );
    let (lo, hi) = env.entry_bounds();
    assert_eq!((lo[(2, 2)], hi[(2, 2)]), (100.0, 1500.0));
    assert_eq!((lo[(0, 1)], hi[(0, 1)]), (-400.0, 400.0));
    // 500 → 250 at 2000 /s² per s takes 0.125 s.
    let d = env.min_ramp_duration(&m(&diag6(500.0)), &m(&diag6(250.0)));
    assert!((d - 0.125).abs() < 1e-12);
    // And back: what an agent publishes.
    assert_eq!(to_envelope(&env), wire);

    // A grasp-stiffness limit crosses both ways and decides as the planner's S_max.
    let limited = GainEnvelope {
        grasp_stiffness_max: Some(GraspStiffnessLimit {
            translational: 1e4,
            rotational: 1e3,
        }),
        ..envelope()
    };
    let env = from_envelope(&limited);
    assert_eq!(
        env.grasp_stiffness_max,
        Some(GraspStiffnessMax {
            translational: 1e4,
            rotational: 1e3
        })
    );
    assert_eq!(to_envelope(&env), limited);
    // Λ = I, K = 2·10⁴ I: the translational block is twice its limit.
    let identity = Matrix6::identity();
    let over = env.stiffness_violation(&identity, &(identity * 2e4), 1e-3);
    assert!(over.is_some_and(|r| (r - 20.0).abs() < 1e-9), "{over:?}");
    assert_eq!(
        env.stiffness_violation(&identity, &(identity * 900.0), 1e-3),
        None
    );
}

/// Bounds the wire cannot carry are capped, and the cap reads back as the same bounds.
#[test]
fn an_unbounded_envelope_goes_out_capped() {
    let env = Envelope::unbounded();
    let wire = to_envelope(&env);
    assert!(wire.kp_min.iter().all(|k| *k > 0.0));
    assert!(wire.max_rate <= MAX_MAGNITUDE);
    assert_eq!(from_envelope(&wire).max_rate, None);
    assert_eq!(to_envelope(&from_envelope(&wire)), wire);
}
