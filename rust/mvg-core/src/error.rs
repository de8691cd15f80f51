//! The one error type of the core: every check on sizes, buffers, parameters and cameras
//! reports through [`HintError`], whose message names the argument as the Python API calls it.

use std::fmt;

/// Why a call to the core was refused. Nothing in the core panics on bad input; it returns one
/// of these instead, and the binding turns it into a Python `ValueError`.
#[derive(Debug, Clone, PartialEq)]
pub enum HintError {
    /// A buffer does not hold `expected` elements for the given sizes.
    Length {
        arg: &'static str,
        expected: usize,
        got: usize,
    },
    /// A size (batch, views, height, width) is zero or too large.
    Size { arg: &'static str, problem: String },
    /// A scalar parameter is outside its range.
    Parameter {
        arg: &'static str,
        expected: &'static str,
        got: String,
    },
    /// A camera matrix (intrinsics or pose) is unusable.
    Camera {
        arg: &'static str,
        sample: usize,
        view: usize,
        problem: String,
    },
    /// An input map holds a value the operation cannot use (e.g. a source index out of range).
    Value { arg: &'static str, problem: String },
}

impl fmt::Display for HintError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Length { arg, expected, got } => write!(
                f,
                "{arg}: expected {expected} elements for the given sizes, got {got}"
            ),
            Self::Size { arg, problem } => write!(f, "{arg}: {problem}"),
            Self::Parameter { arg, expected, got } => {
                write!(f, "{arg}: expected {expected}, got {got}")
            }
            Self::Camera {
                arg,
                sample,
                view,
                problem,
            } => write!(f, "{arg} (sample {sample}, view {view}): {problem}"),
            Self::Value { arg, problem } => write!(f, "{arg}: {problem}"),
        }
    }
}

impl std::error::Error for HintError {}

/// A [`HintError::Parameter`] for argument `arg`, which was expected to be `expected`.
pub(crate) fn parameter(
    arg: &'static str,
    expected: &'static str,
    got: impl ToString,
) -> HintError {
    HintError::Parameter {
        arg,
        expected,
        got: got.to_string(),
    }
}

/// Checks that `buf` holds exactly `expected` elements.
pub(crate) fn check_len<T>(arg: &'static str, buf: &[T], expected: usize) -> Result<(), HintError> {
    if buf.len() == expected {
        Ok(())
    } else {
        Err(HintError::Length {
            arg,
            expected,
            got: buf.len(),
        })
    }
}
