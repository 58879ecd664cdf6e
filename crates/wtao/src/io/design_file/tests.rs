//! The design file written and read back: keys, shapes, and what a reader refuses.

use std::path::{Path, PathBuf};

use faer::Mat;

use super::*;
use crate::io::fits::tests::{design, hdus};

fn params() -> LoopParams {
    LoopParams {
        gains: crate::control::law::Gains {
            alpha: 0.82,
            gamma_tweeter: 0.99,
            gamma_woofer: 0.995,
            gain_tweeter: 0.4,
            gain_woofer: 0.3,
        },
        beta: (-0.2f64).exp(),
        delay: 1,
        rate_hz: 1000.0,
    }
}

#[test]
fn design_round_trips_with_shapes_values_and_keys() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("design.fits");
    let d = design();
    write_hdus(
        &path,
        &params(),
        &[Key::str("PRESET", "shaneao", "system")],
        &hdus(&d),
    )
    .unwrap();
    let c = read(&path, &DESIGN_HDUS).unwrap();
    for (name, m) in &d.mats {
        assert_eq!(&c.matrix(name).unwrap(), m, "{name}");
        assert_eq!(c.image(name).unwrap().unit.as_deref(), Some("rad/m"));
    }
    let infl = c.image("INFL_T").unwrap();
    assert_eq!(infl.shape, [5, 4, 4]);
    assert_eq!(infl.data, d.infl_t);
    assert_eq!(
        c.image("pupil").unwrap().data,
        d.pupil,
        "names are case-insensitive"
    );
    let p = params();
    assert_eq!(c.key_f64("ALPHA").unwrap(), p.gains.alpha);
    assert_eq!(
        c.key_f64("BETA").unwrap(),
        p.beta,
        "floats round-trip exactly"
    );
    assert_eq!(c.key_f64("GAMMA").unwrap(), 0.99);
    assert_eq!(c.key_f64("GAIN").unwrap(), 0.4);
    assert_eq!(c.key_f64("GAIN_W").unwrap(), 0.3);
    assert_eq!(c.key_i64("DELAY").unwrap(), 1);
    assert_eq!(c.key_f64("RATE").unwrap(), 1000.0);
    assert_eq!(c.key_str("PRESET").unwrap(), "shaneao");
    assert_eq!(c.key_str("ORIGIN").unwrap(), "wtao");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "no temporary file left"
    );
}

#[test]
fn missing_hdu_is_named_with_what_the_file_has() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("design.fits");
    let d = design();
    let mut h = hdus(&d);
    h.remove(7); // RECON
    write_hdus(&path, &params(), &[], &h).unwrap();
    let e = read(&path, &DESIGN_HDUS).unwrap_err().to_string();
    assert!(
        e.contains("RECON: no such HDU") && e.contains("H_T (6 × 4)"),
        "{e}"
    );
    let e = fits::read_image(&path, "RECON").unwrap_err().to_string();
    assert!(e.contains("RECON") && e.contains("C_WT (2 × 4)"), "{e}");
}

#[test]
fn inconsistent_shapes_are_refused_naming_both_hdus() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("design.fits");
    let mut d = design();
    // C_WT with 3 woofer modes where H_W has 2.
    d.mats[6].1 = Mat::zeros(3, 4);
    write_hdus(&path, &params(), &[], &hdus(&d)).unwrap();
    let e = read(&path, &DESIGN_HDUS).unwrap_err().to_string();
    assert!(
        e.contains("C_WT") && e.contains("H_W") && e.contains("6 × 2") && e.contains("3 × 4"),
        "{e}"
    );
    // A 2-D influence matrix where a cube is expected.
    let d = design();
    let mut h = hdus(&d);
    h[8] = Hdu::array("INFL_T", &[5, 16], &d.infl_t, "m/m").unwrap();
    write_hdus(&path, &params(), &[], &h).unwrap();
    let e = read(&path, &[]).unwrap_err().to_string();
    assert!(
        e.contains("INFL_T") && e.contains("3 axes") && e.contains("5 × 16"),
        "{e}"
    );
}

