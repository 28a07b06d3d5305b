use std::path::PathBuf;

/// Why a scenario cannot be read or run.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read {}: {message}", path.display())]
    Io { path: PathBuf, message: String },
    #[error("{}: {message}", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("scenario field {field}: {message}")]
    Field { field: String, message: String },
    #[error(transparent)]
    Model(#[from] dyad_model::ModelError),
    #[error(transparent)]
    Deviation(#[from] dyad_deviation::DeviationError),
    #[error(transparent)]
    Control(#[from] dyad_control::ControlError),
    #[error(transparent)]
    Plant(#[from] dyad_plant::PlantError),
}

impl ScenarioError {
    pub fn field(field: &str, message: impl Into<String>) -> Self {
        ScenarioError::Field {
            field: field.to_string(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, ScenarioError>;
