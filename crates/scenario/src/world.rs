//! A scenario turned into the things that run it: the plant (arms welded to the object,
//! loads, wrenches, a human hand) and, per arm, its model, base and controller settings.
//! The offline runner and the simulator service build their worlds here.

use dyad_plant::{
    ArmSpec, Attachment, HumanImpedance, ObjectSpec, Plant, PlantConfig, PointLoad,
    StiffnessSchedule, WrenchStep,
};
use nalgebra::{DMatrix, Matrix3, Vector6};

use crate::error::Result;
use crate::file::{HumanSpec, Scenario, diag3, vec3};

/// An arm's setup is `dyad_arm`'s: what every scenario robot is built as.
pub use dyad_arm::setup::{ArmSetup, DEFAULT_KP_RANGE, DEFAULT_OFF_DIAGONAL_MAX, envelope_of};

/// A human hand on the object.
#[derive(Clone, Debug)]
pub struct HumanSetup {
    pub spec: HumanSpec,
    /// Rested stiffness (N/m, world axes).
    pub stiffness: Matrix3<f64>,
    /// Its index among the plant's humans.
    pub plant_index: usize,
}

/// Everything a scenario builds.
pub struct World {
    pub plant: Plant,
    pub arms: Vec<ArmSetup>,
    pub human: Option<HumanSetup>,
}

impl World {
    /// Builds the plant and the arms of `scenario`.
    pub fn build(scenario: &Scenario) -> Result<World> {
        let f = &scenario.file;
        let gravity = vec3(&f.gravity);
        let arms = f
            .robots
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let dir = scenario
                    .source
                    .parent()
                    .unwrap_or(std::path::Path::new("."));
                Ok(ArmSetup::from_spec(
                    r,
                    &gravity,
                    f.control_rate,
                    dir,
                    &format!("robots[{i}]"),
                )?)
            })
            .collect::<Result<Vec<_>>>()?;
        let specs = arms
            .iter()
            .map(|a| ArmSpec::new(a.name.clone(), a.model.clone(), a.base, a.q0.clone()))
            .collect();
        let object = f.object.as_ref().map(|o| ObjectSpec {
            mass: o.mass,
            com: vec3(&o.com_offset),
            inertia: diag3(&o.inertia),
        });
        let mut config = PlantConfig::new(specs, object);
        config.gravity = gravity;
        config.substep = f.substep;
        config.loads = f
            .loads
            .iter()
            .map(|l| PointLoad {
                mass: l.mass,
                point: vec3(&l.offset),
                at: l.at,
            })
            .collect();
        config.wrenches = f
            .wrenches
            .iter()
            .map(|w| {
                let mut wrench = Vector6::zeros();
                wrench.fixed_rows_mut::<3>(0).copy_from(&vec3(&w.force));
                wrench.fixed_rows_mut::<3>(3).copy_from(&vec3(&w.torque));
                WrenchStep {
                    body: Attachment::Object,
                    point: vec3(&w.offset),
                    wrench,
                    start: w.at,
                    end: w.until.unwrap_or(f64::INFINITY),
                }
            })
            .collect();
        let mut human = None;
        if let Some(h) = &f.human {
            let stiffness = to3(&h.stiffness.matrix(3, "human.stiffness")?);
            config.humans.push(HumanImpedance {
                body: Attachment::Object,
                grasp: vec3(&h.grasp_offset),
                equilibrium: None,
                stiffness: StiffnessSchedule::Constant(stiffness),
                damping: to3(&h.damping.matrix(3, "human.damping")?),
                rotational: None,
            });
            human = Some(HumanSetup {
                spec: h.clone(),
                stiffness,
                plant_index: 0,
            });
        }
        let plant = Plant::new(config)?;
        Ok(World { plant, arms, human })
    }
}

fn to3(m: &DMatrix<f64>) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| m[(i, j)])
}
