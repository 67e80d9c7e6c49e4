//! `[motion.envelope]`: the workspace and the limits, and their checks.

use serde::{Deserialize, Serialize};

/// What a move is for; sets its speed limit and whether the cone applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MoveKind {
    /// Between stand-off poses, away from the skin.
    Transit,
    /// Along the normal, from the stand-off towards the skin.
    Approach,
    /// Back out along the normal.
    Retract,
}

/// UR3e shoulder height above the base frame's origin (DH d1, Universal
/// Robots' published parameters): the centre of the reach sphere.
pub const UR3E_SHOULDER_HEIGHT_M: f64 = 0.15185;

/// ISO/TS 15066 quasi-static limit for the chest (N).
pub const ISO_TS_15066_CHEST_N: f64 = 140.0;

/// `[motion.envelope]` (SI units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvelopeConfig {
    /// Axis-aligned box the tool origin must stay in (base frame, m).
    pub workspace_min_m: [f64; 3],
    pub workspace_max_m: [f64; 3],
    /// The reach sphere is centred on the shoulder joint, this far above
    /// the base origin (UR3e: 0.15185 m) …
    pub shoulder_height_m: f64,
    /// … and the tool origin stays within this distance of it (UR3e reach
    /// 0.5 m, less a margin) …
    pub reach_m: f64,
    /// … and at least this far from the base's vertical axis (the arm
    /// cannot work inside its own column).
    pub keep_out_m: f64,
    /// Speed limits per kind (m/s). Near the patient 0.1 m/s at most.
    pub transit_speed_mps: f64,
    pub approach_speed_mps: f64,
    pub retract_speed_mps: f64,
    /// Hard ceiling for any move (m/s); the per-kind limits must be ≤ it.
    pub max_speed_mps: f64,
    /// Linear acceleration cap (m/s²).
    pub max_accel_mps2: f64,
    /// Approach and retract: the probe axis must lie within this angle of
    /// −normal (rad).
    pub cone_half_angle_rad: f64,
    /// A contact search may not stop on a force above this (N); at most
    /// half the ISO/TS 15066 chest limit.
    pub max_contact_force_n: f64,
    /// A contact search may not travel further than this (m): stand-off
    /// plus the depth allowed past the localized skin.
    pub max_contact_travel_m: f64,
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        Self {
            workspace_min_m: [-0.45, -0.45, -0.25],
            workspace_max_m: [0.45, 0.45, 0.45],
            shoulder_height_m: UR3E_SHOULDER_HEIGHT_M,
            reach_m: 0.48,
            keep_out_m: 0.10,
            transit_speed_mps: 0.10,
            approach_speed_mps: 0.01,
            retract_speed_mps: 0.05,
            max_speed_mps: 0.10,
            max_accel_mps2: 0.5,
            cone_half_angle_rad: 10f64.to_radians(),
            max_contact_force_n: 30.0,
            max_contact_travel_m: 0.10,
        }
    }
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl EnvelopeConfig {
    /// Check every number; the message names the key. Rejected, never clamped.
    pub fn validate(&self) -> Result<(), String> {
        let nums = [
            ("shoulder_height_m", self.shoulder_height_m),
            ("reach_m", self.reach_m),
            ("keep_out_m", self.keep_out_m),
            ("transit_speed_mps", self.transit_speed_mps),
            ("approach_speed_mps", self.approach_speed_mps),
            ("retract_speed_mps", self.retract_speed_mps),
            ("max_speed_mps", self.max_speed_mps),
            ("max_accel_mps2", self.max_accel_mps2),
            ("cone_half_angle_rad", self.cone_half_angle_rad),
            ("max_contact_force_n", self.max_contact_force_n),
            ("max_contact_travel_m", self.max_contact_travel_m),
        ];
        for (name, v) in nums {
            if !v.is_finite() {
                return Err(format!("{name} = {v} is not a finite number"));
            }
        }
        if !finite(&self.workspace_min_m) || !finite(&self.workspace_max_m) {
            return Err("workspace_min_m / workspace_max_m must be finite".into());
        }
        for i in 0..3 {
            if self.workspace_min_m[i] >= self.workspace_max_m[i] {
                return Err(format!("workspace_min_m ≥ workspace_max_m on axis {i}"));
            }
        }
        if !(0.0..=0.3).contains(&self.shoulder_height_m) {
            return Err(format!(
                "shoulder_height_m = {} not in [0, 0.3] (UR3e: {UR3E_SHOULDER_HEIGHT_M})",
                self.shoulder_height_m
            ));
        }
        if self.reach_m <= 0.0 || self.reach_m > 0.5 {
            return Err(format!("reach_m = {} not in (0, 0.5] (UR3e)", self.reach_m));
        }
        // The keep-out cannot be switched off: the arm must never work
        // inside its own column (the UR3e's base is 64 mm in radius).
        if self.keep_out_m < 0.05 || self.keep_out_m >= self.reach_m {
            return Err(format!(
                "keep_out_m = {} not in [0.05, reach_m) (the arm's own column)",
                self.keep_out_m
            ));
        }
        if self.max_speed_mps <= 0.0 || self.max_speed_mps > 0.25 {
            return Err(format!(
                "max_speed_mps = {} not in (0, 0.25] (collaborative limit near a person)",
                self.max_speed_mps
            ));
        }
        for (name, v) in [
            ("transit_speed_mps", self.transit_speed_mps),
            ("approach_speed_mps", self.approach_speed_mps),
            ("retract_speed_mps", self.retract_speed_mps),
        ] {
            if v <= 0.0 || v > self.max_speed_mps {
                return Err(format!("{name} = {v} not in (0, max_speed_mps]"));
            }
        }
        if self.max_accel_mps2 <= 0.0 || self.max_accel_mps2 > 2.0 {
            return Err(format!(
                "max_accel_mps2 = {} not in (0, 2]",
                self.max_accel_mps2
            ));
        }
        if self.cone_half_angle_rad <= 0.0 || self.cone_half_angle_rad > 45f64.to_radians() {
            return Err("cone_half_angle_rad not in (0, 45°]".into());
        }
        if self.max_contact_force_n <= 0.0 || self.max_contact_force_n > 0.5 * ISO_TS_15066_CHEST_N
        {
            return Err(format!(
                "max_contact_force_n = {} not in (0, 70] N (half the ISO/TS 15066 chest limit)",
                self.max_contact_force_n
            ));
        }
        if self.max_contact_travel_m <= 0.0 || self.max_contact_travel_m > 0.25 {
            return Err(format!(
                "max_contact_travel_m = {} not in (0, 0.25] m",
                self.max_contact_travel_m
            ));
        }
        Ok(())
    }
}
