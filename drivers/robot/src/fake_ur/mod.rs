//! A protocol-faithful fake UR controller, in-process on loopback: the
//! dashboard server (29999), a script sink (30003) that "starts the
//! program" on upload, and an RTDE server (30004, protocol v2) that
//! negotiates recipes, streams outputs at the requested frequency and
//! decodes inputs by the recipes it handed out. Behind the registers it
//! plays ur_rtde's control script (`output_int_register_0` 1 = ready,
//! 2 = done; the command id in `input_int_register_0`; the progress
//! register; the RTDE watchdog; contact detection; protective stop) on the shared
//! [`Kinematics`](crate::motion::Kinematics), one 2 ms tick at a time, with
//! the typed [`FaultPlan`](crate::sim::FaultPlan). Tests wait on
//! [`FakeUr::wait_for`] (a condition variable), never on sleeps.

mod controller;
mod script;
mod server;
pub mod wire;

pub use controller::{Controller, ControllerSnapshot};
pub use script::cmd;
pub use server::{FakeUr, FakeUrConfig};
