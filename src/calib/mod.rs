//! Eye-to-hand calibration (pure): the hand-eye solvers and their
//! residuals (`handeye`), synthetic pose-level data (`poses`), `AprilTag`
//! bitmaps and corners (`tag`).
//! docs/calibration.md.

pub mod folder;
pub mod handeye;
pub mod plan;
pub mod pnp;
pub mod poses;
pub mod refine;
pub mod render;
pub mod tag;
mod tag_data;

#[cfg(test)]
mod tests;
