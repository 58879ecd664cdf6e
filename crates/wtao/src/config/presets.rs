//! Built-in system descriptions, embedded in the binary from `crates/wtao/presets/NAME.toml`.
//!
//! - `shaneao`: ShaneAO-like on the Lick 3-m: 32 × 32 MEMS tweeter, 52-actuator woofer (8 × 8 minus
//!   corners), 16 × 16 Shack-Hartmann, 1 kHz, woofer τ = 5 ms (β ≈ 0.82). Each value cites its source.
//! - `shaneao-8x`: the same with ShaneAO's low-order 8 × 8 sensor.
//! - `elt-like`: 39 m, 80 × 80 tweeter, 20 × 20 woofer, 80 × 80 sensor, for scaling.
//!
//! ```
//! let cfg = wtao::config::presets::get("shaneao").unwrap();
//! assert_eq!(cfg.tweeter.actuator_count(), 1024);
//! assert_eq!(cfg.woofer.actuator_count(), 52);
//! assert!(wtao::config::presets::toml("shaneao").unwrap().contains("[tweeter]"));
//! ```

use crate::config::SystemConfig;
use crate::{Error, Result};

const PRESETS: [(&str, &str); 3] = [
    ("shaneao", include_str!("../../presets/shaneao.toml")),
    ("shaneao-8x", include_str!("../../presets/shaneao-8x.toml")),
    ("elt-like", include_str!("../../presets/elt-like.toml")),
];

/// The names of the built-in presets, in a fixed order.
pub fn names() -> Vec<&'static str> {
    PRESETS.iter().map(|(n, _)| *n).collect()
}

/// The TOML text of a preset, comments and citations included (what `wtao presets --show NAME` prints).
pub fn toml(name: &str) -> Result<&'static str> {
    PRESETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, t)| *t)
        .ok_or_else(|| {
            Error::invalid(
                "preset",
                name,
                format!("is not a preset; available: {}", names().join(", ")),
            )
        })
}

/// A preset, parsed and validated (errors name the preset as the file).
pub fn get(name: &str) -> Result<SystemConfig> {
    SystemConfig::from_toml_str(toml(name)?, &format!("preset {name}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_parses_and_validates() {
        assert_eq!(names(), ["shaneao", "shaneao-8x", "elt-like"]);
        for name in names() {
            let cfg = get(name).unwrap_or_else(|e| panic!("{e}"));
            assert!(!cfg.description.is_empty(), "{name} has a description");
        }
    }

    #[test]
    fn shown_text_round_trips_through_the_parser() {
        for name in names() {
            let shown = toml(name).unwrap();
            let a = SystemConfig::from_toml_str(shown, "shown.toml").unwrap();
            // Written out by the serialiser and read again, the same system.
            let b = SystemConfig::from_toml_str(&a.to_toml().unwrap(), "again.toml").unwrap();
            assert_eq!(a, b, "{name}");
            assert_eq!(a, get(name).unwrap());
        }
    }

    #[test]
    fn shaneao_matches_the_paper() {
        let cfg = get("shaneao").unwrap();
        assert_eq!(cfg.tweeter.actuator_count(), 1024);
        assert_eq!(cfg.woofer.actuator_count(), 52);
        assert_eq!(cfg.sensor.subapertures_across, 16);
        let p = cfg.control_params();
        assert_eq!(p.rate_hz, 1000.0);
        assert!((p.beta - 0.82).abs() < 0.005, "β = {}", p.beta);
        assert!(cfg.telescope.obstruction_m > 0.0);
        assert_eq!(cfg.pupil.grid, 128);
        // The pupil fills the MEMS active aperture, (32 − 1) pitches.
        assert!((31.0 * cfg.tweeter.pitch_m - cfg.telescope.diameter_m).abs() < 1e-5);
        let low = get("shaneao-8x").unwrap();
        assert_eq!(low.sensor.subapertures_across, 8);
        assert_eq!(low.tweeter, cfg.tweeter);
        assert_eq!(low.woofer, cfg.woofer);
    }

    #[test]
    fn elt_like_is_sized_for_scaling() {
        let cfg = get("elt-like").unwrap();
        assert!((cfg.telescope.diameter_m - 40.0).abs() < 2.0);
        assert_eq!(cfg.tweeter.layout.side(), 80);
        assert_eq!(cfg.woofer.layout.side(), 20);
        assert_eq!(cfg.sensor.subapertures_across, 80);
        assert_eq!(cfg.pupil.grid, 3 * 80);
    }

    #[test]
    fn unknown_name_lists_the_presets() {
        let e = get("keck").unwrap_err().to_string();
        assert!(
            e.contains("keck") && e.contains("shaneao, shaneao-8x, elt-like"),
            "{e}"
        );
    }
}
