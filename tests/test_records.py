"""Record readers, the synthetic generator and the integration, against hand-written files
and closed-form motions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stsi_hil.errors import InputDataError
from stsi_hil.excitation import load_excitation
from stsi_hil.records import (
    Record,
    acceleration_to_displacement,
    find_record,
    kanai_tajimi,
    read_at2,
    read_record,
    read_table,
    write_at2,
    write_table,
)
from stsi_physics.constants import STANDARD_GRAVITY as G_STANDARD
from stsi_physics.schema import profile_dir

NGA_WEST2 = """PEER NGA STRONG MOTION DATABASE RECORD
Imperial Valley-06, 10/15/1979, Some Station, 230
ACCELERATION TIME SERIES IN UNITS OF G
NPTS=      7, DT=   .0050 SEC
  .2370934E-03  -.2374685E-02   .1000000E+00  -.5000000E-01   .0000000E+00
  .1234567E-01   .7654321E+00
"""

NGA_OLD = """PEER STRONG MOTION DATABASE RECORD. PROCESSING BY PACIFIC ENGINEERING.
IMPERIAL VALLEY 10/15/79 2316, SOME STATION, 230
ACCELERATION TIME HISTORY IN UNITS OF G
    4    0.01000    NPTS, DT
  0.1000000E+00  0.2000000E+00 -0.3000000E+00
  0.4000000E+00
