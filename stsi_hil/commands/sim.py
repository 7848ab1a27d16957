"""``stsi serve-sim`` (old name ``stsi sim``): serve a simulated device as its own process.

It serves the wire protocol on any python-can channel or serial port, so a controller in
another process (or on another machine, over a real bus) talks to it as to a real device.
``--device`` is the URL the controller then opens (``stsi run --device URL``)::

    stsi serve-sim --device serial:pty --table nbut --specimen nbut-sdof   # prints the pty
    stsi serve-sim --device can:socketcan:vcan0 --table nbut --clock realtime
    stsi serve-sim --device can:remote:ws://127.0.0.1:54701/ --table eerc  # python-can-remote

``stsi simulate`` is the other simulator: an offline run in one process, no bus.

``can:virtual:...`` works only inside one process: across processes use a serial pty,
socketcan, or a loopback python-can server. SIGINT/SIGTERM stop it cleanly (exit 0).
"""

from __future__ import annotations

import math
import signal
import threading
from urllib.parse import urlencode

from drivers.errors import DriverUrlError
from drivers.registry import DeviceUrl, open_link, parse_url
from sim_backend.server import simulator_from_options
from stsi_hil.commands import add_choice, add_command, add_device, add_table_arguments
from stsi_hil.commands._args import (
    alias,
    duration,
    frequency,
    nonnegative_integer,
    positive_integer,
)


def register(sub) -> None:
    p = add_command(
        sub,
        "serve-sim",
        (
            "Serve the stsi-hil wire protocol as a simulated servo controller around the "
            "time-domain plant, until interrupted, for a controller in another process "
            "(stsi run/compensate/certify --device URL). --device takes "
            "can:INTERFACE:CHANNEL[?opts] or serial:PORT[?baud=N]; serial:pty creates a "
            "pseudo-terminal pair and prints the path for the controller to open. "
            "(For an offline run in this process, see stsi simulate.)"
        ),
    )
    add_device(
        p,
        required=True,
        help_text="(required) the bus or port to serve on, as the controller's --device URL: "
        "can:socketcan:vcan0, serial:pty, serial:/dev/ttyUSB0",
        old=("--bus",),
    )
    add_table_arguments(p, set_help=None)
    add_choice(
        p,
        "--clock",
        ("lockstep", "realtime"),
        "lockstep: one plant period per command (default); realtime: own clock",
    )
    rate = p.add_argument(
        "--loop-rate",
        type=frequency(above=0),
        default=None,
        help="loop rate (Hz; default 1000), e.g. 1kHz",
    )
    alias(p, rate, "--rate")
    p.add_argument(
        "--watchdog",
        type=positive_integer(),
        default=None,
        metavar="PERIODS",
        help="real-time watchdog: armed periods without a command (default 20)",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=duration(above=0),
        default=None,
        metavar="TIME",
        help="lockstep watchdog: armed time without a command (s; default 1), e.g. 500ms",
    )
    add_choice(
        p, "--effects", ("none", "typical"), "plant effects (default none: the linear thesis model)"
    )
    p.add_argument(
        "--seed", type=nonnegative_integer(), default=None, help="seed of noise and injected faults"
    )
    p.add_argument(
        "--inject",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="fault injection, repeatable: drop, duplicate, corrupt, delay, delay_frames, "
        "command_drop, stuck, stuck_at, spike, spike_every, spike_size, supply_loss_at, "
        "supply_decay",
    )
    p.add_argument(
        "--duration",
        type=duration(above=0),
        default=None,
        metavar="TIME",
        help="stop after this long (s; default: until interrupted), e.g. 30s or 2min",
    )
    p.set_defaults(func=cmd_sim)


def cmd_sim(args) -> int:
    options: dict[str, str] = {"clock": args.clock}
    if args.specimen:
        options["specimen"] = args.specimen
    for key, value in (
        ("rate", args.loop_rate),
        ("watchdog", args.watchdog),
        ("lockstep_timeout", args.lockstep_timeout),
        ("seed", args.seed),
    ):
        if value is not None:
            options[key] = str(value)
    if args.effects != "none":
        options["effects"] = args.effects
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise DriverUrlError(f"--duration {args.duration}: must be a positive number of seconds")
    for item in args.inject:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise DriverUrlError(f"--inject {item!r}: expected KEY=VALUE")
        options[key.strip()] = value.strip()
    bus = parse_url(args.device)
    if bus.scheme not in ("can", "serial"):
        raise DriverUrlError(f"--device {args.device!r}: expected a can: or serial: URL")
    if "node" in bus.options:
        # the bus URL's node picks the identifiers of both sides: the link's receive
        # filter (open_link) and what the simulated device sends and answers
        options["node"] = bus.options["node"]
    u = DeviceUrl(f"sim:{args.table}?{urlencode(options)}", "sim", args.table, options)
    opts = dict(options)
    opts["transport"] = bus.scheme
    sim = simulator_from_options(u, args.table, opts, lambda _t: open_link(args.device)[0])
    stop = threading.Event()

    def _stop(signum, frame):
        stop.set()

    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    timer = None
    if args.duration is not None:
        timer = threading.Timer(max(args.duration, 0.0), stop.set)
        timer.daemon = True
        timer.start()
    link = sim.link
    where = f"serial:{link.pty_path}" if getattr(link, "pty_path", None) else args.device
    p, ids = sim.params, sim.ids
    print(
        f"stsi serve-sim: serving {p.table_name} + {p.specimen_name or 'bare'} on {where} "
        f"({sim.clock} clock, {sim.rate:g} Hz), own-protocol node {ids.node} "
        f"(identifiers 0x{min(ids.by_id):03X}-0x{max(ids.by_id):03X})",
        flush=True,
    )
    try:
        sim.serve(stop)
    finally:
        if timer is not None:
            timer.cancel()
        for s, h in previous.items():
            signal.signal(s, h)
        sim.close()
    st = sim.stats
    print(
        f"stsi serve-sim: stopped after {st.ticks} ticks, {st.commands} commands, "
        f"{st.corrupted} corrupted and {st.lost} lost frames received",
        flush=True,
    )
    return 0