/// The sample design file and mode cube of the astropy check
/// (`crates/wtao/tests/ref/check_fits.py`) read back with this module's reader as that script
/// expects astropy to read them: every matrix `M[i, j] = s + 100 i + j` with its offset `s`,
/// the cube `data[mode, y, x] = 100 mode + 10 y + x`. The files go to a temporary folder, or
/// to `$WTAO_FITS_SAMPLE` for the astropy run: `WTAO_FITS_SAMPLE=/tmp/x cargo test -p wtao
/// --lib sample_for_astropy` leaves `/tmp/x/design.fits` and `/tmp/x/modes.fits`.
#[test]
fn sample_for_astropy_reads_back_as_the_script_expects() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = std::env::var_os("WTAO_FITS_SAMPLE")
        .map_or_else(|| tmp.path().to_path_buf(), PathBuf::from);
    let d = design();
    let design_path = dir.join("design.fits");
    write_hdus(
        &design_path,
        &params(),
        &[Key::str("PRESET", "test", "system")],
        &hdus(&d),
    )
    .unwrap();
    let grid = 3;
    let modes = Mat::from_fn(grid * grid, 2, |p, m| {
        (100 * m + 10 * (p / grid) + p % grid) as f64
    });
    let modes_path = dir.join("modes.fits");
    fits::write_mode_cube(&modes_path, modes.as_ref(), grid, "m", &[]).unwrap();

    // The offsets of check_fits.py's SAMPLE_OFFSETS.
    let offsets = [
        ("H_T", 0.5),
        ("H_W", 0.25),
        ("A_T", 0.0),
        ("A_W", 0.0),
        ("M_T", 1.0),
        ("M_W", 1.0),
        ("C_WT", -1.0),
        ("RECON", 0.125),
    ];
    let c = read(&design_path, &DESIGN_HDUS).unwrap();
    assert_eq!(c.key_str("PRESET").unwrap(), "test");
    for (name, s) in offsets {
        let img = c.image(name).unwrap();
        let [r, cols] = img.shape[..] else {
            panic!("{name}: shape {:?}", img.shape);
        };
        for i in 0..r {
            for j in 0..cols {
                let want = s + (100 * i + j) as f64;
                assert_eq!(img.data[i * cols + j], want, "{name}[{i}, {j}]");
            }
        }
    }
    let cube = fits::read_image(&modes_path, "MODES").unwrap();
    assert_eq!(cube.shape, [2, grid, grid]);
    for m in 0..2 {
        for y in 0..grid {
            for x in 0..grid {
                let want = (100 * m + 10 * y + x) as f64;
                assert_eq!(
                    cube.data[(m * grid + y) * grid + x],
                    want,
                    "MODES[{m}, {y}, {x}]"
                );
            }
        }
    }
}

/// The parts of a small design with a 2 × 2-lenslet camera, its file written by [`write`].
fn written(dir: &Path) -> (PathBuf, Matrices, CameraTables) {
    let d = design();
    let m = |name: &str| d.mats.iter().find(|(n, _)| *n == name).unwrap().1.clone();
    let matrices = Matrices {
        a_t: m("A_T"),
        a_w: m("A_W"),
        h_t: m("H_T"),
        h_w: m("H_W"),
        recon: m("RECON"),
        m_t: m("M_T"),
        m_w: m("M_W"),
        c_wt: m("C_WT"),
    };
    let camera = CameraTables {
        lenslets: 2,
        pixels: 8,
        centroid: Centroid::Thresholded { fraction: 0.1 },
        valid: vec![0, 1, 3],
        calibration: vec![
            [[1.0, 0.0], [0.0, 1.0]],
            [[2.0, 0.5], [0.5, 2.0]],
            [[3.0; 2]; 2],
        ],
    };
    let grid_t = ActuatorGrid {
        side: 3,
        sites: vec![-1, 0, -1, 1, 2, 3, -1, 4, -1],
    };
    let grid_w = ActuatorGrid {
        side: 2,
        sites: vec![0, 1, 2, -1],
    };
    let pupil: Vec<bool> = d.pupil.iter().map(|&v| v > 0.0).collect();
    let path = dir.join("design.fits");
    write(
        &path,
        &DesignParts {
            params: &params(),
            matrices: &matrices,
            grid: 4,
            pupil: &pupil,
            diameter_m: 3.0,
            tweeter: MirrorPart {
                grid: &grid_t,
                stroke_m: 1.75e-6,
                influence: Some(&d.infl_t),
            },
            woofer: MirrorPart {
                grid: &grid_w,
                stroke_m: 1e-5,
                influence: None,
            },
            camera: Some(&camera),
            modal_gains: Some(&ModalGains {
                tweeter: vec![0.4, 0.3, 0.2, 0.1],
                woofer: vec![0.3, 0.25],
            }),
        },
    )
    .unwrap();
    (path, matrices, camera)
}

