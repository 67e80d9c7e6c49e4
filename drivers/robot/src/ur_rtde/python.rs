//! The `ur-rtde` thread: every Python call, on ur_rtde's
//! `RTDEReceiveInterface` and `RTDEControlInterface`, runs here. One call
//! per request; a failed read is an error, never a made-up value.

use std::path::{Path, PathBuf};

use pyo3::prelude::*;
use pyo3::types::PyList;

use super::lane::Lane;
use super::UrRtdeConfig;
use crate::{Lifecycle, Pose6, RobotError};

/// The controller's report of its asynchronous operations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct AsyncOp {
    /// Incremented by the control script each time an operation begins.
    pub id: i32,
    pub running: bool,
}

/// One cycle's raw readings.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Raw {
    pub timestamp_s: f64,
    pub pose: Pose6,
    pub speed: [f64; 6],
    pub q: [f64; 6],
    pub force: [f64; 6],
    pub safety_mode: i32,
    pub robot_mode: i32,
    pub connected: bool,
    pub program_running: bool,
    /// Read only with the control interface (while active).
    pub op: Option<AsyncOp>,
}

#[derive(Debug, Clone, Copy)]
pub(crate) enum Call {
    Connect,
    /// Start the control interface and arm the controller's watchdog.
    Activate {
        watchdog_hz: f64,
    },
    Deactivate,
    /// Read the state; kick the watchdog first when asked.
    Read {
        kick: bool,
    },
    /// Probe, forget, connect anew (a reconnection, beside the loop).
    Reconnect,
    MoveL {
        pose: Pose6,
        speed: f64,
        accel: f64,
    },
    StopL(f64),
    StartContactDetection([f64; 3]),
    /// Whether the controller's contact detection fired.
    ReadContactDetection,
    StopContactDetection,
    ProtectiveStop,
    /// `zeroFtSensor`: the sensor reads zero where the tool is.
    ZeroFtSensor,
    /// `setPayload(mass, cog)`.
    SetPayload {
        mass_kg: f64,
        cog_m: [f64; 3],
    },
    Shutdown,
}

#[derive(Debug, Clone, Copy)]
#[allow(clippy::large_enum_variant)] // one reply at a time, moved once
pub(crate) enum Answer {
    Done,
    State(Raw),
    Flag(bool),
}

pub(crate) type Reply = Result<Answer, RobotError>;

struct Py3 {
    receive: Option<Py<PyAny>>,
    control: Option<Py<PyAny>>,
    /// Interfaces of a lost connection: kept, not destroyed (ur_rtde's
    /// destructors talk to the dead peer and can block), until shutdown.
    graveyard: Vec<Py<PyAny>>,
}

fn py_err(e: &PyErr) -> String {
    e.to_string()
}

pub(crate) fn serve(cfg: &UrRtdeConfig, lane: &Lane<Call, Reply>) {
    let mut st = Py3 {
        receive: None,
        control: None,
        graveyard: Vec::new(),
    };
    while let Some(job) = lane.next() {
        let r = Python::attach(|py| handle(py, cfg, &mut st, job.call));
        let _ = job.reply.send(r);
    }
}

fn vec6(v: &Bound<'_, PyAny>) -> PyResult<[f64; 6]> {
    let v: Vec<f64> = v.extract()?;
    <[f64; 6]>::try_from(v).map_err(|v| {
        pyo3::exceptions::PyValueError::new_err(format!("expected 6 numbers, got {}", v.len()))
    })
}

fn connect_receive(py: Python<'_>, cfg: &UrRtdeConfig, st: &mut Py3) -> Reply {
    let connect = |e: PyErr| RobotError::Connect {
        address: cfg.host.clone(),
        reason: py_err(&e),
    };
    let sys = py.import("sys").map_err(connect)?;
    let site = site_packages(&cfg.venv_or_default());
    if let Ok(path) = sys
        .getattr("path")
        .and_then(|p| p.cast_into::<PyList>().map_err(Into::into))
    {
        let _ = path.insert(0, site.display().to_string());
    }
    // ur_rtde's extension modules carry their own instantiations of
    // standard-library and Boost templates (std::regex among them, which
    // its dashboard client uses). Another C++ library already in the
    // process's global scope — librealsense in a build with the
    // `realsense` feature, whose copies were compiled by another GCC —
    // would otherwise win the lookup of those weak symbols and corrupt the
    // heap (`free(): invalid pointer` in DashboardClient::polyscopeVersion).
    // RTLD_DEEPBIND makes the modules and their librtde bind to their own
    // first. Restored after the imports.
    let deep = set_deepbind(py, &sys);
    let m = py.import("rtde_receive").and_then(|m| {
        py.import("rtde_control")?;
        py.import("dashboard_client")?;
        Ok(m)
    });
    if let Some(old) = deep {
        let _ = sys.call_method1("setdlopenflags", (old,));
    }
    let m = m.map_err(connect)?;
    let r = m
        .getattr("RTDEReceiveInterface")
        .and_then(|c| c.call1((cfg.host.as_str(), cfg.frequency_hz)))
        .map_err(connect)?;
    if let Some(old) = st.receive.replace(r.unbind()) {
        st.graveyard.push(old);
    }
    Ok(Answer::Done)
}

