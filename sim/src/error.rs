//! The simulator's error type.
//!
//! Every failure that input can cause (a bad action, a step after the end of an
//! episode, an impossible config, an unknown name) is one of these variants. Each
//! message says what was wrong and what is allowed, so a caller can show it as is.

use thiserror::Error;

/// Errors raised by `descrl-sim`.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SimError {
    /// An action index outside the task's action space.
    #[error("action {action} is out of range for task {task}: allowed actions are 0..{num_actions} ({allowed})")]
    ActionOutOfRange {
        action: i64,
        num_actions: usize,
        task: String,
        allowed: String,
    },

    /// `step` was called on an episode that already ended while auto-reset is off.
    #[error(
        "env {env}: step called after the episode ended (auto-reset is off); call reset first"
    )]
    EpisodeEnded { env: usize },

    /// A config field holds a value that cannot work.
    #[error("invalid config: field `{field}` = {value}: {allowed}")]
    InvalidConfig {
        field: String,
        value: String,
        allowed: String,
    },

    /// A name (task, category, room type, split, ...) that is not one of the known ones.
    #[error("unknown {kind} `{name}`: allowed are {allowed}")]
    UnknownName {
        kind: &'static str,
        name: String,
        allowed: String,
    },

    /// A batch whose length does not match the number of envs.
    #[error("got {got} actions for {expected} envs: pass exactly one action per env")]
    BatchSize { got: usize, expected: usize },

    /// No episode could be generated under the given constraints.
    #[error("could not build an episode: {0}")]
    NoEpisode(String),

    /// Reading or writing a file failed.
    #[error("{path}: {message}")]
    Io { path: String, message: String },

    /// A remote simulator (the `Simulator` service) failed or answered something
    /// unusable.
    #[error("remote simulator {addr}: {message}")]
    Remote { addr: String, message: String },
}

impl SimError {
    /// An `InvalidConfig` error; `allowed` says what values would be accepted.
    pub fn config(field: &str, value: impl std::fmt::Display, allowed: &str) -> Self {
        SimError::InvalidConfig {
            field: field.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }

    /// An `Io` error for `path`.
    pub fn io(path: &std::path::Path, err: impl std::fmt::Display) -> Self {
        SimError::Io {
            path: path.display().to_string(),
            message: err.to_string(),
        }
    }
}

/// Result alias for the simulator.
pub type Result<T> = std::result::Result<T, SimError>;
