//! The `wtao` command's plots, as a library: the PNGs of a simulation's report folder (drawn by
//! `wtao simulate` and by Python's `wtao.simulate(out=…)`) and the analysis commands' figures,
//! with plotters and an embedded font; and the commands' failure type.

pub mod identify_plot;
pub mod plot;
pub mod report;

/// A command's failure: bad usage or configuration (exit 2) or a failure while running (exit 1).
pub enum Failure {
    /// Bad usage or configuration.
    Usage(String),
    /// A failure while running.
    Runtime(String),
}

impl Failure {
    /// The message.
    pub fn message(&self) -> &str {
        match self {
            Failure::Usage(m) | Failure::Runtime(m) => m,
        }
    }
}

impl From<wtao::Error> for Failure {
    fn from(e: wtao::Error) -> Self {
        match e {
            wtao::Error::Io { .. } | wtao::Error::Numerical(_) => Failure::Runtime(e.to_string()),
            _ => Failure::Usage(e.to_string()),
        }
    }
}
