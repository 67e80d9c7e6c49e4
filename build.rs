// The pleura binary and tests link librealsense through pleura-camera
// when built with the `realsense` feature: the same run-time search path.
include!("drivers/camera/build.rs");
