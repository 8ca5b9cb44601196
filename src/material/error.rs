//! The error type of the material layer, with its codes from the one table (`ErrorCode`).

use thiserror::Error;

use crate::error_code::ErrorCode;

/// Everything that can go wrong while reading or writing material maps and photos.
///
/// `field` is the name of the upload (e.g. `albedo`, `target0`) so the message can tell the user
/// which file to fix. Messages are meant to be shown to people as they are.
#[derive(Debug, Error)]
pub enum MaterialError {
    #[error(
        "`{field}`: the file is not a PNG, JPEG, BMP or OpenEXR image; upload the {field} map in \
         one of those formats"
    )]
    UnknownFormat { field: String },

    #[error("`{field}`: the image could not be read ({reason}); check that the file is complete and re-export it")]
    Corrupt { field: String, reason: String },

    #[error(
        "`{field}`: the image is {width}x{height} pixels, more than allowed ({limit}); downscale it \
         and upload again"
    )]
    TooLarge {
        field: String,
        width: u64,
        height: u64,
        limit: String,
    },

    #[error("`{field}`: {reason}")]
    Unsupported { field: String, reason: String },

    #[error("could not encode {what}: {reason}")]
    Encode { what: String, reason: String },
}

impl MaterialError {
    /// The code of the API's error body (an encoding failure is the server's fault).
    pub fn code(&self) -> ErrorCode {
        match self {
            MaterialError::UnknownFormat { .. } => ErrorCode::UnknownFormat,
            MaterialError::Corrupt { .. } => ErrorCode::InvalidImage,
            MaterialError::TooLarge { .. } => ErrorCode::ImageTooLarge,
            MaterialError::Unsupported { .. } => ErrorCode::UnsupportedImage,
            MaterialError::Encode { .. } => ErrorCode::InternalError,
        }
    }

    /// The upload field the error is about, if any (encoding errors have none).
    pub fn field(&self) -> Option<&str> {
        match self {
            MaterialError::UnknownFormat { field }
            | MaterialError::Corrupt { field, .. }
            | MaterialError::TooLarge { field, .. }
            | MaterialError::Unsupported { field, .. } => Some(field),
            MaterialError::Encode { .. } => None,
        }
    }

    pub(crate) fn corrupt(field: &str, reason: impl std::fmt::Display) -> Self {
        MaterialError::Corrupt {
            field: field.to_string(),
            reason: reason.to_string(),
        }
    }

    pub(crate) fn unsupported(field: &str, reason: impl Into<String>) -> Self {
        MaterialError::Unsupported {
            field: field.to_string(),
            reason: reason.into(),
        }
    }

    pub(crate) fn encode(what: &str, reason: impl std::fmt::Display) -> Self {
        MaterialError::Encode {
            what: what.to_string(),
            reason: reason.to_string(),
        }
    }
}
