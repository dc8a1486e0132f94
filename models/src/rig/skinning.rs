//! (skinning: filled in by its owner.)
