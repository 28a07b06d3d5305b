//! The plant: n arms welded to one rigid object, stepped by semi-implicit Euler through
//! the KKT system of the welds (docs/architecture.md §Plant).
//!
//! Generalised velocities `u = [q̇_1, …, q̇_n, ν_o]`, with `ν_o = [v_o; ω_o]` the object's
//! velocity at its reference point o, in world axes (classical, not spatial). For arm i
//! with its EE origin welded at `r_i = R_o s_i` from o (s_i fixed in object axes), the weld
//! is `J_c,i u = J_w,i q̇_i − X_i ν_o = 0`, with `J_w,i = blkdiag(R_b, R_b) J_i` the world
//! Jacobian and `X_i = [[I, −[r_i]×], [0, I]]` the twist transport from o to the EE. The
//! constraint wrench `λ_i` is the wrench the object applies **to** end effector i (world
//! axes, at its origin), so the equations of motion are
//!
//! ```text
//!   M_i q̈_i = τ_i − (h_i + g_i) − b_i∘q̇_i + J_w,iᵀ (λ_i + W_i)        (arm i)
//!   M_o ν̇_o = W_o + w_o(gravity) − b_o(ν_o) − Σ_i X_iᵀ λ_i              (object)
//!   J_w,i q̈_i − X_i ν̇_o = γ_i                                           (weld i)
//! ```
//!
//! i.e. the KKT system `[M −J_cᵀ; J_c 0][u̇; λ] = [f; γ]` (often written with `+J_cᵀ`
//! and the multiplier of the opposite sign). At rest this gives the force balance
//! `Σ_i X_iᵀ λ_i = w_o + W_o` on the object and `τ_i = g_i − J_iᵀ λ_i` on each arm.
//! `γ_i = −J̇_c,i u − (ρ/dt)(J_c,i u − ½dt J̇_c,i u) − (π/dt²) φ_i` with
//! `J̇_c,i u = R_b (J̇q̇)_i − [ω×(ω×r_i); 0]` (d/dt(ω×r) = α×r + ω×(ω×r) since r is fixed
//! in the object): Baumgarte's stabilisation on the weld error φ_i and its rate, the rate
//! measured at the half step where semi-implicit Euler's velocity lives (see
//! [`Stabilisation`]). With ρ = π = 0, `compute_dynamics` gives the exact continuous-time
//! constrained accelerations; along a simulated trajectory the stabilisation terms only
//! repair the O(dt³) per-step weld error, and they vanish at rest.

use dyad_model::{AllTerms, Data, Inertia, Model, Se3};
use nalgebra::{
    DMatrix, DVector, Matrix3, Matrix6, Matrix6xX, MatrixXx6, UnitQuaternion, Vector3, Vector6,
};

use crate::chol;
use crate::config::{
    ArmSpec, Attachment, HumanImpedance, KktSolver, ObjectSpec, PlantConfig, PointLoad,
    Stabilisation, StiffnessSchedule, WrenchStep,
};
use crate::error::{PlantError, Result, check_finite, check_vector};
use dyad_model::log3;

mod kkt;
mod step;

/// Events (loads, wrench steps) start on the first substep whose start time is within
/// this much (s) of the event: the accumulated time's rounding must not shift an event by
/// a whole substep.
pub const EVENT_TOLERANCE: f64 = 1e-9;

/// A mass matrix whose Cholesky pivot falls below this fraction of its diagonal entry is
/// rejected (the model is broken: M is always PD, with condition ~1e3 for a Panda).
const MASS_PIVOT_RATIO: f64 = 1e-12;

/// The Schur path falls back to the dense LU when a pivot of `J M⁻¹ Jᵀ` (or of the team's
/// inertia) falls below this fraction of its diagonal entry: an arm within ~1e-4 (relative
/// singular value) of a singularity, where the Schur complement would lose more than
/// ~1e-8 of relative accuracy.
const SCHUR_PIVOT_RATIO: f64 = 1e-8;

