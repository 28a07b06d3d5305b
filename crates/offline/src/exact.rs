//! Exact static prediction (`--exact`): instead of the linear model δ = H f, solve the
//! static equilibrium the controllers and the kinematics reach — Newton's method on the
//! controllers' own static laws (their torque at q̇ = 0), the welds and the object's
//! force balance. What the linear model leaves (second order in the load: Λ and J change
//! along the deviation, the object tilts when gains differ) goes away
//! (docs/paper-corrections.md §Second-order residual).

use dyad_control::ArmController;
use dyad_model::{Data, Model, Se3, log3};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3, Vector6};

use dyad_scenario::{Result, ScenarioError};

/// Largest Newton iterations before giving up.
const MAX_ITERATIONS: usize = 50;
/// Central-difference step for joint positions (rad).
const FD_STEP: f64 = 1e-6;

/// Residual (N·m, N, m, rad) at which an equilibrium counts as solved.
const RESIDUAL_TOLERANCE: f64 = 1e-11;

/// Newton's method with a central-difference Jacobian: finds x with r(x) = 0. The
/// residual falls quadratically at first, then (the Jacobian being a difference) linearly
/// at a rate of ~1e-8; it stops at [`RESIDUAL_TOLERANCE`], or when rounding stops the
/// residual from shrinking below 1e-8.
fn newton(
    mut x: DVector<f64>,
    steps: &DVector<f64>,
    mut residual: impl FnMut(&DVector<f64>) -> Result<DVector<f64>>,
) -> Result<(DVector<f64>, usize)> {
    let n = x.len();
    let mut previous = f64::INFINITY;
    for iteration in 0..MAX_ITERATIONS {
        let r = residual(&x)?;
        let size = r.amax();
        if !size.is_finite() {
            return Err(ScenarioError::field(
                "exact",
                "the static residual is not finite",
            ));
        }
        if size <= RESIDUAL_TOLERANCE || (iteration >= 3 && size > 0.5 * previous && size < 1e-8) {
            return Ok((x, iteration));
        }
        previous = size;
        let mut jac = DMatrix::zeros(r.len(), n);
        for k in 0..n {
            let h = steps[k];
            let mut xp = x.clone();
            xp[k] += h;
            let mut xm = x.clone();
            xm[k] -= h;
            let d = (residual(&xp)? - residual(&xm)?) / (2.0 * h);
            jac.set_column(k, &d);
        }
        let dx = jac.lu().solve(&(-&r)).ok_or_else(|| {
            ScenarioError::field("exact", "the static equilibrium's Jacobian is singular")
        })?;
        x += &dx;
    }
    Err(ScenarioError::field(
        "exact",
        format!(
            "no static equilibrium found (Newton did not converge in {MAX_ITERATIONS} \
             iterations): the wrench may be more than the controller can hold"
        ),
    ))
}

/// The static equilibrium of one arm.
#[derive(Clone, Debug)]
pub struct ArmEquilibrium {
    pub q: DVector<f64>,
    /// End-effector position displacement from `q_start` (m, base axes).
    pub translation: Vector3<f64>,
    /// End-effector rotation from `q_start`, log(R R₀ᵀ) (rad, base axes).
    pub rotation: Vector3<f64>,
    pub iterations: usize,
}

/// Solves τ_ctrl(q, 0) + J(q)ᵀ w − g(q) = 0 for q, starting at `q_start`: the pose the
/// controller settles at under the wrench `w` (`[f; m]` on the end effector, base axes),
/// with the gains it has at `time`.
pub fn arm_equilibrium(
    controller: &mut dyn ArmController,
    q_start: &DVector<f64>,
    wrench: &Vector6<f64>,
    time: f64,
) -> Result<ArmEquilibrium> {
    let model = controller.model().clone();
    let mut data = Data::new(&model);
    let n = model.nq();
    let rest = DVector::zeros(n);
    let w = DVector::from_column_slice(wrench.as_slice());
    let (q, iterations) = newton(q_start.clone(), &DVector::from_element(n, FD_STEP), |q| {
        let tau = controller.torque(time, q, &rest)?;
        model.forward_kinematics(&mut data, q)?;
        let j = model.frame_jacobian(&data, model.end_effector);
        let g = model.gravity_torque(&mut data, q)?;
        Ok(tau + j.transpose() * &w - g)
    })?;
    let end = ee_pose(&model, &mut data, &q)?;
    let start = ee_pose(&model, &mut data, q_start)?;
    Ok(ArmEquilibrium {
        q,
        translation: end.translation - start.translation,
        rotation: log3(&(end.rotation * start.rotation.transpose())),
        iterations,
    })
}

