//! (features: filled in by its owner.)
