use std::path::PathBuf;

/// Why an arm's description cannot be read or built. The texts are a scenario's
/// (`dyad_scenario::ScenarioError` carries each variant unchanged): an arm's fields are
/// a scenario's `[[robots]]` entry's.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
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
}

impl SpecError {
    pub fn field(field: &str, message: impl Into<String>) -> Self {
        SpecError::Field {
            field: field.to_string(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, SpecError>;
