//! (procedural: filled in by its owner.)
