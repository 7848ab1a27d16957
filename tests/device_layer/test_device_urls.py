"""Device URLs: the grammar, one-line errors for bad URLs, and the ``stsi sim`` CLI's."""

from __future__ import annotations

import pytest

from device_layer.drivertools import assert_one_line_error
from drivers import DriverConnectionError, DriverUrlError, open_device, parse_url


@pytest.mark.parametrize(
    ("url", "scheme", "target", "options"),
    [
        ("can:virtual:bench", "can", "virtual:bench", {}),
        ("can:socketcan:vcan0", "can", "socketcan:vcan0", {}),
        (
            "can:pcan:PCAN_USBBUS1?bitrate=1000000",
            "can",
            "pcan:PCAN_USBBUS1",
            {"bitrate": "1000000"},
        ),
        ("serial:/dev/ttyUSB0?baud=921600", "serial", "/dev/ttyUSB0", {"baud": "921600"}),
        ("serial:socket://127.0.0.1:5000", "serial", "socket://127.0.0.1:5000", {}),
        ("sim:nbut?specimen=nbut-sdof", "sim", "nbut", {"specimen": "nbut-sdof"}),
        ("sim:eerc?clock=realtime&drop=0.01", "sim", "eerc", {"clock": "realtime", "drop": "0.01"}),
    ],
)
def test_url_grammar(url, scheme, target, options):
    u = parse_url(url)
    assert (u.scheme, u.target, u.options) == (scheme, target, options)


@pytest.mark.parametrize(
    ("url", "needle"),
    [
        ("", "empty"),
        ("nbut", "expected SCHEME"),
        ("udp:239.0.0.1", "unknown scheme 'udp'"),
        ("can:", "nothing after can:"),
        ("can:virtual", "expected can:INTERFACE:CHANNEL"),
        ("can:virtual:x?max_bad_run=many", "option max_bad_run='many': expected a whole number"),
        ("can:virtual:x?open_timeout=-1", "option open_timeout='-1': must be positive"),
        ("serial:/dev/ttyS0?speed=9600", "unknown option(s) speed"),
        ("sim:nbut?clock=fast", "option clock='fast'"),
        ("sim:nbut?transport=udp", "option transport='udp'"),
        ("sim:nbut?drop=1.5", "probability"),
        ("sim:nbut?stuck=temperature", "option stuck='temperature'"),
        ("sim:nbut?colour=red", "unknown option(s) colour"),
        ("sim:nbut?seed=1&seed=2", "option 'seed' given twice"),
        ("sim:no-such-table", "unknown table profile 'no-such-table'"),
        ("sim:nbut?specimen=no-such-specimen", "no-such-specimen"),
        ("sim:nbut?rate=50", "245 Hz"),
    ],
)
def test_bad_urls_fail_with_one_line_naming_url_and_problem(url, needle):
    with pytest.raises(DriverUrlError) as info:
        open_device(url)
    msg = str(info.value)
    assert "\n" not in msg and needle in msg
    if url:
        assert repr(url) in msg


def test_transport_that_cannot_open_is_a_connection_error():
    with pytest.raises(DriverConnectionError, match=r"can:no_such_interface:x.*cannot open"):
        open_device("can:no_such_interface:x")
    with pytest.raises(DriverConnectionError, match="serial:/dev/no-such-port"):
        open_device("serial:/dev/no-such-port")


def test_no_device_on_the_channel_is_a_connection_error():
    with pytest.raises(DriverConnectionError, match=r"no device answered within 0.2 s"):
        open_device("can:virtual:nobody-here?open_timeout=0.2")


def test_cli_sim_errors_are_one_line(cli):
    assert_one_line_error(cli("sim", "--bus", "udp:x", "--table", "nbut"), "unknown scheme 'udp'")
    assert_one_line_error(
        cli("sim", "--bus", "sim:nbut", "--table", "nbut"), "expected a can: or serial: URL"
    )
    assert_one_line_error(
        cli("sim", "--bus", "serial:pty", "--table", "nope"), "unknown table profile 'nope'"
    )
    assert_one_line_error(
        cli("sim", "--bus", "serial:pty", "--table", "nbut", "--inject", "drop"),
        "--inject 'drop': expected KEY=VALUE",
    )
    assert_one_line_error(
        cli("sim", "--bus", "serial:pty", "--table", "nbut", "--inject", "drop=lots"),
        "option drop='lots': expected a number",
    )
    assert_one_line_error(
        cli("sim", "--bus", "can:no_such_interface:x", "--table", "nbut"),
        "cannot open CAN interface",
    )
