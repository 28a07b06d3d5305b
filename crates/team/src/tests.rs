use super::*;

fn spd(seed: f64) -> Matrix6<f64> {
    let a = Matrix6::from_fn(|i, j| ((i * 7 + j * 3) as f64 * seed).sin());
    a * a.transpose() + Matrix6::identity() * 2.0
}

fn robot(name: &str, seed: f64, p: Vector3<f64>, yaw: f64) -> RobotPartner {
    RobotPartner {
        name: name.into(),
        apparent_mass: spd(seed),
        base_rotation: *nalgebra::Rotation3::from_euler_angles(0.0, 0.0, yaw).matrix(),
        grasp_point: p,
        own_kp: Matrix6::identity() * 500.0,
        nominal_kp: Matrix6::identity() * 500.0,
        bounds: Envelope::unbounded(),
        weight: 0.0,
        compensates: true,
        tank: None,
    }
}

fn two_robots() -> TeamState {
    TeamState {
        robots: vec![
            robot("left", 0.3, Vector3::new(0.47, 0.0, 0.5), 0.0),
            robot(
                "right",
                0.7,
                Vector3::new(0.83, 0.0, 0.5),
                std::f64::consts::PI,
            ),
        ],
        humans: vec![],
        reference_point: Vector3::new(0.65, 0.0, 0.5),
    }
}

#[test]
fn full_plan_keeps_the_team_stiffness() {
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 250.0;
    let before = team.team(&|r| r.nominal_kp).unwrap().team_stiffness();
    let plan = team.plan(TeamModel::Full, None).unwrap();
    assert_eq!(plan.weakened, vec!["left".to_string()]);
    // One command per compensating robot: the weakened one keeps its own gains.
    assert_eq!(plan.commands.len(), 2);
    assert_eq!(plan.commands[0].kp, Matrix6::identity() * 250.0);
    let kp_right = plan.commands[1].kp;
    let after = team
        .team(&|r| {
            if r.name == "right" {
                kp_right
            } else {
                r.own_kp
            }
        })
        .unwrap()
        .team_stiffness();
    assert!((after - before).norm() < 1e-9 * before.norm());
    assert!(kp_right.trace() > 6.0 * 500.0, "the right arm stiffens");
}

#[test]
fn a_monitor_reports_the_open_deficit_and_commands_nothing() {
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 250.0;
    let w = Vector6::new(0.0, 0.0, -19.62, 0.0, 0.0, 0.0);
    let m = team.monitor(Some(&w)).unwrap();
    assert!(m.commands.is_empty());
    assert_eq!(m.weakened, vec!["left".to_string()]);
    assert!(!m.bound_binds);
    // The deficit is the left arm's whole drop, seen at o.
    let nominal = team.team(&|r| r.nominal_kp).unwrap().team_stiffness();
    let now = team.team(&|r| r.own_kp).unwrap().team_stiffness();
    assert!((m.remaining_deficit_norm - (nominal - now).norm()).abs() < 1e-9);
    assert!(m.remaining_deficit_norm > 0.0);
    let growth = m.deviation_growth.unwrap();
    assert!(growth[2] < 0.0, "the load sags further: {growth:?}");
    // At full strength: nothing weak, nothing open.
    let m = two_robots().monitor(Some(&w)).unwrap();
    assert!(m.weakened.is_empty() && m.commands.is_empty());
    assert_eq!(m.remaining_deficit_norm, 0.0);
    assert!(m.deviation_growth.is_none());
}

/// K_team with each robot at the plan's gains (its own gains if not commanded).
fn planned_team(team: &TeamState, plan: &Plan) -> Matrix6<f64> {
    team.team(&|r| {
        plan.commands
            .iter()
            .find(|c| c.robot == r.name)
            .map_or(r.own_kp, |c| c.kp)
    })
    .unwrap()
    .team_stiffness()
}

#[test]
fn a_second_weakening_of_the_compensating_arm_is_compensated_too() {
    // Left weakened (300) and right, which was compensating it, steps to 400: both
    // weak, both compensate, from their own gains.
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 300.0;
    team.robots[1].own_kp = Matrix6::identity() * 400.0;
    let nominal = team.nominal_team_stiffness().unwrap();
    let plan = team.plan(TeamModel::Full, None).unwrap();
    assert_eq!(plan.weakened, vec!["left".to_string(), "right".to_string()]);
    assert_eq!(plan.commands.len(), 2);
    assert!(
        plan.remaining_deficit_norm < 1e-9 * nominal.norm(),
        "{}",
        plan.remaining_deficit_norm
    );
    let after = planned_team(&team, &plan);
    assert!((after - nominal).norm() < 1e-9 * nominal.norm());
    assert!(!plan.bound_binds);
}

