"""Many calibrations at once on :mod:`dask.distributed`: a lab's archive of runs
(``stsi calibrate --batch DIR``) or a validation matrix.

By default the work runs on a :class:`distributed.LocalCluster` of worker processes on
this machine, bound to the loopback interface (127.0.0.1), one thread each; ``scheduler``
(``--scheduler ADDRESS``) sends it to a running cluster instead. dask is an optional
dependency (``pip install 'stsi-hil[batch]'``), imported only here, only when a batch runs
(it costs about a second to import and most commands never need it).

**Grouping.** Each data file of the folder is one test, except that files whose names
differ only by a trailing level suffix ``-L1``, ``-L2``… (``case-L1.csv``, ``case-L2.csv``)
are the levels of one test and are calibrated together, so amplitude dependence can be
seen.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from stsi_hil.calibration import calibrate, prepare_runs
from stsi_hil.calibration.report import write_report
from stsi_hil.datafiles import read_data
from stsi_hil.errors import ERRORS, InputDataError, ProfileError

__all__ = ["DATA_SUFFIXES", "group_files", "run_map", "calibrate_files"]

#: Files the batch reads from a folder.
DATA_SUFFIXES = (".csv", ".h5", ".hdf5", ".uff", ".unv")
_LEVEL = re.compile(r"^(?P<stem>.+)-L\d+$")


def group_files(folder: str | Path) -> dict[str, list[Path]]:
    """The tests in ``folder``: name -> its files (levels together), sorted.

    Raises
    ------
    InputDataError
        Not a folder, or no data file in it.
    """
    d = Path(folder)
    if not d.is_dir():
        raise InputDataError(f"--batch {d}: not a folder")
    groups: dict[str, list[Path]] = {}
    for p in sorted(d.iterdir()):
        if p.is_file() and p.suffix.lower() in DATA_SUFFIXES:
            m = _LEVEL.match(p.stem)
            groups.setdefault(m.group("stem") if m else p.stem, []).append(p)
    if not groups:
        raise InputDataError(
            f"--batch {d}: no data files ({', '.join(DATA_SUFFIXES)}) in the folder"
        )
    return groups


def _client(scheduler: str | None, workers: int):
    """A dask client: to ``scheduler``, or to a new loopback LocalCluster of ``workers``."""
    try:
        # optional and ~1 s to import: only a batch needs it
        from distributed import Client, LocalCluster
    except ImportError:
        raise ProfileError(
            "--batch needs dask.distributed: pip install 'stsi-hil[batch]' (or 'dask[distributed]')"
        ) from None
    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as err:
            raise ProfileError(f"--scheduler {scheduler}: cannot connect ({err})") from None
    cluster = LocalCluster(
        n_workers=max(1, int(workers)),
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=50,
    )
    return Client(cluster), cluster


def run_map(
    fn: Callable,
    items: Iterable,
    *,
    scheduler: str | None = None,
    workers: int = 1,
) -> Iterator[tuple[int, object, float]]:
    """Run ``fn(item)`` for every item on a dask cluster; yields (index, result, seconds of
    wall time since the start) in the order they finish.

    ``fn`` must be importable by the workers (a module-level function) and its items and
    results picklable. An exception inside ``fn`` is returned as its result (a dict with
    ``error``), so one bad input does not stop the batch.
    """
    items = list(items)
    client, cluster = _client(scheduler, workers)
    t0 = time.perf_counter()
    try:
        from distributed import as_completed  # optional and ~1 s, as in _client

        futures = client.map(_guarded, [fn] * len(items), items, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures):
            yield index[fut.key], fut.result(), time.perf_counter() - t0
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _guarded(fn, item):
    try:
        return fn(item)
    except Exception as err:  # reported per item; the batch goes on
        return {"error": f"{type(err).__name__}: {err}"}


def calibrate_files(job: dict) -> dict:
    """Calibrate one test of a batch (runs on a worker): ``job`` holds ``name``, ``files``
    and the calibration options; returns the calibration's JSON dict (with ``name``,
    ``files``, and ``report`` when a report folder was asked for), or ``error``."""
    t0 = time.perf_counter()
    try:
        items = []
        for f in job["files"]:
            items.extend(read_data(f))
        runs = prepare_runs(items, **job.get("prepare", {}))
        cal = calibrate(runs, **job.get("calibrate", {}))
    except ERRORS as err:
        return {"name": job["name"], "files": job["files"], "error": str(err)}
    d = cal.as_dict()
    if job.get("report"):
        d["files_written"] = write_report(cal, Path(job["report"]) / job["name"])
    d.update(name=job["name"], files=job["files"], worker_seconds=time.perf_counter() - t0)
    return d
