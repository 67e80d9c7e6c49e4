//! Pure geometry: cameras, transforms, triangulation, TSDF fusion, point
//! clouds, k-d trees and rotations. No I/O, no threads beyond scoped data
//! parallelism, no hardware. Units: metres and radians.

pub mod camera;
pub mod cloud;
pub mod kdtree;
pub mod rotation;
pub mod transform;
pub mod triangulate;
pub mod tsdf;

pub use nalgebra::{Matrix3, Matrix3x4, Matrix4, Point2, Point3, Vector2, Vector3};
