"""The bounds the loaders keep, at their edges: what is just inside is read, what is just
outside is refused in one line naming the file and the line or key.

The corpus (test_bad_inputs.py) throws far-out inputs at the command line; these tests pin
the limits themselves, so a limit that drifts (or a check that stops firing at its edge)
shows here.
"""

from __future__ import annotations

import argparse
import math
import os

import numpy as np
import pytest

from reliability.make_corpus import shipped, short_sine, sub
from stsi_hil.certification.sequence import load_certification
from stsi_hil.commands._args import integer, number, output_file, positive_number
from stsi_hil.errors import ProfileError, UnitError
from stsi_hil.runlog import RunLogError, default_run_path, free_run_path
from stsi_hil.signals import NYQUIST_FRACTION, frequency_limit
from stsi_hil.testprofile import load_test_profile
from stsi_physics.profiles import load_system
from stsi_physics.schema import (
    MAX_DIGITS,
    MAX_NESTING,
    MAX_PROFILE_BYTES,
    SI_RANGE,
    name_problem,
    read_toml,
)
from stsi_physics.units import MAX_EXPONENT, MAX_PARENTHESES, MAX_UNIT_LENGTH, parse_unit


def _write(tmp_path, text: str | bytes, name: str = "p.toml"):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


# ------------------------------------------------------------------ the TOML reader
def test_profile_size_limit_is_exact(tmp_path):
    body = "x = 1\n# "
    ok = body + "a" * (MAX_PROFILE_BYTES - len(body) - 1) + "\n"
    assert len(ok.encode()) == MAX_PROFILE_BYTES
    assert read_toml(_write(tmp_path, ok))[0] == {"x": 1}
    with pytest.raises(ProfileError, match=r"p\.toml: 1\.0 MB is larger than a profile may be"):
        read_toml(_write(tmp_path, ok + "a"))


def test_nesting_limit_is_exact(tmp_path):
    inside = "x = " + "[" * MAX_NESTING + "]" * MAX_NESTING + "\n"
    assert read_toml(_write(tmp_path, inside))[0]["x"] is not None
    deeper = "y = 2\nx = " + "[" * (MAX_NESTING + 1) + "]" * (MAX_NESTING + 1) + "\n"
    with pytest.raises(ProfileError, match=r"p\.toml: line 2, key x: arrays or tables nested"):
        read_toml(_write(tmp_path, deeper))
    # brackets inside strings and comments are text, not nesting
    quoted = 'x = "' + "[" * 100 + '"\n# ' + "{" * 100 + "\ny = '''" + "[" * 100 + "'''\n"
    assert read_toml(_write(tmp_path, quoted))[0]["x"] == "[" * 100


def test_digit_and_integer_limits(tmp_path):
    ok = f"x = {'1' * MAX_DIGITS}.5\n"
    assert read_toml(_write(tmp_path, ok))[0]["x"] == pytest.approx(float("1" * MAX_DIGITS))
    with pytest.raises(ProfileError, match=rf"line 1, key x: a number of {MAX_DIGITS + 1} digits"):
        read_toml(_write(tmp_path, f"x = {'1' * (MAX_DIGITS + 1)}\n"))
    # TOML 1.0: integers are 64-bit; one beyond must be refused, not rounded into a float
    assert read_toml(_write(tmp_path, f"[a]\nseed = {2**63 - 1}\n"))[0]["a"]["seed"] == 2**63 - 1
    with pytest.raises(ProfileError, match=r"line 2: \[a\] seed: integer beyond the 64-bit"):
        read_toml(_write(tmp_path, f"[a]\nseed = {2**63}\n"))
    with pytest.raises(ProfileError, match=r"\[a\] seed: integer beyond"):
        read_toml(_write(tmp_path, f"[a]\nseed = -{2**63 + 1}\n"))


def test_not_utf8_names_the_line(tmp_path):
    p = _write(tmp_path, b'[table]\nname = "x"\ndescription = "caf\xe9"\n')
    with pytest.raises(ProfileError, match=r"p\.toml: line 3: not UTF-8 text \(byte 0xe9\)"):
        read_toml(p)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    with pytest.raises(ProfileError, match="not a regular file"):
        read_toml(fifo)


