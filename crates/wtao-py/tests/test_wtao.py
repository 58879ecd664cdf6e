"""The Python API against the `wtao` command: same system, same numbers, same messages."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
from astropy.io import fits

import wtao


def test_version_presets_and_their_toml_are_the_cli_s(cli):
    assert wtao.__version__ == "0.1.0"
    listing = cli("presets").stdout
    assert wtao.presets() == ["shaneao", "shaneao-8x", "elt-like"]
    for name in wtao.presets():
        assert name in listing
    assert wtao.preset_toml("shaneao") == cli("presets", "--show", "shaneao").stdout
    with pytest.raises(wtao.WtaoError, match="preset = nope is not allowed"):
        wtao.preset_toml("nope")


def test_design_arrays_are_design_fits(shaneao, tmp_path):
    d = shaneao
    shapes = {
        "h_t": (392, 196),
        "h_w": (392, 31),
        "a_t": (1024, 196),
        "a_w": (52, 31),
        "m_t": (196, 196),
        "m_w": (31, 31),
        "c_wt": (31, 196),
        "recon": (196, 392),
    }
    path = tmp_path / "design.fits"
    assert d.write_fits(path) == []
    with fits.open(path) as f:
        for name, shape in shapes.items():
            a = getattr(d, name)
            assert a.shape == shape, name
            assert a.dtype == np.float64
            np.testing.assert_array_equal(a, f[name.upper()].data, err_msg=name)
        assert f[0].header["GAIN"] == 0.4
    with pytest.raises(wtao.WtaoError, match="path"):
        d.write_fits(tmp_path / "no" / "such" / "d.fits")


def test_report_is_what_wtao_design_prints(shaneao, cli, tmp_path):
    printed = cli("design", "--preset", "shaneao", "--out", tmp_path / "d.fits").stdout
    r = shaneao.report
    assert (r["valid_subapertures"], r["slopes"]) == (196, 392)
    assert (r["tweeter"]["actuators"], r["tweeter"]["illuminated_actuators"]) == (1024, 892)
    assert (r["tweeter"]["modes"], r["woofer"]["modes"]) == (196, 31)
    med, mx = r["woofer_fit_error"]
    assert f"relative RMS fit error median {med:.4f}, max {mx:.4f}" in printed
    assert f"H_t: condition number {r['condition_h_t']:.1f}; H_w: {r['condition_h_w']:.1f}" in printed
    c = r["closed_loop"]
    assert f"full T of {c['states']} states" in printed
    assert f"controllable {c['controllable_spectral_radius']:.6f} → stable" in printed
    assert r["warnings"] == []
    assert [s for s, _ in r["stage_seconds"]][0] == "pupil, mirrors, sensor"


def test_design_stability_is_the_cli_json(shaneao, cli):
    want = json.loads(cli("stability", "--preset", "shaneao", "--json").stdout)
    got = shaneao.stability()
    assert got["system"] == want["system"] == "preset shaneao"
    assert got["stable"] is want["stable"] is True
    for part in ("full", "shared", "isolated"):
        for key in ("spectral_radius", "controllable_spectral_radius"):
            assert got[part][key] == pytest.approx(want[part][key], rel=1e-9), (part, key)
        assert len(got[part]["eigenvalues"]) == len(want[part]["eigenvalues"])
    assert got["parameters"] == want["parameters"]


def test_stability_is_the_cli_json_and_refuses_bad_parameters(cli):
    want = json.loads(cli("stability", "--delay", "1", "--gamma", "0.99", "--gain", "1.2", "--json").stdout)
    got = wtao.stability(delay=1, gamma=0.99, gain=1.2)
    assert got == want
    assert got["stable"] is False
    assert wtao.stability() == json.loads(cli("stability", "--json").stdout)
    for kwargs, name in [({"alpha": 1.5}, "alpha"), ({"gain": 5}, "gain"), ({"rate": -1}, "rate")]:
        with pytest.raises(wtao.WtaoError, match=name):
            wtao.stability(**kwargs)


def test_from_toml_and_from_file_build_the_same_system(shaneao, small, tmp_path):
    text = wtao.preset_toml("shaneao")
    again = wtao.Design.from_toml(text, "shaneao.toml")
    np.testing.assert_array_equal(again.recon, shaneao.recon)
    path = tmp_path / "my.toml"
    path.write_text(text)
    assert wtao.Design.from_file(path).label == str(path)
    s = wtao.Design.from_file(small)
    assert s.h_t.shape == (2 * s.report["valid_subapertures"], s.report["tweeter"]["modes"])
    bad = text.replace("grid = 128", "gird = 128")
    with pytest.raises(wtao.WtaoError, match="gird"):
        wtao.Design.from_toml(bad, "bad.toml")
    with pytest.raises(ValueError, match="no-such.toml"):
        wtao.Design.from_file(tmp_path / "no-such.toml")


def test_controller_steps_the_law(shaneao):
    d = shaneao
    c = wtao.Controller(d)
    assert c.shape == (392, 1024, 52)
    rng = np.random.default_rng(1)
    s = (rng.standard_normal(392) * 1e-7).astype(np.float32)
    t, w = c.step(s)
    assert (t.dtype, w.dtype, t.shape, w.shape) == (np.float32, np.float32, (1024,), (52,))
    # From rest: a_t = −g A_t H_t† s and a_w = −g_w A_w M_w C_wt H_t† s (eqs. tweeterState, wooferState).
    g = 0.4
    np.testing.assert_allclose(t, -g * d.a_t @ (d.recon @ s), rtol=1e-3, atol=1e-6 * np.abs(t).max())
    ww = -g * d.a_w @ (d.m_w @ d.c_wt @ (d.recon @ s))
    np.testing.assert_allclose(w, ww, rtol=1e-3, atol=1e-6 * np.abs(w).max())
    t64, _ = c.step(s.astype(np.float64))
    assert c.counters["frames"] == 2
    s[3] = np.nan
    t_held, _ = c.step(s)
    np.testing.assert_array_equal(t_held, t64)
    assert c.counters["rejected"] == 1 and c.counters["last_rejected"]
    c.reset()
    assert c.counters["frames"] == 3, "reset keeps the counters"
    t0, w0 = c.step(np.zeros(392, np.float32))
    assert not t0.any() and not w0.any()
    with pytest.raises(wtao.WtaoError, match="expected 392, found 3"):
        c.step(np.zeros(3, np.float32))
    with pytest.raises(wtao.WtaoError, match="1-D"):
        c.step(np.zeros((2, 196)))
    with pytest.raises(wtao.WtaoError, match="strategy"):
        wtao.Controller(d, strategy="fast")


SUMMARY_TIMINGS = ("frames_per_second", "stage_us_per_frame")


def test_simulate_gives_the_cli_s_numbers_and_report(small, cli, tmp_path):
    a, b = tmp_path / "cli", tmp_path / "py"
    want = json.loads(cli("simulate", "--config", small, "--frames", 300, "--seed", 5, "--json", "--out", a).stdout)
    run = wtao.simulate(config=small, frames=300, seed=5, out=b)
    got = run.summary
    for key in want:
        if key not in SUMMARY_TIMINGS:
            assert got[key] == want[key], key
    assert run.frames["frame"].shape == (300,)
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    assert {"residual.png", "stroke.png", "shared_psd.png", "psf.png", "fighting.png", "commands.png"} <= {
        p.name for p in b.iterdir()
    }
    assert (a / "frames.csv").read_text() == (b / "frames.csv").read_text()
    assert json.loads((b / "summary.json").read_text())["residual_rms_nm"] == want["residual_rms_nm"]
    csv = np.genfromtxt(a / "frames.csv", delimiter=",", names=True)
    for name in csv.dtype.names:
        np.testing.assert_allclose(run.frames[name], csv[name], atol=1e-4, err_msg=name)
    with fits.open(a / "telemetry.fits") as fa, fits.open(b / "telemetry.fits") as fb:
        for col in ("SLOPES", "TWEETER", "WOOFER"):
            np.testing.assert_array_equal(fa[1].data[col], fb[1].data[col])
        with fits.open(a / "psf.fits") as pa, fits.open(b / "psf.fits") as pb:
            np.testing.assert_array_equal(pa["PSF"].data, pb["PSF"].data)


def test_simulate_with_f16_storage_keeps_the_cli_s_numbers(small, cli, tmp_path):
    want = json.loads(
        cli("simulate", "--config", small, "--frames", 300, "--precision", "f16", "--json", "--out", tmp_path).stdout
    )
    got = wtao.simulate(config=small, frames=300, precision="f16").summary
    assert got["residual_rms_nm"] == want["residual_rms_nm"]
    f32 = wtao.simulate(config=small, frames=300).summary
    assert abs(got["residual_rms_nm"] / f32["residual_rms_nm"] - 1) < 0.01


def test_simulate_every_strategy(small, tmp_path):
    runs = wtao.simulate(config=small, frames=200, strategy="all", out=tmp_path)
    assert [r.summary["strategy"] for r in runs] == [
        "woofer-tweeter", "tweeter-only", "naive-split", "static-split", "open-loop"
    ]
    assert all((tmp_path / r.summary["strategy"] / "summary.json").is_file() for r in runs)


def test_simulate_refuses_bad_input_with_the_cli_s_messages(small, cli, tmp_path):
    msg = cli("simulate", "--config", small, "--strategy", "fast", "--out", tmp_path, check=False).stderr
    with pytest.raises(wtao.WtaoError) as e:
        wtao.simulate(config=small, strategy="fast")
    assert str(e.value) in msg
    for kwargs, needle in [
        ({"r0": -1.0}, "r0 = -1 is not allowed"),
        ({"wind": float("nan")}, "wind"),
        ({"frames": 0}, "frames = 0 is not allowed"),
        ({"gain": 5.0}, "gain"),
        ({"preset": "shaneao"}, "give one of them"),
        ({"aot": tmp_path / "no" / "a.fits"}, "aot"),
        ({"strategy": "all", "aot": tmp_path / "a.fits"}, "one strategy"),
        ({"threads": 0}, "threads"),
        ({"precision": "f64"}, "precision = f64 is not allowed: must be f32, f16, i16 or bf16"),
    ]:
        with pytest.raises(wtao.WtaoError, match=needle):
            wtao.simulate(**{"config": small, "frames": 20, **kwargs})
    assert not (tmp_path / "a.fits").exists()


def test_aot_file_is_read_by_aotpy_with_no_issue_and_holds_the_telemetry(small, tmp_path):
    import warnings

    import aotpy
    from aotpy.io.fits._file import AOTFITSErrorLevel, AOTFITSFile

    path = tmp_path / "run.aot.fits"
    wtao.simulate(config=small, frames=250, out=tmp_path, aot=path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        f = AOTFITSFile.from_file(
            path, log_level=AOTFITSErrorLevel.PEDANTIC, exception_level=AOTFITSErrorLevel.PEDANTIC
        )
    assert f.issue_manager.error == {}
    assert [str(w.message) for w in caught] == []
    s = aotpy.AOSystem.read_from_file(path)
    assert s.ao_mode == "SCAO" and s.name == str(small)
    with fits.open(tmp_path / "telemetry.fits") as t:
        rows = t[1].data
        sensor = s.wavefront_sensors[0]
        assert sensor.measurements.data.shape == (250, 2, rows["SLOPES"].shape[1] // 2)
        np.testing.assert_array_equal(sensor.measurements.data.reshape(250, -1), rows["SLOPES"])
        tweeter, woofer = s.loops
        assert tweeter.commanded_corrector.uid == "tweeter" and woofer.commanded_corrector.uid == "woofer"
        np.testing.assert_array_equal(tweeter.commands.data, rows["TWEETER"])
        np.testing.assert_array_equal(woofer.commands.data, rows["WOOFER"])
        assert list(tweeter.time.frame_numbers) == list(range(250))
    assert tweeter.framerate == 1000.0 and tweeter.delay == 1.0
    np.testing.assert_array_equal(tweeter.time_filter_num.data, [[0.4]])
    np.testing.assert_array_equal(tweeter.time_filter_den.data, [[1.0, -0.99]])
    assert s.atmosphere_params[0].r0 == [0.1]
    assert s.wavefront_correctors[1].tfz_den == pytest.approx([1.0, -np.exp(-1 / 5)])
    d = wtao.Design.from_file(small)
    np.testing.assert_allclose(
        tweeter.control_matrix.data.reshape(d.a_t.shape[0], -1), -(d.a_t @ d.recon), rtol=1e-5, atol=1e-9
    )


def test_long_calls_release_the_gil_and_stop_on_ctrl_c(small):
    ticks = []
    done = threading.Event()

    def count():
        while not done.is_set():
            ticks.append(1)
            time.sleep(0.001)

    counter = threading.Thread(target=count)
    counter.start()
    try:
        wtao.simulate(config=small, frames=400, threads=1)
    finally:
        done.set()
        counter.join()
    assert len(ticks) > 10, "Python threads did not run while wtao worked"

    main = threading.get_ident()
    timer = threading.Timer(1.0, lambda: signal.pthread_kill(main, signal.SIGINT))
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        wtao.simulate(config=small, frames=10_000_000, threads=1)
    timer.join()


def test_identify_is_the_cli_json(small, cli, tmp_path):
    run = tmp_path / "run"
    wtao.simulate(config=small, frames=1000, out=run)
    tel = run / "telemetry.fits"
    want = json.loads(cli("identify", tel, "--config", small, "--json").stdout)
    got = wtao.identify(tel, wtao.Design.from_file(small))
    assert got == want
    assert abs(got["plant"]["tau_s"] - 0.005) < 0.05 * 0.005
    assert got["gains"]["suggested"][0] > 0
    with pytest.raises(wtao.WtaoError, match="missing.fits"):
        wtao.identify(tmp_path / "missing.fits", wtao.Design.from_file(small))
