//! What the coordinator decides, without I/O (docs/team-model.md §Planning a team): the
//! partners it knows, which of them weakened, and the gains that compensate them. The
//! offline scenario runner and the networked coordinator daemon both plan with this
//! crate (when to plan is still decided separately: docs/decisions.md §Known gaps).
//!
//! A robot reports two gains: `own_kp`, what it chose itself (its nominal gains, or
//! lower ones when it weakens), and `nominal_kp`, its gains at full strength. The drop
//! `nominal − own` of a weakened robot, and `nominal − estimate` of a tiring human, are
//! compensated by every robot that compensates — a weakened one too, from its own
//! gains up to its envelope — so that a second weakening, of the arm that was
//! compensating the first, is compensated as well; when the weak partner recovers the
//! drop vanishes and the plan relaxes the others back to their own gains. When the
//! envelopes (or nobody compensating) leave part of the deficit open, the plan says how
//! much: never zero for a deficit it did not close.

use dyad_deviation::{
    Compensator, DeviationError, Envelope, InternalDecomposition, InternalLimit,
    InternalWrenchBound, Load, Partner, StiffnessDrop, Team, Unplannable, UnplannedCompensator,
    compensate_for_load, deviation_growth, embed_translational, robot_world_stiffness,
    stiffness_deficit,
};
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use serde::Serialize;

/// Why no plan could be made.
#[derive(Debug, thiserror::Error)]
pub enum TeamError {
    #[error(transparent)]
    Deviation(#[from] DeviationError),
    #[error("{0}")]
    Unsupported(&'static str),
}

/// Which team model plans the compensation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum TeamModel {
    /// K_team = Σ X_iᵀ K_i X_i in 6D, eq. (24) generalised (the default).
    Full,
    /// The paper's form: position blocks only, no grasp-point transforms, eq. (24) as
    /// printed, one compensator. For comparison.
    Paper,
}

impl std::str::FromStr for TeamModel {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "full" => Ok(TeamModel::Full),
            "paper" => Ok(TeamModel::Paper),
            other => Err(format!("'{other}' is not a team model (full, paper)")),
        }
    }
}

/// What the coordinator knows of a robot partner.
#[derive(Clone, Debug)]
pub struct RobotPartner {
    pub name: String,
    /// Λ at its current configuration, in its base axes (kg, kg·m, kg·m²).
    pub apparent_mass: Matrix6<f64>,
    /// Base → world rotation.
    pub base_rotation: Matrix3<f64>,
    /// End-effector origin in the world (m).
    pub grasp_point: Vector3<f64>,
    /// K_Px it chose itself (1/s², base axes).
    pub own_kp: Matrix6<f64>,
    /// K_Px at full strength (1/s², base axes).
    pub nominal_kp: Matrix6<f64>,
    /// Its declared gain envelope.
    pub bounds: Envelope,
    /// Weight of its gain changes in a multi-compensator program (≥ 0).
    pub weight: f64,
    /// Whether it stiffens for others.
    pub compensates: bool,
    /// What its energy tank can still pay for a stiffening; `None`: no tank.
    pub tank: Option<TankBudget>,
}

/// What a robot's energy tank can pay for a stiffening (docs/decisions.md §Energy tank):
/// a change G of K_Px from `own_kp` costs ½ eᵀ Λ G e at its pose error e.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TankBudget {
    /// e = x* ⊖ x, base axes (m, rad).
    pub pose_error: Vector6<f64>,
    /// The most a plan may draw, counted from `own_kp` (J, ≥ 0).
    pub budget: f64,
}

impl RobotPartner {
    /// nominal − own: how much it weakened (zero when at full strength).
    pub fn drop(&self) -> Matrix6<f64> {
        self.nominal_kp - self.own_kp
    }

    /// Whether its drop exceeds `tolerance` (relative to its nominal gains, Frobenius).
    pub fn is_weakened(&self, tolerance: f64) -> bool {
        self.drop().norm() > tolerance * self.nominal_kp.norm()
    }

    /// Its stiffness at its grasp point in world axes for gains `kp`: R Λ K_Px Rᵀ.
    pub fn world_stiffness(&self, kp: &Matrix6<f64>) -> Matrix6<f64> {
        robot_world_stiffness(&self.apparent_mass, &self.base_rotation, kp)
    }

