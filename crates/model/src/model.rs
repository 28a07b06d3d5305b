//! The kinematic tree of a serial arm, built from URDF.
//!
//! Pinocchio's reduction rules: fixed joints are merged into their parent body, chosen
//! joints are locked at given values (and merged likewise), links attached to the
//! universe (the root link and whatever is fixed to it) carry no dynamics.

use std::collections::{HashMap, VecDeque};

use nalgebra::{Matrix3, Unit, Vector3};

use crate::error::{ModelError, Result};
use crate::spatial::{Inertia, Motion, Se3};

/// What a joint lets its child body do relative to its parent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
}

/// Joint limits (rad or m, rad/s or m/s, N·m or N, N·m/s or N/s). Infinite where the
/// URDF or the robot file has none.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointLimits {
    pub lower: f64,
    pub upper: f64,
    pub velocity: f64,
    pub effort: f64,
    /// Fastest change of the commanded torque (not in URDF; the robot file's
    /// `limits.torque_rate`, 1000 N·m/s for a Panda: libfranka's `kMaxTorqueRate`).
    pub torque_rate: f64,
}

/// One moving joint of the chain; joint `i` moves body `i`.
#[derive(Clone, Debug)]
pub struct Joint {
    pub name: String,
    pub kind: JointKind,
    /// Unit axis in the joint frame.
    pub axis: Unit<Vector3<f64>>,
    /// Pose of the joint frame (at q = 0) in the frame of the parent body.
    pub placement: Se3,
    pub limits: JointLimits,
}

impl Joint {
    /// The motion subspace S (a single column): `[0; a]` revolute, `[a; 0]` prismatic.
    pub fn motion_subspace(&self) -> Motion {
        match self.kind {
            JointKind::Revolute => Motion::new(Vector3::zeros(), self.axis.into_inner()),
            JointKind::Prismatic => Motion::new(self.axis.into_inner(), Vector3::zeros()),
        }
    }

    /// The joint's own motion at configuration `q`.
    pub fn joint_transform(&self, q: f64) -> Se3 {
        match self.kind {
            JointKind::Revolute => Se3::rotation_about(&self.axis, q),
            JointKind::Prismatic => Se3::new(Matrix3::identity(), self.axis.into_inner() * q),
        }
    }
}

/// A named frame (one per URDF link) rigidly attached to a body.
#[derive(Clone, Debug)]
pub struct Frame {
    pub name: String,
    /// The moving body it is attached to, `None` for the fixed base.
    pub body: Option<usize>,
    /// Pose of the frame in the body's joint frame (or in the base frame).
    pub placement: Se3,
}

/// What to build from a URDF: the end-effector frame and the joints to lock.
#[derive(Clone, Debug, Default)]
pub struct BuildOptions {
    /// Name of the link used as the end effector; the chain runs from the root to it.
    pub end_effector: String,
    /// Joints held at a fixed value (rad or m) and merged into their parent body.
    pub locked_joints: HashMap<String, f64>,
}

/// A fixed-base serial arm: its joints, body inertias and frames.
#[derive(Clone, Debug)]
pub struct Model {
    pub name: String,
    pub joints: Vec<Joint>,
    /// Inertia of body `i`, in the frame of joint `i`.
    pub inertias: Vec<Inertia>,
    pub frames: Vec<Frame>,
    /// Index in `frames` of the end effector.
    pub end_effector: usize,
    /// Gravity acceleration in the base frame (m/s²).
    pub gravity: Vector3<f64>,
}

impl Model {
    /// Number of moving joints (the size of q).
    pub fn nq(&self) -> usize {
        self.joints.len()
    }

    /// Each joint's limits, in joint order.
    pub fn joint_limits(&self) -> Vec<JointLimits> {
        self.joints.iter().map(|j| j.limits).collect()
    }

    pub fn frame_index(&self, name: &str) -> Result<usize> {
        self.frames
            .iter()
            .position(|f| f.name == name)
            .ok_or_else(|| ModelError::UnknownFrame {
                name: name.to_string(),
                known: self.frames.iter().map(|f| f.name.clone()).collect(),
            })
    }

