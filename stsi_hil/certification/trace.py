"""Traceability of a certification: what was run, on what, by whom, from which files.

* :func:`sha256_file` and :class:`InputFile` — every input (certification, test, table and
  specimen profiles, record and RRS files, the run logs, an EDS) with its SHA-256;
* :func:`software` — package version and, in a git checkout, the commit (and whether the
  tree had changes);
* :func:`simulated` — whether the device is simulated (``sim:``/``sim-canopen:`` URLs, an
  in-process simulator, a python-can ``virtual`` bus): the report then carries a
  SIMULATED DEVICE mark on every page;
* :func:`transducer_status` — the table profile's transducers against the test date: a
  calibration past its due date fails the certification unless a waiver is written
  (not judged on a simulated device, whose channels are the simulator's own);
* :func:`report_id` — a report identifier that is the same for the same inputs and
  differs when any of them changes (a hash of the facts above, not of the time of writing).

Paths in a report are relative (:func:`display_path`): to the report folder, or
``profiles/…`` for a shipped profile, or the file name alone.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from drivers.registry import parse_url
from stsi_hil import __version__
from stsi_physics.schema import profile_dir

__all__ = [
    "InputFile",
    "sha256_file",
    "sha256_bytes",
    "software",
    "simulated",
    "transducer_status",
    "report_id",
    "display_path",
]


def sha256_file(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True)
class InputFile:
    """One input of the certification: a file (``path``) or generated data (``path`` None,
    ``label`` says what; the hash is of the generated samples)."""

    role: str
    sha256: str
    path: Path | None = None
    label: str = ""

    def as_dict(self, base: Path | None) -> dict:
        return {
            "role": self.role,
            "path": display_path(self.path, base) if self.path else None,
            "label": self.label,
            "sha256": self.sha256,
        }

    @classmethod
    def of(cls, role: str, path: str | Path) -> InputFile:
        p = Path(path)
        return cls(role, sha256_file(p), p.resolve())


def display_path(path: str | Path, base: str | Path | None) -> str:
    """A path as a report shows it, never absolute: ``profiles/…`` for a shipped profile,
    else relative to ``base`` (the report folder; default the working directory) when
    that takes at most three ``..``, else the file name alone."""
    p = Path(path).resolve()
    shipped = profile_dir().resolve()
    if p.is_relative_to(shipped):
        return "profiles/" + p.relative_to(shipped).as_posix()
    root = Path(base).resolve() if base else Path.cwd().resolve()
    rel = Path(os.path.relpath(p, root))
    if rel.parts[:4].count("..") <= 3 and rel.parts[:4] != ("..",) * 4:
        return rel.as_posix()
    return p.name


def software() -> dict:
    """Package version, and the git commit of the source tree when it is a checkout."""
    out = {"name": "stsi-hil", "version": __version__, "commit": None, "modified": None}
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10
        )
        if commit.returncode == 0:
            out["commit"] = commit.stdout.strip()
            status = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=here,
                capture_output=True,
                text=True,
                timeout=10,
            )
            out["modified"] = bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):  # no git, or not a checkout: version only
        pass
    return out


def simulated(url: str, device=None) -> tuple[bool, str]:
    """(True, why) when the device is not physical hardware."""
    u = parse_url(url)
    if u.scheme in ("sim", "sim-canopen"):
        return True, f"{u.scheme}: URL (the in-process simulated device)"
    if device is not None and getattr(device, "simulator", None) is not None:
        return True, "the device runs an in-process simulator"
    iface = u.target.split(":")[0]
    if u.scheme in ("can", "canopen") and iface == "virtual":
        return True, "python-can virtual bus (software only, no hardware on it)"
    return False, ""


def transducer_status(transducers: list[dict], test_date: datetime.date, sim: bool) -> list[dict]:
    """Each transducer with ``status`` (``in date``, ``LAPSED``, ``waived``) and
    ``outcome`` (PASS, FAIL, or NOT JUDGED on a simulated device)."""
    out = []
    for t in transducers:
        due = t["calibration_due"]
        lapsed = test_date > due
        status = "in date" if not lapsed else "waived" if t.get("waiver") else "LAPSED"
        outcome = "NOT JUDGED" if sim else ("FAIL" if status == "LAPSED" else "PASS")
        out.append(
            {
                **{k: (v.isoformat() if isinstance(v, datetime.date) else v) for k, v in t.items()},
                "status": status,
                "outcome": outcome,
            }
        )
    return out


def report_id(profile: str, facts: dict) -> str:
    """``STSI-<PROFILE>-<test date>-<12 hex>``: the hex is SHA-256 of the canonical JSON of
    ``facts`` (inputs' hashes, device, identity, software, lab fields, test date)."""
    digest = sha256_bytes(json.dumps(facts, sort_keys=True, default=str).encode())[:12].upper()
    slug = "".join(c if c.isalnum() else "-" for c in profile.upper()).strip("-")
    return f"STSI-{slug}-{str(facts.get('test_date', '')).replace('-', '')}-{digest}"


def eds_file(url: str) -> Path | None:
    """The EDS a ``canopen:`` URL names, if it exists."""
    u = parse_url(url)
    eds = u.options.get("eds") if u.scheme == "canopen" else None
    return Path(eds) if eds and os.path.isfile(eds) else None
