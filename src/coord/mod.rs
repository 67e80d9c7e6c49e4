//! The daemon's coordination, without I/O: the session task's logic
//! ([`hub`]) and the motion loop's ([`motion`]), each a state machine its
//! owner feeds with inputs and their times. The daemon owns the runtime,
//! the threads, the sockets and the journal, and drives these; the seeded
//! simulation (`tests/cell_sim.rs`) drives the same code on simulated time
//! through thousands of interleavings and checks the safety invariants
//! after every step.
//!
//! The STOP epoch ties them together: a counter only STOP (and halt) bump,
//! once per press however many paths carry it. Every command the hub sends
//! the motion loop carries the highest epoch the hub has handled; the
//! motion loop acts on a new epoch before any command and drops a command
//! issued under an older one. So a command queued just before a STOP can
//! never run after it, whatever the order the two arrive in.

pub mod hub;
pub mod motion;
