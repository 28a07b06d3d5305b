//! Featherstone's recursive algorithms on a serial chain, in Pinocchio's vocabulary:
//! forward kinematics, frame Jacobian (LOCAL_WORLD_ALIGNED), frame classical
//! acceleration (J̇q̇), CRBA, RNEA and forward dynamics. Body quantities are expressed in
//! each body's joint frame; results are in the base frame.

use nalgebra::{DMatrix, DVector, Matrix6xX, Vector3, Vector6};

use crate::error::{ModelError, Result};
use crate::model::Model;
use crate::spatial::{Force, Motion, Se3};

/// Work space of the algorithms (Pinocchio's `Data`): allocated once per model so that a
/// 1 kHz control loop does not allocate for its body quantities.
#[derive(Clone, Debug)]
pub struct Data {
    /// Pose of body i in its parent body (`liMi`).
    pub li_m_i: Vec<Se3>,
    /// Pose of body i in the base frame (`oMi`).
    pub o_m_i: Vec<Se3>,
    v: Vec<Motion>,
    a: Vec<Motion>,
    /// Accelerations with gravity left out, for J̇q̇.
    a_free: Vec<Motion>,
    f: Vec<Force>,
}

/// Everything a computed-torque controller needs at one instant (Pinocchio's
/// `computeAllTerms`, restricted to the end effector).
#[derive(Clone, Debug)]
pub struct AllTerms {
    /// Joint-space inertia M(q) (kg·m², kg).
    pub mass_matrix: DMatrix<f64>,
    /// h(q, q̇) + g(q): Coriolis, centrifugal and gravity torques (N·m).
    pub nonlinear_effects: DVector<f64>,
    /// g(q) (N·m).
    pub gravity_torque: DVector<f64>,
    /// End-effector pose in the base frame.
    pub pose: Se3,
    /// End-effector frame Jacobian, LOCAL_WORLD_ALIGNED (6×n, `[v; ω]`).
    pub jacobian: Matrix6xX<f64>,
    /// J̇q̇: classical acceleration of the end effector at q̈ = 0, base axes.
    pub bias_acceleration: Vector6<f64>,
}

impl Data {
    pub fn new(model: &Model) -> Data {
        let n = model.nq();
        Data {
            li_m_i: vec![Se3::identity(); n],
            o_m_i: vec![Se3::identity(); n],
            v: vec![Motion::zero(); n],
            a: vec![Motion::zero(); n],
            a_free: vec![Motion::zero(); n],
            f: vec![Force::zero(); n],
        }
    }
}

fn check_vector(model: &Model, what: &'static str, x: &DVector<f64>) -> Result<()> {
    if x.len() != model.nq() {
        return Err(ModelError::Dimension {
            what,
            expected: model.nq(),
            got: x.len(),
        });
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(ModelError::NonFinite {
            what: format!("{what}[{i}]"),
        });
    }
    Ok(())
}

impl Model {
    /// Forward kinematics: fills `data.li_m_i` and `data.o_m_i` for configuration `q`.
    pub fn forward_kinematics(&self, data: &mut Data, q: &DVector<f64>) -> Result<()> {
        check_vector(self, "q", q)?;
        let mut parent = Se3::identity();
        for (i, joint) in self.joints.iter().enumerate() {
            // Serial chain: the parent of body i is body i − 1 (or the base).
            data.li_m_i[i] = joint.placement.compose(&joint.joint_transform(q[i]));
            parent = parent.compose(&data.li_m_i[i]);
            data.o_m_i[i] = parent;
        }
        Ok(())
    }

    /// Pose of a frame in the base frame, after [`Model::forward_kinematics`].
    pub fn frame_placement(&self, data: &Data, frame: usize) -> Se3 {
        let f = &self.frames[frame];
        match f.body {
            Some(b) => data.o_m_i[b].compose(&f.placement),
            None => f.placement,
        }
    }

