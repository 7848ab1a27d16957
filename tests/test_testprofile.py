"""Test profiles: shipped ones build, bad ones are refused with one line."""

import numpy as np
import pytest

from stsi_hil.errors import ProfileError
from stsi_hil.testprofile import load_test_profile

from clisupport import REPO

SHIPPED = sorted(p.stem for p in (REPO / "profiles" / "tests").glob("*.toml"))


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_profiles_build_a_reference(name):
    tp = load_test_profile(name)
    x = tp.reference(1000.0).displacement
    assert x.size > 1000 and np.all(np.isfinite(x))
    assert abs(x[0]) < 1e-4  # starts at rest


def test_random_profile_has_declared_rms():
    x = load_test_profile("nbut-random-frf").reference(1000.0).displacement
    assert np.sqrt(np.mean(x**2)) == pytest.approx(1e-3, rel=1e-6)


BASE = (REPO / "profiles" / "tests" / "nbut-sine-7hz.toml").read_text()


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda t: t.replace("[signal]", "[signal]\nbogus = 1"), "unknown key 'bogus'"),
        (
            lambda t: t.replace(
                'frequency = { value = 7, unit = "Hz" }', 'frequency = { value = 7, unit = "mm" }'
            ),
            "expected a frequency",
        ),
        (
            lambda t: t.replace('frequency = { value = 7, unit = "Hz" }\n', ""),
            "missing required key 'frequency'",
        ),
        (lambda t: t.replace('kind = "sine_dwell"', 'kind = "square"'), "kind must be one of"),
        (
            lambda t: t.replace('value = 1000, unit = "Hz"', 'value = 1, unit = "MHz"'),
            "unknown unit symbol",
        ),
        (
            lambda t: t.replace('value = 1000, unit = "Hz"', 'value = 20, unit = "Hz"'),
            "loop_rate must be",
        ),
        (lambda t: t.replace('method = "none"', 'method = "guess"'), "method must be"),
        (lambda t: t + "\n[extras]\n", "unknown section [extras]"),
        (lambda t: t.replace("value = 2, unit", "value = nan, unit"), "finite"),
        (lambda t: t + '\n[compensation]\nquantity = "jerk"\n', "quantity must be one of"),
        (lambda t: t + "\n[compensation]\nweight = 1.5\n", "[compensation] weight must be"),
        (lambda t: t + "\n[compensation]\ngain_limit = 0.5\n", "gain_limit must be"),
        (lambda t: t + "\n[compensation]\nalpha = 0\n", "alpha must be > 0"),
    ],
)
def test_bad_test_profiles(tmp_path, edit, needle):
    path = tmp_path / "t.toml"
    path.write_text(edit(BASE))
    with pytest.raises(ProfileError) as ei:
        load_test_profile(path)
    msg = str(ei.value)
    assert str(path) in msg and needle in msg and "\n" not in msg


def test_compensation_section_is_read_in_si():
    tp = load_test_profile("nbut-earthquake")
    c = tp.compensation
    assert c["quantity"] == "acceleration" and c["target_error"] == pytest.approx(0.10)
    assert c["gain_limit"] == 100 and c["alpha"] == 1.0 and c["iterations"] == 5
    assert load_test_profile("nbut-sine-7hz").compensation == {}
