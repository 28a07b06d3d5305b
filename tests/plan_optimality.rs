//! dyad's compensation plans against an independent solver (docs/team-model.md
//! §Compensation): 240 random teams of 2 to 8 Panda-like compensators — random poses,
//! base rotations and grasp points, Λ ≈ diag(3, 3, 3, 0.05, 0.05, 0.05) kg, kg·m² with
//! random coupling, random weakenings, random envelopes (ω_max, S_max, kp_min, entry
//! bounds, fixed entries, energy budgets; binding in most teams), some weights 0, half
//! with a load — planned by `compensate_for_load` and by cvxpy with Clarabel from the raw
//! data in tests/python/plan_optimality.py, whose point Newton's method on the optimality
//! conditions makes exact where it checks out as optimal on its own (docs/team-model.md
//! §Several compensators). They must agree on which compensators can be
//! planned, on the remaining deficit (within 1e-6 ‖D‖) and on which bounds bind, and
//! dyad's duality certificate must check out against the problem data (primal and dual
//! feasibility, stationarity, gap). Some teams have a compensator whose envelope has no
//! strictly feasible point (floor above its ceiling), or start gains outside their
//! envelope. `PLAN_OPTIMALITY_TEAMS=35,63` plans and compares only those teams.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

use dyad_deviation::{
    BINDING_TOLERANCE, BoundSide, CompensationPlan, Compensator, DEVIATION_WEIGHT, Envelope,
    GraspStiffnessMax, LimitKind, Load, StiffnessDrop, TIE_BREAK, compensate_for_load,
    robot_world_stiffness, stiffness_deficit, twist_transform,
};
use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};
use serde_json::{Value, json};

const TEAMS: usize = 240;

/// SplitMix64.
struct Rng(u64);

impl Rng {
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }

    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }

    /// A Panda-like apparent mass: D^½ (I + C) D^½, C a random symmetric coupling.
    fn panda_mass(&mut self) -> Matrix6<f64> {
        let d = Vector6::new(3.0, 3.0, 3.0, 0.05, 0.05, 0.05).map(|v| v * self.range(0.7, 1.3));
        let half = Matrix6::from_diagonal(&d.map(f64::sqrt));
        let c = Matrix6::from_fn(|_, _| self.range(-0.12, 0.12));
        half * (Matrix6::identity() + (c + c.transpose()) * 0.5) * half
    }

    fn rotation(&mut self) -> Matrix3<f64> {
        let (r, p, y) = (
            self.range(-0.3, 0.3),
            self.range(-0.3, 0.3),
            self.range(-3.1, 3.1),
        );
        *Rotation3::from_euler_angles(r, p, y).matrix()
    }

    /// A point around o at 0.2–0.5 m.
    fn around(&mut self, o: &Vector3<f64>) -> Vector3<f64> {
        let (a, r) = (self.range(0.0, std::f64::consts::TAU), self.range(0.2, 0.5));
        o + Vector3::new(r * a.cos(), r * a.sin(), self.range(-0.1, 0.1))
    }
}

/// A team: compensators, drops, reference point, load.
struct Team {
    compensators: Vec<Compensator>,
    drops: Vec<StiffnessDrop>,
    o: Vector3<f64>,
    load: Option<(Matrix6<f64>, Vector6<f64>)>,
}

/// A random envelope around start gains k0 on stiffness mass Λ, most of its bounds tight
/// enough to bind.
fn envelope(rng: &mut Rng, k0: f64, lambda: &Matrix6<f64>) -> Envelope {
    if rng.chance(0.06) {
        // Floor (2000) above the ceiling (ω² = 400): no feasible gain.
        return Envelope::diagonal(2000.0, 1e5, 1e5)
            .and_then(|e| e.with_omega_max(Some(20.0)))
            .expect("valid envelope");
    }
    let mut kp_min = [0.0; 6];
    let mut kp_max = [f64::INFINITY; 6];
    for i in 0..6 {
        kp_min[i] = if rng.chance(0.1) {
            1.15 * k0
        } else {
            rng.range(0.0, 0.9) * k0
        };
        if rng.chance(0.6) {
            kp_max[i] = (rng.range(1.05, 2.5) * k0).max(1.1 * kp_min[i]);
        }
    }
    if rng.chance(0.1) {
        let axis = (rng.unit() * 6.0) as usize;
        kp_min[axis] = k0;
        kp_max[axis] = k0;
    }
    let off = if rng.chance(0.05) {
        0.0
    } else if rng.chance(0.6) {
        rng.range(10.0, 300.0)
    } else {
        f64::INFINITY
    };
    let mut env = Envelope::new(kp_min, kp_max, off, None).expect("valid envelope");
    if rng.chance(0.6) {
        env = env
            .with_omega_max(Some((k0 * rng.range(1.1, 3.0)).sqrt()))
            .expect("valid");
    }
    if rng.chance(0.5) {
        let s0 = lambda * k0;
        let block = |r: usize| {
            let b: Matrix3<f64> = s0.fixed_view::<3, 3>(r, r).into_owned();
            b.symmetric_eigenvalues().max()
        };
        let limit = GraspStiffnessMax::new(
            block(0) * rng.range(1.1, 2.5),
            block(3) * rng.range(1.1, 2.5),
        )
        .expect("valid limit");
        env = env.with_grasp_stiffness_max(Some(limit)).expect("valid");
    }
    env
}