    /// Parses a URDF document and reduces it to the serial chain from the root link to
    /// `options.end_effector`.
    pub fn from_urdf_str(urdf: &str, options: &BuildOptions) -> Result<Model> {
        let robot = urdf_rs::read_from_string(urdf).map_err(|e| ModelError::Urdf(e.to_string()))?;
        build(&robot, options)
    }
}

fn build(robot: &urdf_rs::Robot, options: &BuildOptions) -> Result<Model> {
    check_locked_joints(robot, options)?;
    let (root, on_chain) = root_and_chain(robot, options)?;

    let moves = |j: &urdf_rs::Joint| {
        j.joint_type != urdf_rs::JointType::Fixed && !options.locked_joints.contains_key(&j.name)
    };

    // Breadth-first from the root: each link gets its body and its pose in that body.
    let mut link_frame: HashMap<&str, (Option<usize>, Se3)> = HashMap::new();
    link_frame.insert(root, (None, Se3::identity()));
    let mut joints: Vec<Joint> = Vec::new();
    let mut queue: VecDeque<&str> = VecDeque::from([root]);
    let mut frames: Vec<Frame> = vec![Frame {
        name: root.to_string(),
        body: None,
        placement: Se3::identity(),
    }];
    while let Some(parent) = queue.pop_front() {
        let (body, parent_placement) = link_frame[parent];
        for j in robot.joints.iter().filter(|j| j.parent.link == parent) {
            let origin =
                parent_placement.compose(&Se3::from_xyz_rpy(j.origin.xyz.0, j.origin.rpy.0));
            let child = j.child.link.as_str();
            let entry = if moves(j) {
                if !on_chain.contains(&j.name.as_str()) {
                    return Err(ModelError::JointOffChain {
                        joint: j.name.clone(),
                        frame: options.end_effector.clone(),
                    });
                }
                joints.push(moving_joint(j, origin)?);
                (Some(joints.len() - 1), Se3::identity())
            } else {
                let locked = match options.locked_joints.get(&j.name) {
                    Some(&value) => locked_joint(j, value)?.joint_transform(value),
                    None => Se3::identity(),
                };
                (body, origin.compose(&locked))
            };
            link_frame.insert(child, entry);
            frames.push(Frame {
                name: child.to_string(),
                body: entry.0,
                placement: entry.1,
            });
            queue.push_back(child);
        }
    }

    // Body inertias: every link's inertia moved into the frame of the body it is welded to.
    let inertias = body_inertias(robot, &link_frame, joints.len());

    let end_effector = frames
        .iter()
        .position(|f| f.name == options.end_effector)
        .ok_or_else(|| ModelError::UnknownFrame {
            name: options.end_effector.clone(),
            known: vec![],
        })?;
    if joints.is_empty() {
        return Err(ModelError::Urdf(format!(
            "no moving joint between the root link {root} and {}",
            options.end_effector
        )));
    }
    Ok(Model {
        name: robot.name.clone(),
        joints,
        inertias,
        frames,
        end_effector,
        gravity: Vector3::new(0.0, 0.0, -9.81),
    })
}

/// Every locked joint is one of the robot's and is locked at a finite value.
fn check_locked_joints(robot: &urdf_rs::Robot, options: &BuildOptions) -> Result<()> {
    for name in options.locked_joints.keys() {
        if !robot.joints.iter().any(|j| &j.name == name) {
            return Err(ModelError::UnknownJoint { name: name.clone() });
        }
    }
    for (name, value) in &options.locked_joints {
        if !value.is_finite() {
            return Err(ModelError::NonFinite {
                what: format!("locked value of joint {name}"),
            });
        }
    }
    Ok(())
}

