//! Cross-crate golden tests live in `tests/tests/`.
