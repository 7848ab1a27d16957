"""Certification profiles (``profiles/certification/*.toml``) and running them.

A certification profile is a sequence of steps, each a test profile run through the
:class:`~stsi_hil.controller.Controller` (pre-flight before anything is armed, an HDF5 run
log per step), and a list of criteria read from the steps' data. A step that errors
(pre-flight refusal, device error) is recorded with its message and its criteria are
``NOT RUN``; the sequence then goes on or stops (``on_error``). The schema is documented in
docs/certification.md::

    [certification]
    name = "nbut"
    table = "nbut"                    # the device must run this table
    device = "sim:nbut?specimen=nbut-sdof"   # default --device (optional)
    on_error = "continue"             # or "stop" (default for every step)
    extends = "other"                 # optional: inherit steps and criteria

    [[step]]
    name = "specimen-random"
    test = "nbut-random-frf"          # test profile name, or a path relative to this file
    specimen = "nbut-rigid-20t"       # optional; simulated devices only (swaps the specimen)
    [step.signal]                     # overrides of the test profile's [signal]
    duration = { value = 16, unit = "s" }

    [[criterion]]
    name = "bandwidth"
    kind = "bandwidth_3db"
    step = "specimen-random"
    minimum = { value = 3.5, unit = "Hz" }
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.errors import DriverError
from drivers.registry import open_device, parse_url
from stsi_hil import __version__
from stsi_hil.certification.criteria import (
    NOT_RUN,
    PASS,
    Criterion,
    Outcome,
    StepData,
    read_criterion,
)
from stsi_hil.controller import Controller, abort_on_signals, system_for_device
from stsi_hil.errors import ERRORS, ProfileError
from stsi_hil.measure import run_frf
from stsi_hil.runlog import free_run_path, read_run
from stsi_hil.safety import State
from stsi_hil.testprofile import (
    FRF_KEYS,
    TestProfile,
    check_test,
    load_test_profile,
    read_signal,
)
from stsi_physics.schema import (
    check_sections,
    declare,
    read_section,
    read_tables,
    read_toml,
    resolve,
)

__all__ = [
    "CertificationProfile",
    "Step",
    "StepResult",
    "CertificationResult",
    "load_certification",
    "run_certification",
]


@dataclass
class Step:
    name: str
    test: str
    specimen: str | None = None
    on_error: str = "continue"
    signal: dict = field(default_factory=dict)  # raw TOML quantities
    description: str = ""
    frf: dict = field(default_factory=dict)  # raw TOML quantities (resolution, f_min, f_max)


@dataclass
class CertificationProfile:
    name: str
    path: Path
    steps: list[Step]
    criteria: list[Criterion]
    table: str | None = None
    specimen: str | None = None
    device: str | None = None
    description: str = ""
    text: str = ""


@dataclass
class StepResult:
    """One step: ``status`` COMPLETE, TRIPPED, ABORTED, ERROR or NOT RUN."""

    name: str
    test: str
    status: str
    run_file: str | None = None
    message: str = ""
    device: str = ""
    specimen: str | None = None
    summary: dict = field(default_factory=dict)
    data: StepData | None = None
    seconds: float = 0.0

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "test": self.test,
            "status": self.status,
            "run_file": self.run_file,
            "message": self.message,
            "device": self.device,
            "specimen": self.specimen,
            "seconds": round(self.seconds, 3),
            "trips": self.summary.get("trips", []),
            "samples": self.summary.get("samples"),
        }


@dataclass
class CertificationResult:
    """The whole run; ``verdict`` is PASS, FAIL or ERROR (a step could not be run)."""

    profile: CertificationProfile
    device: str
    table: str
    specimen: str | None
    steps: list[StepResult]
    outcomes: list[Outcome]
    started_utc: str
    finished_utc: str
    software_version: str

    @property
    def verdict(self) -> str:
        if any(s.status == "ERROR" for s in self.steps):
            return "ERROR"
        if all(o.outcome == PASS for o in self.outcomes) and all(
            s.status == "COMPLETE" for s in self.steps
        ):
            return PASS
        return "FAIL"

    @property
    def exit_status(self) -> int:
        return {PASS: 0, "FAIL": 1}.get(self.verdict, 2)

    def as_dict(self) -> dict:
        return {
            "profile": self.profile.name,
            "profile_file": str(self.profile.path),
            "verdict": self.verdict,
            "software_version": self.software_version,
            "table": self.table,
            "specimen": self.specimen,
            "device": self.device,
            "started_utc": self.started_utc,
            "finished_utc": self.finished_utc,
            "steps": [s.as_dict() for s in self.steps],
            "criteria": [o.as_dict() for o in self.outcomes],
            "counts": {
                k: sum(o.outcome == k for o in self.outcomes) for k in (PASS, "FAIL", NOT_RUN)
            },
        }


# ------------------------------------------------------------------ loading
_HEAD = declare("""
    name         name             optional  profile name (default: the file stem)
    description  text             optional  what it certifies
    table        path             optional  the table the device must run
    specimen     path             optional  the specimen mounted
    device       text             optional  default --device
    on_error     continue|stop    optional  after a step error: continue or stop (every step's default)
    extends      path             optional  certification profile to inherit steps and criteria from
""")
STEP_KEYS = declare("""
    name         name           required  unique step name (part of its run log's name)
    test         path           required  test profile name, or a path relative to this file
    specimen     path           optional  specimen to mount (simulated devices only)
    on_error     continue|stop  optional  after an error in this step: continue or stop
    signal       table          optional  overrides of the test profile's [signal]
    frf          table          optional  overrides of the test profile's [frf] resolution, f_min, f_max
    description  text           optional  what the step is for
""")
_STEP_FRF = {k: FRF_KEYS[k] for k in ("resolution", "f_min", "f_max")}


def _parent(path: Path, head: dict, seen: tuple) -> CertificationProfile | None:
    if "extends" not in head:
        return None
    ref = head["extends"]
    cand = path.parent / f"{ref}.toml"
    try:
        return load_certification(cand if cand.is_file() else ref, seen + (path.resolve(),))
    except ProfileError as err:
        raise ProfileError(f"{path}: [certification] extends {ref!r}: {err}") from None


def _steps(path: Path, data: dict, on_error: str) -> list[Step]:
    steps = []
    for i, raw in enumerate(read_tables(path, "[[step]]", data.get("step"))):
        where = f"[[step]] #{i + 1}"
        v = read_section(path, where, raw, STEP_KEYS)
        test = v["test"]
        if test.endswith(".toml") or "/" in test:
            if not (path.parent / test).is_file():
                raise ProfileError(f"{path}: {where}: test profile {test!r} not found")
            test = str(path.parent / test)
        steps.append(
            Step(
                v["name"],
                test,
                v.get("specimen"),
                v.get("on_error", on_error),
                dict(v.get("signal", {})),
                v.get("description", ""),
                dict(v.get("frf", {})),
            )
        )
    return steps


def load_certification(name_or_path: str | Path, _seen: tuple = ()) -> CertificationProfile:
    """Load and check a certification profile (steps resolve, criteria name known steps).

    Raises
    ------
    ProfileError
        One line naming the file, entry and key.
    """
    path = resolve(name_or_path, "certification", "certification")
    if path.resolve() in _seen:
        raise ProfileError(f"{path}: 'extends' forms a cycle")
    data, text = read_toml(path)
    check_sections(path, data, ("certification", "step", "criterion"))
    head = read_section(path, "[certification]", data.get("certification", {}), _HEAD)
    parent = _parent(path, head, _seen)
    steps = _steps(path, data, head.get("on_error", "continue")) or (parent.steps if parent else [])
    names = [s.name for s in steps]
    if len(set(names)) != len(names):
        raise ProfileError(f"{path}: step names must be unique, got {names}")
    if not steps:
        raise ProfileError(f"{path}: no [[step]] entries")
    crits = [
        read_criterion(path, i, raw, names)
        for i, raw in enumerate(read_tables(path, "[[criterion]]", data.get("criterion")))
    ]
    if parent is not None and not crits:
        crits = parent.criteria
    cn = [c.name for c in crits]
    if len(set(cn)) != len(cn):
        raise ProfileError(f"{path}: criterion names must be unique")
    base = parent or CertificationProfile("", path, [], [])
    cp = CertificationProfile(
        name=head.get("name", path.stem),
        path=path,
        steps=steps,
        criteria=crits,
        table=head.get("table", base.table),
        specimen=head.get("specimen", base.specimen),
        device=head.get("device", base.device),
        description=head.get("description", base.description),
        text=text,
    )
    for s in cp.steps:  # every step's test profile and overrides must load now, not mid-run
        _test_profile(cp, s)
    return cp


def _test_profile(cp: CertificationProfile, step: Step) -> TestProfile:
    """The step's test profile with the step's [signal] and [frf] overrides."""
    try:
        tp = load_test_profile(step.test)
    except ProfileError as err:
        raise ProfileError(f"{cp.path}: step {step.name!r}: {err}") from None
    where = f"step {step.name!r}"
    sig = read_signal(cp.path, f"{where} [signal]", step.signal, tp.kind, required=False)
    if "record" in sig:  # a file next to the certification profile
        cand = cp.path.parent / sig["record"]
        sig["record"] = str(cand) if cand.is_file() else sig["record"]
    frf = read_section(cp.path, f"{where} [frf]", step.frf, _STEP_FRF)
    merged = dataclasses.replace(tp, signal={**tp.signal, **sig}, frf={**tp.frf, **frf})
    check_test(merged, cp.path, f"{where} ")
    return merged


# ------------------------------------------------------------------ running
def _step_url(url: str, specimen: str | None) -> str:
    """The device URL for a step: ``specimen`` swapped in on a simulated device."""
    if specimen is None:
        return url
    if parse_url(url).scheme != "sim":
        raise ProfileError(
            f"step needs specimen {specimen!r} mounted; only simulated devices can swap specimens"
        )
    base, _, query = url.partition("?")
    opts = [o for o in query.split("&") if o and not o.startswith("specimen=")]
    return base + "?" + "&".join([f"specimen={specimen}", *opts])


def _step_data(record, drive: np.ndarray, tp, fs: float) -> StepData:
    ch = record.channels
    idx = np.nonzero(ch["state"] == float(State.RUNNING))[0]
    n = min(idx.size, drive.size)
    sl = slice(idx[0], idx[0] + n)
    offset = ch["reference"][idx[0]] - drive[0]  # the profile runs about where the table stood
    d = StepData(
        time=ch["time"][sl] - ch["time"][idx[0]],
        reference=ch["reference"][sl] - offset,
        displacement=ch["table_displacement"][sl] - offset,
        acceleration=ch["table_acceleration"][sl],
        fs=fs,
    )
    method = tp.frf.get(
        "method", "welch" if tp.kind in ("random", "multisine", "sine_sweep") else "none"
    )
    if method != "none":
        d.frf = run_frf(record)
    if tp.kind == "sine_dwell":
        d.sine_frequency = tp.signal["frequency"]
        dur = tp.signal["duration"]
        ramp = tp.signal.get("ramp_in", min(2.0 / d.sine_frequency, 0.1 * dur))
        d.steady = (ramp + 0.5, dur - ramp)
    return d


def run_certification(
    cp: CertificationProfile,
    *,
    device_url: str,
    run_dir: str | Path,
    table: str | None = None,
    specimen: str | None = None,
    overrides=(),
    progress=None,
) -> CertificationResult:
    """Run every step on the device and evaluate every criterion.

    Parameters
    ----------
    cp : CertificationProfile
    device_url : str
        The device (a ``sim:`` URL names its table and specimen).
    run_dir : str or Path
        Folder for the steps' HDF5 run logs (created; files are never overwritten).
    table, specimen : str, optional
        Table and specimen profiles for hardware URLs.
    overrides : sequence of str
        ``NAME=VALUE`` parameter overrides (as ``stsi run --set``).
    progress : callable, optional
        Called with one line of text per step (the CLI prints it to stderr).

    Raises
    ------
    ProfileError
        Before any step: the device runs another table than the profile names.
    """
    say = progress or (lambda _msg: None)
    p0 = system_for_device(device_url, table, specimen, list(overrides))
    if cp.table and p0.table_name != cp.table:
        raise ProfileError(
            f"{cp.path}: profile is for table {cp.table!r}, device {device_url!r} runs {p0.table_name!r}"
        )
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    results: list[StepResult] = []
    stop = None
    for i, step in enumerate(cp.steps):
        sr = StepResult(
            step.name, Path(step.test).stem, NOT_RUN, specimen=step.specimen or p0.specimen_name
        )
        results.append(sr)
        if stop is not None:
            sr.message = f"not run: step {stop!r} errored and the profile says stop"
            continue
        t0 = time.monotonic()
        try:
            _run_step(cp, i, step, sr, device_url, run_dir, table, specimen, list(overrides))
        except (*ERRORS, DriverError) as err:
            sr.status, sr.message = "ERROR", str(err)
        except (OSError, RuntimeError, ValueError, ArithmeticError) as err:
            # recorded like any step error: the sequence and its report go on
            sr.status, sr.message = "ERROR", f"{type(err).__name__}: {err}"
        sr.seconds = time.monotonic() - t0
        say(
            f"step {i + 1}/{len(cp.steps)} {step.name}: {sr.status}"
            + (f" ({sr.message})" if sr.message else "")
        )
        if sr.status == "ERROR" and step.on_error == "stop":
            stop = step.name
    return CertificationResult(
        profile=cp,
        device=device_url,
        table=p0.table_name,
        specimen=p0.specimen_name,
        steps=results,
        outcomes=_outcomes(cp, results),
        started_utc=started,
        finished_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        software_version=__version__,
    )


def _outcomes(cp: CertificationProfile, results: list[StepResult]) -> list[Outcome]:
    """Every criterion on its step's data, NOT RUN where the step measured nothing."""
    by_name = {s.name: s for s in results}
    outcomes = []
    for c in cp.criteria:
        s = by_name[c.step]
        if s.data is None:
            outcomes.append(c.not_run(f"step {s.name!r} {s.status}: {s.message or s.status}"))
        else:
            outcomes.append(c.evaluate(s.data))
    return outcomes


def _run_step(
    cp, i: int, step: Step, sr: StepResult, device_url, run_dir, table, specimen, overrides
):
    """Run one step on its device into a new run log; fill in ``sr``."""
    url = _step_url(device_url, step.specimen)
    sr.device = url
    p = system_for_device(url, table, step.specimen or specimen, overrides)
    sr.specimen = p.specimen_name
    tp = _test_profile(cp, step)
    fs = tp.loop_rate()
    exc = tp.reference(fs)
    run_path = free_run_path(run_dir, f"{i + 1:02d}-{step.name}")
    meta = {
        **exc.meta,
        "certification": cp.name,
        "certification_step": step.name,
        "signal": dict(tp.signal),
    }
    with open_device(url) as dev:
        c = Controller(
            dev,
            p,
            tp,
            run_path=run_path,
            reference=exc.displacement,
            reference_meta=meta,
            device_url=url,
        )
        with abort_on_signals(c):
            summary = c.run().as_dict()
    sr.run_file, sr.summary, sr.status = str(run_path), summary, summary["state"]
    if sr.status == "COMPLETE":
        sr.data = _step_data(read_run(run_path), exc.displacement, tp, fs)
    else:
        sr.message = "; ".join(summary["trips"]) or summary["state"]
