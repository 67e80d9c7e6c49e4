//! Time, injected: the core reads no clock of its own. Callers that want
//! stage timings hand one in ([`Clock`]); without one no timing is
//! recorded and the results are the same.

use std::collections::BTreeMap;

/// A monotonic clock in seconds (any origin).
pub trait Clock: Sync {
    fn now_s(&self) -> f64;
}

/// Records stage durations (ms) when it has a clock.
#[derive(Clone, Copy)]
pub struct Stopwatch<'a> {
    clock: Option<&'a dyn Clock>,
}

impl<'a> Stopwatch<'a> {
    #[must_use]
    pub fn new(clock: Option<&'a dyn Clock>) -> Self {
        Self { clock }
    }

    /// No clock: nothing is timed.
    #[must_use]
    pub fn off() -> Self {
        Self { clock: None }
    }

    /// A mark to measure from (NaN without a clock).
    #[must_use]
    pub fn mark(&self) -> f64 {
        self.clock.map_or(f64::NAN, Clock::now_s)
    }

    /// Milliseconds since `mark`, when timed.
    #[must_use]
    pub fn since_ms(&self, mark: f64) -> Option<f64> {
        self.clock.map(|c| (c.now_s() - mark) * 1e3)
    }

    /// Record the milliseconds since `mark` under `name`.
    pub fn record(&self, timing: &mut BTreeMap<String, f64>, name: &str, mark: f64) {
        if let Some(ms) = self.since_ms(mark) {
            timing.insert(name.to_owned(), ms);
        }
    }
}
