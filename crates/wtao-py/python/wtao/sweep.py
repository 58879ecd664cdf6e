"""Parameter sweeps of `wtao.simulate` as Dask tasks, on any `distributed` cluster."""

import inspect
import itertools

from ._native import WtaoError, simulate

#: The keyword arguments of `simulate` a grid or a base may set.
PARAMETERS = tuple(
    name for name in inspect.signature(simulate).parameters if name not in ("out", "aot")
)


def summary_row(summary):
    """A flat dict of a run's summary: nested dicts become `outer_inner` keys."""
    row = {}
    for key, value in summary.items():
        if isinstance(value, dict):
            for inner, v in value.items():
                row[f"{key}_{inner}"] = v
        else:
            row[key] = value
    return row


def _point(point, base):
    run = simulate(**{**base, **point})
    return {**point, **summary_row(run.summary)}


def sweep(grid, base=None, client=None, retries=2, workers=2):
    """Runs `simulate` for every combination of `grid` (parameter -> values) as one Dask task each.

    `base` holds the settings every point shares (e.g. `{"preset": "shaneao", "frames": 2000}`;
    each run uses one thread unless `base` says otherwise). The tasks run on `client` (a
    `distributed.Client`, or a scheduler address such as "tcp://host:8786"), or on a local cluster
    of `workers` processes started and closed here. A task that raises is retried `retries` times;
    a worker that dies has its tasks rescheduled by the scheduler. Returns a pandas DataFrame, one
    row per point in grid order: the point's parameters, then the summary's fields.
    """
    import distributed
    import pandas as pd

    grid = dict(grid)
    base = dict(base or {})
    for where, keys in (("grid", grid), ("base", base)):
        for key in keys:
            if key not in PARAMETERS:
                raise WtaoError(
                    f"{where} key {key!r} is not allowed: must be one of {', '.join(PARAMETERS)}"
                )
    for key, values in grid.items():
        if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
            raise WtaoError(f"grid[{key!r}] = {values!r} is not allowed: must be a list of values")
    if "all" in list(grid.get("strategy", [])) + [base.get("strategy")]:
        raise WtaoError("strategy = 'all' is not allowed in a sweep: list the strategies in the grid")
    base.setdefault("threads", 1)
    keys = list(grid)
    points = [dict(zip(keys, values)) for values in itertools.product(*(list(grid[k]) for k in keys))]
    cluster = None
    own = client is None or isinstance(client, str)
    if client is None:
        cluster = distributed.LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = distributed.Client(cluster)
    elif isinstance(client, str):
        client = distributed.Client(client)
    try:
        futures = client.map(_point, points, base=base, retries=retries, pure=False)
        rows = client.gather(futures)
    finally:
        if own:
            client.close()
        if cluster is not None:
            cluster.close()
    return pd.DataFrame(rows)