/// Add `RTLD_DEEPBIND` to Python's dlopen flags; the previous flags, to
/// restore (`None`: unchanged).
fn set_deepbind(py: Python<'_>, sys: &Bound<'_, PyAny>) -> Option<i64> {
    let os = py.import("os").ok()?;
    let deep: i64 = os.getattr("RTLD_DEEPBIND").ok()?.extract().ok()?;
    let old: i64 = sys.call_method0("getdlopenflags").ok()?.extract().ok()?;
    sys.call_method1("setdlopenflags", (old | deep,)).ok()?;
    Some(old)
}

fn control<'py>(py: Python<'py>, st: &Py3) -> Result<Bound<'py, PyAny>, RobotError> {
    st.control
        .as_ref()
        .map(|c| c.bind(py).clone())
        .ok_or(RobotError::WrongLifecycle(Lifecycle::Connected))
}

/// A control-script command that answers a boolean.
fn command_flag(py: Python<'_>, st: &Py3, name: &str) -> Result<bool, RobotError> {
    let c = control(py, st)?;
    c.call_method0(name)
        .and_then(|v| v.extract())
        .map_err(|e| RobotError::Rejected(format!("{name}: {}", py_err(&e))))
}

#[allow(clippy::needless_pass_by_value)] // a request is consumed by its handler
fn handle(py: Python<'_>, cfg: &UrRtdeConfig, st: &mut Py3, call: Call) -> Reply {
    match call {
        Call::Connect => connect_receive(py, cfg, st),
        Call::Reconnect => {
            super::probe_rtde(&cfg.host, cfg.probe_timeout())
                .map_err(RobotError::ConnectionLost)?;
            // The lost link's interfaces are set aside, not called.
            st.graveyard.extend(st.control.take());
            st.graveyard.extend(st.receive.take());
            connect_receive(py, cfg, st)
        }
        Call::Activate { watchdog_hz } => {
            let refused = |e: PyErr| RobotError::ProgramRefused(py_err(&e));
            let m = py.import("rtde_control").map_err(refused)?;
            let c = m
                .getattr("RTDEControlInterface")
                .and_then(|c| c.call1((cfg.host.as_str(), cfg.frequency_hz)))
                .map_err(refused)?;
            let running: bool = c
                .call_method0("isProgramRunning")
                .and_then(|v| v.extract())
                .map_err(refused)?;
            if !running {
                return Err(RobotError::ProgramNotRunning);
            }
            let armed: bool = c
                .call_method1("setWatchdog", (watchdog_hz,))
                .and_then(|v| v.extract())
                .map_err(refused)?;
            if !armed {
                return Err(RobotError::ProgramRefused(
                    "the controller refused to arm its RTDE watchdog".into(),
                ));
            }
            st.control = Some(c.unbind());
            Ok(Answer::Done)
        }
        Call::Deactivate => {
            release_control(py, st);
            Ok(Answer::Done)
        }
        Call::Read { kick } => read(py, st, kick).map(Answer::State),
        Call::MoveL { pose, speed, accel } => {
            let ok: bool = control(py, st)?
                .call_method1("moveL", (pose.to_vec(), speed, accel, true))
                .and_then(|v| v.extract())
                .map_err(|e| RobotError::Rejected(py_err(&e)))?;
            if ok {
                Ok(Answer::Done)
            } else {
                Err(RobotError::Rejected("moveL returned false".into()))
            }
        }
        Call::StopL(a) => {
            // stopL answers nothing (None); a failure raises.
            control(py, st)?
                .call_method1("stopL", (a, true))
                .map_err(|e| RobotError::StopFailed(py_err(&e)))?;
            Ok(Answer::Done)
        }
        Call::StartContactDetection(d) => {
            let ok: bool = control(py, st)?
                .call_method1(
                    "startContactDetection",
                    (vec![d[0], d[1], d[2], 0.0, 0.0, 0.0],),
                )
                .and_then(|v| v.extract())
                .map_err(|e| RobotError::Rejected(py_err(&e)))?;
            if ok {
                Ok(Answer::Done)
            } else {
                Err(RobotError::Rejected(
                    "startContactDetection returned false".into(),
                ))
            }
        }
        Call::ReadContactDetection => {
            command_flag(py, st, "readContactDetection").map(Answer::Flag)
        }
        Call::StopContactDetection => {
            command_flag(py, st, "stopContactDetection").map(Answer::Flag)
        }
        Call::ProtectiveStop => {
            // Its answer says little (the script pauses instead of
            // answering); the caller checks the safety mode that follows.
            control(py, st)?
                .call_method0("triggerProtectiveStop")
                .map_err(|e| RobotError::StopFailed(py_err(&e)))?;
            Ok(Answer::Done)
        }
        Call::ZeroFtSensor => {
            if command_flag(py, st, "zeroFtSensor")? {
                Ok(Answer::Done)
            } else {
                Err(RobotError::Rejected("zeroFtSensor returned false".into()))
            }
        }
        Call::SetPayload { mass_kg, cog_m } => {
            let ok: bool = control(py, st)?
                .call_method1("setPayload", (mass_kg, cog_m.to_vec()))
                .and_then(|v| v.extract())
                .map_err(|e| RobotError::Rejected(py_err(&e)))?;
            if ok {
                Ok(Answer::Done)
            } else {
                Err(RobotError::Rejected("setPayload returned false".into()))
            }
        }
        Call::Shutdown => {
            release_control(py, st);
            if let Some(r) = st.receive.take() {
                let _ = r.bind(py).call_method0("disconnect");
            }
            Ok(Answer::Done)
        }
    }
}

