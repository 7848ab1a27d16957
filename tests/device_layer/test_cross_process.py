"""The simulated device and the controller in two processes, over a pseudo-terminal pair:
``stsi sim --bus serial:pty`` in one, the serial driver in this one."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from device_layer.drivertools import run_p_loop
from drivers import DeviceState, open_device
from sim_backend.plant import simulate_closed_loop


@pytest.fixture(params=[1, 2], ids=["node1", "node2"])
def sim_process(request):
    """``stsi sim`` on a pty, own-protocol node 1 (the default) or 2 (``?node=2``): the
    process, the pty's path and the node."""
    node = request.param
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stsi_hil.cli",
            "sim",
            "--bus",
            "serial:pty" + ("" if node == 1 else f"?node={node}"),
            "--table",
            "nbut",
            "--specimen",
            "nbut-sdof",
            "--duration",
            "120",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    first: list[str] = []
    reader = threading.Thread(target=lambda: first.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(60)
    try:
        line = first[0] if first else ""
        match = re.search(r" on serial:(\S+) \(lockstep clock, 1000 Hz\)", line)
        assert match, (line, proc.poll())
        assert f"own-protocol node {node} " in line, line
        yield proc, match.group(1), node
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_controller_and_simulated_device_in_two_processes(sim_process, params, p_gain):
    # node 2: the bus URL's node reaches the simulated device, which sends and answers
    # node 2's identifiers (a node-1 device would never answer this controller)
    proc, port, node = sim_process
    n = 300
    ref = 0.004 * np.sin(2 * np.pi * 2.0 * np.arange(n) * 1e-3)
    # generous timeouts: the other process may get no CPU for a second on a loaded machine
    with open_device(
        f"serial:{port}?node={node}", feedback_timeout=10.0, ack_timeout=10.0, open_timeout=20.0
    ) as dev:
        assert dev.lockstep and dev.state == DeviceState.DISARMED
        dev.arm()
        fbs = run_p_loop(dev, p_gain, ref)
        dev.disarm()
        assert dev.stats.corrupted == dev.stats.lost == 0
    # the other process ran the same physics as the offline loop here
    x = np.array([f.table_displacement for f in fbs[:n]])
    assert np.max(np.abs(x - simulate_closed_loop(params, ref)["table_displacement"])) < 5e-6
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert f"stopped after {n} ticks, {n} commands" in out