fn ee_pose(model: &Model, data: &mut Data, q: &DVector<f64>) -> Result<Se3> {
    model.forward_kinematics(data, q)?;
    Ok(model.frame_placement(data, model.end_effector))
}

/// One arm of a team for the exact solve.
pub struct TeamArm<'a> {
    pub controller: &'a mut dyn ArmController,
    pub base: Se3,
    /// Where it starts the solve (rad).
    pub q: DVector<f64>,
    /// Its configuration when the welds were made (rad).
    pub q_weld: DVector<f64>,
}

/// What pushes on the object at the equilibrium, as a function of the object's pose:
/// returns the wrench at o (world axes) given the object's rotation R_o (relative to its
/// start) and the position of o.
pub type ObjectLoad<'a> = dyn Fn(&Matrix3<f64>, &Vector3<f64>) -> Vector6<f64> + 'a;

/// The static equilibrium of a team.
#[derive(Clone, Debug)]
pub struct TeamEquilibrium {
    pub q: Vec<DVector<f64>>,
    /// Displacement of o from its start (m, world) and rotation of the object (rad).
    pub deviation: Vector6<f64>,
    pub iterations: usize,
}

/// Solves the team's statics: each arm's control law at rest balances the wrench λ_i the
/// object applies to its end effector; the welds hold every end effector where it was
/// relative to arm 0's; the λ_i balance the loads on the object. `o_start` is the
/// reference point when the welds were made (world). Controllers are evaluated at `time`.
pub fn team_equilibrium(
    arms: &mut [TeamArm<'_>],
    o_start: &Vector3<f64>,
    load: &ObjectLoad<'_>,
    time: f64,
) -> Result<TeamEquilibrium> {
    let models: Vec<Model> = arms.iter().map(|a| a.controller.model().clone()).collect();
    let mut datas: Vec<Data> = models.iter().map(Data::new).collect();
    let sizes: Vec<usize> = models.iter().map(|m| m.nq()).collect();
    let nq: usize = sizes.iter().sum();
    let na = arms.len();
    // EE poses (world) at the weld; each arm's weld relative to arm 0's EE.
    let mut weld_poses = Vec::with_capacity(na);
    for (i, a) in arms.iter().enumerate() {
        weld_poses.push(
            a.base
                .compose(&ee_pose(&models[i], &mut datas[i], &a.q_weld)?),
        );
    }
    let e0_start = weld_poses[0];
    let o_in_e0 = e0_start.inverse().act_point(o_start);

    let (x, steps) = start_point(arms, &sizes);

    let mut residual = |x: &DVector<f64>| -> Result<DVector<f64>> {
        let mut r = DVector::zeros(nq + 6 * na);
        let mut poses = Vec::with_capacity(na);
        let mut off = 0;
        for i in 0..na {
            let n = sizes[i];
            let q = x.rows(off, n).into_owned();
            let lambda_world: Vector6<f64> = x.fixed_rows::<6>(nq + 6 * i).into_owned();
            let (balance, pose) = arm_balance(
                &mut arms[i],
                (&models[i], &mut datas[i]),
                &q,
                &lambda_world,
                time,
            )?;
            r.rows_mut(off, n).copy_from(&balance);
            poses.push(pose);
            off += n;
        }
        // The object moves with arm 0's end effector.
        let r_o = poses[0].rotation * e0_start.rotation.transpose();
        let o = poses[0].act_point(&o_in_e0);
        let welds = 6 * (na - 1);
        weld_residuals(
            r.rows_mut(off, welds),
            &poses,
            &weld_poses,
            (&r_o, &o, o_start),
        );
        off += welds;
        // Object balance at o: the loads plus −λ_i from every end effector.
        let mut balance = load(&r_o, &o);
        add_weld_wrenches(&mut balance, &poses, x.rows(nq, 6 * na), &o);
        r.fixed_rows_mut::<6>(off).copy_from(&balance);
        Ok(r)
    };
    let (x, iterations) = newton(x, &steps, &mut residual)?;
    let q = split_joints(&x, &sizes);
    let pose0 = arms[0]
        .base
        .compose(&ee_pose(&models[0], &mut datas[0], &q[0])?);
    let r_o = pose0.rotation * e0_start.rotation.transpose();
    let o = pose0.act_point(&o_in_e0);
    let dr = log3(&r_o);
    let dp = o - o_start;
    Ok(TeamEquilibrium {
        q,
        deviation: Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z),
        iterations,
    })
}

