//! (import: filled in by its owner.)