/// Where an arm's end effector is welded: its origin's offset from o and its orientation,
/// both in object axes (fixed at t = 0).
#[derive(Clone, Debug)]
struct Weld {
    offset: Vector3<f64>,
    rotation: Matrix3<f64>,
}

/// One arm of the plant: its state, the terms of its dynamics at that state, and what the
/// last dynamics evaluation found (accelerations, constraint wrench).
#[derive(Clone, Debug)]
pub struct ArmState {
    name: String,
    model: Model,
    data: Data,
    base: Se3,
    q: DVector<f64>,
    qdot: DVector<f64>,
    qddot: DVector<f64>,
    friction: DVector<f64>,
    /// M, h + g, g, EE pose, J, J̇q̇ at (q, q̇), base frame.
    terms: AllTerms,
    ee_pose: Se3,
    /// J_w = blkdiag(R_b, R_b) J (world axes, at the EE origin).
    jacobian: Matrix6xX<f64>,
    /// R_b J̇q̇ (world axes).
    bias: Vector6<f64>,
    /// J_w q̇.
    twist: Vector6<f64>,
    weld: Option<Weld>,
    /// Wrench steps and humans acting on this EE, world axes, at the EE origin.
    applied: Vector6<f64>,
    lambda: Vector6<f64>,
    external_torque: DVector<f64>,
    // Work space of the dynamics, allocated once.
    force: DVector<f64>,
    /// L_M⁻¹ f_i and L_M⁻¹ J_w,iᵀ (M_i = L_M L_Mᵀ): half solves, so that
    /// J M⁻¹ Jᵀ = WᵀW and J M⁻¹ f = Wᵀ g need only forward substitutions.
    half_force: DVector<f64>,
    half_jt: MatrixXx6<f64>,
    /// Cholesky factor of M_i (lower triangle), valid after `factor_mass`.
    mass_factor: DMatrix<f64>,
    lever: Vector3<f64>,
    transport: Matrix6<f64>,
    /// J_c,i u: the weld's velocity error.
    weld_velocity: Vector6<f64>,
    gamma: Vector6<f64>,
    /// γ_i − J_w M⁻¹ f_i: the EE acceleration the weld must add.
    free_gap: Vector6<f64>,
    /// Cholesky factor L_A of J_w M⁻¹ J_wᵀ = Λ_i⁻¹, and L_A⁻¹ X_i, L_A⁻¹ (γ_i − J_w M⁻¹ f_i).
    inv_inertia_factor: Matrix6<f64>,
    half_transport: Matrix6<f64>,
    half_gap: Vector6<f64>,
}

impl ArmState {
    pub fn name(&self) -> &str {
        &self.name
    }
    /// The arm's model, with `gravity` set to `R_baseᵀ g_world` (what its controller needs).
    pub fn model(&self) -> &Model {
        &self.model
    }
    /// Pose of the base in the world.
    pub fn base(&self) -> &Se3 {
        &self.base
    }
    pub fn q(&self) -> &DVector<f64> {
        &self.q
    }
    pub fn qdot(&self) -> &DVector<f64> {
        &self.qdot
    }
    /// q̈ of the last dynamics evaluation (the start of the last step).
    pub fn qddot(&self) -> &DVector<f64> {
        &self.qddot
    }
    /// M, h + g, g, pose, J and J̇q̇ at the current state, in the base frame.
    pub fn terms(&self) -> &AllTerms {
        &self.terms
    }
    /// End-effector pose in the world (current state).
    pub fn ee_pose(&self) -> &Se3 {
        &self.ee_pose
    }
    /// End-effector twist `[v; ω]` at its origin, world axes (current state).
    pub fn ee_twist(&self) -> &Vector6<f64> {
        &self.twist
    }
    /// World-axes Jacobian `blkdiag(R_b, R_b) J` at the current state.
    pub fn world_jacobian(&self) -> &Matrix6xX<f64> {
        &self.jacobian
    }
    /// λ_i: the wrench `[f; m]` the object applies to this end effector (world axes, at the
    /// EE origin), from the last dynamics evaluation. Zero for a free arm.
    pub fn constraint_wrench(&self) -> &Vector6<f64> {
        &self.lambda
    }
    /// Wrench steps and human impedances acting on this end effector at the last
    /// evaluation (world axes, at the EE origin).
    pub fn applied_wrench(&self) -> &Vector6<f64> {
        &self.applied
    }
    /// The joint torque the outside applies to the arm through its end effector,
    /// `J_iᵀ (λ_i + W_i)` with the wrench in base axes (equivalently `J_w,iᵀ` with it in
    /// world axes): what the simulator publishes as the "external joint torque" (N·m).
    pub fn external_joint_torque(&self) -> &DVector<f64> {
        &self.external_torque
    }