#[test]
fn the_strong_arm_compensates_first_and_the_weak_one_keeps_its_own_gains() {
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 300.0;
    let nominal = team.nominal_team_stiffness().unwrap();
    let plan = team.plan(TeamModel::Full, None).unwrap();
    let left = plan.commands.iter().find(|c| c.robot == "left").unwrap();
    assert_eq!(
        left.kp,
        Matrix6::identity() * 300.0,
        "left is not stiffened again"
    );
    assert!((planned_team(&team, &plan) - nominal).norm() < 1e-9 * nominal.norm());
}

#[test]
fn a_bounded_strong_arm_leaves_the_rest_to_the_weak_one_and_then_reports_the_deficit() {
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 300.0;
    // Right may not go past 550 on the diagonal (and 0 off it): not enough alone.
    team.robots[1].bounds = Envelope::diagonal(0.0, 550.0, 0.0).unwrap();
    let nominal = team.nominal_team_stiffness().unwrap();
    let plan = team.plan(TeamModel::Full, None).unwrap();
    let left = plan.commands.iter().find(|c| c.robot == "left").unwrap();
    assert!(
        left.kp.trace() > 6.0 * 300.0,
        "the weak arm makes up the rest"
    );
    assert!(
        plan.remaining_deficit_norm < 1e-6 * nominal.norm(),
        "{}",
        plan.remaining_deficit_norm
    );
    // Left bounded at its own gains too: the deficit stays open, and the plan says so.
    team.robots[0].bounds = Envelope::diagonal(0.0, 300.0, 0.0).unwrap();
    let w = Vector6::new(0.0, 0.0, -19.62, 0.0, 0.0, 0.0);
    let plan = team.plan(TeamModel::Full, Some(&w)).unwrap();
    let open = (nominal - planned_team(&team, &plan)).norm();
    assert!(plan.bound_binds);
    assert!(plan.remaining_deficit_norm > 1e-3 * nominal.norm());
    assert!(
        (plan.remaining_deficit_norm - open).abs() < 1e-6 * nominal.norm(),
        "{} vs {open}",
        plan.remaining_deficit_norm
    );
    assert!(
        plan.deviation_growth.is_some_and(|g| g[2] < 0.0),
        "the load sags further"
    );
}

/// A compensator whose energy tank can pay half of what its stiffening would cost
/// (½ eᵀ Λ G e at its pose error) is planned within it; the weakened arm makes up the
/// rest, and when it may not, the plan says the energy budget binds.
#[test]
fn a_tank_budget_holds_a_compensators_stiffening() {
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 300.0;
    team.robots[0].compensates = false;
    let e = Vector6::new(0.0, 0.0, 4e-3, 1e-3, 0.0, 0.0);
    let free = team.plan(TeamModel::Full, None).unwrap();
    let (own, mass) = (team.robots[1].own_kp, team.robots[1].apparent_mass);
    let cost = |plan: &Plan| {
        let right = plan.commands.iter().find(|c| c.robot == "right").unwrap();
        0.5 * e.dot(&(mass * (right.kp - own) * e))
    };
    let unbounded = cost(&free);
    assert!(unbounded > 0.0, "{unbounded}");
    assert!(!free.bound_binds);
    team.robots[1].tank = Some(TankBudget {
        pose_error: e,
        budget: 0.5 * unbounded,
    });
    let held = team.plan(TeamModel::Full, None).unwrap();
    assert!(
        cost(&held) <= 0.5 * unbounded * (1.0 + 1e-9),
        "{} J for a budget of {} J",
        cost(&held),
        0.5 * unbounded
    );
    assert!(held.bound_binds);
    assert!(
        held.binding_bounds
            .iter()
            .any(|b| b.contains("energy_budget")),
        "{:?}",
        held.binding_bounds
    );
    assert!(held.remaining_deficit_norm > free.remaining_deficit_norm);
}

#[test]
fn nobody_compensating_reports_the_whole_deficit_not_zero() {
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 250.0;
    for r in &mut team.robots {
        r.compensates = false;
    }
    let plan = team.plan(TeamModel::Full, None).unwrap();
    let monitor = team.monitor(None).unwrap();
    assert!(plan.commands.is_empty());
    assert!(plan.remaining_deficit_norm > 0.0);
    assert_eq!(plan.remaining_deficit_norm, monitor.remaining_deficit_norm);
}

