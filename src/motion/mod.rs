//! Motion, the pure half: the safety envelope every command passes
//! ([`envelope`], the `pleura-envelope` crate the drivers share), the
//! approach plan to a scan target ([`plan`]), the approach as a state
//! machine stepped once per control cycle ([`executor`], its inputs and
//! outputs in [`events`]) and a loop owner for the CLI and tests
//! ([`runner`]). No I/O and no clock of its own: the robot drivers take
//! only the envelope's validated commands, and time is the controller's.

pub use pleura_envelope as envelope;

pub mod events;
pub mod executor;
pub mod plan;
pub mod resume;
pub mod runner;

#[cfg(test)]
mod properties;