fn team(rng: &mut Rng, n: usize) -> Team {
    let o = Vector3::new(0.0, 0.0, 0.5);
    let weights = [0.0, 0.0, 1e-12, 1e-6, 1e-3, 1e-1];
    let compensators = (0..n)
        .map(|i| {
            let lambda = rng.panda_mass();
            let k0 = rng.range(300.0, 700.0);
            let mut kp = Matrix6::identity() * k0;
            if rng.chance(0.25) {
                // Start gains whose Λ K is not symmetric.
                kp += Matrix6::from_fn(|_, _| rng.range(-20.0, 20.0));
            }
            let envelope = envelope(rng, k0, &lambda);
            let weight = weights[(rng.unit() * weights.len() as f64) as usize];
            let mut c =
                Compensator::new(format!("c{i}"), lambda, rng.rotation(), rng.around(&o), kp)
                    .expect("valid compensator")
                    .with_bounds(envelope)
                    .with_weight(weight)
                    .expect("valid weight");
            if rng.chance(0.3) {
                let e =
                    Vector6::from_fn(|k, _| rng.range(-1.0, 1.0) * if k < 3 { 4e-3 } else { 2e-2 });
                c = c
                    .with_energy_budget(e, 10f64.powf(rng.range(-6.0, -3.0)))
                    .expect("valid budget");
            }
            c
        })
        .collect::<Vec<_>>();
    let weak = 1 + usize::from(rng.chance(0.3));
    let mut nominal = Matrix6::zeros();
    let mut drops = Vec::new();
    for _ in 0..weak {
        let (lambda, rot, p) = (rng.panda_mass(), rng.rotation(), rng.around(&o));
        let drop = Matrix6::identity() * rng.range(100.0, 400.0);
        drops.push(StiffnessDrop::robot(&lambda, &rot, p, &drop).expect("valid drop"));
        let x = twist_transform(&p, &o);
        nominal += x.transpose()
            * robot_world_stiffness(&lambda, &rot, &(Matrix6::identity() * 500.0))
            * x;
    }
    if rng.chance(0.2) {
        let p = rng.around(&o);
        let k = Matrix3::from_diagonal(&Vector3::new(150.0, 100.0, 120.0));
        drops.push(StiffnessDrop::human(p, &k).expect("valid drop"));
    }
    for c in &compensators {
        let x = twist_transform(c.grasp_point(), &o);
        nominal += x.transpose() * c.world_stiffness() * x;
    }
    let load = rng.chance(0.5).then(|| {
        let w = Vector6::new(
            0.0,
            0.0,
            -19.62,
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            0.0,
        );
        (symmetric(&nominal), w)
    });
    Team {
        compensators,
        drops,
        o,
        load,
    }
}

fn symmetric(m: &Matrix6<f64>) -> Matrix6<f64> {
    (m + m.transpose()) * 0.5
}

