"""wtao.sweep on a local two-worker Dask cluster."""

import os
import signal
import threading
import time

import pytest

import wtao


def test_sweep_runs_every_point_on_two_workers(small):
    grid = {"r0": [0.08, 0.16], "strategy": ["woofer-tweeter", "tweeter-only"]}
    df = wtao.sweep(grid, base={"config": str(small), "frames": 200})
    assert len(df) == 4
    assert list(df[["r0", "strategy"]].itertuples(index=False, name=None)) == [
        (0.08, "woofer-tweeter"), (0.08, "tweeter-only"), (0.16, "woofer-tweeter"), (0.16, "tweeter-only")
    ]
    for col in ("residual_rms_nm", "strehl_psf", "woofer_shared_variance_fraction", "frames"):
        assert col in df.columns
    one = wtao.simulate(config=small, frames=200, r0=0.16, strategy="tweeter-only", threads=1).summary
    row = df[(df.r0 == 0.16) & (df.strategy == "tweeter-only")].iloc[0]
    assert row.residual_rms_nm == one["residual_rms_nm"]
    assert row.strehl_psf == one["strehl"]["psf"]
    # Worse seeing, larger residual; the woofer takes the shared modes only when it is used.
    wt = df[df.strategy == "woofer-tweeter"].set_index("r0")
    assert wt.residual_rms_nm[0.08] > wt.residual_rms_nm[0.16]
    assert (df[df.strategy == "tweeter-only"].woofer_shared_variance_fraction == 0).all()


def test_sweep_survives_a_worker_dying(small):
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None)
    client = distributed.Client(cluster)
    try:
        result = {}
        grid = {"seed": list(range(1, 7))}
        t = threading.Thread(
            target=lambda: result.update(df=wtao.sweep(grid, base={"config": str(small), "frames": 300}, client=client))
        )
        t.start()
        # Kill one worker's process as soon as it is working on a point.
        victim = None
        while victim is None and t.is_alive():
            busy = [w for w, tasks in client.processing().items() if tasks]
            victim = busy[0] if busy else None
            time.sleep(0.05)
        assert victim is not None, "no task ever started"
        pid = client.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)
        t.join()
        df = result["df"]
        assert sorted(df.seed) == list(range(1, 7))
        assert df.residual_rms_nm.notna().all()
    finally:
        client.close()
        cluster.close()


def test_sweep_refuses_unknown_parameters():
    with pytest.raises(wtao.WtaoError, match="grid key 'r_0' is not allowed"):
        wtao.sweep({"r_0": [0.1]})
    with pytest.raises(wtao.WtaoError, match="must be a list"):
        wtao.sweep({"r0": 0.1})
    with pytest.raises(wtao.WtaoError, match="'all' is not allowed"):
        wtao.sweep({"strategy": ["all"]})
