//! Noise schedules and the reverse-process coefficient tables (SPEC §1.1, §1.3).

use serde::{Deserialize, Serialize};

/// The beta schedule (SPEC §1.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ScheduleKind {
    /// DDPM's linear betas, scaled for T != 1000.
    Linear,
    /// Nichol & Dhariwal's cosine alpha-bar.
    Cosine,
}