#[test]
fn written_design_reads_back_for_the_controller_and_the_camera() {
    let dir = tempfile::tempdir().unwrap();
    let (path, matrices, camera) = written(dir.path());
    let c = read_control(&path).unwrap();
    assert_eq!(c.matrices.recon, matrices.recon);
    assert_eq!(c.matrices.c_wt, matrices.c_wt);
    assert_eq!(c.gains, params().gains);
    assert_eq!(
        (c.beta, c.delay, c.rate_hz),
        (params().beta, 1, Some(1000.0))
    );
    assert_eq!(c.strokes_m, Some([1.75e-6, 1e-5]));
    let [t, w] = c.grids.unwrap();
    assert_eq!((t.side, w.sites), (3, vec![0, 1, 2, -1]));
    let g = c.modal_gains.unwrap();
    assert_eq!((g.tweeter.len(), g.woofer[1]), (4, 0.25));
    assert_eq!(read_camera(&path).unwrap(), camera);
    let all = read(&path, &[]).unwrap();
    assert!(all.image("INFL_T").is_ok() && all.image("INFL_W").is_err());
    assert_eq!(all.key_f64("DIAMETER").unwrap(), 3.0);
    assert_eq!(all.key_i64("NSLOPES").unwrap(), 6);
}

#[test]
fn retuned_design_keeps_every_other_key_and_hdu() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _, camera) = written(dir.path());
    let out = dir.path().join("tuned.fits");
    let mut gains = params().gains;
    gains.gain_tweeter = 0.5;
    gains.gain_woofer = 0.25;
    let modal = ModalGains {
        tweeter: vec![0.5, 0.45, 0.3, 0.2],
        woofer: vec![0.4, 0.35],
    };
    let retune = Retune {
        gains,
        identified_beta: 0.8,
        identified_delay: 1.0,
        gain_before: 0.4,
        modal_gains: Some(&modal),
    };
    write_retuned(&path, &out, &retune).unwrap();
    let c = read_control(&out).unwrap();
    assert_eq!(c.gains, gains);
    assert_eq!(c.strokes_m, Some([1.75e-6, 1e-5]));
    assert_eq!(c.modal_gains.as_ref(), Some(&modal));
    assert_eq!(read_camera(&out).unwrap(), camera);
    let all = read(&out, &[]).unwrap();
    assert_eq!(all.key_f64("ID_BETA").unwrap(), 0.8);
    // Retuned again to the scalar law: no per-mode gains left.
    let again = dir.path().join("again.fits");
    write_retuned(
        &out,
        &again,
        &Retune {
            modal_gains: None,
            ..retune
        },
    )
    .unwrap();
    assert_eq!(read_control(&again).unwrap().modal_gains, None);
    let all = read(&again, &[]).unwrap();
    assert!(all.image("GAIN_MODES_T").is_err() && all.image("ACTMAP_T").is_ok());
}

#[test]
fn modal_gains_of_the_wrong_length_or_half_given_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (path, ..) = written(dir.path());
    let bad = dir.path().join("bad.fits");
    let g = ModalGains {
        tweeter: vec![0.4; 3],
        woofer: vec![0.3; 2],
    };
    let retune = Retune {
        gains: params().gains,
        identified_beta: 0.8,
        identified_delay: 0.0,
        gain_before: 0.4,
        modal_gains: Some(&g),
    };
    write_retuned(&path, &bad, &retune).unwrap();
    let e = read_control(&bad).unwrap_err().to_string();
    assert!(e.contains("4 gains") && e.contains("tweeter"), "{e}");
    let half = dir.path().join("half.fits");
    fits::write(
        &half,
        &[],
        &[Hdu::array("GAIN_MODES_T", &[1], &[0.4], "").unwrap()],
    )
    .unwrap();
    let e = read_modal_gains(&half).unwrap_err().to_string();
    assert!(e.contains("GAIN_MODES_W"), "{e}");
}
