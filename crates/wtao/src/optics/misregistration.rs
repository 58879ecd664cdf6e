//! Misregistration: a mirror's actuator grid as the lenslet grid sees it, against its model.
//!
//! A mirror imaged on the pupil sits shifted, rotated and scaled with respect to where the
//! design put it. An actuator at model position p (metres on the pupil, about its centre, the
//! optical axis) is seen at
//!
//! ```text
//! p' = m R(θ) p + pitch · (dx, dy),      R(θ) = [cos θ  −sin θ; sin θ  cos θ],
//! ```
//!
//! scaled by the magnification m and rotated by θ (counter-clockwise, x towards y) about the
//! pupil centre, then shifted by (dx, dy) actuator pitches. Its influence function, imaged with
//! it, is m times as wide. [`Misregistration::apply`] is this transform, the one place it is
//! written; [`super::mirror::Mirror::on_bench`] builds a mirror's influence functions under it,
//! and [`BenchFaults`] carries what a software bench (`wtao simulate --misregister`, `--dead`)
//! does differently from its model.

use crate::design::Which;
use crate::{Error, Result};

/// Largest shift accepted, in actuator pitches.
pub const MAX_SHIFT_PITCHES: f64 = 100.0;

/// Magnifications accepted.
pub const MAGNIFICATION_RANGE: (f64, f64) = (0.5, 2.0);

/// Shift, rotation and magnification of a mirror on the pupil; see the
/// [module documentation](self).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Misregistration {
    /// Shift along x, actuator pitches.
    pub dx: f64,
    /// Shift along y, actuator pitches.
    pub dy: f64,
    /// Rotation about the pupil centre, degrees, counter-clockwise.
    pub rotation_deg: f64,
    /// Magnification (1: none).
    pub magnification: f64,
}

impl Default for Misregistration {
    fn default() -> Self {
        Misregistration::NONE
    }
}

impl std::fmt::Display for Misregistration {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "dx {} pitch, dy {} pitch, rotation {}°, magnification {}",
            self.dx, self.dy, self.rotation_deg, self.magnification
        )
    }
}

impl Misregistration {
    /// The model's own registration.
    pub const NONE: Misregistration = Misregistration {
        dx: 0.0,
        dy: 0.0,
        rotation_deg: 0.0,
        magnification: 1.0,
    };

    /// Whether this moves nothing.
    pub fn is_identity(&self) -> bool {
        *self == Misregistration::NONE
    }

    /// p' = m R(θ) p + pitch (dx, dy) for each of `positions` (metres about the pupil centre).
    pub fn apply(&self, positions: &[[f64; 2]], pitch: f64) -> Vec<[f64; 2]> {
        let (s, c) = self.rotation_deg.to_radians().sin_cos();
        let m = self.magnification;
        let (tx, ty) = (self.dx * pitch, self.dy * pitch);
        positions
            .iter()
            .map(|&[x, y]| [m * (c * x - s * y) + tx, m * (s * x + c * y) + ty])
            .collect()
    }

