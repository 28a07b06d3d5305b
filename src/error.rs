/// Why a command failed; printed as one line on stderr, exit code 2.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Model(#[from] dyad_model::ModelError),
    #[error(transparent)]
    Deviation(#[from] dyad_deviation::DeviationError),
    #[error(transparent)]
    Scenario(#[from] dyad_scenario::ScenarioError),
    #[error(transparent)]
    Control(#[from] dyad_control::ControlError),
    #[error(transparent)]
    Certs(#[from] dyad_certs::CertError),
    #[error("{0}")]
    Input(String),
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
}

impl CliError {
    pub fn input(message: impl Into<String>) -> Self {
        CliError::Input(message.into())
    }
}
