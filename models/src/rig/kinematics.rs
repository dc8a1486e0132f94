//! (kinematics: filled in by its owner.)