    /// Λ_p = ((Λ⁻¹)_pp)⁻¹, the position-only apparent mass, in world axes.
    fn apparent_mass_position_world(&self) -> Result<Matrix3<f64>, DeviationError> {
        let inv = self
            .apparent_mass
            .try_inverse()
            .ok_or(DeviationError::Singular {
                what: "apparent mass Λ",
                reciprocal_condition: 0.0,
            })?;
        let block: Matrix3<f64> = inv.fixed_view::<3, 3>(0, 0).into_owned();
        let lp = block.try_inverse().ok_or(DeviationError::Singular {
            what: "position block of Λ⁻¹",
            reciprocal_condition: 0.0,
        })?;
        Ok(self.base_rotation * lp * self.base_rotation.transpose())
    }
}

/// What the coordinator knows of a human partner: a translational stiffness estimate.
#[derive(Clone, Debug)]
pub struct HumanPartner {
    pub name: String,
    /// Grasp point in the world (m).
    pub grasp_point: Vector3<f64>,
    /// Current estimate K_h (N/m, world axes).
    pub stiffness: Matrix3<f64>,
    /// Rested stiffness (N/m, world axes).
    pub nominal_stiffness: Matrix3<f64>,
}

/// The gains a plan commands.
#[derive(Clone, Debug, Serialize)]
pub struct GainCommand {
    pub robot: String,
    /// New K_Px (1/s², base axes).
    pub kp: Matrix6<f64>,
}

/// A compensation plan.
#[derive(Clone, Debug, Serialize)]
pub struct Plan {
    /// One command per compensating robot (its nominal gains when nothing is weak).
    pub commands: Vec<GainCommand>,
    /// Weak partners the plan compensates.
    pub weakened: Vec<String>,
    /// ‖K_team,nominal − K_team,planned‖_F at o, after compensation (N/m and mixed).
    pub remaining_deficit_norm: f64,
    /// Whether a bound held a compensator back in any stage of the plan (what it left
    /// went to the next stage, the weakened robots; `remaining_deficit_norm` is what is
    /// left at the end).
    pub bound_binds: bool,
    /// The bounds that stopped it, by name (`kp_max`, `omega_max`, `grasp_stiffness_max`,
    /// `energy_budget`, …: `CompensationPlan::binding_bound_names`), and why a
    /// compensating robot could not be planned (`infeasible_envelope`,
    /// `singular_apparent_mass`), for status messages.
    pub binding_bounds: Vec<String>,
    /// The compensating robots that take no change (their own gains), and why.
    pub unplanned: Vec<UnplannedCompensator>,
    /// How much more the reference point deviates under the reference wrench than at
    /// full strength, because of the remaining deficit (m, rad).
    pub deviation_growth: Option<Vector6<f64>>,
}

/// A team at one instant, around a reference point o.
#[derive(Clone, Debug)]
pub struct TeamState {
    pub robots: Vec<RobotPartner>,
    pub humans: Vec<HumanPartner>,
    pub reference_point: Vector3<f64>,
}

/// Relative gain change below which a robot counts as at full strength.
pub const WEAKENING_TOLERANCE: f64 = 1e-9;

/// Part of the deficit (relative, Frobenius) a stage of the plan may leave and still
/// count as closed: the least-squares solve is exact to ~1e-12.
const CLOSED_TOLERANCE: f64 = 1e-9;

/// What every stage of the full plan shares: the load (nominal K_team and reference
/// wrench) and the internal-wrench decomposition and bound.
struct StageContext<'a> {
    load: Option<(&'a Matrix6<f64>, &'a Vector6<f64>)>,
    decomposition: Option<InternalDecomposition>,
    internal_bound: Option<InternalWrenchBound>,
}

/// The full plan as its stages build it.
struct Staged {
    /// What the next stage must make up, as drops.
    to_close: Vec<StiffnessDrop>,
    remaining: Matrix6<f64>,
    bound_binds: bool,
    binding_bounds: Vec<String>,
    commands: Vec<GainCommand>,
    unplanned: Vec<UnplannedCompensator>,
}

impl Staged {
    /// Nothing planned yet: every drop to close, the whole deficit remaining.
    fn open(drops: &[StiffnessDrop], deficit: Matrix6<f64>) -> Staged {
        Staged {
            to_close: drops.to_vec(),
            remaining: deficit,
            bound_binds: false,
            binding_bounds: Vec::new(),
            commands: Vec::new(),
            unplanned: Vec::new(),
        }
    }

    /// `robots` keep their own gains.
    fn keep_own(&mut self, robots: &[&RobotPartner]) {
        self.commands.extend(robots.iter().map(|r| GainCommand {
            robot: r.name.clone(),
            kp: r.own_kp,
        }));
    }
}

