//! The agent of an arm set up from its description (`dyad_arm`): what the agent daemon,
//! the offline runner and the benches build, each from the arm's own events.

use dyad_arm::{ArmSetup, EventSpec, SpecError};
use dyad_proto::Id;

use crate::agent::{AgentTiming, Arm, ArmParams, Envelope, OwnEvent};

impl Arm {
    /// The agent of `setup` (the state machines the agent daemon and the offline runner
    /// both drive: its team side and its control loop): its controller, the gain events
    /// of `events` that name it as its own changes, accepting `envelope`.
    pub fn from_setup(
        setup: &ArmSetup,
        events: &[EventSpec],
        envelope: Envelope,
        timing: AgentTiming,
    ) -> Result<Arm, SpecError> {
        let id = Id::new(setup.name.clone())
            .map_err(|r| SpecError::field("robots.name", r.to_string()))?;
        let events = events
            .iter()
            .enumerate()
            .filter(|(_, e)| e.robot == setup.name)
            .map(|(i, e)| {
                Ok(OwnEvent {
                    at: e.at,
                    duration: e.duration,
                    kp: e.kp.matrix6(&format!("events[{i}].kp"))?,
                    announced: e.announced,
                })
            })
            .collect::<Result<Vec<_>, SpecError>>()?;
        let params = ArmParams {
            id,
            base: setup.base,
            kind: setup.kind,
            dof: setup.q0.len(),
            compensates: setup.compensates,
            weight: setup.weight,
        };
        Arm::new(params, setup.controller()?, events, envelope, timing)
            .map_err(|e| SpecError::field(&format!("robots.{}", setup.name), e.to_string()))
    }
}
