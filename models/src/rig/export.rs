//! (export: filled in by its owner.)