    /// Arm `index` from its spec at rest at its `q0`, its model's gravity in its base
    /// axes, its kinematics refreshed.
    fn at_rest(index: usize, spec: ArmSpec, gravity: &Vector3<f64>) -> Result<ArmState> {
        spec.validate(index)?;
        let n = spec.model.nq();
        let mut model = spec.model;
        model.gravity = spec.base.rotation.transpose() * gravity;
        let mut data = Data::new(&model);
        let qdot = DVector::zeros(n);
        let terms = model
            .compute_all_terms(&mut data, &spec.q0, &qdot)
            .map_err(|source| PlantError::Model {
                arm: index,
                name: spec.name.clone(),
                source,
            })?;
        let mut arm = ArmState {
            name: spec.name,
            model,
            data,
            base: spec.base,
            q: spec.q0,
            qdot,
            qddot: DVector::zeros(n),
            friction: spec.friction.unwrap_or_else(|| DVector::zeros(n)),
            terms,
            ee_pose: Se3::identity(),
            jacobian: Matrix6xX::zeros(n),
            bias: Vector6::zeros(),
            twist: Vector6::zeros(),
            weld: None,
            applied: Vector6::zeros(),
            lambda: Vector6::zeros(),
            external_torque: DVector::zeros(n),
            force: DVector::zeros(n),
            half_force: DVector::zeros(n),
            half_jt: MatrixXx6::zeros(n),
            mass_factor: DMatrix::zeros(n, n),
            lever: Vector3::zeros(),
            transport: Matrix6::identity(),
            weld_velocity: Vector6::zeros(),
            gamma: Vector6::zeros(),
            free_gap: Vector6::zeros(),
            inv_inertia_factor: Matrix6::zeros(),
            half_transport: Matrix6::zeros(),
            half_gap: Vector6::zeros(),
        };
        arm.refresh(index)?;
        Ok(arm)
    }

    fn refresh(&mut self, index: usize) -> Result<()> {
        let terms = self
            .model
            .compute_all_terms(&mut self.data, &self.q, &self.qdot)
            .map_err(|source| PlantError::Model {
                arm: index,
                name: self.name.clone(),
                source,
            })?;
        let rb = self.base.rotation;
        self.ee_pose = self.base.compose(&terms.pose);
        for j in 0..self.model.nq() {
            let top = rb * terms.jacobian.fixed_view::<3, 1>(0, j);
            let bottom = rb * terms.jacobian.fixed_view::<3, 1>(3, j);
            self.jacobian.fixed_view_mut::<3, 1>(0, j).copy_from(&top);
            self.jacobian
                .fixed_view_mut::<3, 1>(3, j)
                .copy_from(&bottom);
        }
        let b = &terms.bias_acceleration;
        self.bias
            .fixed_rows_mut::<3>(0)
            .copy_from(&(rb * b.fixed_rows::<3>(0)));
        self.bias
            .fixed_rows_mut::<3>(3)
            .copy_from(&(rb * b.fixed_rows::<3>(3)));
        self.twist = &self.jacobian * &self.qdot;
        self.terms = terms;
        Ok(())
    }

