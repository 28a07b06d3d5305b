/// Why a scenario cannot be read or run: what an arm's description refuses
/// ([`dyad_arm::SpecError`], whose texts every scenario error but the plant's has: the
/// file unread or unparsed, a field, the model, the deviation maths, a controller), or
/// the plant.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error(transparent)]
    Spec(#[from] dyad_arm::SpecError),
    #[error(transparent)]
    Plant(#[from] dyad_plant::PlantError),
}

impl ScenarioError {
    pub fn field(field: &str, message: impl Into<String>) -> Self {
        dyad_arm::SpecError::field(field, message).into()
    }
}

impl From<dyad_model::ModelError> for ScenarioError {
    fn from(e: dyad_model::ModelError) -> Self {
        dyad_arm::SpecError::from(e).into()
    }
}

impl From<dyad_deviation::DeviationError> for ScenarioError {
    fn from(e: dyad_deviation::DeviationError) -> Self {
        dyad_arm::SpecError::from(e).into()
    }
}

impl From<dyad_control::ControlError> for ScenarioError {
    fn from(e: dyad_control::ControlError) -> Self {
        dyad_arm::SpecError::from(e).into()
    }
}

pub type Result<T> = std::result::Result<T, ScenarioError>;
