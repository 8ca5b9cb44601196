//! What a running job reports: the phase it is in and its progress through it.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// What a running job is doing. Reported by the engine through progress events.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// Waiting for a worker.
    Queued,
    /// Fitting the generator's latent to the input maps.
    Projection,
    /// Optimising towards the look of the target photos.
    Transfer,
    /// Optional per-pixel refinement at the higher resolution.
    Refine,
    /// Encoding and writing the output files.
    Writing,
    /// Finished (whatever the outcome).
    Done,
}

impl Phase {
    pub const ALL: [Phase; 6] = [
        Phase::Queued,
        Phase::Projection,
        Phase::Transfer,
        Phase::Refine,
        Phase::Writing,
        Phase::Done,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Queued => "queued",
            Phase::Projection => "projection",
            Phase::Transfer => "transfer",
            Phase::Refine => "refine",
            Phase::Writing => "writing",
            Phase::Done => "done",
        }
    }

    pub fn parse(s: &str) -> Option<Phase> {
        Phase::ALL.into_iter().find(|p| p.as_str() == s)
    }
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub phase: Phase,
    /// Iterations done in this phase.
    pub iteration: u32,
    /// Iterations this phase will run.
    pub total: u32,
    /// Latest loss terms by name (`loss`, `style`, `content`, ...).
    pub losses: BTreeMap<String, f32>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phase_names_round_trip() {
        for p in Phase::ALL {
            assert_eq!(Phase::parse(p.as_str()), Some(p));
            assert_eq!(serde_json::to_value(p).unwrap(), p.as_str());
        }
    }
}