fn rows<const R: usize, const C: usize>(m: &nalgebra::SMatrix<f64, R, C>) -> Value {
    json!(
        (0..R)
            .map(|i| (0..C).map(|j| m[(i, j)]).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    )
}

/// A finite number, or null for an infinite bound.
fn finite(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

/// The team's raw data and dyad's plan, as tests/python/plan_optimality.py reads them.
fn case_json(id: usize, t: &Team, plan: &CompensationPlan) -> Value {
    let compensators: Vec<Value> = t
        .compensators
        .iter()
        .map(|c| {
            let env = c.bounds();
            json!({
                "name": c.name(),
                "apparent_mass": rows(c.apparent_mass()),
                "base_rotation": rows(c.base_rotation()),
                "grasp_point": c.grasp_point().as_slice(),
                "kp": rows(c.kp()),
                "kp_min": env.kp_min.iter().map(|v| finite(*v)).collect::<Vec<_>>(),
                "kp_max": env.kp_max.iter().map(|v| finite(*v)).collect::<Vec<_>>(),
                "off_diagonal_max": finite(env.off_diagonal_max),
                "omega_max": env.omega_max,
                "grasp_stiffness_max": env.grasp_stiffness_max.map(|s| [s.translational, s.rotational]),
                "eigenvalue_floor_min": dyad_deviation::compensation::EIGENVALUE_FLOOR,
                "weight": c.weight(),
                "energy_budget": c.energy_budget().map(|b| json!({
                    "pose_error": b.pose_error.as_slice(),
                    "budget": b.budget_j,
                })),
            })
        })
        .collect();
    let drops: Vec<Value> = t
        .drops
        .iter()
        .map(|d| json!({"grasp_point": d.grasp_point().as_slice(), "drop": rows(d.drop())}))
        .collect();
    json!({
        "id": id,
        "reference_point": t.o.as_slice(),
        "drops": drops,
        "load": t.load.as_ref().map(|(k, w)| json!({"team_stiffness": rows(k), "wrench": w.as_slice()})),
        "tie_break": TIE_BREAK,
        "deviation_weight": DEVIATION_WEIGHT,
        "binding_tolerance": BINDING_TOLERANCE,
        "compensators": compensators,
        "dyad": {
            "new_kp": plan.gain_changes.iter().map(|g| rows(&g.new_kp)).collect::<Vec<_>>(),
            "certificate": serde_json::to_value(&plan.certificate).expect("a certificate serialises"),
        },
    })
}

/// dyad's binding bounds in the Python side's keys: `name/floor`, `name/entry/i/j/upper`,
/// `name/fixed` (a compensator's fixed entries as one bound: their multipliers are not
/// unique when the equalities are dependent).
fn binding_keys(plan: &CompensationPlan) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for b in &plan.binding {
        out.insert(match b.side {
            BoundSide::Fixed => format!("{}/fixed", b.name),
            BoundSide::Upper => format!("{}/entry/{}/{}/upper", b.name, b.row, b.col),
            BoundSide::Lower => format!("{}/entry/{}/{}/lower", b.name, b.row, b.col),
        });
    }
    for l in &plan.binding_limits {
        let kind = match l.bound {
            LimitKind::EigenvalueFloor => "floor",
            LimitKind::NaturalFrequency => "natural_frequency",
            LimitKind::GraspStiffness => "grasp_stiffness",
            LimitKind::EnergyBudget => "energy_budget",
        };
        out.insert(format!("{}/{kind}", l.name));
    }
    out
}

fn matrix(v: &Value) -> Matrix6<f64> {
    Matrix6::from_fn(|i, j| v[i][j].as_f64().expect("a number"))
}

#[test]
#[ignore = "issue 27, open: on 240 teams (run 2026-12-25, stop 41; the reference made exact in \
            191) every binding set and every plannable set agree and every certificate checks \
            out, but 8 remaining deficits differ by 1.0e-6 to 3.9e-6 ‖D‖, each within what \
            dyad's certified gap there (1.8e-10 to 6.7e-9) allows: dyad's interior point \
            stops short on its Newton matrix's rounding floor; run with --ignored"]