    /// Factors M_i into its preallocated Cholesky buffer.
    fn factor_mass(&mut self, index: usize, time: f64) -> Result<()> {
        self.mass_factor.copy_from(&self.terms.mass_matrix);
        if !chol::factor(
            self.mass_factor.as_mut_slice(),
            self.model.nq(),
            MASS_PIVOT_RATIO,
        ) {
            return Err(PlantError::Singular {
                time,
                reason: format!(
                    "the mass matrix of arm {index} ('{}') is not positive definite",
                    self.name
                ),
            });
        }
        Ok(())
    }
}

/// The welded object: its pose, twist and what the last evaluation found.
#[derive(Clone, Debug)]
pub struct ObjectState {
    spec: ObjectSpec,
    position: Vector3<f64>,
    orientation: UnitQuaternion<f64>,
    twist: Vector6<f64>,
    acceleration: Vector6<f64>,
    start: Se3,
    /// Object plus attached loads: world axes, about o (com relative to o).
    inertia: Inertia,
    mass_matrix: Matrix6<f64>,
    applied: Vector6<f64>,
    force: Vector6<f64>,
}

impl ObjectState {
    /// Pose of the object frame (origin o, object axes) in the world.
    pub fn pose(&self) -> Se3 {
        Se3::new(self.rotation(), self.position)
    }
    /// Its pose at t = 0: origin at the centroid of the EE origins, world axes.
    pub fn start_pose(&self) -> &Se3 {
        &self.start
    }
    /// ν_o = `[v_o; ω_o]`: velocity of the point o and angular velocity, world axes.
    pub fn twist(&self) -> &Vector6<f64> {
        &self.twist
    }
    /// ν̇_o (classical: v̇_o is the acceleration of the point o) of the last evaluation.
    pub fn acceleration(&self) -> &Vector6<f64> {
        &self.acceleration
    }
    /// Object plus the loads attached at the last evaluation: mass, centre of mass
    /// relative to o and rotational inertia about it, world axes.
    pub fn inertia(&self) -> &Inertia {
        &self.inertia
    }
    /// Wrench steps and human impedances on the object at the last evaluation, referred
    /// to o (world axes).
    pub fn applied_wrench(&self) -> &Vector6<f64> {
        &self.applied
    }
    pub fn spec(&self) -> &ObjectSpec {
        &self.spec
    }
    fn rotation(&self) -> Matrix3<f64> {
        self.orientation.to_rotation_matrix().into_inner()
    }
}

#[derive(Clone, Debug)]
struct Human {
    spec: HumanImpedance,
    /// The last wrench the hand applied, world axes, at the grasp point.
    wrench: Vector6<f64>,
}

/// Spatial inertia at o in world axes from the composite inertia:
/// `[[m I, −m[c]×], [m[c]×, I_c − m[c]×[c]×]]`.
fn spatial_matrix(inertia: &Inertia) -> Matrix6<f64> {
    let m = inertia.mass;
    let cx = inertia.com.cross_matrix();
    let mut out = Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(Matrix3::identity() * m));
    out.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-cx * m));
    out.fixed_view_mut::<3, 3>(3, 0).copy_from(&(cx * m));
    out.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(inertia.rotational - cx * cx * m));
    out
}

/// Newton–Euler velocity terms at the non-CoM point o (world axes):
/// `[m ω×(ω×c); ω×(I_c ω) + m c×(ω×(ω×c))]`, so that `M_o ν̇ + b_o` is the wrench at o.
fn object_bias(inertia: &Inertia, twist: &Vector6<f64>) -> Vector6<f64> {
    let w = twist.fixed_rows::<3>(3).into_owned();
    let c = inertia.com;
    let centripetal = w.cross(&w.cross(&c)) * inertia.mass;
    let angular = w.cross(&(inertia.rotational * w)) + c.cross(&centripetal);
    stack(&centripetal, &angular)
}