# ------------------------------------------------------------------ the quantity parser
def test_unit_limits_are_exact():
    assert parse_unit(f"m^{MAX_EXPONENT}").dim == (MAX_EXPONENT, 0, 0, 0)
    with pytest.raises(UnitError, match="out of range"):
        parse_unit(f"m^{MAX_EXPONENT + 1}")
    deep = "(" * MAX_PARENTHESES + "m" + ")" * MAX_PARENTHESES
    assert parse_unit(deep).dim == (1, 0, 0, 0)
    with pytest.raises(UnitError, match="parentheses deeper"):
        parse_unit("(" + deep + ")")
    assert parse_unit("m" + "*1" * ((MAX_UNIT_LENGTH - 1) // 2)).scale == 1.0
    with pytest.raises(UnitError, match="characters long"):
        parse_unit("m" + "*1" * (MAX_UNIT_LENGTH // 2))
    # each partial product must stay a normal float: under- then overflow is refused
    with pytest.raises(UnitError, match="out of range"):
        parse_unit("mm^12*mm^12*mm^12*mm^12*mm^12/mm^12")


def test_a_kip_inch_value_converts_exactly():
    # referee: the exact definitions (1 in = 0.0254 m, 1 lbf = 4.4482216152605 N)
    u = parse_unit("kip*s^2/in")
    assert u.scale == pytest.approx(1e3 * 4.4482216152605 / 0.0254, rel=1e-14)
    assert u.dim == (0, 1, 0, 0)


# ------------------------------------------------------------------ value ranges
@pytest.mark.parametrize("exponent", [-31, 31])
def test_set_outside_the_si_range_is_refused(exponent):
    # Kt is declared in N/m when the table does not give it: the SI value is the text
    with pytest.raises(ProfileError, match=r"--set: Kt: .* is out of range"):
        load_system("nbut", None, [f"Kt=1e{exponent}"])


@pytest.mark.parametrize("exponent", [-29, 29])
def test_set_inside_the_si_range_is_read(exponent):
    p = load_system("nbut", None, [f"Kt=1e{exponent}"])
    assert p.Kt == pytest.approx(10.0**exponent)
    assert SI_RANGE == (1e-30, 1e30)


# ------------------------------------------------------------------ aliasing
def test_a_sine_above_nyquist_is_a_different_sine():
    """Why the profile check exists (closed form, no project code): sampled at fs, a sine
    at fs - f is the mirror of one at f, and one at fs/2 is all zeros."""
    fs = 1000.0
    t = np.arange(1000) / fs
    np.testing.assert_allclose(np.sin(2 * np.pi * 999 * t), -np.sin(2 * np.pi * 1 * t), atol=1e-9)
    np.testing.assert_allclose(np.sin(2 * np.pi * 500 * t), 0.0, atol=1e-9)


def test_the_frequency_limit_is_fs_over_2_56(tmp_path):
    assert NYQUIST_FRACTION == 1 / 1.28
    assert frequency_limit(1000.0) == pytest.approx(1000 / 2.56)
    fs = 1000.0
    below, above = fs / 2.56 * (1 - 1e-6), fs / 2.56 * (1 + 1e-6)
    ok = _write(tmp_path, short_sine(below), "ok.toml")
    assert load_test_profile(ok).signal["frequency"] == pytest.approx(below)
    bad = _write(tmp_path, short_sine(above), "bad.toml")
    with pytest.raises(ProfileError, match=r"bad\.toml: \[signal\] frequency: .*Nyquist"):
        load_test_profile(bad)


def test_a_faster_loop_allows_a_higher_frequency(tmp_path):
    text = sub(short_sine(600), r"^loop_rate = .*$", 'loop_rate = { value = 2000, unit = "Hz" }')
    assert load_test_profile(_write(tmp_path, text)).signal["frequency"] == 600


def test_ramps_must_fit_the_signal(tmp_path):
    # 2 s signal: ramps of 1 s in and 1 s out just fit; a longer one does not
    ok = short_sine(ramp_in='ramp_in = { value = 1, unit = "s" }')
    assert load_test_profile(_write(tmp_path, ok)).signal["ramp_in"] == 1.0
    bad = short_sine(ramp_in='ramp_in = { value = 1.01, unit = "s" }')
    with pytest.raises(ProfileError, match=r"\[signal\] ramp_in: ramps of 1.01 s in"):
        load_test_profile(_write(tmp_path, bad))


def test_certification_step_overrides_are_checked_too(tmp_path):
    text = sub(
        shipped("profiles/certification/nbut.toml"),
        r"^frequency = \{ value = 2, unit = \"Hz\" \}$",
        'frequency = { value = 450, unit = "Hz" }',
    )
    p = _write(tmp_path, text, "cert.toml")
    with pytest.raises(ProfileError, match=r"cert\.toml: step 'sine-2hz' \[signal\] frequency"):
        load_certification(p)


# ------------------------------------------------------------------ run-log names
@pytest.mark.parametrize("stem", ["../evil", "a/b", "/abs", ".hidden", "", "a\nb", "a\x00b"])
def test_path_like_run_names_are_refused(tmp_path, stem):
    with pytest.raises(RunLogError, match="run-log name"):
        free_run_path(tmp_path, stem)


def test_other_characters_become_underscores_and_stay_in_the_folder(tmp_path):
    p = free_run_path(tmp_path, "50%: a*b?")
    assert p.parent == tmp_path and p.name == "50__ a_b_.h5".replace(" ", "_")
    d = default_run_path(tmp_path, "%n%Y")
    assert d.parent == tmp_path and d.name.startswith("_n_Y-") and "\n" not in d.name


def test_shipped_names_are_names():
    for text in ("nbut-sine-7hz", "specimen-random", "thd big", "eerc-foundation"):
        assert name_problem(text) is None


# ------------------------------------------------------------------ flag types
@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "abc", "1e400"])
def test_number_flags_refuse_non_finite(text):
    with pytest.raises(argparse.ArgumentTypeError):
        positive_number()(text)


def test_number_and_integer_ranges():
    assert number(-1, 1)("1") == 1.0
    with pytest.raises(argparse.ArgumentTypeError, match=">= -1 and <= 1"):
        number(-1, 1)("1.0000001")
    assert integer(1, 99)("99") == 99
    for bad in ("0", "100", "1.5", "9" * 30):
        with pytest.raises(argparse.ArgumentTypeError):
            integer(1, 99)(bad)
    assert math.isclose(positive_number()("1e-300"), 1e-300)


def test_output_file_refuses_a_file_as_folder(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(argparse.ArgumentTypeError, match="is a file, not a folder"):
        output_file()(str(tmp_path / "afile" / "deeper" / "o.h5"))
    with pytest.raises(argparse.ArgumentTypeError, match="is a folder"):
        output_file()(str(tmp_path))
    assert output_file(".h5")(str(tmp_path / "new" / "o.h5")).name == "o.h5"