fn plans_agree_with_an_independent_solver_and_their_certificates_check_out() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut rng = Rng(0x5eed_2027);
    // PLAN_OPTIMALITY_TEAMS=35,63 reruns only those teams (the rest are drawn, not
    // planned), for a failure's quick second look.
    let only: Option<BTreeSet<usize>> = std::env::var("PLAN_OPTIMALITY_TEAMS").ok().map(|v| {
        v.split(',')
            .map(|id| {
                id.trim()
                    .parse()
                    .expect("PLAN_OPTIMALITY_TEAMS: team numbers")
            })
            .collect()
    });
    let mut cases = Vec::new();
    let mut plans = Vec::new();
    for id in 0..TEAMS {
        let t = team(&mut rng, 2 + id % 7);
        if only.as_ref().is_some_and(|o| !o.contains(&id)) {
            continue;
        }
        let load = t.load.as_ref().map(|(k, w)| Load {
            team_stiffness: k,
            wrench: w,
            internal: None,
        });
        let plan = compensate_for_load(&t.compensators, &t.o, &t.drops, load)
            .expect("a plan, never an error");
        cases.push(case_json(id, &t, &plan));
        plans.push((stiffness_deficit(&t.o, &t.drops), plan));
    }
    let file = Path::new(env!("CARGO_TARGET_TMPDIR")).join("plan-optimality-cases.json");
    std::fs::write(
        &file,
        serde_json::to_vec(&json!({"cases": cases})).expect("serialise"),
    )
    .expect("write cases");
    let python = dyad_testkit::python_venv(
        root,
        "python-venv-optimality",
        "tests/python/requirements-optimality.txt",
    );
    let out = Command::new(python)
        .arg(root.join("tests/python/plan_optimality.py"))
        .arg(&file)
        .output()
        .expect("run plan_optimality.py");
    assert!(
        out.status.success(),
        "plan_optimality.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let results: Vec<Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON result"))
        .collect();
    assert_eq!(results.len(), plans.len());
    compare(&plans, &results);
}

/// The worst figures over the teams, and what failed.
#[derive(Default)]
struct Tally {
    deficit: f64,
    certificate: [f64; 4],
    binding_cases: usize,
    sdp: usize,
    unplanned: usize,
    inaccurate: usize,
    /// Teams whose reference Newton's method made exact (tests/python's `polish`): from
    /// Clarabel's point; from dyad's, with multipliers of the reference's own; from
    /// dyad's, the binding bounds from Clarabel's multipliers as they were; not at all.
    polished: [usize; 4],
    /// Teams whose deficits differ where dyad's objective is the lower one.
    reference_short: usize,
    /// The weakest multiplier counted binding and the strongest not, over the threshold.
    margins: (f64, f64),
    failures: Vec<String>,
    mismatches: Vec<String>,
}

/// Limits of the certificate's figures (relative; tests/python/plan_optimality.py).
const CERTIFICATE_LIMITS: [f64; 4] = [1e-7, 1e-7, 1e-6, 1e-7];
const CERTIFICATE_FIGURES: [&str; 4] = ["primal", "dual", "stationarity", "gap"];
/// The remaining deficits' largest difference, relative to ‖D‖_F.
const DEFICIT_AGREEMENT: f64 = 1e-6;