fn stack(top: &Vector3<f64>, bottom: &Vector3<f64>) -> Vector6<f64> {
    Vector6::new(top.x, top.y, top.z, bottom.x, bottom.y, bottom.z)
}

fn linear(v: &Vector6<f64>) -> Vector3<f64> {
    v.fixed_rows::<3>(0).into_owned()
}

fn angular(v: &Vector6<f64>) -> Vector3<f64> {
    v.fixed_rows::<3>(3).into_owned()
}

/// `X = [[I, −[r]×], [0, I]]`: a twist at o → the same twist at o + r.
fn transport(r: &Vector3<f64>) -> Matrix6<f64> {
    let mut x = Matrix6::identity();
    x.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(-r.cross_matrix()));
    x
}

/// n arms welded to one rigid object (or free), with loads, wrench steps and human
/// impedances; see the module documentation for the equations and sign conventions.
///
/// The KKT system is solved by a Schur complement on the arms: each arm's `M_i` is
/// positive definite, so `q̈_i = M_i⁻¹(f_i + J_w,iᵀ λ_i)` and, with `Λ_i = (J_w,i M_i⁻¹
/// J_w,iᵀ)⁻¹` (the arm's operational-space inertia), `λ_i = Λ_i (X_i ν̇_o + γ_i −
/// J_w,i M_i⁻¹ f_i)`. What is left is the 6×6 system
/// `(M_o + Σ X_iᵀ Λ_i X_i) ν̇_o = f_o − Σ X_iᵀ Λ_i (γ_i − J_w,i M_i⁻¹ f_i)`, whose matrix is
/// positive definite even for a massless object (M_o = 0) as long as one arm is not
/// singular. All four factorisations are Cholesky's of small SPD matrices (7×7 and 6×6),
/// exact (no regularisation), O(n) in the arms, and about three times cheaper than the
/// dense LU of the 32×32 KKT matrix (a two-Panda step costs ~5.5 µs, 3.3 µs of which are
/// the arms' dynamics terms, against ~9.5 µs with the LU). If an arm is singular (`J_w M⁻¹ J_wᵀ` not PD) the plant falls back to
/// the dense LU of the whole KKT matrix, which stays nonsingular while M is PD on the
/// weld's null space ([`KktSolver`]).
///
/// Integration is semi-implicit Euler: `u ← u + dt u̇`, then `q ← q + dt q̇`,
/// `p_o ← p_o + dt v_o`, `R_o ← exp(dt [ω_o]×) R_o`. Deterministic: no randomness, no
/// threads.
#[derive(Clone, Debug)]
pub struct Plant {
    arms: Vec<ArmState>,
    object: Option<ObjectState>,
    loads: Vec<PointLoad>,
    wrenches: Vec<WrenchStep>,
    humans: Vec<Human>,
    gravity: Vector3<f64>,
    substep: f64,
    stabilisation: Stabilisation,
    solver: KktSolver,
    time: f64,
    /// Kahan compensation of `time`.
    time_error: f64,
    reference_start: Se3,
    fell_back: bool,
}

impl Plant {
    /// Builds the plant at rest at the arms' q0; with an object, welds it to every end
    /// effector with o at the centroid of the EE origins and object axes = world axes.
    pub fn new(config: PlantConfig) -> Result<Plant> {
        let PlantConfig {
            arms: arm_specs,
            object,
            loads,
            wrenches,
            humans,
            gravity,
            substep,
            stabilisation,
            solver,
        } = config;
        check_settings(&arm_specs, &gravity, substep, &stabilisation)?;
        let mut arms = Vec::with_capacity(arm_specs.len());
        for (index, spec) in arm_specs.into_iter().enumerate() {
            arms.push(ArmState::at_rest(index, spec, &gravity)?);
        }

        let object = match object {
            None => None,
            Some(spec) => Some(weld_object(spec, &mut arms)?),
        };
        let reference_start = match &object {
            Some(o) => o.start,
            None => arms.first().map_or_else(Se3::identity, |a| a.ee_pose),
        };
        let mut plant = Plant {
            arms,
            object,
            loads: Vec::new(),
            wrenches: Vec::new(),
            humans: Vec::new(),
            gravity,
            substep,
            stabilisation,
            solver,
            time: 0.0,
            time_error: 0.0,
            reference_start,
            fell_back: false,
        };
        for load in loads {
            plant.add_load(load)?;
        }
        for wrench in wrenches {
            plant.add_wrench_step(wrench)?;
        }
        for human in humans {
            plant.add_human(human)?;
        }
        Ok(plant)
    }