/// Newton's start, the joints then the weld wrenches: each arm's `q` and no wrench; its
/// finite-difference steps (FD_STEP on the joints, 1 on the wrenches).
fn start_point(arms: &[TeamArm<'_>], sizes: &[usize]) -> (DVector<f64>, DVector<f64>) {
    let nq: usize = sizes.iter().sum();
    let na = arms.len();
    let mut x = DVector::zeros(nq + 6 * na);
    let mut offset = 0;
    for (a, &n) in arms.iter().zip(sizes) {
        x.rows_mut(offset, n).copy_from(&a.q);
        offset += n;
    }
    let mut steps = DVector::from_element(nq + 6 * na, 1.0);
    steps.rows_mut(0, nq).fill(FD_STEP);
    (x, steps)
}

/// The arms' joints, out of the solution's stacked vector.
fn split_joints(x: &DVector<f64>, sizes: &[usize]) -> Vec<DVector<f64>> {
    let na = sizes.len();
    let mut q = Vec::with_capacity(na);
    let mut off = 0;
    for &n in sizes {
        q.push(x.rows(off, n).into_owned());
        off += n;
    }
    q
}

/// Arm `arm`'s joint torque balance at `q` under its weld wrench `lambda_world` (world
/// axes, turned into its base axes): its controller's torque + Jᵀ λ − g; and its end
/// effector's pose (world).
fn arm_balance(
    arm: &mut TeamArm<'_>,
    (model, data): (&Model, &mut Data),
    q: &DVector<f64>,
    lambda_world: &Vector6<f64>,
    time: f64,
) -> Result<(DVector<f64>, Se3)> {
    let n = q.len();
    let rb = arm.base.rotation;
    let mut lambda_base = Vector6::zeros();
    lambda_base
        .fixed_rows_mut::<3>(0)
        .copy_from(&(rb.transpose() * lambda_world.fixed_rows::<3>(0)));
    lambda_base
        .fixed_rows_mut::<3>(3)
        .copy_from(&(rb.transpose() * lambda_world.fixed_rows::<3>(3)));
    let tau = arm.controller.torque(time, q, &DVector::zeros(n))?;
    model.forward_kinematics(data, q)?;
    let j = model.frame_jacobian(data, model.end_effector);
    let pose = arm
        .base
        .compose(&model.frame_placement(data, model.end_effector));
    let g = model.gravity_torque(data, q)?;
    let lb = DVector::from_column_slice(lambda_base.as_slice());
    Ok((tau + j.transpose() * lb - g, pose))
}

/// Each arm after the first: how far its end effector is from where its weld holds it
/// on the object moved with arm 0 (`(r_o, o)`, from `o_start`): `[δp; δθ]` per arm.
fn weld_residuals(
    mut r: nalgebra::DVectorViewMut<'_, f64>,
    poses: &[Se3],
    weld_poses: &[Se3],
    (r_o, o, o_start): (&Matrix3<f64>, &Vector3<f64>, &Vector3<f64>),
) {
    for i in 1..poses.len() {
        let target = Se3::new(
            r_o * weld_poses[i].rotation,
            o + r_o * (weld_poses[i].translation - o_start),
        );
        let dp = poses[i].translation - target.translation;
        let dr = log3(&(poses[i].rotation * target.rotation.transpose()));
        r.fixed_rows_mut::<3>(6 * (i - 1)).copy_from(&dp);
        r.fixed_rows_mut::<3>(6 * (i - 1) + 3).copy_from(&dr);
    }
}

/// Adds to the object's balance at `o` the wrench −λ_i each end effector applies to it
/// (`lambdas`: the λ_i stacked, world axes, at the end effectors).
fn add_weld_wrenches(
    balance: &mut Vector6<f64>,
    poses: &[Se3],
    lambdas: nalgebra::DVectorView<'_, f64>,
    o: &Vector3<f64>,
) {
    for (i, pose) in poses.iter().enumerate() {
        let lambda: Vector6<f64> = lambdas.fixed_rows::<6>(6 * i).into_owned();
        let f = -lambda.fixed_rows::<3>(0).into_owned();
        let m = -lambda.fixed_rows::<3>(3).into_owned() + (pose.translation - o).cross(&f);
        *balance += Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z);
    }
}
