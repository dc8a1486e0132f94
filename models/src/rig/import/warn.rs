//! Collects the warnings an import produces.

use crate::rig::types::Warning;

/// The warnings of one import, in the order they arose.
#[derive(Default)]
pub(crate) struct Warnings(pub Vec<Warning>);

impl Warnings {
    /// Adds a warning with a stable `code` and a message that says what and where.
    pub(crate) fn push(&mut self, code: &str, message: String) {
        self.0.push(Warning {
            code: code.to_string(),
            message,
        });
    }
}