    /// Hangs a point load on the object (it takes effect from `load.at` on).
    pub fn add_load(&mut self, load: PointLoad) -> Result<()> {
        load.validate()?;
        if self.object.is_none() {
            return Err(PlantError::Invalid {
                what: "load".into(),
                reason: "the plant has no object to hang it on".into(),
            });
        }
        self.loads.push(load);
        Ok(())
    }

    /// Adds a wrench step.
    pub fn add_wrench_step(&mut self, wrench: WrenchStep) -> Result<()> {
        wrench.validate()?;
        self.check_attachment(wrench.body)?;
        self.wrenches.push(wrench);
        Ok(())
    }

    /// Adds a human impedance; an unset equilibrium point (orientation) becomes the grasp
    /// point's current position (the body's current orientation). Returns its index.
    pub fn add_human(&mut self, mut human: HumanImpedance) -> Result<usize> {
        human.validate()?;
        self.check_attachment(human.body)?;
        let (rotation, origin, _) = self.body_motion(human.body);
        if human.equilibrium.is_none() {
            human.equilibrium = Some(origin + rotation * human.grasp);
        }
        if let Some(r) = &mut human.rotational
            && r.equilibrium.is_none()
        {
            r.equilibrium = Some(rotation);
        }
        self.humans.push(Human {
            spec: human,
            wrench: Vector6::zeros(),
        });
        Ok(self.humans.len() - 1)
    }

    /// Changes a human's translational stiffness schedule (e.g. fatigue).
    pub fn set_human_stiffness(
        &mut self,
        index: usize,
        stiffness: StiffnessSchedule,
    ) -> Result<()> {
        stiffness.validate()?;
        self.human_mut(index)?.spec.stiffness = stiffness;
        Ok(())
    }

    /// Moves a human's equilibrium point (world, m).
    pub fn set_human_equilibrium(&mut self, index: usize, point: Vector3<f64>) -> Result<()> {
        check_finite("human equilibrium point", point.as_slice())?;
        self.human_mut(index)?.spec.equilibrium = Some(point);
        Ok(())
    }

    /// The human impedances, with their equilibria resolved.
    pub fn humans(&self) -> impl Iterator<Item = &HumanImpedance> {
        self.humans.iter().map(|h| &h.spec)
    }

    /// The wrench `[f; m]` human `index` applied at the last evaluation (world axes, at
    /// the grasp point).
    pub fn human_wrench(&self, index: usize) -> Result<Vector6<f64>> {
        let count = self.humans.len();
        self.humans
            .get(index)
            .map(|h| h.wrench)
            .ok_or(PlantError::OutOfRange {
                what: "human",
                index,
                count,
            })
    }

    fn human_mut(&mut self, index: usize) -> Result<&mut Human> {
        let count = self.humans.len();
        self.humans.get_mut(index).ok_or(PlantError::OutOfRange {
            what: "human",
            index,
            count,
        })
    }

    fn check_attachment(&self, body: Attachment) -> Result<()> {
        match body {
            Attachment::Object if self.object.is_none() => Err(PlantError::Invalid {
                what: "attachment".into(),
                reason: "the plant has no object".into(),
            }),
            Attachment::EndEffector(i) if i >= self.arms.len() => Err(PlantError::OutOfRange {
                what: "arm",
                index: i,
                count: self.arms.len(),
            }),
            _ => Ok(()),
        }
    }

