//! The controller's safety and robot modes, every one UR defines, and what
//! each means for the motion task. The mappings are exhaustive (no
//! catch-all arm): a new mode has to be classified before it compiles.

use serde::{Deserialize, Serialize};

/// UR's `safety_mode` (RTDE), one variant per documented value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafetyMode {
    /// 1
    Normal,
    /// 2: reduced speed and force limits are in force (motion allowed).
    Reduced,
    /// 3: stopped by a protective stop (a collision, a limit, a trigger).
    ProtectiveStop,
    /// 4: outside the safety limits; only jogging back in is allowed.
    Recovery,
    /// 5: a safeguard input stopped the arm (a light curtain, a door).
    SafeguardStop,
    /// 6: the cell's emergency stop (system e-stop input).
    SystemEmergencyStop,
    /// 7: the teach pendant's or the robot's own emergency-stop button.
    RobotEmergencyStop,
    /// 8: a safety-system violation.
    Violation,
    /// 9: a safety-system fault.
    Fault,
    /// 10: the joint ids are being validated (commissioning).
    ValidateJointId,
    /// 11: the controller has no safety mode yet.
    Undefined,
    /// 12: safeguard stop of automatic mode.
    AutomaticModeSafeguardStop,
    /// 13: a three-position enabling device was released.
    SystemThreePositionEnablingStop,
    /// A value UR does not document (a newer controller): never motion.
    Unknown(i32),
}

/// What a safety mode means for the motion task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafetyClass {
    /// Motion allowed.
    Operational,
    /// Stopped; recoverable once the cause is removed (unlock on the
    /// pendant or the dashboard, then an operator command).
    ProtectiveStop,
    /// A person pressed an emergency stop: released by that person only.
    EmergencyStop,
    /// A violation or fault of the safety system, or an unknown mode:
    /// needs service or a controller restart.
    Fault,
}

impl SafetyMode {
    /// From the RTDE value.
    #[must_use]
    pub fn from_ur(code: i32) -> Self {
        match code {
            1 => Self::Normal,
            2 => Self::Reduced,
            3 => Self::ProtectiveStop,
            4 => Self::Recovery,
            5 => Self::SafeguardStop,
            6 => Self::SystemEmergencyStop,
            7 => Self::RobotEmergencyStop,
            8 => Self::Violation,
            9 => Self::Fault,
            10 => Self::ValidateJointId,
            11 => Self::Undefined,
            12 => Self::AutomaticModeSafeguardStop,
            13 => Self::SystemThreePositionEnablingStop,
            other => Self::Unknown(other),
        }
    }

    #[must_use]
    pub fn class(self) -> SafetyClass {
        match self {
            Self::Normal | Self::Reduced => SafetyClass::Operational,
            Self::ProtectiveStop
            | Self::SafeguardStop
            | Self::AutomaticModeSafeguardStop
            | Self::SystemThreePositionEnablingStop => SafetyClass::ProtectiveStop,
            Self::SystemEmergencyStop | Self::RobotEmergencyStop => SafetyClass::EmergencyStop,
            Self::Recovery
            | Self::Violation
            | Self::Fault
            | Self::ValidateJointId
            | Self::Undefined
            | Self::Unknown(_) => SafetyClass::Fault,
        }
    }

    #[must_use]
    pub fn allows_motion(self) -> bool {
        self.class() == SafetyClass::Operational
    }
}

/// UR's `robot_mode` (RTDE), one variant per documented value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobotMode {
    /// −1
    NoController,
    /// 0
    Disconnected,
    /// 1
    ConfirmSafety,
    /// 2
    Booting,
    /// 3
    PowerOff,
    /// 4
    PowerOn,
    /// 5: powered, brakes on.
    Idle,
    /// 6: brakes released by hand.
    Backdrive,
    /// 7: ready to move.
    Running,
    /// 8
    UpdatingFirmware,
    /// A value UR does not document.
    Unknown(i32),
}

impl RobotMode {
    /// From the RTDE value.
    #[must_use]
    pub fn from_ur(code: i32) -> Self {
        match code {
            -1 => Self::NoController,
            0 => Self::Disconnected,
            1 => Self::ConfirmSafety,
            2 => Self::Booting,
            3 => Self::PowerOff,
            4 => Self::PowerOn,
            5 => Self::Idle,
            6 => Self::Backdrive,
            7 => Self::Running,
            8 => Self::UpdatingFirmware,
            other => Self::Unknown(other),
        }
    }

    #[must_use]
    pub fn allows_motion(self) -> bool {
        match self {
            Self::Running => true,
            Self::NoController
            | Self::Disconnected
            | Self::ConfirmSafety
            | Self::Booting
            | Self::PowerOff
            | Self::PowerOn
            | Self::Idle
            | Self::Backdrive
            | Self::UpdatingFirmware
            | Self::Unknown(_) => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_documented_mode_maps_to_its_own_variant_and_class() {
        // UR's RTDE guide: safety_mode 1..13; robot_mode −1..8.
        let classes = [
            (1, SafetyClass::Operational),
            (2, SafetyClass::Operational),
            (3, SafetyClass::ProtectiveStop),
            (4, SafetyClass::Fault),
            (5, SafetyClass::ProtectiveStop),
            (6, SafetyClass::EmergencyStop),
            (7, SafetyClass::EmergencyStop),
            (8, SafetyClass::Fault),
            (9, SafetyClass::Fault),
            (10, SafetyClass::Fault),
            (11, SafetyClass::Fault),
            (12, SafetyClass::ProtectiveStop),
            (13, SafetyClass::ProtectiveStop),
            (14, SafetyClass::Fault),
            (-3, SafetyClass::Fault),
        ];
        let mut seen = std::collections::HashSet::new();
        for (code, class) in classes {
            let m = SafetyMode::from_ur(code);
            assert_eq!(m.class(), class, "safety mode {code}: {m:?}");
            assert!(seen.insert(format!("{m:?}")), "{code} shares a variant");
        }
        assert!(matches!(SafetyMode::from_ur(14), SafetyMode::Unknown(14)));
        // The e-stop is not a protective stop (it used to be reported as a fault).
        assert_eq!(SafetyMode::from_ur(7), SafetyMode::RobotEmergencyStop);
        assert_ne!(
            SafetyMode::from_ur(6).class(),
            SafetyMode::from_ur(3).class()
        );
        let running: Vec<i32> = (-1..=9)
            .filter(|c| RobotMode::from_ur(*c).allows_motion())
            .collect();
        assert_eq!(running, [7]);
        let mut seen = std::collections::HashSet::new();
        for code in -1..=8 {
            assert!(seen.insert(format!("{:?}", RobotMode::from_ur(code))));
        }
    }
}