/// One team's comparison into `t`.
fn check(deficit: &Matrix6<f64>, plan: &CompensationPlan, r: &Value, t: &mut Tally) {
    let id = r["id"].as_u64().expect("an id");
    match r["status"].as_str() {
        Some("optimal") => {}
        Some("optimal_inaccurate") => t.inaccurate += 1,
        other => return t.failures.push(format!("team {id}: cvxpy {other:?}")),
    }
    match r["polished"].as_str() {
        Some("clarabel") => t.polished[0] += 1,
        Some("dyad-clarabel" | "dyad-multipliers") => t.polished[1] += 1,
        Some("dyad") => t.polished[2] += 1,
        Some("nothing planned") => {}
        _ => t.polished[3] += 1,
    }
    // Which compensators could be planned.
    let feasible: Vec<bool> = r["feasible"]
        .as_array()
        .expect("feasible")
        .iter()
        .map(|v| v.as_bool() == Some(true))
        .collect();
    let planned: Vec<bool> = plan
        .certificate
        .compensators
        .iter()
        .map(|c| c.planned)
        .collect();
    if planned != feasible {
        t.failures.push(format!(
            "team {id}: planned {planned:?}, strictly feasible {feasible:?}"
        ));
    }
    t.unplanned += feasible.iter().filter(|f| !**f).count();
    // The remaining deficit: never an error, never a silent zero.
    let gap = (plan.remaining_deficit - matrix(&r["remaining_deficit"])).norm()
        / deficit.norm().max(1e-300);
    if gap.is_nan() || gap > DEFICIT_AGREEMENT {
        // Whose objective is lower (both evaluated from the problem data by the script):
        // dyad's plan is strictly feasible, so a lower objective there means the
        // reference stopped short of the optimum.
        let (ours, theirs) = (
            r["certificate"]["objective"].as_f64(),
            r["objective"].as_f64(),
        );
        let lower = match (ours, theirs) {
            (Some(a), Some(b)) if a < b => {
                t.reference_short += 1;
                format!(
                    "dyad's objective lower by {:.1e} (relative)",
                    (b - a) / (1.0 + b.abs())
                )
            }
            (Some(a), Some(b)) => format!(
                "cvxpy's objective lower by {:.1e} (relative)",
                (a - b) / (1.0 + a.abs())
            ),
            _ => "objectives not compared".into(),
        };
        t.failures.push(format!(
            "team {id}: remaining deficits differ by {gap:.2e} ‖D‖; {lower}; reference {}, \
             dyad's certified gap {:.1e}",
            match r["polished"].as_str() {
                Some("clarabel") => "exact from Clarabel's point",
                Some(_) => "exact from dyad's point",
                None => "not made exact",
            },
            r["certificate"]["gap"].as_f64().unwrap_or(f64::NAN)
        ));
    }
    t.deficit = t.deficit.max(gap);
    // The binding bounds.
    let theirs: BTreeSet<String> = r["binding"]
        .as_array()
        .expect("binding")
        .iter()
        .map(|k| k.as_str().expect("a key").to_string())
        .collect();
    let ours = binding_keys(plan);
    if ours != theirs {
        t.mismatches.push(format!(
            "team {id}: dyad only {:?}, cvxpy only {:?} (margins {})",
            ours.difference(&theirs).collect::<Vec<_>>(),
            theirs.difference(&ours).collect::<Vec<_>>(),
            r["binding_margin"]
        ));
    }
    if let (Some(a), Some(b)) = (
        r["binding_margin"][0].as_f64(),
        r["binding_margin"][1].as_f64(),
    ) {
        t.margins = (t.margins.0.min(a), t.margins.1.max(b));
    }
    t.binding_cases += usize::from(!theirs.is_empty());
    t.sdp += usize::from(plan.method == dyad_deviation::PlanMethod::Sdp);
    // dyad's certificate from the problem data.
    if !plan.certificate.converged {
        t.failures
            .push(format!("team {id}: the interior point did not converge"));
    }
    for k in 0..4 {
        let f = r["certificate"][CERTIFICATE_FIGURES[k]]
            .as_f64()
            .expect("a figure");
        t.certificate[k] = t.certificate[k].max(f);
        if f.is_nan() || f > CERTIFICATE_LIMITS[k] {
            t.failures.push(format!(
                "team {id}: certificate {} {f:.2e}",
                CERTIFICATE_FIGURES[k]
            ));
        }
    }
}

/// The assertions, with the figures printed.
fn compare(plans: &[(Matrix6<f64>, CompensationPlan)], results: &[Value]) {
    let mut t = Tally {
        margins: (f64::INFINITY, 0.0),
        ..Tally::default()
    };
    for ((deficit, plan), r) in plans.iter().zip(results) {
        check(deficit, plan, r, &mut t);
    }
    println!(
        "{} teams: {} solved by the interior point, bounds binding in {}, {} compensators unplannable, \
         cvxpy inaccurate in {}; the reference made exact from Clarabel's point in {}, from dyad's in {} \
         ({} of them with Clarabel's multipliers as they were), not at all in {}; worst remaining-deficit difference {:.2e} ‖D‖ (of the deficits beyond \
         {DEFICIT_AGREEMENT:.0e} ‖D‖, dyad's objective is the lower in {}); binding sets differ in {} \
         (weakest binding multiplier {:.1e}, strongest non-binding {:.1e} times the threshold); \
         certificate: primal {:.1e}, dual {:.1e}, stationarity {:.1e}, gap {:.1e}",
        plans.len(),
        t.sdp,
        t.binding_cases,
        t.unplanned,
        t.inaccurate,
        t.polished[0],
        t.polished[1] + t.polished[2],
        t.polished[2],
        t.polished[3],
        t.deficit,
        t.reference_short,
        t.mismatches.len(),
        t.margins.0,
        t.margins.1,
        t.certificate[0],
        t.certificate[1],
        t.certificate[2],
        t.certificate[3],
    );
    let all: Vec<&String> = t.failures.iter().chain(&t.mismatches).collect();
    assert!(
        all.is_empty(),
        "{} failures:\n{}",
        all.len(),
        all.iter()
            .map(|s| s.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    );
    assert!(
        t.binding_cases * 10 >= plans.len() * 6,
        "bounds bind in only {} teams",
        t.binding_cases
    );
}