/// The root link (there must be exactly one) and the joints on the chain from the end
/// effector up to it.
fn root_and_chain<'a>(
    robot: &'a urdf_rs::Robot,
    options: &BuildOptions,
) -> Result<(&'a str, Vec<&'a str>)> {
    let link_names: Vec<&str> = robot.links.iter().map(|l| l.name.as_str()).collect();
    let parent_joint: HashMap<&str, &urdf_rs::Joint> = robot
        .joints
        .iter()
        .map(|j| (j.child.link.as_str(), j))
        .collect();
    let roots: Vec<&str> = link_names
        .iter()
        .copied()
        .filter(|l| !parent_joint.contains_key(l))
        .collect();
    let root = match roots.as_slice() {
        [root] => *root,
        _ => {
            return Err(ModelError::Urdf(format!(
                "expected exactly one root link, found {roots:?}"
            )));
        }
    };
    if !link_names.contains(&options.end_effector.as_str()) {
        return Err(ModelError::UnknownFrame {
            name: options.end_effector.clone(),
            known: link_names.iter().map(|s| s.to_string()).collect(),
        });
    }

    // The chain: joints from the end effector up to the root.
    let mut on_chain: Vec<&str> = Vec::new();
    let mut link = options.end_effector.as_str();
    while let Some(joint) = parent_joint.get(link) {
        on_chain.push(joint.name.as_str());
        link = joint.parent.link.as_str();
    }
    Ok((root, on_chain))
}

/// A moving joint of the chain, at `origin` in its parent body (a continuous joint has
/// no position limits).
fn moving_joint(j: &urdf_rs::Joint, origin: Se3) -> Result<Joint> {
    let kind = joint_kind(j)?;
    let axis = unit_axis(j)?;
    let continuous = j.joint_type == urdf_rs::JointType::Continuous;
    Ok(Joint {
        name: j.name.clone(),
        kind,
        axis,
        placement: origin,
        limits: JointLimits {
            lower: if continuous {
                f64::NEG_INFINITY
            } else {
                j.limit.lower
            },
            upper: if continuous {
                f64::INFINITY
            } else {
                j.limit.upper
            },
            velocity: positive_or_infinite(j.limit.velocity),
            effort: positive_or_infinite(j.limit.effort),
            torque_rate: f64::INFINITY,
        },
    })
}

/// A locked joint as a joint held at `value` (its transform welds the child link).
fn locked_joint(j: &urdf_rs::Joint, value: f64) -> Result<Joint> {
    Ok(Joint {
        name: j.name.clone(),
        kind: joint_kind(j)?,
        axis: unit_axis(j)?,
        placement: Se3::identity(),
        limits: JointLimits {
            lower: value,
            upper: value,
            velocity: 0.0,
            effort: 0.0,
            torque_rate: 0.0,
        },
    })
}

/// Each body's inertia: the inertias of the links welded to it, moved into its frame.
fn body_inertias(
    robot: &urdf_rs::Robot,
    link_frame: &HashMap<&str, (Option<usize>, Se3)>,
    n: usize,
) -> Vec<Inertia> {
    let mut inertias = vec![Inertia::zero(); n];
    for l in &robot.links {
        let Some(&(Some(body), placement)) = link_frame.get(l.name.as_str()) else {
            continue;
        };
        let i = &l.inertial;
        let origin = Se3::from_xyz_rpy(i.origin.xyz.0, i.origin.rpy.0);
        let about_com = Matrix3::new(
            i.inertia.ixx,
            i.inertia.ixy,
            i.inertia.ixz,
            i.inertia.ixy,
            i.inertia.iyy,
            i.inertia.iyz,
            i.inertia.ixz,
            i.inertia.iyz,
            i.inertia.izz,
        );
        let in_link = Inertia {
            mass: i.mass.value,
            com: origin.translation,
            rotational: origin.rotation * about_com * origin.rotation.transpose(),
        };
        inertias[body] = inertias[body].combine(&placement.act_inertia(&in_link));
    }
    inertias
}

fn joint_kind(j: &urdf_rs::Joint) -> Result<JointKind> {
    match j.joint_type {
        urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => Ok(JointKind::Revolute),
        urdf_rs::JointType::Prismatic => Ok(JointKind::Prismatic),
        ref other => Err(ModelError::UnsupportedJoint {
            joint: j.name.clone(),
            kind: format!("{other:?}").to_lowercase(),
        }),
    }
}

fn unit_axis(j: &urdf_rs::Joint) -> Result<Unit<Vector3<f64>>> {
    let a = Vector3::from(j.axis.xyz.0);
    Unit::try_new(a, 1e-12)
        .ok_or_else(|| ModelError::Urdf(format!("joint {} has a zero axis", j.name)))
}

fn positive_or_infinite(x: f64) -> f64 {
    if x > 0.0 { x } else { f64::INFINITY }
}