/// A compensating robot whose apparent mass is singular is skipped, not an error: it
/// keeps its own gains, the plan names it, and the deficit the others leave is
/// reported — all of it when nobody else compensates.
#[test]
fn a_singular_compensating_arm_is_skipped_and_the_deficit_reported() {
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 250.0;
    team.robots[1].apparent_mass = Matrix6::zeros();
    let plan = team.plan(TeamModel::Full, None).unwrap();
    let right = plan.commands.iter().find(|c| c.robot == "right").unwrap();
    assert_eq!(right.kp, team.robots[1].own_kp);
    assert_eq!(
        plan.unplanned,
        vec![UnplannedCompensator {
            name: "right".into(),
            reason: Unplannable::SingularApparentMass,
        }]
    );
    assert!(plan.bound_binds);
    assert!(
        plan.binding_bounds
            .contains(&"singular_apparent_mass".to_string())
    );
    // The weakened left arm makes its own deficit up (its envelope is unbounded).
    let deficit = stiffness_deficit(&team.reference_point, &team.drops().unwrap().0).norm();
    assert!(
        plan.remaining_deficit_norm < 1e-6 * deficit,
        "{}",
        plan.remaining_deficit_norm
    );
    // With the left arm not compensating, the whole deficit stays open.
    team.robots[0].compensates = false;
    let plan = team.plan(TeamModel::Full, None).unwrap();
    assert!((plan.remaining_deficit_norm - deficit).abs() <= 1e-12 * deficit);
    assert!(plan.bound_binds);
}

#[test]
fn recovery_relaxes_to_nominal() {
    let team = two_robots();
    let plan = team.plan(TeamModel::Full, None).unwrap();
    assert!(plan.weakened.is_empty());
    assert_eq!(plan.commands[0].kp, Matrix6::identity() * 500.0);
}

#[test]
fn paper_plan_is_eq_24_on_position_blocks() {
    // With identical arms, coincident frames and Λ equal, eq. (24) gives ΔK_c = −ΔK_w.
    let mut team = two_robots();
    team.robots[1].apparent_mass = team.robots[0].apparent_mass;
    team.robots[1].base_rotation = Matrix3::identity();
    team.robots[0].own_kp = Matrix6::identity() * 250.0;
    let plan = team.plan(TeamModel::Paper, None).unwrap();
    let kp = plan.commands[0].kp;
    assert!((kp.fixed_view::<3, 3>(0, 0) - Matrix3::identity() * 750.0).norm() < 1e-9);
    assert!((kp.fixed_view::<3, 3>(3, 3) - Matrix3::identity() * 500.0).norm() < 1e-12);
}

#[test]
fn a_tiring_human_is_compensated() {
    let mut team = two_robots();
    team.robots.truncate(1);
    team.humans.push(HumanPartner {
        name: "human".into(),
        grasp_point: Vector3::new(0.9, 0.1, 0.5),
        stiffness: Matrix3::identity() * 150.0,
        nominal_stiffness: Matrix3::identity() * 300.0,
    });
    let before = team.nominal_team_stiffness().unwrap();
    let plan = team.plan(TeamModel::Full, None).unwrap();
    assert_eq!(plan.weakened, vec!["human".to_string()]);
    let kp = plan.commands[0].kp;
    let after = team.team(&|_| kp).unwrap().team_stiffness();
    assert!((after - before).norm() < 1e-9 * before.norm());
}

#[test]
fn a_binding_envelope_reports_the_deficit() {
    let mut team = two_robots();
    team.robots[0].own_kp = Matrix6::identity() * 250.0;
    team.robots[1].bounds = Envelope::diagonal(100.0, 600.0, 0.0).unwrap();
    // The weakened left arm may not go above its own gains either.
    team.robots[0].bounds = Envelope::diagonal(100.0, 250.0, 0.0).unwrap();
    let w = Vector6::new(0.0, 0.0, -19.62, 0.0, 0.0, 0.0);
    let plan = team.plan(TeamModel::Full, Some(&w)).unwrap();
    assert!(plan.bound_binds);
    assert!(plan.remaining_deficit_norm > 0.0);
    let growth = plan.deviation_growth.unwrap();
    assert!(growth.fixed_rows::<3>(0).norm() > 0.0);
    let right = plan.commands.iter().find(|c| c.robot == "right").unwrap();
    assert!(right.kp.diagonal().iter().all(|&k| k <= 600.0 + 1e-9));
}
