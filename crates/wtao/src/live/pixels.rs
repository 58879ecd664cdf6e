//! Camera frames to slopes for a live loop (`wtao run --input pixels`): the design's
//! Shack-Hartmann camera (its `WFS_SUBAPS` and `WFS_CALIB` HDUs), dark and flat, the design's
//! centroid, and its per-subaperture calibration.
//!
//! **Frame.** One 2-D image of the lenslet array, (n_sub·n) × (n_sub·n) pixels for n_sub
//! lenslets of n × n pixels across: lenslet (i, j), i along x, has the block of columns
//! i·n … i·n + n − 1 and rows j·n … j·n + n − 1, its pixel (0, 0) at the most negative angles,
//! as [`crate::sensing::diffractive::DiffractiveShackHartmann::spots`] orders each block.
//! Blocks of lenslets outside the valid set are not read. A pixel reads
//! (raw − dark) / flat; then each valid block gives a centroid c (pixels from the lenslet's axis,
//! by [`Centroider`]) and the slopes (s_x, s_y) = M_j c, M_j the design's calibration, all x
//! then all y as the reconstructor takes them. A block whose centroid is undefined (no light)
//! gives zero slopes. Nothing allocates per frame.

use std::path::Path;

use crate::design::Design;
use crate::io::design_file::{self, CameraTables};
use crate::io::fits;
use crate::sensing::diffractive::{Centroid, Centroider, DiffractiveShackHartmann};
use crate::{Error, Result};

/// The design's camera and the buffers of one frame; see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct Camera {
    n_sub: usize,
    n_pix: usize,
    /// Lenslet index (row-major, y outer) of each valid subaperture, in slope order.
    valid: Vec<usize>,
    calibration: Vec<[[f64; 2]; 2]>,
    centroider: Centroider,
    method: Centroid,
    dark: Option<Vec<f32>>,
    flat: Option<Vec<f32>>,
    frame: Vec<f32>,
    block: Vec<f64>,
}

impl Camera {
    /// The camera of a design: the TOML's `[sensor.lenslets]` (or its defaults) on the design's
    /// Shack-Hartmann, calibrated as the diffractive sensor calibrates itself.
    pub fn of(design: &Design) -> Result<Camera> {
        let lenslets = crate::simulation::lenslets(
            &design.config.sensor.lenslets.clone().unwrap_or_default(),
            design,
        )?;
        let wfs = DiffractiveShackHartmann::new(&design.sensor, &design.pupil, lenslets)?;
        Ok(Self::build(
            design.sensor.n_sub(),
            lenslets.pixels_per_subaperture,
            design.sensor.valid_subapertures().to_vec(),
            wfs.calibration().to_vec(),
            lenslets.centroid,
        ))
    }

    fn build(
        n_sub: usize,
        n_pix: usize,
        valid: Vec<usize>,
        calibration: Vec<[[f64; 2]; 2]>,
        method: Centroid,
    ) -> Camera {
        let width = n_sub * n_pix;
        Camera {
            n_sub,
            n_pix,
            valid,
            calibration,
            centroider: Centroider::new(n_pix, method),
            method,
            dark: None,
            flat: None,
            frame: vec![0.0; width * width],
            block: vec![0.0; n_pix * n_pix],
        }
    }

    /// The camera's tables, as the design file holds them.
    pub fn tables(&self) -> CameraTables {
        CameraTables {
            lenslets: self.n_sub,
            pixels: self.n_pix,
            centroid: self.method,
            valid: self.valid.clone(),
            calibration: self.calibration.clone(),
        }
    }

    /// Pixels per lenslet side.
    pub fn pixels(&self) -> usize {
        self.n_pix
    }

    /// The centroid estimator.
    pub fn method(&self) -> Centroid {
        self.method
    }

    /// The camera of a design file ([`design_file::read_camera`]: `WFS_SUBAPS` and `WFS_CALIB`);
    /// refused, naming the HDU, if the file lacks them.
    pub fn from_design_file(path: &Path) -> Result<Camera> {
        let t = design_file::read_camera(path)?;
        Ok(Self::build(
            t.lenslets,
            t.pixels,
            t.valid,
            t.calibration,
            t.centroid,
        ))
    }