/// The compensator a robot plans as, from its own gains (its nominal ones unless it
/// weakened); `None` when its apparent mass cannot be planned with (singular, not
/// positive definite, not symmetric or not finite).
fn compensator_of(r: &RobotPartner) -> Result<Option<Compensator>, TeamError> {
    let c = match Compensator::new(
        r.name.clone(),
        r.apparent_mass,
        r.base_rotation,
        r.grasp_point,
        r.own_kp,
    ) {
        Ok(c) => c,
        Err(
            DeviationError::NotPositiveDefinite { .. }
            | DeviationError::Singular { .. }
            | DeviationError::NotSymmetric { .. }
            | DeviationError::NonFinite {
                what: "apparent mass",
            },
        ) => return Ok(None),
        Err(e) => return Err(e.into()),
    };
    let c = c.with_bounds(r.bounds.clone()).with_weight(r.weight)?;
    Ok(Some(match &r.tank {
        Some(t) => c.with_energy_budget(t.pose_error, t.budget)?,
        None => c,
    }))
}

impl TeamState {
    /// The full-form team (eq. (21) with the grasp-point transforms) for given robot gains.
    pub fn team(&self, kp: &dyn Fn(&RobotPartner) -> Matrix6<f64>) -> Result<Team, DeviationError> {
        let mut partners = Vec::new();
        for r in &self.robots {
            partners.push(Partner::robot(
                r.name.clone(),
                r.grasp_point,
                r.world_stiffness(&kp(r)),
            )?);
        }
        for h in &self.humans {
            partners.push(Partner::human(h.name.clone(), h.grasp_point, h.stiffness)?);
        }
        Team::with_reference_point(partners, self.reference_point)
    }

    /// The team with every robot at its nominal gains and every human rested: the shares
    /// of the internal-wrench decomposition (docs/team-model.md §Internal wrench).
    pub fn nominal_team(&self) -> Result<Team, DeviationError> {
        let mut rested = self.clone();
        for h in &mut rested.humans {
            h.stiffness = h.nominal_stiffness;
        }
        rested.team(&|r| r.nominal_kp)
    }

    /// K_team with every robot at its nominal gains and every human rested.
    pub fn nominal_team_stiffness(&self) -> Result<Matrix6<f64>, DeviationError> {
        let mut k = self.team(&|r| r.nominal_kp)?.team_stiffness();
        for h in &self.humans {
            let x = dyad_deviation::twist_transform(&h.grasp_point, &self.reference_point);
            let dk = embed_translational(&(h.nominal_stiffness - h.stiffness));
            k += x.transpose() * dk * x;
        }
        Ok(k)
    }

    /// The weak partners' stiffness drops, and their names.
    fn drops(&self) -> Result<(Vec<StiffnessDrop>, Vec<String>), TeamError> {
        let mut drops = Vec::new();
        let mut weakened = Vec::new();
        for r in &self.robots {
            if r.is_weakened(WEAKENING_TOLERANCE) {
                drops.push(StiffnessDrop::robot(
                    &r.apparent_mass,
                    &r.base_rotation,
                    r.grasp_point,
                    &r.drop(),
                )?);
                weakened.push(r.name.clone());
            }
        }
        for h in &self.humans {
            let dk = h.nominal_stiffness - h.stiffness;
            if dk.norm() > WEAKENING_TOLERANCE * h.nominal_stiffness.norm() {
                drops.push(StiffnessDrop::human(h.grasp_point, &dk)?);
                weakened.push(h.name.clone());
            }
        }
        Ok((drops, weakened))
    }

    /// What a monitor that commands nothing reports: the weak partners, and the deficit
    /// ‖K_team,nominal − K_team,now‖_F that stays open because nobody compensates (N/m
    /// and mixed), with the deviation growth it causes under `reference_wrench` at o (m,
    /// rad). No commands; `bound_binds` is false (no envelope was asked).
    pub fn monitor(&self, reference_wrench: Option<&Vector6<f64>>) -> Result<Plan, TeamError> {
        let (_, weakened) = self.drops()?;
        let nominal = self.nominal_team_stiffness()?;
        let deficit = nominal - self.team(&|r| r.own_kp)?.team_stiffness();
        let remaining_deficit_norm = deficit.norm();
        let deviation_growth = match reference_wrench {
            Some(w) if remaining_deficit_norm > 0.0 => {
                Some(deviation_growth(&nominal, &deficit, w)?)
            }
            _ => None,
        };
        Ok(Plan {
            commands: vec![],
            weakened,
            remaining_deficit_norm,
            bound_binds: false,
            binding_bounds: vec![],
            unplanned: vec![],
            deviation_growth,
        })
    }