fn read(py: Python<'_>, st: &Py3, kick: bool) -> Result<Raw, RobotError> {
    let r = st
        .receive
        .as_ref()
        .ok_or(RobotError::WrongLifecycle(Lifecycle::Unconfigured))?
        .bind(py);
    let failed = |what: &str, e: &PyErr| RobotError::ReadFailed(format!("{what}: {}", py_err(e)));
    let get = |name: &str| r.call_method0(name).map_err(|e| failed(name, &e));
    let connected: bool = get("isConnected")?
        .extract()
        .map_err(|e| failed("isConnected", &e))?;
    let mut raw = Raw {
        connected,
        ..Raw::default()
    };
    if !connected {
        return Ok(raw);
    }
    if kick {
        if let Some(c) = &st.control {
            // The heartbeat the controller's watchdog waits for. False
            // means the program no longer runs: the read below says so.
            let _ = c.bind(py).call_method0("kickWatchdog");
        }
    }
    let f64_of = |name: &str| -> Result<f64, RobotError> {
        get(name)?.extract().map_err(|e| failed(name, &e))
    };
    let vec_of = |name: &str| -> Result<[f64; 6], RobotError> {
        vec6(&get(name)?).map_err(|e| failed(name, &e))
    };
    let i32_of = |name: &str| -> Result<i32, RobotError> {
        get(name)?.extract().map_err(|e| failed(name, &e))
    };
    raw.timestamp_s = f64_of("getTimestamp")?;
    raw.pose = vec_of("getActualTCPPose")?;
    raw.speed = vec_of("getActualTCPSpeed")?;
    raw.q = vec_of("getActualQ")?;
    raw.force = vec_of("getActualTCPForce")?;
    raw.safety_mode = i32_of("getSafetyMode")?;
    raw.robot_mode = i32_of("getRobotMode")?;
    if let Some(c) = &st.control {
        let c = c.bind(py);
        raw.program_running = c
            .call_method0("isProgramRunning")
            .and_then(|v| v.extract())
            .map_err(|e| failed("isProgramRunning", &e))?;
        let ex = c
            .call_method0("getAsyncOperationProgressEx")
            .map_err(|e| failed("getAsyncOperationProgressEx", &e))?;
        let id: i32 = ex
            .call_method0("operationId")
            .and_then(|v| v.extract())
            .map_err(|e| failed("operationId", &e))?;
        let running: bool = ex
            .call_method0("isAsyncOperationRunning")
            .and_then(|v| v.extract())
            .map_err(|e| failed("isAsyncOperationRunning", &e))?;
        raw.op = Some(AsyncOp { id, running });
    } else {
        raw.program_running = i32_of("getRuntimeState")? == 2;
    }
    Ok(raw)
}

/// Stop, end the control script and disconnect (best effort: this runs on
/// the way out).
fn release_control(py: Python<'_>, st: &mut Py3) {
    if let Some(c) = st.control.take() {
        let c = c.bind(py);
        let _ = c.call_method1("stopL", (2.0, false));
        let _ = c.call_method0("stopScript");
        let _ = c.call_method0("disconnect");
    }
}

/// `<venv>/lib/python3.*/site-packages`.
fn site_packages(venv: &Path) -> PathBuf {
    std::fs::read_dir(venv.join("lib"))
        .ok()
        .and_then(|d| {
            d.flatten().map(|e| e.path()).find(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("python3"))
            })
        })
        .unwrap_or_else(|| venv.join("lib/python3.11"))
        .join("site-packages")
}