    /// Pixels across the frame (n_sub · n).
    pub fn width(&self) -> usize {
        self.n_sub * self.n_pix
    }

    /// Slopes per frame (2 per valid subaperture).
    pub fn slopes(&self) -> usize {
        2 * self.valid.len()
    }

    /// Reads a dark (`flat` false) or flat frame from the first image of a FITS file: width ×
    /// width, finite, a flat > 0 everywhere. `flag` names the option in errors.
    pub fn load_calibration_frame(&mut self, path: &Path, flat: bool, flag: &str) -> Result<()> {
        let image = fits::read(path)?
            .images
            .into_iter()
            .find(|i| !i.data.is_empty())
            .ok_or_else(|| Error::Fits {
                path: path.to_path_buf(),
                hdu: "file".into(),
                problem: "no image".into(),
            })?;
        let w = self.width();
        if image.shape != [w, w] {
            return Err(Error::invalid(
                flag,
                format!("{} ({:?})", path.display(), image.shape),
                format!("must be a {w} x {w} image, the camera frame of this design"),
            ));
        }
        let ok = |v: f64| v.is_finite() && (!flat || v > 0.0);
        if let Some(v) = image.data.iter().find(|&&v| !ok(v)) {
            return Err(Error::invalid(
                flag,
                format!("{} (a pixel {v})", path.display()),
                if flat {
                    "must be finite and > 0 everywhere"
                } else {
                    "must be finite everywhere"
                },
            ));
        }
        let values = image.data.iter().map(|&v| v as f32).collect();
        if flat {
            self.flat = Some(values);
        } else {
            self.dark = Some(values);
        }
        Ok(())
    }

    /// The frame buffer to read a camera frame into (width² pixels, row-major).
    pub fn frame_mut(&mut self) -> &mut [f32] {
        &mut self.frame
    }

    /// The slopes of the frame in [`Camera::frame_mut`] into `out` (its dark and flat applied).
    pub fn measure(&mut self, out: &mut [f32]) -> Result<()> {
        let n_valid = self.valid.len();
        if out.len() != 2 * n_valid {
            return Err(Error::shape("camera slopes", 2 * n_valid, out.len()));
        }
        let (n, w) = (self.n_pix, self.width());
        for (j, &k) in self.valid.iter().enumerate() {
            let (bx, by) = ((k % self.n_sub) * n, (k / self.n_sub) * n);
            for y in 0..n {
                let row = (by + y) * w + bx;
                for x in 0..n {
                    let mut v = self.frame[row + x];
                    if let Some(d) = &self.dark {
                        v -= d[row + x];
                    }
                    if let Some(f) = &self.flat {
                        v /= f[row + x];
                    }
                    self.block[y * n + x] = f64::from(v);
                }
            }
            let [cx, cy] = self.centroider.centroid(&self.block).unwrap_or([0.0, 0.0]);
            let m = &self.calibration[j];
            out[j] = (m[0][0] * cx + m[0][1] * cy) as f32;
            out[n_valid + j] = (m[1][0] * cx + m[1][1] * cy) as f32;
        }
        Ok(())
    }

    /// Places spot blocks (n_valid × n × n, slope order, as the diffractive sensor gives them)
    /// into the frame buffer (zero outside the valid lenslets) and returns it: the bench's side
    /// of the layout.
    pub fn place(&mut self, spots: &[f32]) -> &[f32] {
        let (n, w) = (self.n_pix, self.width());
        self.frame.fill(0.0);
        for (j, &k) in self.valid.iter().enumerate() {
            let (bx, by) = ((k % self.n_sub) * n, (k / self.n_sub) * n);
            for y in 0..n {
                let src = &spots[(j * n + y) * n..(j * n + y + 1) * n];
                self.frame[(by + y) * w + bx..(by + y) * w + bx + n].copy_from_slice(src);
            }
        }
        &self.frame
    }
}
