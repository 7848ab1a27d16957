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
    decision_rule = "simple"          # or "guard_band" (ILAC-G8 §4.2.1 / §4.2.2)
    coherence_floor = 0.5             # FRF lines below it are masked

    [report]                          # the lab's facts for the report (or CLI flags)
    laboratory = "…"
    operator = "…"
    approver = "…"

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
import datetime
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.errors import DriverError
from drivers.registry import open_device, parse_url
from stsi_hil import __version__
from stsi_hil.certification import trace
from stsi_hil.certification.criteria import (
    DECISION_RULES,
    FAIL,
    NOT_RUN,
    PASS,
    Criterion,
    Judgement,
    Outcome,
    StepData,
    read_criterion,
)
from stsi_hil.controller import Controller, abort_on_signals, system_for_device
from stsi_hil.errors import ERRORS, ProfileError
from stsi_hil.measure import run_frf
from stsi_hil.runlog import free_run_path, read_run
from stsi_hil.testprofile import (
    FRF_KEYS,
    TestProfile,
    check_test,
    load_test_profile,
    read_signal,
)
from stsi_physics.profiles import load_table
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
    decision_rule: str = "simple"
    coherence_floor: float = 0.5
    #: the [report] section: laboratory, address, location, customer, operator, approver…
    report: dict = field(default_factory=dict)
    #: this file and the ones it extends
    files: list[Path] = field(default_factory=list)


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
    #: what the device reported about itself, and whether it is simulated
    identity: dict = field(default_factory=dict)
    simulated: tuple[bool, str] = (False, "")
    #: the step's inputs besides the certification profile (test profile, record, run log)
    inputs: list = field(default_factory=list)
    #: peak |load pressure| (Pa) of the running part, a test condition
    peak_load_pressure: float | None = None

    def as_dict(self, base: Path | None = None) -> dict:
        return {
            "name": self.name,
            "test": self.test,
            "status": self.status,
            "run_file": trace.display_path(self.run_file, base) if self.run_file else None,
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
    #: the traceability facts (:mod:`~stsi_hil.certification.trace`), paths still absolute
    trace: dict = field(default_factory=dict)
    inputs: list = field(default_factory=list)

    @property
    def transducers_ok(self) -> bool:
        return all(t["outcome"] != FAIL for t in self.trace.get("transducers", []))

    @property
    def verdict(self) -> str:
        if any(s.status == "ERROR" for s in self.steps):
            return "ERROR"
        if (
            all(o.outcome == PASS for o in self.outcomes)
            and all(s.status == "COMPLETE" for s in self.steps)
            and self.transducers_ok
        ):
            return PASS
        return "FAIL"

    @property
    def exit_status(self) -> int:
        return {PASS: 0, "FAIL": 1}.get(self.verdict, 2)

    def as_dict(self, base: Path | None = None) -> dict:
        """The result as JSON-ready data (docs/certification.md, the report schema); paths
        relative to ``base`` (the report folder) or as :func:`~stsi_hil.certification.
        trace.display_path` shows them."""
        t = dict(self.trace)
        t["inputs"] = [f.as_dict(base) for f in self.inputs]
        t["device"] = dict(t.get("device", {}))
        return {
            "schema": REPORT_SCHEMA,
            "report_id": t.get("report_id"),
            "simulated": bool(t.get("device", {}).get("simulated")),
            "profile": self.profile.name,
            "profile_file": trace.display_path(self.profile.path, base),
            "verdict": self.verdict,
            "software_version": self.software_version,
            "table": self.table,
            "specimen": self.specimen,
            "device": self.device,
            "started_utc": self.started_utc,
            "finished_utc": self.finished_utc,
            "steps": [s.as_dict(base) for s in self.steps],
            "criteria": [o.as_dict() for o in self.outcomes],
            "counts": {
                k: sum(o.outcome == k for o in self.outcomes) for k in (PASS, "FAIL", NOT_RUN)
            },
            "within_uncertainty": [o.name for o in self.outcomes if o.within_uncertainty],
            "traceability": t,
        }


#: the JSON report's schema: name and version (docs/certification.md; report.schema.json)
REPORT_SCHEMA = {"name": "stsi-hil certification report", "version": "1.0"}


# ------------------------------------------------------------------ loading
_HEAD = declare("""
    name         name             optional  profile name (default: the file stem)
    description  text             optional  what it certifies
    table        path             optional  the table the device must run
    specimen     path             optional  the specimen mounted
    device       text             optional  default --device
    on_error     continue|stop    optional  after a step error: continue or stop (every step's default)
    extends      path             optional  certification profile to inherit steps and criteria from
    decision_rule  simple|guard_band  optional  how measured values are judged against limits (ILAC-G8)
    coherence_floor  in:1         optional  FRF lines with a lower coherence are masked (default 0.5)
""")
#: the lab's facts for the report (ISO/IEC 17025 §7.8.2.1); flags override them
REPORT_KEYS = declare("""
    title       text  optional  report title (default "Shake-table certification test report")
    laboratory  text  optional  name of the laboratory
    address     text  optional  address of the laboratory
    location    text  optional  where the test was performed
    customer    text  optional  name and contact of the customer
    item        text  optional  the item tested: description and identification
    method      text  optional  the method, with the edition of any standard it follows
    operator    text  optional  who ran the test
    approver    text  optional  who authorizes the report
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
    check_sections(path, data, ("certification", "step", "criterion", "report"))
    head = read_section(path, "[certification]", data.get("certification", {}), _HEAD)
    report = read_section(path, "[report]", data.get("report", {}), REPORT_KEYS)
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
        decision_rule=head.get("decision_rule", base.decision_rule if parent else "simple"),
        coherence_floor=head.get("coherence_floor", base.coherence_floor if parent else 0.5),
        report={**base.report, **report},
        files=[path, *base.files] if parent else [path],
    )
    if not 0 <= cp.coherence_floor < 1:
        raise ProfileError(f"{path}: [certification] coherence_floor must be in [0, 1)")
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
    sl = record.running()
    part = record.running_part(min(sl.stop - sl.start, drive.size))  # about where it started
    d = StepData(
        time=part.time,
        reference=part.reference,
        displacement=part.table_displacement,
        acceleration=part.table_acceleration,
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


def _transducer_uncertainty(tab, *, simulated: bool) -> dict[str, float]:
    """Each channel's Type B transducer uncertainty, relative: the table profile's
    ``calibration_uncertainty`` (%) / 100 / 2; none for a simulator."""
    sensitivity = {}
    if not simulated:  # a simulator's channels are exact: no Type B transducer component
        for t in tab.transducers:
            if "calibration_uncertainty" in t:
                sensitivity[t["channel"]] = t["calibration_uncertainty"] / 100 / 2
    return sensitivity


def _run_steps(cp, p0, device_url, run_dir, table, specimen, overrides, say) -> list:
    """Run the profile's steps in order; a step's error is recorded in its result and the
    sequence goes on, unless the step says stop (the rest are then not run)."""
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
    return results


def _report_trace(cp, facts: dict, device_url: str, sim, results, tab, test_date) -> dict:
    """The report's traceability: its id, laboratory words, software, device (simulated or
    not, identity), transducers and their calibration status, conditions, decision rule."""
    tds = trace.transducer_status(tab.transducers, test_date, sim[0])
    return {
        "report_id": trace.report_id(cp.name, facts),
        "title": facts["report"].get("title", "Shake-table certification test report"),
        **{k: facts["report"].get(k) for k in REPORT_KEYS if k != "title"},
        "test_date": test_date.isoformat(),
        "software": facts["software"],
        "device": {
            "url": device_url,
            "simulated": sim[0],
            "simulated_reason": sim[1],
            "identity": next((s.identity for s in results if s.identity), {}),
        },
        "transducers": tds,
        "transducer_source": trace.display_path(tab.path, None),
        "conditions": _conditions(tab, results),
        "decision_rule": {
            "name": cp.decision_rule,
            "text": DECISION_RULES[cp.decision_rule][0],
            "reference": DECISION_RULES[cp.decision_rule][1],
            "coherence_floor": cp.coherence_floor,
        },
    }


def run_certification(
    cp: CertificationProfile,
    *,
    device_url: str,
    run_dir: str | Path,
    table: str | None = None,
    specimen: str | None = None,
    overrides=(),
    progress=None,
    report: dict | None = None,
    test_date: datetime.date | None = None,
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
    report : dict, optional
        Lab facts (``laboratory``, ``operator``, ``approver``…) over the profile's [report].
    test_date : datetime.date, optional
        The date the transducers' calibration is checked against (default: the start, UTC).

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
    results = _run_steps(cp, p0, device_url, run_dir, table, specimen, overrides, say)
    test_date = test_date or datetime.date.fromisoformat(started[:10])
    tab = load_table(_table_name(device_url, table))
    sim = next((s.simulated for s in results if s.identity), trace.simulated(device_url))
    sensitivity = _transducer_uncertainty(tab, simulated=sim[0])
    judge = Judgement(cp.decision_rule, cp.coherence_floor, sensitivity)
    inputs = _inputs(cp, results, tab, device_url)
    facts = {
        "profile": cp.name,
        "inputs": sorted((f.role, f.sha256) for f in inputs),
        "device": device_url,
        "identity": [s.identity for s in results],
        "software": trace.software(),
        "report": {**cp.report, **(report or {})},
        "test_date": test_date.isoformat(),
        "decision_rule": cp.decision_rule,
    }
    t = _report_trace(cp, facts, device_url, sim, results, tab, test_date)
    return CertificationResult(
        profile=cp,
        device=device_url,
        table=p0.table_name,
        specimen=p0.specimen_name,
        steps=results,
        outcomes=_outcomes(cp, results, judge),
        started_utc=started,
        finished_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        software_version=__version__,
        trace=t,
        inputs=inputs,
    )


def _table_name(url: str, table: str | None) -> str:
    u = parse_url(url)
    return u.target if u.scheme == "sim" and not table else table or u.target


def _inputs(cp: CertificationProfile, results: list[StepResult], tab, url: str) -> list:
    """Every input file with its SHA-256, in a stable order."""
    files = [trace.InputFile.of("certification profile", p) for p in cp.files]
    files.append(trace.InputFile.of("table profile", tab.path))
    seen = set()
    for c in cp.criteria:
        rrs = c.params.get("rrs")
        if rrs and rrs not in ("target", "ac156", "ieee693") and rrs not in seen:
            seen.add(rrs)
            files.append(trace.InputFile.of(f"RRS table ({c.name})", rrs))
    for s in results:
        files += s.inputs
    eds = trace.eds_file(url)
    if eds:
        files.append(trace.InputFile.of("EDS", eds))
    return files


def _conditions(tab, results: list[StepResult]) -> dict:
    """Supply pressure and oil temperature (not carried by either protocol), the declared
    supply pressure, and the peak load pressure each step measured."""
    declared = tab.values.get("supply_pressure")
    note = "not reported by the device (neither the own protocol nor CiA 408 carries it here)"
    return {
        "supply_pressure": {"value": None, "unit": "Pa", "reported": False, "note": note},
        "oil_temperature": {"value": None, "unit": "K", "reported": False, "note": note},
        "declared_supply_pressure": None
        if declared is None
        else {"value": float(declared.si), "unit": "Pa", "source": "table profile [limits]"},
        "peak_load_pressure": [
            {"step": s.name, "value": s.peak_load_pressure, "unit": "Pa"}
            for s in results
            if s.peak_load_pressure is not None
        ],
    }


def _outcomes(
    cp: CertificationProfile, results: list[StepResult], judge: Judgement | None = None
) -> list[Outcome]:
    """Every criterion on its step's data, NOT RUN where the step measured nothing."""
    judge = judge or Judgement(cp.decision_rule, cp.coherence_floor)
    by_name = {s.name: s for s in results}
    outcomes = []
    for c in cp.criteria:
        s = by_name[c.step]
        if s.data is None:
            outcomes.append(
                c.not_run(f"step {s.name!r} {s.status}: {s.message or s.status}", judge.rule)
            )
        else:
            outcomes.append(c.evaluate(s.data, judge))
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
    sr.inputs.append(trace.InputFile.of(f"test profile ({step.name})", tp.path))
    rec = tp.signal.get("record")
    if rec and Path(rec).is_file():
        sr.inputs.append(trace.InputFile.of(f"record ({step.name})", rec))
    else:  # generated: the hash of the demanded samples identifies them
        sr.inputs.append(
            trace.InputFile(
                f"demand ({step.name})",
                trace.sha256_bytes(np.ascontiguousarray(exc.displacement, "<f8").tobytes()),
                label=f"generated {tp.kind}" + (f" {rec}" if rec else "") + f" at {fs:g} Hz",
            )
        )
    spec_arg = step.specimen or specimen or parse_url(url).options.get("specimen")
    if spec_arg not in (None, "", "bare", "none"):
        sp_path = resolve(spec_arg, "specimens", "specimen")
        sr.inputs.append(trace.InputFile.of(f"specimen profile ({step.name})", sp_path))
    with open_device(url) as dev:
        sr.identity = dev.identity
        sr.simulated = trace.simulated(url, dev)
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
    sr.inputs.append(trace.InputFile.of(f"run log ({step.name})", run_path))
    if sr.status == "COMPLETE":
        record = read_run(run_path)
        sr.data = _step_data(record, exc.displacement, tp, fs)
        sr.peak_load_pressure = float(np.max(np.abs(record.channels["load_pressure"])))
    else:
        sr.message = "; ".join(summary["trips"]) or summary["state"]
