//! dyad's decisions, as pure state machines (docs/decisions.md): no I/O and no clock of
//! their own — time is an input. The coordinator daemon and the agent daemon drive them
//! from the bus; the offline runner (`dyad scenario run`) drives the very same machines
//! from its simulation, so an offline result is what the daemons would do.
//!
//! - [`coordinator::Coordinator`]: partner states, liveliness and clock ticks in; gain
//!   commands, events and the team status out (triggers, dead band, flapping, announced
//!   ramps, monitor-only, the deficit left open and its alarm). The plans are
//!   `dyad_team`'s.
//! - [`arm_loop::ArmLoop`]: one arm's control loop on the robot's clock (its controller,
//!   missed ticks and the safe hold, own gain changes and their composition with a
//!   compensation, commands applied at a tick boundary), and the [`arm_loop::ArmSnapshot`]
//!   it leaves for the team side; [`agent::ArmAgent`]: the team side of the arm (command
//!   admission from the snapshots, commands held for a coordinator, the partner state and
//!   when it is due, announcements); [`contact::CoordinatorContact`]: whether it still
//!   hears its coordinator (the coordinator-lost alarm).
//! - [`human::human_state`]: what a person's stiffness estimate looks like on the bus.
//! - [`admission::CoordinatorWatch`]: which coordinator's commands an agent takes.
//! - [`wire`]: the machines' partner states and gain commands ([`PartnerView`],
//!   [`Command`]) from and to their messages, converted once at the edge.
//!
//! A robot and a person carry a load; the person tires (their estimated stiffness falls to
//! 60 %) and the coordinator stiffens the robot. Time is the partners' clock, given:
//!
//! ```
//! use dyad_decide::{Coordinator, Policy, human_state};
//! use dyad_proto::{HeaderSource, Id, PartnerKind, PartnerState, ToWire};
//! use nalgebra::{Matrix3, Matrix6, Vector3};
//!
//! let arm = Id::new("arm").unwrap();
//! let person = Id::new("person").unwrap();
//! // The arm's apparent mass Λ (kg, kg·m, kg·m²; base axes = world axes here) and K_Px.
//! let lambda = Matrix6::from_diagonal(&nalgebra::Vector6::new(3.0, 3.0, 3.0, 0.05, 0.05, 0.05));
//! let kp = Matrix6::identity() * 500.0; // 1/s²
//! let robot = PartnerState {
//!     header: HeaderSource::new(arm.clone()).next(0.0),
//!     kind: PartnerKind::Robot,
//!     controller: "cartesian_computed_torque".into(),
//!     base_rotation: Matrix3::identity().to_wire(),
//!     grasp_point: [0.5, 0.0, 0.5],
//!     grasp_rotation: Matrix3::identity().to_wire(),
//!     apparent_mass: Some(lambda.to_wire()),
//!     kp: Some(kp.to_wire()),
//!     kd: None,
//!     own_kp: Some(kp.to_wire()),
//!     nominal_kp: Some(kp.to_wire()),
//!     stiffness: dyad_deviation::robot_world_stiffness(&lambda, &Matrix3::identity(), &kp)
//!         .to_wire(),
//!     stiffness_position: None,
//!     nominal_stiffness_position: None,
//!     external_wrench: None,
//!     pose_error: None,
//!     applied_command: None,
//!     envelope: None,
//!     planned_ramps: vec![],
//!     rejected: Default::default(),
//!     safe_hold: false,
//!     jacobian: None,
//!     torque_rate_limit: None,
//!     torque_rate_used: None,
//!     tank: None,
//! };
//! let rested = Matrix3::identity() * 400.0; // N/m, world axes
//! let hand = Vector3::new(0.9, 0.0, 0.5); // m, world
//! let mut person_headers = HeaderSource::new(person.clone());
//! let mut arm_headers = HeaderSource::new(arm.clone());
//! let mut robot_at = |t: f64| PartnerState {
//!     header: arm_headers.next(t),
//!     ..robot.clone()
//! };
//!
//! let mut coordinator = Coordinator::new(
//!     Id::new("coordinator").unwrap(),
//!     vec![arm.clone(), person.clone()],
//!     Policy::default(),
//!     1, // epoch
//! );
//! coordinator.on_sim_time(0.0);
//! coordinator.on_liveness(arm.clone(), true);
//! coordinator.on_state(arm.clone(), robot_at(0.0));
//! coordinator.on_liveness(person.clone(), true);
//! coordinator.on_state(
//!     person.clone(),
//!     human_state(person_headers.next(0.0), &rested, &rested, &hand),
//! );
//! assert!(coordinator.enable_planning().commands.is_empty(), "nobody is weak");
//!
//! coordinator.on_sim_time(0.05);
//! let tired = rested * 0.6;
//! coordinator.on_state(
//!     person.clone(),
//!     human_state(person_headers.next(0.05), &tired, &rested, &hand),
//! );
//! // The plan waits for every partner's state of that instant (a snapshot of the team).
//! let out = coordinator.on_state(arm.clone(), robot_at(0.05));
//! let command = &out.commands[0];
//! assert_eq!(command.target, "arm");
//! let stiffer = command.kp;
//! assert!(stiffer.trace() > kp.trace(), "the arm takes over what the person lost");
//! ```

pub mod admission;
pub mod agent;
pub mod arm_loop;
pub mod arm_params;
mod arm_setup;
pub mod contact;
pub mod coordinator;
pub mod human;
pub mod prediction;
pub mod torque_rate;
pub mod wire;

pub use admission::{Admission, CoordinatorWatch};
pub use agent::{
    AgentTiming, Arm, ArmAgent, ArmError, ArmParams, Decision, Envelope, FCI_MAX_MISSED_TICKS,
    HeldCommands, OwnEvent, SafeHold, StiffeningSlowed, WAITING_COMMANDS,
};
pub use arm_loop::{Apply, ApplyRefusal, ArmLoop, ArmSnapshot, EventSink, LoopEvent};
pub use contact::{
    COORDINATOR_TIMEOUT, ContactChange, CoordinatorContact, CoordinatorLost, LostCause,
};
pub use coordinator::{Coordinator, LostRobot, Outputs, Policy, StartGate, WrenchBox};
pub use human::{EstimateSchedule, human_state};
pub use torque_rate::{RAMP_SHARE_MAX, RAMP_SHARE_MIN, TORQUE_RATE_SHARE, TorqueRateRamp};
pub use wire::{Command, PartnerView, Ramp};