    /// Frame Jacobian at the frame origin, in base axes (LOCAL_WORLD_ALIGNED): maps q̇ to
    /// `[v; ω]` of the frame. Needs [`Model::forward_kinematics`] first.
    ///
    /// # Examples
    ///
    /// At q = 0 the Panda's flange is at (0.088, 0, 0.926) m in its base frame. Joint 1
    /// turns about the base z axis, so the first column of J is `[z × p; z]`.
    ///
    /// ```
    /// use dyad_model::{Data, RobotConfig};
    /// use nalgebra::{DVector, Vector3};
    ///
    /// let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/robots/panda.toml");
    /// let model = RobotConfig::load(std::path::Path::new(path))?.model()?;
    /// let mut data = Data::new(&model);
    /// model.forward_kinematics(&mut data, &DVector::zeros(model.nq()))?;
    /// let flange = model.frame_placement(&data, model.end_effector).translation;
    /// assert!((flange - Vector3::new(0.088, 0.0, 0.926)).norm() < 1e-12);
    ///
    /// let j = model.frame_jacobian(&data, model.end_effector);
    /// assert_eq!(j.shape(), (6, 7));
    /// let z = Vector3::z();
    /// let first = j.column(0);
    /// assert!((first.fixed_rows::<3>(0) - z.cross(&flange)).norm() < 1e-12);
    /// assert!((first.fixed_rows::<3>(3) - z).norm() < 1e-12);
    /// # Ok::<(), dyad_model::ModelError>(())
    /// ```
    pub fn frame_jacobian(&self, data: &Data, frame: usize) -> Matrix6xX<f64> {
        let n = self.nq();
        let mut j = Matrix6xX::zeros(n);
        let origin = self.frame_placement(data, frame).translation;
        let Some(body) = self.frames[frame].body else {
            return j;
        };
        // Only joints between the base and the frame's body move it (serial chain).
        for i in 0..=body {
            let s = data.o_m_i[i].act_motion(&self.joints[i].motion_subspace());
            // s.linear is the velocity of the point at the base origin: move it to `origin`.
            let linear = s.linear + s.angular.cross(&origin);
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&linear);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&s.angular);
        }
        j
    }

    /// First (forward) pass of RNEA: velocities and accelerations of every body, with
    /// gravity entered as an upward acceleration of the base, and once more without it.
    fn forward_pass(&self, data: &mut Data, v: &DVector<f64>, a: Option<&DVector<f64>>) {
        let a_gravity = Motion::new(-self.gravity, Vector3::zeros());
        let mut v_parent = Motion::zero();
        let mut a_parent = a_gravity;
        let mut a_free_parent = Motion::zero();
        for (i, joint) in self.joints.iter().enumerate() {
            let s = joint.motion_subspace();
            let m = &data.li_m_i[i];
            let vi = m.act_inv_motion(&v_parent) + s.scale(v[i]);
            // The velocity-product acceleration v_i × S q̇_i.
            let mut ai = vi.cross_motion(&s.scale(v[i]));
            if let Some(a) = a {
                ai = ai + s.scale(a[i]);
            }
            data.v[i] = vi;
            data.a[i] = m.act_inv_motion(&a_parent) + ai;
            data.a_free[i] = m.act_inv_motion(&a_free_parent) + ai;
            v_parent = data.v[i];
            a_parent = data.a[i];
            a_free_parent = data.a_free[i];
        }
    }

    /// Backward pass of RNEA: body forces summed towards the base, projected on each joint.
    fn backward_pass(&self, data: &mut Data) -> DVector<f64> {
        let n = self.nq();
        for i in 0..n {
            let inertia = &self.inertias[i];
            let vi = data.v[i];
            data.f[i] = inertia.mul_motion(&data.a[i]) + vi.cross_force(&inertia.mul_motion(&vi));
        }
        let mut tau = DVector::zeros(n);
        for i in (0..n).rev() {
            tau[i] = data.f[i].dot(&self.joints[i].motion_subspace());
            if i > 0 {
                let transmitted = data.li_m_i[i].act_force(&data.f[i]);
                data.f[i - 1] += transmitted;
            }
        }
        tau
    }

    /// RNEA: the inverse dynamics τ = M(q) q̈ + h(q, q̇) + g(q).
    pub fn rnea(
        &self,
        data: &mut Data,
        q: &DVector<f64>,
        v: &DVector<f64>,
        a: &DVector<f64>,
    ) -> Result<DVector<f64>> {
        self.forward_kinematics(data, q)?;
        check_vector(self, "v", v)?;
        check_vector(self, "a", a)?;
        self.forward_pass(data, v, Some(a));
        Ok(self.backward_pass(data))
    }

    /// Nonlinear effects h(q, q̇) + g(q) = RNEA(q, q̇, 0).
    pub fn nonlinear_effects(
        &self,
        data: &mut Data,
        q: &DVector<f64>,
        v: &DVector<f64>,
    ) -> Result<DVector<f64>> {
        self.forward_kinematics(data, q)?;
        check_vector(self, "v", v)?;
        self.forward_pass(data, v, None);
        Ok(self.backward_pass(data))
    }

    /// g(q): the joint torques that hold the arm still against gravity.
    pub fn gravity_torque(&self, data: &mut Data, q: &DVector<f64>) -> Result<DVector<f64>> {
        self.nonlinear_effects(data, q, &DVector::zeros(self.nq()))
    }

    /// h(q, q̇) = C(q, q̇) q̇: Coriolis and centrifugal torques, gravity excluded.
    pub fn coriolis_centrifugal_torque(
        &self,
        data: &mut Data,
        q: &DVector<f64>,
        v: &DVector<f64>,
    ) -> Result<DVector<f64>> {
        let g = self.gravity_torque(data, q)?;
        Ok(self.nonlinear_effects(data, q, v)? - g)
    }

    /// CRBA: the joint-space inertia matrix M(q), symmetric, from composite rigid bodies.
    ///
    /// # Examples
    ///
    /// M is symmetric positive definite at any configuration, here the reference
    /// scenario's start; and an arm at rest whose torque is its gravity torque g(q) does not
    /// accelerate ([`Model::forward_dynamics`]).
    ///
    /// ```
    /// use dyad_model::{Data, RobotConfig};
    /// use nalgebra::DVector;
    ///
    /// let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/robots/panda.toml");
    /// let model = RobotConfig::load(std::path::Path::new(path))?.model()?;
    /// let mut data = Data::new(&model);
    /// let q = DVector::from_row_slice(&[0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]);
    ///
    /// let m = model.crba(&mut data, &q)?;
    /// assert_eq!(m.shape(), (7, 7));
    /// assert!((&m - m.transpose()).amax() < 1e-12);
    /// assert!(m.clone().cholesky().is_some(), "positive definite");
    ///
    /// let rest = DVector::zeros(7);
    /// let g = model.gravity_torque(&mut data, &q)?;
    /// let qdd = model.forward_dynamics(&mut data, &q, &rest, &g)?;
    /// assert!(qdd.amax() < 1e-9);
    /// # Ok::<(), dyad_model::ModelError>(())
    /// ```
    pub fn crba(&self, data: &mut Data, q: &DVector<f64>) -> Result<DMatrix<f64>> {
        self.forward_kinematics(data, q)?;
        Ok(self.crba_after_kinematics(data))
    }

    fn crba_after_kinematics(&self, data: &Data) -> DMatrix<f64> {
        let n = self.nq();
        let mut m = DMatrix::zeros(n, n);
        // Composite inertia of the sub-chain i..n, in frame i.
        let mut composite = self.inertias[n - 1];
        for i in (0..n).rev() {
            if i < n - 1 {
                composite = self.inertias[i].combine(&data.li_m_i[i + 1].act_inertia(&composite));
            }
            let s_i = self.joints[i].motion_subspace();
            let mut f = composite.mul_motion(&s_i);
            m[(i, i)] = f.dot(&s_i);
            for j in (0..i).rev() {
                f = data.li_m_i[j + 1].act_force(&f);
                let mij = f.dot(&self.joints[j].motion_subspace());
                m[(i, j)] = mij;
                m[(j, i)] = mij;
            }
        }
        m
    }

    /// Classical acceleration of a frame at q̈ = 0 — J̇q̇ — `[linear; angular]` in base axes
    /// (Pinocchio's frame classical acceleration, LOCAL_WORLD_ALIGNED).
    pub fn frame_bias_acceleration(
        &self,
        data: &mut Data,
        q: &DVector<f64>,
        v: &DVector<f64>,
        frame: usize,
    ) -> Result<Vector6<f64>> {
        self.forward_kinematics(data, q)?;
        check_vector(self, "v", v)?;
        self.forward_pass(data, v, None);
        Ok(self.frame_classical_acceleration(data, frame))
    }

    fn frame_classical_acceleration(&self, data: &Data, frame: usize) -> Vector6<f64> {
        let f = &self.frames[frame];
        let Some(body) = f.body else {
            return Vector6::zeros();
        };
        let vf = f.placement.act_inv_motion(&data.v[body]);
        let af = f.placement.act_inv_motion(&data.a_free[body]);
        // Spatial → classical: the frame origin's acceleration adds ω × v.
        let linear = af.linear + vf.angular.cross(&vf.linear);
        let r = self.frame_placement(data, frame).rotation;
        let mut out = Vector6::zeros();
        out.fixed_rows_mut::<3>(0).copy_from(&(r * linear));
        out.fixed_rows_mut::<3>(3).copy_from(&(r * af.angular));
        out
    }

    /// Forward dynamics q̈ = M⁻¹ (τ − h − g), by CRBA and a Cholesky factorisation.
    pub fn forward_dynamics(
        &self,
        data: &mut Data,
        q: &DVector<f64>,
        v: &DVector<f64>,
        tau: &DVector<f64>,
    ) -> Result<DVector<f64>> {
        check_vector(self, "tau", tau)?;
        let nle = self.nonlinear_effects(data, q, v)?;
        let m = self.crba_after_kinematics(data);
        let chol = m.cholesky().ok_or(ModelError::NotPositiveDefinite {
            what: "mass matrix",
        })?;
        Ok(chol.solve(&(tau - nle)))
    }

    /// M, h + g, g, the end-effector pose, Jacobian and J̇q̇ in one kinematics pass.
    pub fn compute_all_terms(
        &self,
        data: &mut Data,
        q: &DVector<f64>,
        v: &DVector<f64>,
    ) -> Result<AllTerms> {
        let nonlinear_effects = self.nonlinear_effects(data, q, v)?;
        let frame = self.end_effector;
        let bias_acceleration = self.frame_classical_acceleration(data, frame);
        let mass_matrix = self.crba_after_kinematics(data);
        let jacobian = self.frame_jacobian(data, frame);
        let pose = self.frame_placement(data, frame);
        // g(q) reuses the kinematics: only the two passes run again, at q̇ = 0.
        self.forward_pass(data, &DVector::zeros(self.nq()), None);
        let gravity_torque = self.backward_pass(data);
        Ok(AllTerms {
            mass_matrix,
            nonlinear_effects,
            gravity_torque,
            pose,
            jacobian,
            bias_acceleration,
        })
    }
}