    /// Parses `MIRROR:DX:DY:ROT:MAG` (`flag` names the option in errors): MIRROR `tweeter` or
    /// `woofer`, DX and DY in actuator pitches (|·| ≤ [`MAX_SHIFT_PITCHES`]), ROT in degrees
    /// ([−180, 180]), MAG in [`MAGNIFICATION_RANGE`].
    pub fn parse(flag: &str, text: &str) -> Result<(Which, Misregistration)> {
        let form = "must be MIRROR:DX:DY:ROT:MAG (MIRROR tweeter or woofer; DX, DY in the \
                    mirror's actuator pitches; ROT in degrees; MAG a scale, 1 for none), e.g. \
                    tweeter:0.5:0:2:1";
        let parts: Vec<&str> = text.split(':').map(str::trim).collect();
        let [mirror, rest @ ..] = &parts[..] else {
            return Err(Error::invalid(flag, text, form));
        };
        let which = parse_mirror(flag, text, mirror)?;
        let v: Vec<f64> = rest
            .iter()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| Error::invalid(flag, text, form))?;
        let [dx, dy, rotation_deg, magnification] = v[..] else {
            return Err(Error::invalid(flag, text, form));
        };
        if !(dx.abs() <= MAX_SHIFT_PITCHES && dy.abs() <= MAX_SHIFT_PITCHES) {
            return Err(Error::invalid(
                flag,
                text,
                format!("its shifts DX, DY must be within ±{MAX_SHIFT_PITCHES} actuator pitches"),
            ));
        }
        if rotation_deg.is_nan() || rotation_deg.abs() > 180.0 {
            return Err(Error::invalid(
                flag,
                text,
                "its rotation ROT must be in [-180, 180] degrees",
            ));
        }
        let (lo, hi) = MAGNIFICATION_RANGE;
        if !(magnification >= lo && magnification <= hi) {
            return Err(Error::invalid(
                flag,
                text,
                format!("its magnification MAG must be in [{lo}, {hi}] (1 for none)"),
            ));
        }
        Ok((
            which,
            Misregistration {
                dx,
                dy,
                rotation_deg,
                magnification,
            },
        ))
    }
}

fn parse_mirror(flag: &str, text: &str, mirror: &str) -> Result<Which> {
    match mirror {
        "tweeter" => Ok(Which::Tweeter),
        "woofer" => Ok(Which::Woofer),
        other => Err(Error::invalid(
            flag,
            text,
            format!("its mirror `{other}` must be tweeter or woofer"),
        )),
    }
}

/// What one simulated mirror does differently from its model.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct MirrorFaults {
    /// Where its actuators really are.
    pub misregistration: Misregistration,
    /// Actuators that give no surface, ascending.
    pub dead: Vec<usize>,
}

impl MirrorFaults {
    /// Whether the mirror is its model.
    pub fn is_none(&self) -> bool {
        self.misregistration.is_identity() && self.dead.is_empty()
    }
}

/// What a software bench does differently from its model, per mirror (`wtao simulate
/// --misregister`, `--dead`): applied to the simulated mirrors' surfaces only, never to the
/// controller's design.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct BenchFaults {
    /// The tweeter's.
    pub tweeter: MirrorFaults,
    /// The woofer's.
    pub woofer: MirrorFaults,
}

impl BenchFaults {
    /// Whether the bench is its model.
    pub fn is_none(&self) -> bool {
        self.tweeter.is_none() && self.woofer.is_none()
    }

    /// Parses the `--misregister MIRROR:DX:DY:ROT:MAG` values (at most one per mirror) and the
    /// `--dead MIRROR:i,j,…` values (indices below `actuators` = [tweeter, woofer]; repeated
    /// flags for one mirror add up).
    pub fn parse(misregister: &[String], dead: &[String], actuators: [usize; 2]) -> Result<Self> {
        let mut faults = BenchFaults::default();
        let mut seen = [false; 2];
        for text in misregister {
            let (which, m) = Misregistration::parse("--misregister", text)?;
            let i = which as usize;
            if std::mem::replace(&mut seen[i], true) {
                return Err(Error::invalid(
                    "--misregister",
                    text,
                    format!("gives the {} a second time: one per mirror", name(which)),
                ));
            }
            faults.mirror_mut(which).misregistration = m;
        }
        let form = "must be MIRROR:i,j,… (MIRROR tweeter or woofer, actuator indices), e.g. \
                    tweeter:100,205";
        for text in dead {
            let Some((mirror, list)) = text.split_once(':') else {
                return Err(Error::invalid("--dead", text, form));
            };
            let which = parse_mirror("--dead", text, mirror.trim())?;
            let n = actuators[which as usize];
            let mut indices = Vec::new();
            for t in list.split(',') {
                let i: usize = t
                    .trim()
                    .parse()
                    .map_err(|_| Error::invalid("--dead", text, form))?;
                if i >= n {
                    return Err(Error::invalid(
                        "--dead",
                        text,
                        format!(
                            "actuator {i} is out of range: the {} has {n} actuators (0 to {})",
                            name(which),
                            n.saturating_sub(1)
                        ),
                    ));
                }
                indices.push(i);
            }
            let d = &mut faults.mirror_mut(which).dead;
            d.extend(indices);
            d.sort_unstable();
            d.dedup();
        }
        Ok(faults)
    }

