//! The one error type of the core.
//!
//! `InvalidArgument` is bad input (mapped to Python's `ValueError`), `Numerical`
//! is a numerical failure inside a computation (mapped to `RuntimeError`).
//! Hitting an iteration limit is *not* an error: solvers report it in their
//! result status.

use thiserror::Error;

#[derive(Debug, Clone, Error, PartialEq)]
pub enum CoreError {
    /// An argument has the wrong shape, a non-finite value or an impossible value.
    #[error("{arg}: {msg}")]
    InvalidArgument { arg: String, msg: String },
    /// A computation broke down (singular system, non-finite intermediate, ...).
    #[error("numerical failure: {0}")]
    Numerical(String),
}

impl CoreError {
    pub fn arg(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        CoreError::InvalidArgument {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, CoreError>;

/// Fails with `InvalidArgument` naming `arg` when any value is NaN or infinite.
pub fn check_finite(arg: &str, values: &[f64]) -> Result<()> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(CoreError::arg(
            arg,
            format!(
                "contains a non-finite value ({}) at flat index {i}",
                values[i]
            ),
        ));
    }
    Ok(())
}
