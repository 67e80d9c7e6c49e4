//! RTDE protocol v2 on the wire: package framing (`u16` size including
//! the 3-byte header, `u8` type), the package types, the data types and
//! the table of variables the fake controller knows. Big-endian throughout.

use std::io::{self, Read, Write};

/// Package types (ASCII letters on the wire).
pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
pub const GET_URCONTROL_VERSION: u8 = b'v';
pub const TEXT_MESSAGE: u8 = b'M';
pub const DATA_PACKAGE: u8 = b'U';
pub const SETUP_OUTPUTS: u8 = b'O';
pub const SETUP_INPUTS: u8 = b'I';
pub const START: u8 = b'S';
pub const PAUSE: u8 = b'P';

/// Read one package: (type, payload). `None` at a clean end of stream.
pub fn read_package(r: &mut impl Read) -> io::Result<Option<(u8, Vec<u8>)>> {
    let mut head = [0u8; 3];
    match r.read_exact(&mut head) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let size = usize::from(u16::from_be_bytes([head[0], head[1]]));
    if size < 3 {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("package size {size} < 3"),
        ));
    }
    let mut payload = vec![0u8; size - 3];
    r.read_exact(&mut payload)?;
    Ok(Some((head[2], payload)))
}

/// Write one package.
pub fn write_package(w: &mut impl Write, kind: u8, payload: &[u8]) -> io::Result<()> {
    let size = u16::try_from(payload.len() + 3)
        .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "package too large"))?;
    let mut buf = Vec::with_capacity(payload.len() + 3);
    buf.extend_from_slice(&size.to_be_bytes());
    buf.push(kind);
    buf.extend_from_slice(payload);
    w.write_all(&buf)
}

/// RTDE data types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    Bool,
    Uint8,
    Uint32,
    Uint64,
    Int32,
    Double,
    Vector3d,
    Vector6d,
    Vector6Int32,
    Vector6Uint32,
}

impl DataType {
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "BOOL",
            Self::Uint8 => "UINT8",
            Self::Uint32 => "UINT32",
            Self::Uint64 => "UINT64",
            Self::Int32 => "INT32",
            Self::Double => "DOUBLE",
            Self::Vector3d => "VECTOR3D",
            Self::Vector6d => "VECTOR6D",
            Self::Vector6Int32 => "VECTOR6INT32",
            Self::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    /// Bytes on the wire.
    #[must_use]
    pub fn size(self) -> usize {
        match self {
            Self::Bool | Self::Uint8 => 1,
            Self::Uint32 | Self::Int32 => 4,
            Self::Uint64 | Self::Double => 8,
            Self::Vector3d | Self::Vector6Int32 | Self::Vector6Uint32 => 24,
            Self::Vector6d => 48,
        }
    }
}

/// A value of one variable.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Bool(bool),
    Uint8(u8),
    Uint32(u32),
    Uint64(u64),
    Int32(i32),
    Double(f64),
    Vector3d([f64; 3]),
    Vector6d([f64; 6]),
    Vector6Int32([i32; 6]),
    Vector6Uint32([u32; 6]),
}

