//! Cross-module tests of the material layer: round trips through files, real samples.
