//! (normalize: filled in by its owner.)
