//! Errors of the DSP core. Every failure is a value, never a panic, so the binding can turn it
//! into a Python exception that names the argument and the value.

use std::fmt;

/// Which Python exception an error maps to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// A value out of range or inconsistent with the stream (Python `ValueError`).
    Value,
    /// A value of the wrong type or dtype (Python `TypeError`).
    Type,
}

/// An error with a message that names the offending argument and value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DspError {
    pub kind: ErrorKind,
    pub message: String,
}

impl DspError {
    pub fn value(message: impl Into<String>) -> Self {
        DspError {
            kind: ErrorKind::Value,
            message: message.into(),
        }
    }

    pub fn type_error(message: impl Into<String>) -> Self {
        DspError {
            kind: ErrorKind::Type,
            message: message.into(),
        }
    }
}

impl fmt::Display for DspError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for DspError {}

pub type Result<T> = std::result::Result<T, DspError>;