    /// The gains that compensate every weak partner, given `reference_wrench` at o for the
    /// deviation-growth report.
    ///
    /// # Examples
    ///
    /// Two robots hold a load, the right one's base turned by π about z. The left one's own
    /// gains drop from 500 to 250 (1/s²): the plan commands the right one so that the team
    /// stiffness K_team = Σ X_iᵀ K_i X_i at o is what it was at full strength.
    ///
    /// ```
    /// use dyad_deviation::Envelope;
    /// use dyad_team::{RobotPartner, TeamModel, TeamState};
    /// use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};
    ///
    /// let robot = |name: &str, yaw: f64, x: f64| RobotPartner {
    ///     name: name.into(),
    ///     // Λ in base axes (kg, kg·m²): any symmetric positive definite matrix.
    ///     apparent_mass: Matrix6::from_fn(|i, j| if i == j { 3.0 + i as f64 } else { 0.1 }),
    ///     base_rotation: *Rotation3::from_euler_angles(0.0, 0.0, yaw).matrix(),
    ///     grasp_point: Vector3::new(x, 0.0, 0.5),
    ///     own_kp: Matrix6::identity() * 500.0,
    ///     nominal_kp: Matrix6::identity() * 500.0,
    ///     bounds: Envelope::unbounded(),
    ///     weight: 0.0,
    ///     compensates: true,
    ///     tank: None,
    /// };
    /// let mut team = TeamState {
    ///     robots: vec![robot("left", 0.0, 0.475), robot("right", std::f64::consts::PI, 0.825)],
    ///     humans: vec![],
    ///     reference_point: Vector3::new(0.65, 0.0, 0.5),
    /// };
    ///
    /// // At full strength K_team is symmetric positive definite, and nothing is weak.
    /// let nominal = team.team(&|r| r.nominal_kp)?.team_stiffness();
    /// assert!((nominal - nominal.transpose()).amax() < 1e-9 * nominal.amax());
    /// assert!(nominal.cholesky().is_some());
    /// assert!(team.plan(TeamModel::Full, None)?.weakened.is_empty());
    ///
    /// team.robots[0].own_kp = Matrix6::identity() * 250.0;
    /// let weight = Vector6::new(0.0, 0.0, -19.62, 0.0, 0.0, 0.0); // 2 kg at o (N)
    /// let plan = team.plan(TeamModel::Full, Some(&weight))?;
    /// assert_eq!(plan.weakened, vec!["left".to_string()]);
    /// // One command per compensating robot; the strong one makes the deficit up, the
    /// // weakened one keeps its own gains.
    /// assert_eq!(plan.commands.len(), 2);
    /// assert_eq!(plan.commands[0].kp, Matrix6::identity() * 250.0);
    /// assert_eq!(plan.commands[1].robot, "right");
    /// assert!(!plan.bound_binds && plan.remaining_deficit_norm < 1e-9 * nominal.norm());
    ///
    /// let right_kp = plan.commands[1].kp;
    /// let after = team
    ///     .team(&|r| if r.name == "right" { right_kp } else { r.own_kp })?
    ///     .team_stiffness();
    /// assert!((after - nominal).norm() < 1e-9 * nominal.norm());
    /// assert!(right_kp.trace() > 6.0 * 500.0, "the right arm stiffens");
    ///
    /// // Nobody compensating: the monitor reports the deficit left open and the extra sag.
    /// let open = team.monitor(Some(&weight))?;
    /// assert!(open.commands.is_empty() && open.remaining_deficit_norm > 0.0);
    /// assert!(open.deviation_growth.expect("a growth")[2] < 0.0, "the load sags further");
    /// # Ok::<(), dyad_team::TeamError>(())
    /// ```
    pub fn plan(
        &self,
        model: TeamModel,
        reference_wrench: Option<&Vector6<f64>>,
    ) -> Result<Plan, TeamError> {
        self.plan_bounded(model, reference_wrench, None)
    }

