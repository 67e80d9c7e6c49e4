//! Typed configuration (`config/pleura.toml`), validated before anything
//! else runs. Every field has a documented default; invalid values are
//! rejected, never clamped.

use serde::{Deserialize, Serialize};

use crate::method::{Gates, LocalizeOptions, Mode, RatioSet, SurfaceOptions};

/// `[localize]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LocalizeConfig {
    /// `default` (pleura's method) or `paper` (the published method).
    pub mode: Mode,
    /// Ratios file (JSON or TOML: `T1 = [r1, r2]` …); empty = the reference's defaults.
    pub ratios_file: String,
    /// Worker threads; 0 = one per core.
    pub threads: usize,
    pub gates: Gates,
    pub surface: SurfaceOptions,
}

impl Default for LocalizeConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Default,
            ratios_file: String::new(),
            threads: 0,
            gates: Gates::default(),
            surface: SurfaceOptions::default(),
        }
    }
}

/// The whole file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PleuraConfig {
    pub localize: LocalizeConfig,
    /// `pleura synth`: synthetic subjects, cell and sensor models.
    pub synth: crate::synth::SynthConfig,
}

impl PleuraConfig {
    /// Parse TOML text and validate it.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let cfg: Self = config::Config::builder()
            .add_source(config::File::from_str(text, config::FileFormat::Toml))
            .build()
            .and_then(config::Config::try_deserialize)
            .map_err(|e| e.to_string())?;
        cfg.options(RatioSet::REFERENCE_DEFAULT)?;
        cfg.synth.validate().map_err(|e| format!("[synth]: {e}"))?;
        Ok(cfg)
    }

    /// Localization options from this config and the given ratios.
    pub fn options(&self, ratios: RatioSet) -> Result<LocalizeOptions, String> {
        let mut o = LocalizeOptions::new(self.localize.mode);
        o.ratios = ratios;
        o.gates = self.localize.gates;
        o.surface = self.localize.surface;
        if self.localize.threads > 0 {
            o.threads = self.localize.threads;
        }
        o.validate()?;
        Ok(o)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_parses() {
        let text = include_str!("../config/pleura.toml");
        let cfg = PleuraConfig::from_toml(text).expect("valid");
        assert_eq!(cfg.localize.mode, Mode::Default);
        // The shipped file documents the defaults: every value equal.
        assert_eq!(cfg, PleuraConfig::default());
    }

    #[test]
    fn partial_sections_keep_the_other_defaults() {
        // Regression: a [localize.surface.tsdf] section with one key used to
        // fail with "missing field voxel_m".
        let cfg = PleuraConfig::from_toml("[localize.surface.tsdf]\nsdf_trunc_m = 0.03\n")
            .expect("valid");
        let t = cfg.localize.surface.tsdf;
        assert!((t.sdf_trunc_m - 0.03).abs() < 1e-12);
        assert_eq!(t.block_resolution, 16);
        assert!((t.voxel_m - 1.0 / 512.0).abs() < 1e-15);
    }

    #[test]
    fn bad_values_are_rejected_not_clamped() {
        for bad in [
            "[localize]\nmode = \"fast\"\n",
            "[localize.gates]\nmin_confidence = 1.5\n",
            "[localize.surface]\ndownsample_m = 0.0\n",
            "[localize]\nunknown_key = 1\n",
            "[localize.surface.tsdf]\nvoxel_m = -1.0\n",
            "[synth.population]\nheight_m = [1.9, 1.5]\n",
            "[synth]\ndefault_pose_model = \"nosuch\"\n",
            "[synth.depth_noise]\nbaseline_m = 0.0\n",
            "[synth]\ndefault_pose_model = \"a\"\n[[synth.pose_models]]\nkey = \"a\"\nlabel = \"x\"\nquality = 0.1\nshared_fraction = 0.5\nside_hip_miss = 0.0\nside_hip_swap = 0.0\n[[synth.pose_models]]\nkey = \"a\"\nlabel = \"y\"\nquality = 0.2\nshared_fraction = 0.5\nside_hip_miss = 0.0\nside_hip_swap = 0.0\n",
        ] {
            assert!(PleuraConfig::from_toml(bad).is_err(), "accepted: {bad}");
        }
    }
}
