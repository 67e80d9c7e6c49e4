//! Motion, the pure half: the safety envelope every commanded pose passes
//! ([`envelope`]) and the approach plan to a scan target ([`plan`]). No
//! driver, no I/O, no clock: the robot drivers take only
//! [`envelope::ValidatedMove`]s.

pub mod envelope;
pub mod executor;
pub mod plan;

#[cfg(test)]
mod properties;
