//! The policy crate's error type.

pub type Result<T> = std::result::Result<T, PolicyError>;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Model(#[from] models::ModelError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("policy config `{field}`: {message}")]
    Config { field: String, message: String },
    #[error("invalid input: {0}")]
    Input(String),
}

impl PolicyError {
    pub fn input(message: impl Into<String>) -> Self {
        PolicyError::Input(message.into())
    }

    pub fn config(field: &str, message: impl Into<String>) -> Self {
        PolicyError::Config {
            field: field.to_owned(),
            message: message.into(),
        }
    }
}
