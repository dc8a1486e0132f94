//! (diffusion: filled in by its owner.)
