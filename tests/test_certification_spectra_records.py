"""Response spectra of real accelerograms against two independent packages.

Referees (neither shares code with :mod:`stsi_hil.certification.spectra`):

* **eqsig** ``sdof.pseudo_response_spectra`` (time-domain Nigam–Jennings, its own code),
  given the record linearly upsampled so that every oscillator sees at least 200 samples
  per period: the same piecewise-linear input, and its sampled peak is then within
  1 − cos(π/200) = 1.2e-4 of the true one. Tolerance: **0.1 %** at every frequency from
  0.1 Hz to the record's Nyquist frequency, with the project's default sampling.
* **pyrotd** ``calc_spec_accels`` (frequency domain: the record's Fourier transform times
  the oscillator's transfer function). It interpolates the record band-limited, not
  linearly, and works on the periodic extension, so both spectra are of the record padded
  with 400 s of zeros (the 0.1 Hz, 5 % oscillator decays by e^−12 in that time) and compared
  where the record has ≥ 40 samples per period. Tolerance: **0.5 %**.

The records are real PEER-style files (tests/data/records/SOURCES-spectra.md), read here by
a reader of the test's own so that the check does not depend on the project's record reader.
"""

from __future__ import annotations

import re
from pathlib import Path

import eqsig
import numpy as np
import pyrotd
import pytest

from stsi_hil.certification.spectra import response_spectrum

DATA = Path(__file__).parent / "data" / "records"
RECORDS = ["elCentro_Peknold.AT2", "IELC180.AT2", "ARL360.at2", "Oak_2_50_5_FN.AT2"]
G = 9.80665
ZETA = 0.05


def read_at2(path: Path) -> tuple[np.ndarray, float]:
    """Acceleration (m/s²) and step (s) of a PEER .AT2 file: the NPTS/DT line found by its
    tokens, every number after it until the first line that is not numbers."""
    lines = path.read_bytes().decode("ascii").replace("\r", "").split("\n")
    head = None
    for i, line in enumerate(lines):
        m = re.search(r"NPTS\s*=\s*(\d+)\s*,\s*DT\s*=\s*([0-9.Ee+-]+)", line, re.I) or re.search(
            r"^\s*(\d+)\s+([0-9.Ee+-]+)\s+NPTS", line
        )
        if m:
            head, dt = i, float(m.group(2))
            break
    assert head is not None, f"{path.name}: no NPTS/DT line"
    values: list[float] = []
    for line in lines[head + 1 :]:
        try:
            values += [float(x) for x in line.split()]
        except ValueError:
            break
    return np.asarray(values) * G, dt


def eqsig_referee(a: np.ndarray, dt: float, f: np.ndarray, per_period: int = 200) -> np.ndarray:
    """eqsig's PSA with the record linearly upsampled to ``per_period`` samples per period
    of the highest oscillator of each chunk."""
    out = []
    t = np.arange(a.size) * dt
    for chunk in np.array_split(f, 6):
        up = max(1, int(np.ceil(per_period * dt * chunk.max())))
        tu = np.arange((a.size - 1) * up + 1) * (dt / up)
        out.append(
            eqsig.sdof.pseudo_response_spectra(np.interp(tu, t, a), dt / up, 1 / chunk, ZETA)[2]
        )
    return np.concatenate(out)


@pytest.mark.parametrize("name", RECORDS)
def test_default_sampling_agrees_with_eqsig_within_0p1_percent(name):
    a, dt = read_at2(DATA / name)
    f = np.geomspace(0.1, 0.5 / dt, 24)
    ours = response_spectrum(a, dt, f, damping=ZETA).psa  # the default sampling
    ref = eqsig_referee(a, dt, f)
    rel = np.abs(ours / ref - 1)
    i = int(np.argmax(rel))
    assert rel[i] <= 1e-3, f"{name}: {rel[i]:.2e} at {f[i]:.3g} Hz"


@pytest.mark.parametrize("name", RECORDS)
def test_agrees_with_pyrotd_where_the_record_is_well_sampled(name):
    a, dt = read_at2(DATA / name)
    pad = np.r_[a, np.zeros(int(400 / dt))]
    pad = pad if pad.size % 2 == 0 else np.r_[pad, 0.0]  # pyrotd 0.6.1: even length
    f = np.geomspace(0.1, 1 / (40 * dt), 20)
    pyrotd.processes = 1
    ref = pyrotd.calc_spec_accels(dt, pad, f, ZETA, osc_type="psa")["spec_accel"]
    ours = response_spectrum(pad, dt, f, damping=ZETA).psa
    rel = np.abs(ours / ref - 1)
    i = int(np.argmax(rel))
    assert rel[i] <= 5e-3, f"{name}: {rel[i]:.2e} at {f[i]:.3g} Hz"


def test_the_records_read_as_their_headers_say():
    # the reader above is the test's own: check it against the files' stated facts
    a, dt = read_at2(DATA / "elCentro_Peknold.AT2")
    assert (a.size, dt) == (1559, 0.02)
    assert np.max(np.abs(a)) / G == pytest.approx(0.31882)  # its PGA, t = 2.02 s
    assert int(np.argmax(np.abs(a))) == 101
    for name, n, step in [
        ("IELC180.AT2", 905, 0.01),
        ("ARL360.at2", 1000, 0.02),
        ("Oak_2_50_5_FN.AT2", 1000, 0.005),
    ]:
        a, dt = read_at2(DATA / name)
        assert (a.size, dt) == (n, step), name