    /// [`TeamState::plan`] with every component of every partner's predicted internal
    /// wrench after the plan within `internal_bound` (docs/team-model.md §Internal
    /// wrench; full model with a reference wrench only — the load it is predicted under).
    /// When the bound holds the plan back, `bound_binds` says so.
    pub fn plan_bounded(
        &self,
        model: TeamModel,
        reference_wrench: Option<&Vector6<f64>>,
        internal_bound: Option<InternalWrenchBound>,
    ) -> Result<Plan, TeamError> {
        let (drops, weakened) = self.drops()?;
        // The paper's eq. (24) moves one strong arm for one weak one; the full form lets
        // every compensating robot take a share, a weakened one from its own gains.
        let compensators: Vec<&RobotPartner> = self
            .robots
            .iter()
            .filter(|r| r.compensates && (model == TeamModel::Full || !weakened.contains(&r.name)))
            .collect();
        if drops.is_empty() {
            // Nothing to make up: every compensator back to its own gains.
            return Ok(Plan {
                commands: compensators
                    .iter()
                    .map(|r| GainCommand {
                        robot: r.name.clone(),
                        kp: r.own_kp,
                    })
                    .collect(),
                remaining_deficit_norm: 0.0,
                bound_binds: false,
                binding_bounds: vec![],
                unplanned: vec![],
                deviation_growth: None,
                weakened,
            });
        }
        if compensators.is_empty() {
            // Nobody may stiffen: the whole deficit stays open, and the plan says so.
            return self.monitor(reference_wrench);
        }
        match model {
            TeamModel::Full => self.plan_full(
                &compensators,
                &drops,
                weakened,
                reference_wrench,
                internal_bound,
            ),
            TeamModel::Paper => self.plan_paper(&compensators, weakened),
        }
    }

    /// The full form in two stages: the robots that did not weaken close what they can
    /// (all of it unless an envelope binds); only what they leave open goes to the
    /// weakened robots that compensate, each from its own gains, so a weakened arm is
    /// stiffened again only when nobody else can make its deficit up. A robot whose
    /// apparent mass is singular or not positive definite is skipped (it keeps its own
    /// gains, the plan names it in `unplanned` and `binding_bounds`, and the deficit
    /// the others leave is reported).
    fn plan_full(
        &self,
        compensators: &[&RobotPartner],
        drops: &[StiffnessDrop],
        weakened: Vec<String>,
        reference_wrench: Option<&Vector6<f64>>,
        internal_bound: Option<InternalWrenchBound>,
    ) -> Result<Plan, TeamError> {
        let (strong, weak): (Vec<&RobotPartner>, Vec<&RobotPartner>) = compensators
            .iter()
            .partition(|r| !weakened.contains(&r.name));
        let deficit = stiffness_deficit(&self.reference_point, drops);
        let closed = CLOSED_TOLERANCE * deficit.norm();
        // With the load known, a deficit a bound leaves is placed where it moves the
        // load least.
        let nominal = match reference_wrench {
            Some(_) => Some(self.nominal_team_stiffness()?),
            None => None,
        };
        let context = StageContext {
            load: nominal.as_ref().zip(reference_wrench),
            decomposition: match internal_bound {
                Some(_) => Some(InternalDecomposition::new(self.nominal_team()?)?),
                None => None,
            },
            internal_bound,
        };
        let mut outcome = Staged::open(drops, deficit);
        for stage in [strong, weak] {
            if stage.is_empty() {
                continue;
            }
            if outcome.remaining.norm() <= closed {
                // Nothing left for this stage: its robots keep their own gains.
                outcome.keep_own(&stage);
                continue;
            }
            self.plan_stage(&stage, &context, &mut outcome)?;
        }
        let Staged {
            mut commands,
            remaining,
            mut bound_binds,
            mut binding_bounds,
            unplanned,
            ..
        } = outcome;
        // A robot that could not be planned holds the plan back as a bound would.
        bound_binds |= !unplanned.is_empty();
        for name in unplanned.iter().map(|u| u.reason.name().to_string()) {
            if !binding_bounds.contains(&name) {
                binding_bounds.push(name);
            }
        }
        // In the robots' order, whatever stage planned them.
        commands.sort_by_key(|c| self.robots.iter().position(|r| r.name == c.robot));
        let remaining_deficit_norm = remaining.norm();
        let deviation_growth = match reference_wrench {
            Some(w) if remaining_deficit_norm > closed => Some(deviation_growth(
                &self.nominal_team_stiffness()?,
                &remaining,
                w,
            )?),
            _ => None,
        };
        Ok(Plan {
            commands,
            weakened,
            remaining_deficit_norm,
            bound_binds,
            binding_bounds,
            unplanned,
            deviation_growth,
        })
    }