"""


def test_read_nga_west2_values_exactly(tmp_path):
    f = tmp_path / "RSN6_IMPVALL.I_I-ELC180.AT2"
    f.write_text(NGA_WEST2)
    r = read_at2(f)
    assert r.dt == 0.005 and r.quantity == "acceleration" and r.unit == "g"
    g = [0.2370934e-03, -0.2374685e-02, 0.1, -0.05, 0.0, 0.1234567e-01, 0.7654321]
    np.testing.assert_allclose(r.values, np.array(g) * G_STANDARD, rtol=1e-15)
    assert r.pga == pytest.approx(0.7654321 * G_STANDARD)
    assert "Imperial Valley-06" in r.name


def test_read_old_nga_header(tmp_path):
    f = tmp_path / "old.at2"
    f.write_text(NGA_OLD)
    r = read_record(f)
    assert r.dt == 0.01 and r.values.size == 4
    np.testing.assert_allclose(r.values / G_STANDARD, [0.1, 0.2, -0.3, 0.4])


def test_read_nga_cm_units_and_velocity(tmp_path):
    f = tmp_path / "x.VT2"
    f.write_text(
        NGA_WEST2.replace(
            "ACCELERATION TIME SERIES IN UNITS OF G", "VELOCITY TIME SERIES IN UNITS OF CM/SEC"
        )
    )
    r = read_at2(f)
    assert r.quantity == "velocity"
    assert r.values[2] == pytest.approx(0.001)  # 0.1 cm/s


def test_at2_round_trip(tmp_path):
    rec = kanai_tajimi(5.0, seed=3, dt=0.005)
    path = tmp_path / "kt.AT2"
    write_at2(rec, path)
    back = read_at2(path)
    assert back.dt == pytest.approx(rec.dt) and back.values.size == rec.values.size
    np.testing.assert_allclose(back.values, rec.values, rtol=1e-7, atol=1e-7 * rec.pga)


@pytest.mark.parametrize(
    "text,needle",
    [
        (NGA_WEST2.replace("NPTS=      7", "NPTS=      9"), "NPTS=9 but the file holds 7 values"),
        (NGA_WEST2.replace("NPTS=      7, DT=   .0050 SEC", "seven points"), "line 4"),
        (NGA_WEST2.replace("UNITS OF G", "UNITS OF FURLONGS"), "line 3: cannot tell the units"),
        (NGA_WEST2.replace(".1000000E+00", ".10000x0E+00"), "line 5: not a number"),
        # the header is found by content now: no NPTS/DT line at all is what is wrong
        ("PEER NGA\nonly two lines\n", "no 'NPTS= n, DT= dt' line in the first 80 lines"),
    ],
)
def test_malformed_at2_names_file_and_line(tmp_path, text, needle):
    f = tmp_path / "bad.AT2"
    f.write_text(text)
    with pytest.raises(InputDataError) as err:
        read_at2(f)
    assert needle in str(err.value) and str(f) in str(err.value)


def test_csv_round_trip_with_header_units(tmp_path):
    rec = kanai_tajimi(4.0, seed=2, dt=0.01)
    path = tmp_path / "kt.csv"
    write_table(rec, path, unit="g")
    assert path.read_text().splitlines()[1] == "time (s),acceleration (g)"
    back = read_table(path)
    assert back.quantity == "acceleration" and back.dt == pytest.approx(0.01, rel=1e-12)
    np.testing.assert_allclose(back.values, rec.values, rtol=1e-8, atol=1e-12)


def test_text_formats_and_declared_units(tmp_path):
    rows = "\n".join(f"{0.02 * i:.2f}  {v}" for i, v in enumerate([0.0, 1.5, -2.0, 0.5]))
    a = tmp_path / "a.txt"
    a.write_text("# units: s, cm/s^2\n" + rows + "\n")
    assert read_table(a).values[1] == pytest.approx(0.015)
    b = tmp_path / "b.txt"
    b.write_text(rows + "\n")
    with pytest.raises(InputDataError, match="no units"):
        read_table(b)
    assert read_table(b, units="g").values[2] == pytest.approx(-2.0 * G_STANDARD)
    c = tmp_path / "c.csv"
    c.write_text("t [s];disp [mm]\n0;0\n0.1;1\n0.2;3\n")
    r = read_table(c)
    assert (
        r.quantity == "displacement"
        and r.dt == pytest.approx(0.1)
        and r.values[2] == pytest.approx(3e-3)
    )
    d = tmp_path / "d.txt"
    d.write_text("# dt: 5 ms\n# units: g\n0.1\n0.2\n-0.1\n")
    r = read_table(d)
    assert r.dt == pytest.approx(0.005) and r.values.size == 3


@pytest.mark.parametrize(
    "body,needle",
    [
        ("time (s),acc (g)\n0,0\n0.01,1\n0.03,2\n0.04,1\n", "line 4: non-uniform time step"),
        ("time (s),acc (g)\n0,0\n0.01,abc\n", "line 3: not numbers"),
        ("time (s),acc (kg)\n0,0\n0.01,1\n", "expected an acceleration"),
        ("time (s),acc (g)\n0,0\n", "at least two samples"),
        # more columns are fine (--record-column picks one), but not more than the header names
        (
            "time (s),acc (g)\n0,0,1\n0.01,1,1\n0.02,1,1\n",
            "line 2: 3 columns, the header (line 1) names 2",
        ),
        ("time (s),acc (g)\n0,0\n0.01,nan\n", "line 3: values must be finite"),
    ],
)
def test_malformed_text_names_line(tmp_path, body, needle):
    f = tmp_path / "bad.csv"
    f.write_text(body)
    with pytest.raises(InputDataError) as err:
        read_table(f)
    assert needle in str(err.value) and str(f) in str(err.value)


def test_shipped_records_read():
    names = sorted(p.name for p in (profile_dir() / "records").iterdir())
    assert "example-nga.AT2" in names and "kanai-tajimi-seed1.csv" in names
    at2 = read_record(find_record("example-nga"))
    assert at2.values.size == 800 and at2.dt == 0.01
    assert at2.pga == pytest.approx(0.2 * G_STANDARD, rel=1e-6)
    csv = read_record(find_record("kanai-tajimi-seed1.csv"))
    # the shipped CSV is the generator's output for its seed
    np.testing.assert_allclose(
        csv.values,
        kanai_tajimi(20.0, pga=0.3 * G_STANDARD, dt=0.01, seed=1).values,
        rtol=1e-8,
        atol=1e-12,
    )


def test_kanai_tajimi_seeded_scaled_enveloped():
    a = kanai_tajimi(20.0, pga=0.4 * G_STANDARD, seed=11)
    b = kanai_tajimi(20.0, pga=0.4 * G_STANDARD, seed=11)
    c = kanai_tajimi(20.0, pga=0.4 * G_STANDARD, seed=12)
    np.testing.assert_array_equal(a.values, b.values)
    assert not np.array_equal(a.values, c.values)
    assert a.pga == pytest.approx(0.4 * G_STANDARD, rel=1e-12)
    # envelope: quiet start (t/t1)², strong middle, decays to 5 % at the end
    n = a.values.size
    rms = lambda x: np.sqrt(np.mean(x**2))  # noqa: E731
    assert rms(a.values[: n // 50]) < 0.05 * rms(a.values[n // 5 : 2 * n // 5])
    assert rms(a.values[-n // 20 :]) < 0.2 * rms(a.values[n // 5 : 2 * n // 5])


def test_kanai_tajimi_spectrum_follows_the_filter():
    """Averaged over seeds, the periodogram of the stationary part has the shape
    |H_KT·H_CP|² (an independent evaluation of the textbook filter)."""
    fg, zg, dt, T = 2.5, 0.6, 0.01, 40.0
    P = 0
    for seed in range(40):
        r = kanai_tajimi(T, dt=dt, seed=seed, rise=0.0, strong=T - 0.5, fg=fg, zg=zg)
        x = r.values[200:3800]  # envelope 1 here
        x = x / np.sqrt(np.mean(x**2))
        P = P + np.abs(np.fft.rfft(x * np.hanning(x.size))) ** 2
    f = np.fft.rfftfreq(3600, dt)
    w, wg, wf = 2 * np.pi * f, 2 * np.pi * fg, 2 * np.pi * fg / 10
    H = (
        (wg**2 + 2j * zg * wg * w)
        / (wg**2 - w**2 + 2j * zg * wg * w)
        * w**2
        / (wf**2 - w**2 + 2j * zg * wf * w)
    )
    S = np.abs(H) ** 2
    band = (f > 0.5) & (f < 10)
    # compare shapes in octave-wide averages
    edges = [0.5, 1, 2, 4, 8]
    meas = np.array([P[(f >= a) & (f < b)].mean() for a, b in zip(edges, edges[1:])])
    theo = np.array([S[(f >= a) & (f < b)].mean() for a, b in zip(edges, edges[1:])])
    np.testing.assert_allclose(meas / meas.sum(), theo / theo.sum(), rtol=0.1)
    assert band.any()


def test_integration_recovers_a_closed_form_displacement():
    """d(t) = D·sin⁴(πt/Tp) on [0, Tp]: a = 4D(π/Tp)²·(3 sin²·cos² − sin⁴), zero at both ends."""
    D, Tp, dt = 0.05, 2.0, 0.002
    t = np.arange(int(Tp / dt) + 1) * dt
    c = math.pi * t / Tp
    acc = 4 * D * (math.pi / Tp) ** 2 * (3 * np.sin(c) ** 2 * np.cos(c) ** 2 - np.sin(c) ** 4)
    m = acceleration_to_displacement(acc, dt, highpass_hz=0.0)
    s = m.meta["start"]
    d = m.displacement[s : s + t.size]
    np.testing.assert_allclose(d, D * np.sin(c) ** 4, atol=1e-5 * D)
    # the default 0.1 Hz high-pass keeps an oscillating 1 Hz motion (no net offset)
    T = 6.0
    t = np.arange(int(T / dt) + 1) * dt
    d = D * np.sin(math.pi * t / T) ** 4 * np.sin(2 * math.pi * 1.0 * t)
    acc = np.zeros_like(d)
    acc[1:-1] = (d[2:] - 2 * d[1:-1] + d[:-2]) / dt**2
    m2 = acceleration_to_displacement(acc, dt)
    s = m2.meta["start"]
    np.testing.assert_allclose(m2.displacement[s : s + t.size], d, atol=0.03 * D)


def test_integrated_record_starts_and_ends_at_rest():
    rec = kanai_tajimi(20.0, seed=1)
    m = acceleration_to_displacement(rec.values, rec.dt)
    assert m.displacement[0] == 0 and m.displacement[-1] == 0
    assert abs(m.velocity[0]) < 1e-4 and abs(m.velocity[-1]) < 1e-4
    # acceleration and displacement are consistent: integrate the returned acceleration back
    v = np.concatenate([[0], np.cumsum(0.5 * (m.acceleration[1:] + m.acceleration[:-1]) * m.dt)])
    d = np.concatenate([[0], np.cumsum(0.5 * (v[1:] + v[:-1]) * m.dt)])
    assert np.max(np.abs(d - m.displacement)) < 0.01 * np.max(np.abs(m.displacement))


def test_scaling_to_pga_and_peak_displacement(tmp_path):
    f = tmp_path / "r.AT2"
    f.write_text(NGA_WEST2)
    write_at2(kanai_tajimi(10.0, seed=4), f)
    base = load_excitation(str(f), fs=1000.0)
    ex = load_excitation(str(f), fs=1000.0, pga=0.5 * G_STANDARD)
    assert ex.meta["pga"] == pytest.approx(0.5 * G_STANDARD, rel=1e-6)
    ratio = 0.5 * G_STANDARD / base.meta["pga"]
    np.testing.assert_allclose(
        ex.displacement,
        base.displacement * ratio,
        rtol=0,
        atol=1e-9 * np.max(np.abs(ex.displacement)),
    )
    ex = load_excitation(str(f), fs=1000.0, peak_displacement=0.03)
    assert np.max(np.abs(ex.displacement)) == pytest.approx(0.03)
    kt = load_excitation("kanai-tajimi:seed=1:pga=0.3g:20s", fs=1000.0)
    assert kt.meta["pga"] == pytest.approx(0.3 * G_STANDARD) and kt.meta["source"] == "synthetic"
    assert load_excitation("example-nga", fs=1000.0).meta["record_dt"] == 0.01


@pytest.mark.parametrize(
    "text,needle",
    [
        ("missing.AT2", "no such record file"),
        ("kanai-tajimi:seed=x", "seed"),
        ("kanai-tajimi:pga=3kg", "pga"),
        ("kanai-tajimi:colour=1", "unknown field"),
    ],
)
def test_bad_inputs(text, needle):
    with pytest.raises(InputDataError, match=needle):
        load_excitation(text, fs=1000.0)


def test_record_scaled_copy():
    r = Record(np.array([1.0, -2.0]), 0.01)
    assert r.scaled(2.0).pga == 4.0 and r.pga == 2.0