    /// Simulated time (s).
    pub fn time(&self) -> f64 {
        self.time
    }
    /// Gravity in the world (m/s²).
    pub fn gravity(&self) -> &Vector3<f64> {
        &self.gravity
    }
    /// The configured substep (s).
    pub fn substep(&self) -> f64 {
        self.substep
    }
    pub fn arms(&self) -> &[ArmState] {
        &self.arms
    }
    /// Arm `index`, checked.
    pub fn arm(&self, index: usize) -> Result<&ArmState> {
        let count = self.arms.len();
        self.arms.get(index).ok_or(PlantError::OutOfRange {
            what: "arm",
            index,
            count,
        })
    }
    pub fn object(&self) -> Option<&ObjectState> {
        self.object.as_ref()
    }
    pub fn loads(&self) -> &[PointLoad] {
        &self.loads
    }
    pub fn wrench_steps(&self) -> &[WrenchStep] {
        &self.wrenches
    }
    /// Whether the last evaluation had to fall back to the dense LU (a singular arm).
    pub fn fell_back_to_lu(&self) -> bool {
        self.fell_back
    }

    /// Pose of the reference point the scenarios measure: the object frame (origin o), or
    /// with no object the end effector of arm 0.
    pub fn reference_pose(&self) -> Se3 {
        match &self.object {
            Some(o) => o.pose(),
            // A plant always has an arm (checked in `new`).
            None => self.arms.first().map_or_else(Se3::identity, |a| a.ee_pose),
        }
    }

    /// The reference pose at t = 0.
    pub fn reference_start(&self) -> &Se3 {
        &self.reference_start
    }

    /// The deviation the scenarios measure: `[p − p₀; log(R R₀ᵀ)]` of the reference frame
    /// (m, rad; world axes), the displacement of o from its start
    /// (docs/reference-scenario.md §Setup).
    pub fn deviation(&self) -> Vector6<f64> {
        let now = self.reference_pose();
        let start = &self.reference_start;
        let dp = now.translation - start.translation;
        let dr = log3(&(now.rotation * start.rotation.transpose()));
        stack(&dp, &dr)
    }

    /// The weld error of arm `index`, `φ = [p_ee − (p_o + R_o s); log(R_ee (R_o R_s)ᵀ)]`
    /// (m, rad; world axes); zero for a free arm.
    pub fn weld_error(&self, index: usize) -> Result<Vector6<f64>> {
        let arm = self.arm(index)?;
        Ok(match (&self.object, &arm.weld) {
            (Some(o), Some(w)) => weld_error(arm, w, &o.rotation(), &o.position),
            _ => Vector6::zeros(),
        })
    }

    /// The largest weld drift over the arms: (position, m; orientation, rad).
    pub fn weld_drift(&self) -> (f64, f64) {
        let Some(o) = &self.object else {
            return (0.0, 0.0);
        };
        let rotation = o.rotation();
        self.arms
            .iter()
            .filter_map(|a| {
                a.weld
                    .as_ref()
                    .map(|w| weld_error(a, w, &rotation, &o.position))
            })
            .fold((0.0, 0.0), |(p, r), e| {
                (p.max(linear(&e).norm()), r.max(angular(&e).norm()))
            })
    }

    /// Kinetic energy `½ Σ q̇ᵀ M q̇ + ½ ν_oᵀ M_o ν_o` (J), with the loads attached now.
    pub fn kinetic_energy(&self) -> f64 {
        let arms: f64 = self
            .arms
            .iter()
            .map(|a| 0.5 * a.qdot.dot(&(&a.terms.mass_matrix * &a.qdot)))
            .sum();
        let object = self.object.as_ref().map_or(0.0, |o| {
            let m = spatial_matrix(&self.object_inertia(o, self.time));
            0.5 * o.twist.dot(&(m * o.twist))
        });
        arms + object
    }
}

