//! Eye-to-hand calibration (pure): the hand-eye solvers and their
//! residuals (`handeye`), synthetic pose-level data (`poses`).
//! docs/calibration.md.

pub mod handeye;
pub mod poses;

#[cfg(test)]
mod tests;
