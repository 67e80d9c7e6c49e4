//! A live camera for `calibrate run` and `calibrate check`: one
//! `[[cameras]]` entry opened through librealsense (a D415 by serial, or a
//! recording it plays), streaming while the arm moves; a view is taken from
//! frames that arrive after the arm has settled.

use pleura_camera::replay::View;

use super::super::Failure;

/// The colour image and what the device says about it.
pub struct Frame {
    pub view: View,
}

#[cfg(feature = "realsense")]
pub struct LiveCamera {
    src: pleura_camera::realsense::RealSenseSource,
}

#[cfg(feature = "realsense")]
impl LiveCamera {
    /// Open `[[cameras]]` entry `name` (only it) and wait until it streams.
    pub fn open(cfg: &pleura::config::PleuraConfig, name: &str) -> Result<Self, Failure> {
        use pleura_camera::RgbdSource as _;
        let mut one = cfg.clone();
        one.cameras.retain(|c| c.name == name);
        if one.cameras.is_empty() {
            return Err(not_live(name));
        }
        let mut src = super::super::cameras::source(&one)?;
        src.connect().map_err(unavailable)?;
        src.activate().map_err(unavailable)?;
        Ok(Self { src })
    }

    /// One view from frames that arrive after now.
    pub fn grab(&mut self) -> Result<Frame, Failure> {
        use pleura_camera::RgbdSource as _;
        let mut c = self.src.capture().map_err(unavailable)?;
        let view = c
            .views
            .pop()
            .ok_or_else(|| unavailable(anyhow::anyhow!("the camera gave no view")))?;
        Ok(Frame { view })
    }
}

#[cfg(feature = "realsense")]
impl Drop for LiveCamera {
    fn drop(&mut self) {
        use pleura_camera::RgbdSource as _;
        let _ = self.src.shutdown();
    }
}

#[cfg(feature = "realsense")]
fn unavailable(e: impl Into<anyhow::Error>) -> Failure {
    Failure {
        error: e.into(),
        code: super::super::ctl::EXIT_UNAVAILABLE,
    }
}

/// Without the `realsense` feature no live camera can exist.
#[cfg(not(feature = "realsense"))]
pub enum LiveCamera {}

#[cfg(not(feature = "realsense"))]
impl LiveCamera {
    pub fn open(cfg: &pleura::config::PleuraConfig, name: &str) -> Result<Self, Failure> {
        if !cfg.cameras.iter().any(|c| c.name == name) {
            return Err(not_live(name));
        }
        Err(Failure::config(anyhow::anyhow!(
            "camera {name}: this pleura was built without the `realsense` feature (scripts/setup_realsense.sh, then cargo build --features realsense), so it cannot read a camera; --render-truth calibrates a simulated cell"
        )))
    }

    pub fn grab(&mut self) -> Result<Frame, Failure> {
        match *self {}
    }
}

/// A camera that is not a `[[cameras]]` entry has no live stream.
fn not_live(name: &str) -> Failure {
    Failure::config(anyhow::anyhow!(
        "camera {name} is not a [[cameras]] entry (a replay capture's camera cannot see the arm move): configure it (docs/cameras.md), or give --render-truth to calibrate a simulated cell"
    ))
}