impl Value {
    pub fn encode(&self, out: &mut Vec<u8>) {
        match self {
            Self::Bool(b) => out.push(u8::from(*b)),
            Self::Uint8(v) => out.push(*v),
            Self::Uint32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Uint64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Int32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Double(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Vector3d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Vector6d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Vector6Int32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Vector6Uint32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
        }
    }

    /// Decode a value of type `t` from the front of `b`.
    #[must_use]
    pub fn decode(t: DataType, b: &[u8]) -> Option<Self> {
        let f = |i: usize| {
            b.get(i * 8..i * 8 + 8)
                .map(|s| f64::from_be_bytes(s.try_into().unwrap_or_default()))
        };
        let i32_at = |i: usize| {
            b.get(i * 4..i * 4 + 4)
                .map(|s| i32::from_be_bytes(s.try_into().unwrap_or_default()))
        };
        let u32_at = |i: usize| {
            b.get(i * 4..i * 4 + 4)
                .map(|s| u32::from_be_bytes(s.try_into().unwrap_or_default()))
        };
        Some(match t {
            DataType::Bool => Self::Bool(*b.first()? != 0),
            DataType::Uint8 => Self::Uint8(*b.first()?),
            DataType::Uint32 => Self::Uint32(u32_at(0)?),
            DataType::Int32 => Self::Int32(i32_at(0)?),
            DataType::Uint64 => Self::Uint64(u64::from_be_bytes(b.get(..8)?.try_into().ok()?)),
            DataType::Double => Self::Double(f(0)?),
            DataType::Vector3d => Self::Vector3d([f(0)?, f(1)?, f(2)?]),
            DataType::Vector6d => Self::Vector6d([f(0)?, f(1)?, f(2)?, f(3)?, f(4)?, f(5)?]),
            DataType::Vector6Int32 => Self::Vector6Int32([
                i32_at(0)?,
                i32_at(1)?,
                i32_at(2)?,
                i32_at(3)?,
                i32_at(4)?,
                i32_at(5)?,
            ]),
            DataType::Vector6Uint32 => Self::Vector6Uint32([
                u32_at(0)?,
                u32_at(1)?,
                u32_at(2)?,
                u32_at(3)?,
                u32_at(4)?,
                u32_at(5)?,
            ]),
        })
    }
}

/// The register index of `prefix` + `N` names (`output_int_register_12` → 12).
#[must_use]
pub fn register(name: &str, prefix: &str) -> Option<usize> {
    name.strip_prefix(prefix)?.parse().ok().filter(|i| *i < 48)
}

/// Type of an output variable this controller streams (`None`: NOT_FOUND).
#[must_use]
pub fn output_type(name: &str) -> Option<DataType> {
    use DataType::{Double, Int32, Uint32, Uint64, Vector3d, Vector6Int32, Vector6d};
    if register(name, "output_int_register_").is_some()
        || register(name, "input_int_register_").is_some()
    {
        return Some(Int32);
    }
    if register(name, "output_double_register_").is_some()
        || register(name, "input_double_register_").is_some()
    {
        return Some(Double);
    }
    Some(match name {
        "timestamp"
        | "actual_execution_time"
        | "speed_scaling"
        | "target_speed_fraction"
        | "actual_momentum"
        | "actual_main_voltage"
        | "actual_robot_voltage"
        | "actual_robot_current"
        | "standard_analog_input0"
        | "standard_analog_input1"
        | "standard_analog_output0"
        | "standard_analog_output1"
        | "payload"
        | "tcp_force_scalar" => Double,
        "target_q"
        | "target_qd"
        | "target_qdd"
        | "target_current"
        | "target_moment"
        | "actual_q"
        | "actual_qd"
        | "actual_current"
        | "joint_control_output"
        | "actual_TCP_pose"
        | "actual_TCP_speed"
        | "actual_TCP_force"
        | "target_TCP_pose"
        | "target_TCP_speed"
        | "joint_temperatures"
        | "actual_joint_voltage"
        | "ft_raw_wrench"
        | "payload_inertia" => Vector6d,
        "actual_tool_accelerometer" | "payload_cog" | "elbow_position" | "elbow_velocity" => {
            Vector3d
        }
        "actual_digital_input_bits" | "actual_digital_output_bits" => Uint64,
        "robot_mode" | "safety_mode" | "safety_status" => Int32,
        "joint_mode" => Vector6Int32,
        "runtime_state" | "robot_status_bits" | "safety_status_bits" => Uint32,
        _ => return None,
    })
}

/// Type of an input variable clients may write (`None`: NOT_FOUND).
#[must_use]
pub fn input_type(name: &str) -> Option<DataType> {
    if register(name, "input_int_register_").is_some() {
        return Some(DataType::Int32);
    }
    if register(name, "input_double_register_").is_some() {
        return Some(DataType::Double);
    }
    match name {
        "external_force_torque" => Some(DataType::Vector6d),
        "speed_slider_mask" => Some(DataType::Uint32),
        "speed_slider_fraction" => Some(DataType::Double),
        "standard_digital_output_mask"
        | "standard_digital_output"
        | "configurable_digital_output_mask"
        | "configurable_digital_output"
        | "tool_digital_output_mask"
        | "tool_digital_output" => Some(DataType::Uint8),
        _ => None,
    }
}

/// Variable names of a setup request: comma-separated, a trailing comma
/// (ur_rtde sends one) ignored.
#[must_use]
pub fn names(payload: &[u8]) -> Vec<String> {
    String::from_utf8_lossy(payload)
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packages_round_trip_and_reject_short_sizes() {
        let mut buf = Vec::new();
        write_package(&mut buf, SETUP_OUTPUTS, b"\x01DOUBLE").expect("write");
        assert_eq!(&buf[..3], &[0, 10, b'O']);
        let mut r = &buf[..];
        assert_eq!(
            read_package(&mut r).expect("read"),
            Some((b'O', b"\x01DOUBLE".to_vec()))
        );
        assert_eq!(read_package(&mut r).expect("eof"), None);
        let mut bad: &[u8] = &[0, 2, b'V'];
        assert!(read_package(&mut bad).is_err());
    }

    #[test]
    fn values_round_trip_every_type() {
        for v in [
            Value::Bool(true),
            Value::Uint8(7),
            Value::Uint32(0xdead_beef),
            Value::Uint64(1 << 40),
            Value::Int32(-5),
            Value::Double(-0.125),
            Value::Vector3d([1.0, -2.0, 3.5]),
            Value::Vector6d([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]),
            Value::Vector6Int32([1, -2, 3, -4, 5, -6]),
            Value::Vector6Uint32([1, 2, 3, 4, 5, 6]),
        ] {
            let t = match v {
                Value::Bool(_) => DataType::Bool,
                Value::Uint8(_) => DataType::Uint8,
                Value::Uint32(_) => DataType::Uint32,
                Value::Uint64(_) => DataType::Uint64,
                Value::Int32(_) => DataType::Int32,
                Value::Double(_) => DataType::Double,
                Value::Vector3d(_) => DataType::Vector3d,
                Value::Vector6d(_) => DataType::Vector6d,
                Value::Vector6Int32(_) => DataType::Vector6Int32,
                Value::Vector6Uint32(_) => DataType::Vector6Uint32,
            };
            let mut b = Vec::new();
            v.encode(&mut b);
            assert_eq!(b.len(), t.size());
            assert_eq!(Value::decode(t, &b), Some(v));
        }
    }

    #[test]
    fn ur_rtde_variable_lists_are_all_known() {
        // What ur_rtde 1.6.5's receive and control interfaces ask for.
        let receive = "timestamp,target_q,target_qd,target_qdd,target_current,target_moment,actual_q,actual_qd,actual_current,joint_control_output,actual_TCP_pose,actual_TCP_speed,actual_TCP_force,target_TCP_pose,target_TCP_speed,actual_digital_input_bits,joint_temperatures,actual_execution_time,robot_mode,joint_mode,safety_mode,actual_tool_accelerometer,speed_scaling,target_speed_fraction,actual_momentum,actual_main_voltage,actual_robot_voltage,actual_robot_current,actual_joint_voltage,actual_digital_output_bits,runtime_state,standard_analog_input0,standard_analog_input1,standard_analog_output0,standard_analog_output1,robot_status_bits,safety_status_bits,ft_raw_wrench,payload,payload_cog,payload_inertia,output_int_register_2,output_int_register_12,output_double_register_19,";
        for n in names(receive.as_bytes()) {
            assert!(output_type(&n).is_some(), "{n}");
        }
        assert!(input_type("external_force_torque").is_some());
        assert!(input_type("input_double_register_17").is_some());
        assert!(output_type("no_such_thing").is_none());
        assert!(output_type("output_int_register_48").is_none());
    }
}