/// The plant's settings: at least one arm, a finite gravity, a positive substep, and
/// stabilisation gains semi-implicit Euler keeps stable.
fn check_settings(
    arm_specs: &[ArmSpec],
    gravity: &Vector3<f64>,
    substep: f64,
    stabilisation: &Stabilisation,
) -> Result<()> {
    if arm_specs.is_empty() {
        return Err(PlantError::Invalid {
            what: "plant".into(),
            reason: "it has no arm".into(),
        });
    }
    check_finite("gravity", gravity.as_slice())?;
    if !(substep.is_finite() && substep > 0.0) {
        return Err(PlantError::TimeStep { dt: substep });
    }
    for (what, g) in [
        ("stabilisation rate gain", stabilisation.rate),
        ("stabilisation position gain", stabilisation.position),
    ] {
        if !(0.0..=1.0).contains(&g) {
            return Err(PlantError::Invalid {
                what: what.into(),
                reason: format!("{g} is outside [0, 1] (unstable with semi-implicit Euler)"),
            });
        }
    }
    Ok(())
}

/// The object welded at the arms' end effectors, its reference point at their centroid.
fn weld_object(spec: ObjectSpec, arms: &mut [ArmState]) -> Result<ObjectState> {
    spec.validate()?;
    let centroid = arms
        .iter()
        .map(|a| a.ee_pose.translation)
        .sum::<Vector3<f64>>()
        / arms.len() as f64;
    for arm in arms.iter_mut() {
        arm.weld = Some(Weld {
            offset: arm.ee_pose.translation - centroid,
            rotation: arm.ee_pose.rotation,
        });
    }
    let start = Se3::new(Matrix3::identity(), centroid);
    Ok(ObjectState {
        spec,
        position: centroid,
        orientation: UnitQuaternion::identity(),
        twist: Vector6::zeros(),
        acceleration: Vector6::zeros(),
        start,
        inertia: Inertia {
            mass: spec.mass,
            com: spec.com,
            rotational: spec.inertia,
        },
        mass_matrix: Matrix6::zeros(),
        applied: Vector6::zeros(),
        force: Vector6::zeros(),
    })
}

fn weld_error(
    arm: &ArmState,
    weld: &Weld,
    rotation: &Matrix3<f64>,
    position: &Vector3<f64>,
) -> Vector6<f64> {
    let p = arm.ee_pose.translation - (position + rotation * weld.offset);
    let r = log3(&(arm.ee_pose.rotation * (rotation * weld.rotation).transpose()));
    stack(&p, &r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyad_model::Motion;

    #[test]
    fn object_bias_matches_the_spatial_newton_euler_equations() {
        // f = I a_s + ν ×* (I ν) with the spatial acceleration a_s = [v̇ − ω×v; α], so the
        // classical form M_o [v̇; α] + b_o has b_o = ν ×* (I ν) − I [ω×v; 0].
        let inertia = Inertia {
            mass: 1.7,
            com: Vector3::new(0.05, -0.12, 0.3),
            rotational: Matrix3::new(0.02, 0.001, -0.003, 0.001, 0.05, 0.002, -0.003, 0.002, 0.04),
        };
        let v = Vector3::new(0.3, -1.1, 0.4);
        let w = Vector3::new(-2.0, 0.7, 1.3);
        let nu = Motion::new(v, w);
        let momentum = inertia.mul_motion(&nu);
        let spatial = nu.cross_force(&momentum)
            - inertia.mul_motion(&Motion::new(w.cross(&v), Vector3::zeros()));
        let expected = stack(&spatial.linear, &spatial.angular);
        let got = object_bias(&inertia, &stack(&v, &w));
        assert!(
            (got - expected).norm() < 1e-13 * expected.norm(),
            "{got} vs {expected}"
        );
        // And the mass matrix is the momentum map.
        let m = spatial_matrix(&inertia) * stack(&v, &w);
        assert!((m - stack(&momentum.linear, &momentum.angular)).norm() < 1e-13);
    }
}