    /// One stage: its robots' plan for what is still open, recorded in `outcome`.
    fn plan_stage(
        &self,
        stage: &[&RobotPartner],
        context: &StageContext<'_>,
        outcome: &mut Staged,
    ) -> Result<(), TeamError> {
        let mut comps = Vec::with_capacity(stage.len());
        for r in stage {
            match compensator_of(r)? {
                Some(c) => comps.push(c),
                None => {
                    outcome.keep_own(&[r]);
                    outcome.unplanned.push(UnplannedCompensator {
                        name: r.name.clone(),
                        reason: Unplannable::SingularApparentMass,
                    });
                }
            }
        }
        if comps.is_empty() {
            return Ok(());
        }
        // The team this stage plans from: earlier stages' commands, everyone else's own
        // gains, the humans' estimates.
        let stage_team = match context.internal_bound {
            Some(_) => Some(self.team(&|r| {
                outcome
                    .commands
                    .iter()
                    .find(|c: &&GainCommand| c.robot == r.name)
                    .map_or(r.own_kp, |c| c.kp)
            })?),
            None => None,
        };
        let load = context.load.map(|(k, w)| Load {
            team_stiffness: k,
            wrench: w,
            internal: stage_team
                .as_ref()
                .zip(context.decomposition.as_ref())
                .zip(context.internal_bound)
                .map(|((team, decomposition), bound)| InternalLimit {
                    team,
                    decomposition,
                    wrench: w,
                    bound,
                }),
        });
        let plan = compensate_for_load(&comps, &self.reference_point, &outcome.to_close, load)?;
        // A bound that held a stage back is reported even when a later stage closed what
        // it left: it is what the plan cost.
        for name in plan.binding_bound_names() {
            if !outcome.binding_bounds.iter().any(|b| b == name) {
                outcome.binding_bounds.push(name.to_string());
            }
        }
        outcome.bound_binds |= plan.bound_binds;
        outcome.unplanned.extend(plan.unplanned);
        outcome
            .commands
            .extend(plan.gain_changes.into_iter().map(|g| GainCommand {
                robot: g.name,
                kp: g.new_kp,
            }));
        outcome.remaining = plan.remaining_deficit;
        // What is left, as one drop at o (no transform), for the next stage.
        outcome.to_close = vec![StiffnessDrop::new(self.reference_point, outcome.remaining)?];
        Ok(())
    }

    /// The paper's eq. (24) on position blocks: ΔK_c = −Λ_p,c⁻¹ Λ_p,w ΔK_w (world axes),
    /// written into the translational block of the compensator's gain.
    fn plan_paper(
        &self,
        compensators: &[&RobotPartner],
        weakened: Vec<String>,
    ) -> Result<Plan, TeamError> {
        let [c] = compensators else {
            return Err(TeamError::Unsupported(
                "the paper's eq. (24) takes exactly one compensator",
            ));
        };
        if !self.humans.is_empty() {
            return Err(TeamError::Unsupported(
                "the paper's eq. (24) has no human partner",
            ));
        }
        let lc = c.apparent_mass_position_world()?;
        let lc_inv = lc.try_inverse().ok_or(DeviationError::Singular {
            what: "position apparent mass Λ_p",
            reciprocal_condition: 0.0,
        })?;
        let mut delta_world = Matrix3::zeros();
        for w in self.robots.iter().filter(|r| weakened.contains(&r.name)) {
            let lw = w.apparent_mass_position_world()?;
            let dk: Matrix3<f64> = w.drop().fixed_view::<3, 3>(0, 0).into_owned();
            let dk_world = w.base_rotation * dk * w.base_rotation.transpose();
            delta_world += -lc_inv * lw * dk_world;
        }
        let delta_base = c.base_rotation.transpose() * delta_world * c.base_rotation;
        let mut kp = c.nominal_kp;
        let block: Matrix3<f64> = kp.fixed_view::<3, 3>(0, 0) - delta_base;
        kp.fixed_view_mut::<3, 3>(0, 0).copy_from(&block);
        Ok(Plan {
            commands: vec![GainCommand {
                robot: c.name.clone(),
                kp,
            }],
            weakened,
            remaining_deficit_norm: 0.0,
            bound_binds: false,
            binding_bounds: vec![],
            unplanned: vec![],
            deviation_growth: None,
        })
    }
}

#[cfg(test)]
mod tests;
