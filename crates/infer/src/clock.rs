//! One monotonic clock for the whole process: live frame sources time their frames on it and
//! the flight loop reads it when it commands, so capture-to-command latency is a subtraction.

use std::sync::OnceLock;
use std::time::Instant;

static EPOCH: OnceLock<Instant> = OnceLock::new();

/// Seconds since this process first asked.
pub fn now_s() -> f64 {
    EPOCH.get_or_init(Instant::now).elapsed().as_secs_f64()
}