    /// The faults of mirror `which`.
    pub fn mirror(&self, which: Which) -> &MirrorFaults {
        match which {
            Which::Tweeter => &self.tweeter,
            Which::Woofer => &self.woofer,
        }
    }

    fn mirror_mut(&mut self, which: Which) -> &mut MirrorFaults {
        match which {
            Which::Tweeter => &mut self.tweeter,
            Which::Woofer => &mut self.woofer,
        }
    }
}

fn name(which: Which) -> &'static str {
    match which {
        Which::Tweeter => "tweeter",
        Which::Woofer => "woofer",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_transform_shifts_rotates_and_scales_about_the_centre() {
        let m = Misregistration {
            dx: 0.5,
            dy: -1.0,
            rotation_deg: 90.0,
            magnification: 2.0,
        };
        let p = m.apply(&[[1.0, 0.0], [0.0, 0.0]], 0.2);
        // (1, 0) → scaled (2, 0) → rotated (0, 2) → shifted (0.1, 1.8).
        assert!((p[0][0] - 0.1).abs() < 1e-12 && (p[0][1] - 1.8).abs() < 1e-12);
        assert!((p[1][0] - 0.1).abs() < 1e-12 && (p[1][1] + 0.2).abs() < 1e-12);
        assert!(Misregistration::NONE.is_identity());
        assert_eq!(
            Misregistration::NONE.apply(&[[0.3, -0.7]], 1.0),
            vec![[0.3, -0.7]]
        );
    }

    #[test]
    fn flags_parse_and_bad_values_name_the_flag_and_what_is_allowed() {
        let f = BenchFaults::parse(
            &["tweeter:0.5:0:2:1".into(), "woofer:0.25:0:0:1".into()],
            &["tweeter:5,3".into(), "tweeter:3,7".into()],
            [144, 25],
        )
        .unwrap();
        assert_eq!(f.tweeter.misregistration.dx, 0.5);
        assert_eq!(f.tweeter.misregistration.rotation_deg, 2.0);
        assert_eq!(f.woofer.misregistration.dx, 0.25);
        assert_eq!(f.tweeter.dead, vec![3, 5, 7]);
        assert!(f.woofer.dead.is_empty());
        for (m, d, says) in [
            (vec!["mirror:0:0:0:1"], vec![], "must be tweeter or woofer"),
            (vec!["tweeter:0:0:0"], vec![], "MIRROR:DX:DY:ROT:MAG"),
            (vec!["tweeter:x:0:0:1"], vec![], "MIRROR:DX:DY:ROT:MAG"),
            (vec!["tweeter:0:0:0:0"], vec![], "magnification"),
            (vec!["tweeter:0:0:400:1"], vec![], "rotation"),
            (vec!["tweeter:1e9:0:0:1"], vec![], "shifts"),
            (
                vec!["tweeter:0:0:0:1", "tweeter:1:0:0:1"],
                vec![],
                "second time",
            ),
            (
                vec![],
                vec!["woofer:25"],
                "actuator 25 is out of range: the woofer has 25",
            ),
            (vec![], vec!["woofer"], "MIRROR:i,j"),
            (vec![], vec!["woofer:1,a"], "MIRROR:i,j"),
        ] {
            let m: Vec<String> = m.into_iter().map(String::from).collect();
            let d: Vec<String> = d.into_iter().map(String::from).collect();
            let e = BenchFaults::parse(&m, &d, [144, 25])
                .unwrap_err()
                .to_string();
            assert!(e.contains(says) && e.starts_with("--"), "{e}");
        }
    }
}
