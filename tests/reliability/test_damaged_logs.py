"""Damaged HDF5 run logs: the guards of the one run-log reader, and a seeded bit-flip matrix.

The corpus (make_corpus.damaged_logs) runs hand-made damage through ``stsi frf`` and
``stsi calibrate``; here the watchdog is checked against reads that hang or crash (a
sleeping and a self-killing child, not a damaged file, so the test does not depend on
what the HDF5 library happens to do), the superblock pre-check on both superblock
versions, and every reader against seeded random bit flips and cuts of a real run log:
each must give a record or one :class:`InputDataError` line, nothing else, no hang.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
import zlib

import h5py
import numpy as np
import pytest

from stsi_hil import h5safe
from stsi_hil.datafiles import read_run_log
from stsi_hil.errors import InputDataError
from stsi_hil.runlog import RunLogWriter, read_run

from .make_corpus import REPO, RUN_LOG


def _sleep_forever(path):
    while True:
        time.sleep(1)


def _crash(path):
    os.kill(os.getpid(), signal.SIGKILL)


def _raise_oserror(path):
    raise OSError("Can't synchronously read data (filter returned failure during read)")


def test_watchdog_turns_a_hung_read_into_one_line(tmp_path):
    p = tmp_path / "x.h5"
    p.write_bytes(b"x")
    t0 = time.monotonic()
    with pytest.raises(InputDataError, match=r"x\.h5: reading the HDF5 file did not finish in 2 s"):
        h5safe.guarded(p, _sleep_forever, deadline=2.0)
    assert time.monotonic() - t0 < 20


def test_watchdog_turns_a_crashed_read_into_one_line(tmp_path):
    p = tmp_path / "x.h5"
    p.write_bytes(b"x")
    with pytest.raises(InputDataError, match=r"x\.h5: the HDF5 library failed .*signal 9"):
        h5safe.guarded(p, _crash, deadline=20.0)
    with pytest.raises(InputDataError, match=r"x\.h5: HDF5 file is damaged \(Can't synch"):
        h5safe.guarded(p, _raise_oserror, deadline=20.0)


def test_guarded_read_returns_what_the_child_read():
    rec = read_run(REPO / RUN_LOG)
    with h5py.File(REPO / RUN_LOG, "r") as fh:  # h5py directly, no guard: the referee
        data = fh["cycles/data"][()]
    assert np.array_equal(rec.channels["time"], data[:, 0])
    assert np.array_equal(rec.channels["spool"], data[:, 6])  # 'valve' in this old log


@pytest.mark.parametrize("userblock", [0, 512])
@pytest.mark.parametrize("libver", ["earliest", "v110"])
def test_precheck_refuses_truncation_on_both_superblock_versions(tmp_path, libver, userblock):
    p = tmp_path / "log.h5"
    high = "v110" if libver == "v110" else "latest"
    with h5py.File(p, "w", libver=(libver, high), userblock_size=userblock) as fh:
        fh["d"] = np.arange(100_000.0)
    h5safe.precheck(p)  # whole: passes
    size = p.stat().st_size
    p.write_bytes(p.read_bytes()[: size - 1])
    with pytest.raises(InputDataError, match=rf"truncated: {size - 1} bytes of the {size}"):
        h5safe.precheck(p)


def _flip_cases(n: int, seed: int, size: int) -> list[tuple[str, list[int] | int]]:
    rng = random.Random(seed)
    out: list[tuple[str, list[int] | int]] = []
    for _ in range(n):
        r = rng.random()
        if r < 0.6:
            out.append(("flip", [rng.randrange(size) for _ in range(rng.choice((1, 1, 2, 8)))]))
        elif r < 0.8:  # the first 8 KiB: superblock, object headers, B-tree (metadata)
            out.append(("flip", [rng.randrange(min(size, 8192)) for _ in range(1)]))
        else:
            out.append(("cut", rng.randrange(size)))
    return out


def test_seeded_bit_flips_and_cuts_give_a_record_or_one_line(tmp_path):
    """200 seeded damages of the example run log (random bit flips anywhere, in the
    metadata, and cuts), each read by read_run and read_run_log."""
    raw = (REPO / RUN_LOG).read_bytes()
    cases = _flip_cases(200, seed=14, size=len(raw))
    outcome = {"read": 0, "refused": 0}
    failures = []
    for i, (kind, where) in enumerate(cases):
        buf = bytearray(raw)
        if kind == "flip":
            for at in where:
                buf[at] ^= 1 << (at % 8)
        else:
            buf = buf[:where]
        p = tmp_path / f"d{i}.h5"
        p.write_bytes(bytes(buf))
        for reader in (read_run, read_run_log):
            t0 = time.monotonic()
            try:
                reader(p)
                outcome["read"] += 1
            except InputDataError as err:
                outcome["refused"] += 1
                msg = str(err)
                if "\n" in msg or str(p) not in msg:
                    failures.append(f"{i} {kind} {where}: {reader.__name__}: {msg[:200]!r}")
            except Exception as err:  # noqa: BLE001 - what the test is looking for
                failures.append(f"{i} {kind} {where}: {reader.__name__}: {type(err).__name__}")
            if time.monotonic() - t0 > h5safe.DEADLINE_S:
                failures.append(f"{i} {kind} {where}: {reader.__name__}: took too long")
    total = 2 * len(cases)
    print(
        f"bit flips/cuts: {total} reads, {outcome['read']} read, {outcome['refused']} refused "
        f"in one line, {len(failures)} failed ({len(failures) / total:.1%})"
    )
    assert not failures, "\n".join(failures[:20])


def _write_log(path, rng, rows: int = 3000) -> None:
    """A run log from the real writer: noisy channels (as a run's are), a few events."""
    with RunLogWriter(path, attrs={"loop_rate_hz": 1000.0}) as log:
        walk = np.cumsum(rng.normal(scale=1e-5, size=(rows, 6)), axis=0)
        for k in range(rows):
            log.append((k / 1000, *walk[k], 2))
            if k % 250 == 0:
                log.event(k / 1000, "indicate", f"event {k} {rng.integers(1 << 30)}")


def _quiet_flip(stored: bytes, gz: bool, rng) -> int | None:
    """A bit of a stored chunk (its 4-byte fletcher32 checksum excluded) that gzip's own
    stream still accepts unchanged (zlib alone: the referee of "still decompresses"), or
    any bit of an uncompressed chunk; None when the chunk has none."""
    body = stored[:-4]
    if not gz:
        return int(rng.integers(len(body) * 8))
    ref = zlib.decompress(body)
    bits = []
    for bit in range(max(0, len(body) - 12) * 8, len(body) * 8):  # the stream's end
        c = bytearray(body)
        c[bit // 8] ^= 1 << (bit % 8)
        try:
            if zlib.decompress(bytes(c)) == ref:
                bits.append(bit)
        except zlib.error:
            pass
    return int(rng.choice(bits)) if bits else None


@pytest.mark.parametrize("dataset", ["cycles/data", "events"])
@pytest.mark.parametrize("seed", range(4))
def test_a_flip_gzip_misses_is_a_checksum_failure_naming_file_and_dataset(tmp_path, seed, dataset):
    """A bit flipped in a stored chunk of a run log the real writer wrote, in /cycles/data
    where gzip still decompresses it to the same bytes (its padding: invisible to gzip's
    own check), or anywhere in an uncompressed /events chunk: the fletcher32 checksum of
    the stored chunk refuses it, in one line naming the file, the dataset and the rows."""
    rng = np.random.default_rng(seed)
    path = tmp_path / "log.h5"
    _write_log(path, rng)
    raw = bytearray(path.read_bytes())
    with h5py.File(path, "r") as fh:  # h5py's own view of the layout: the referee of where
        ds = fh[dataset]
        assert ds.fletcher32, "the writer must checksum every chunk"
        gz = ds.compression == "gzip"
        infos = [ds.id.get_chunk_info(i) for i in range(ds.id.get_num_chunks())]
        chunk_rows, n_rows = ds.chunks[0], ds.shape[0]
    for i in rng.permutation(len(infos)):
        info = infos[i]
        stored = bytes(raw[info.byte_offset : info.byte_offset + info.size])
        bit = _quiet_flip(stored, gz, rng)
        if bit is not None:
            break
    else:
        pytest.fail("no chunk with a bit gzip does not check")
    raw[info.byte_offset + bit // 8] ^= 1 << (bit % 8)
    path.write_bytes(bytes(raw))
    first = info.chunk_offset[0]
    for reader in (read_run, read_run_log):
        with pytest.raises(InputDataError) as err:
            reader(path)
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(f"{path}: /{dataset}: checksum failure"), msg
        assert f"rows {first}–{min(first + chunk_rows, n_rows) - 1} " in msg, msg


def test_the_cli_names_a_checksum_failure_in_one_line_exit_2(tmp_path):
    rng = np.random.default_rng(99)
    path = tmp_path / "log.h5"
    _write_log(path, rng)
    raw = bytearray(path.read_bytes())
    with h5py.File(path, "r") as fh:
        info = fh["events"].id.get_chunk_info(0)
    raw[info.byte_offset + 3] ^= 0x04
    path.write_bytes(bytes(raw))
    before = path.read_bytes()
    out = subprocess.run(
        [sys.executable, "-m", "stsi_hil.cli", "frf", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert out.returncode == 2, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "/events: checksum failure" in lines[0], out.stderr
    assert str(path) in lines[0] and "Traceback" not in out.stderr
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["log.h5"]
