//! The dist crate's error type.

#[derive(Debug, thiserror::Error)]
pub enum DistError {
    #[error("{0}")]
    Launch(String),
    #[error("the distributed store: {0}")]
    Store(String),
    #[error("rank {rank} of {world}: {op} failed: {message}")]
    Collective {
        rank: usize,
        world: usize,
        op: &'static str,
        message: String,
    },
}

pub type Result<T> = std::result::Result<T, DistError>;
