"""The bad-input corpus: every case a bad profile, data file or flag, made at test time.

Each :class:`Case` names the command line to run, the files to write first (the 50 MB and
binary files too: generated here from a seed, never committed) and the words the one error
line must hold (the file's name and the key, line or flag). Every case must be refused:
exit status 2, one line on stderr, no traceback, no hang, no file created or changed.

The good inputs the cases start from are the shipped profiles and example files, edited
as text, so a case tracks the shipped schema.

Run it to write the corpus to a folder and print each case's command::

    python tests/reliability/make_corpus.py OUT_DIR
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[2]
#: the folder a case runs in, under its own root (the root is what is hashed: a file
#: written next to or above the working folder is caught too)
WORKDIR = "lab/bench/work"

FileMaker = Callable[[], bytes]


@dataclass
class Case:
    """One bad input: ``argv`` run in ``WORKDIR`` after ``files`` are written there."""

    name: str
    argv: list[str]
    needles: tuple[str, ...]
    files: dict[str, bytes | FileMaker] = field(default_factory=dict)
    timeout: float = 60.0
    note: str = ""

    def write(self, root: Path) -> Path:
        """Write the case's files under ``root``; return the working folder."""
        work = root / WORKDIR
        work.mkdir(parents=True, exist_ok=True)
        for rel, content in self.files.items():
            p = work / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            data = content() if callable(content) else content
            p.write_bytes(
                data.replace(b"{ROOT}", str(root).encode()) if len(data) < 1 << 20 else data
            )
        return work


def shipped(rel: str) -> str:
    """The text of a shipped file (``profiles/...``, ``docs/examples/...``)."""
    return (REPO / rel).read_text(encoding="utf-8")


def sub(text: str, pattern: str, repl: str, count: int = 1) -> str:
    """``text`` with ``pattern`` replaced; the pattern must occur (the corpus tracks the
    shipped files: a pattern that no longer matches is an error in the corpus)."""
    new, n = re.subn(pattern, lambda _m: repl, text, count=count, flags=re.M)
    if n == 0:
        raise ValueError(f"corpus: {pattern!r} not found")
    return new


def _b(text: str) -> bytes:
    return text.encode()


def random_bytes(n: int, seed: int) -> FileMaker:
    return lambda: np.random.default_rng(seed).bytes(n)


# ------------------------------------------------------------------ bases
TABLE = "profiles/tables/nbut.toml"
SINE = "profiles/tests/nbut-sine-7hz.toml"
SWEEP = "profiles/tests/nbut-sweep.toml"
RANDOM = "profiles/tests/nbut-random-frf.toml"
MULTISINE = "profiles/tests/nbut-multisine-frf.toml"
CERT = "profiles/certification/nbut.toml"
HISTORY = "docs/examples/time-history.csv"


def model(table: str = "bad.toml", *extra: str) -> list[str]:
    return ["model", "frf", "--table", table, "--points", "20", *extra]


def run(profile: str = "bad.toml", *extra: str, out: bool = True) -> list[str]:
    argv = ["run", profile, "--device", "sim:nbut", "--yes", "--no-console", *extra]
    return argv + (["--out", "out.h5"] if out else [])


def calibrate(data: str = "bad.csv", *extra: str) -> list[str]:
    return ["calibrate", data, "--max-effects", "0", *extra]


def simulate(*extra: str) -> list[str]:
    return ["simulate", "--table", "nbut", "--input", "sine:2Hz:1s:1mm", *extra]


def table_with(pattern: str, repl: str) -> bytes:
    return _b(sub(shipped(TABLE), pattern, repl))


def short_sine(freq: float | None = None, **signal: str) -> str:
    """The shipped sine dwell, 2 s long (a case that is accepted runs only briefly)."""
    text = sub(shipped(SINE), r"^duration = .*$", 'duration = { value = 2, unit = "s" }')
    text = sub(text, r"^ramp_in = .*$", 'ramp_in = { value = 0.2, unit = "s" }')
    if freq is not None:
        text = sub(text, r"^frequency = .*$", f'frequency = {{ value = {freq}, unit = "Hz" }}')
    for key, line in signal.items():
        text = sub(text, rf"^{key} = .*$", line)
    return text


def with_section(text: str, section: str, lines: str) -> str:
    """``text`` with ``lines`` added at the start of ``[section]`` (the section made if
    absent)."""
    if re.search(rf"^\[{section}\]\s*$", text, flags=re.M):
        return sub(text, rf"^\[{section}\]\s*$", f"[{section}]\n{lines}")
    return text + f"\n[{section}]\n{lines}\n"


def history_with(pattern: str, repl: str) -> bytes:
    return _b(sub(shipped(HISTORY), pattern, repl))


def deep(open_: str, close: str, n: int) -> str:
    return open_ * n + close * n


# ------------------------------------------------------------------ damaged run logs
RUN_LOG = "docs/examples/run-log.h5"


def _edited_log(edit: Callable[[h5py.File], None] | None, libver: str | None = None) -> bytes:
    """The shipped example run log (HDF5 superblock version 0), or a copy written with
    ``libver`` bounds (``"v110"``: version 3, what ``stsi run`` writes), with ``edit``
    applied through h5py."""
    with tempfile.TemporaryDirectory() as tmp:
        dst = Path(tmp) / "log.h5"
        if libver is None:
            shutil.copyfile(REPO / RUN_LOG, dst)
        else:
            with (
                h5py.File(REPO / RUN_LOG, "r") as src,
                h5py.File(dst, "w", libver=(libver, libver)) as out,
            ):
                for k, v in src.attrs.items():
                    out.attrs[k] = v
                for name in src:
                    src.copy(name, out)
        if edit is not None:
            with h5py.File(dst, "r+") as fh:
                edit(fh)
        return dst.read_bytes()


def damaged_log(
    edit: Callable[[h5py.File], None] | None = None,
    *,
    keep: int | float | None = None,
    flip: Callable[[bytes], list[int]] | None = None,
    libver: str | None = None,
) -> FileMaker:
    """A run log damaged at test time: edited, cut to ``keep`` bytes (a fraction: that
    share of its size) or with one bit flipped at each offset ``flip`` picks."""

    def make() -> bytes:
        raw = _edited_log(edit, libver)
        if flip is not None:
            buf = bytearray(raw)
            for at in flip(raw):
                buf[at] ^= 0x10
            raw = bytes(buf)
        if keep is not None:
            raw = raw[: int(len(raw) * keep) if isinstance(keep, float) else keep]
        return raw

    return make


def _first_chunk(raw: bytes) -> list[int]:
    """An offset in the middle of the first gzip'd chunk of /cycles/data."""
    with tempfile.NamedTemporaryFile(suffix=".h5") as tmp:
        tmp.write(raw)
        tmp.flush()
        with h5py.File(tmp.name, "r") as fh:
            info = fh["cycles/data"].id.get_chunk_info(0)
    return [info.byte_offset + info.size // 2]


def _superblock_eof(raw: bytes) -> list[int]:
    """The low byte of the superblock's end-of-file address (version 0: offset 40)."""
    return [40]


def _set_attr(path: str, key: str, value) -> Callable[[h5py.File], None]:
    def edit(fh: h5py.File) -> None:
        fh[path].attrs[key] = value

    return edit


def _replace(path: str, data) -> Callable[[h5py.File], None]:
    def edit(fh: h5py.File) -> None:
        attrs = dict(fh[path].attrs) if isinstance(fh[path], h5py.Dataset) else {}
        del fh[path]
        fh[path] = data
        for k, v in attrs.items():
            fh[path].attrs[k] = v

    return edit


def _events(rows) -> Callable[[h5py.File], None]:
    def edit(fh: h5py.File) -> None:
        del fh["events"]
        fh["events"] = rows

    return edit


def _cycles_is_dataset(fh: h5py.File) -> None:
    del fh["cycles"]
    fh["cycles"] = np.zeros(4)


def damaged_logs() -> list[tuple[str, FileMaker, tuple[str, ...]]]:
    """(name, file, words the error line must hold) for every damaged run log."""
    chans = '["time", "reference", "command", "table_displacement"]'
    return [
        ("cut-2000-bytes", damaged_log(keep=2000), ("truncated",)),
        ("cut-2000-bytes-v110", damaged_log(keep=2000, libver="v110"), ("truncated",)),
        ("cut-half", damaged_log(keep=0.5), ("truncated",)),
        ("cut-half-v110", damaged_log(keep=0.5, libver="v110"), ("truncated",)),
        ("cut-last-byte", damaged_log(keep=-1), ("truncated",)),
        ("cut-in-superblock", damaged_log(keep=30), ("superblock",)),
        ("cut-to-signature", damaged_log(keep=8), ("superblock",)),
        ("empty-file", lambda: b"", ("HDF5",)),
        ("not-hdf5", random_bytes(4096, 7), ("HDF5",)),
        ("bit-flip-in-chunk", damaged_log(flip=_first_chunk), ("damaged",)),
        ("bit-flip-in-superblock-eof", damaged_log(flip=_superblock_eof), ("HDF5",)),
        ("data-1-d", damaged_log(_replace("cycles/data", np.zeros(100))), ("/cycles/data",)),
        (
            "data-strings",
            damaged_log(_replace("cycles/data", np.array([[b"a"] * 8] * 20))),
            ("/cycles/data",),
        ),
        (
            "data-too-few-columns",
            damaged_log(_replace("cycles/data", np.zeros((50, 3)))),
            ("/cycles/data",),
        ),
        ("cycles-is-dataset", damaged_log(_cycles_is_dataset), ("/cycles",)),
        (
            "channels-not-json",
            damaged_log(_set_attr("cycles/data", "channels", "[time,")),
            ("channels",),
        ),
        (
            "channels-json-object",
            damaged_log(_set_attr("cycles/data", "channels", '{"a": 1}')),
            ("channels",),
        ),
        (
            "channels-numbers",
            damaged_log(_set_attr("cycles/data", "channels", "[1, 2, 3]")),
            ("channels",),
        ),
        (
            "channels-an-integer",
            damaged_log(_set_attr("cycles/data", "channels", 7)),
            ("channels",),
        ),
        (
            "channels-fewer-than-columns",
            damaged_log(_set_attr("cycles/data", "channels", chans)),
            ("/cycles/data",),
        ),
        (
            "events-not-json",
            damaged_log(_events(np.array([b"{not json"], dtype="S256"))),
            ("/events", "row 0"),
        ),
        (
            "events-json-list",
            damaged_log(_events(np.array([b'{"time": 1}', b"[1]"], dtype="S256"))),
            ("/events", "row 1"),
        ),
        ("events-2-d-numbers", damaged_log(_events(np.zeros((3, 3)))), ("/events",)),
        ("gains-json-list", damaged_log(_set_attr("/", "gains", "[1, 2]")), ("gains",)),
        (
            "gains-text-value",
            damaged_log(_set_attr("/", "gains", '{"Gp": "fast"}')),
            ("gains", "Gp"),
        ),
        ("loop-rate-text", damaged_log(_set_attr("/", "loop_rate_hz", "fast")), ("loop_rate_hz",)),
        ("loop-rate-zero", damaged_log(_set_attr("/", "loop_rate_hz", 0.0)), ("loop_rate_hz",)),
        (
            "loop-rate-nan",
            damaged_log(_set_attr("/", "loop_rate_hz", float("nan"))),
            ("loop_rate_hz",),
        ),
    ]


# ------------------------------------------------------------------ the cases
def cases() -> list[Case]:
    """Every case of the corpus (files are made when a case is written)."""
    c: list[Case] = []
    add = c.append
    bad = "bad.toml"

    # -- the one TOML reader: bytes that are no TOML text, size, nesting, numbers
    add(Case("toml-binary", model(), (bad,), {bad: random_bytes(4096, 1)}))
    add(
        Case(
            "toml-not-utf8",
            model(),
            (bad, "line 5", "UTF-8"),
            {
                bad: table_with(r'^description = "', 'description = "caf\xe9 ').replace(
                    b"\xc3\xa9", b"\xe9"
                )
            },
        )
    )
    add(Case("toml-random-50mb", model(), (bad, "MB"), {bad: random_bytes(50 << 20, 2)}))
    add(Case("toml-nul-bytes", model(), (bad,), {bad: b"\x00" * 1000}))
    add(
        Case(
            "toml-int-400-digits",
            model(),
            (bad, "line 9", "Mt"),
            {bad: table_with(r"^Mt = \{ value = 0.0885", "Mt = { value = 1" + "0" * 400)},
        )
    )
    add(
        Case(
            "toml-int-5000-digits",
            model(),
            (bad, "line 9"),
            {bad: table_with(r"^Mt = \{ value = 0.0885", "Mt = { value = 1" + "0" * 5000)},
        )
    )
    add(
        Case(
            "toml-int-beyond-64-bit",
            model(),
            (bad, "Mt"),
            {bad: table_with(r"^Mt = \{ value = 0.0885", "Mt = { value = 9223372036854775808")},
        )
    )
    add(
        Case(
            "toml-float-overflow",
            model(),
            (bad, "Mt"),
            {bad: table_with(r"^Mt = \{ value = 0.0885", "Mt = { value = 1e400")},
        )
    )
    add(Case("toml-deep-arrays", model(), (bad, "nest"), {bad: _b("x = " + deep("[", "]", 3000))}))
    add(
        Case(
            "toml-deep-inline-tables",
            model(),
            (bad, "nest"),
            {bad: _b("x = " + "{a = " * 3000 + "1" + "}" * 3000)},
        )
    )
    add(
        Case(
            "toml-deep-dotted-keys",
            model(),
            (bad, "nest"),
            {bad: _b(".".join(["a"] * 3000) + " = 1\n")},
        )
    )
    add(
        Case(
            "toml-deep-header",
            model(),
            (bad, "nest"),
            {bad: _b("[" + ".".join(["a"] * 3000) + "]\n")},
        )
    )
    add(
        Case(
            "toml-deep-matrix",
            model("nbut", "--specimen", bad),
            (bad, "M"),
            {
                bad: _b(
                    '[specimen]\nkind = "mdof"\n[parameters]\n'
                    f'M = {{ value = {deep("[", "]", 3000)}, unit = "kg" }}\n'
                )
            },
        )
    )
    add(Case("toml-dev-zero", model("/dev/zero"), ("/dev/zero",)))

    # -- the quantity parser: units
    for name, unit in (
        ("unit-exponent-underflow", "kip*s^2/in*mm^200/mm^200"),
        ("unit-exponent-overflow", "kip*s^2/in*kip^400/kip^400"),
        ("unit-exponent-5000-digits", "kip*s^2/in^" + "9" * 5000),
        ("unit-deep-parentheses", deep("(", "", 3000) + "kip*s^2/in" + deep("", ")", 3000)),
        ("unit-very-long", "kip*s^2/in" + "*1" * 200_000),
    ):
        add(
            Case(
                name,
                model(),
                (bad, "Mt", "unit"),
                {bad: table_with(r'unit = "kip\*s\^2/in", note = "15.5 t"', f'unit = "{unit}"')},
            )
        )

    # -- sections of the wrong type
    for name, text, argv, key in (
        ("section-test-is-number", "test = 5\n", run(), "[test]"),
        (
            "section-signal-is-array",
            'signal = [1, 2]\n[test]\nkind = "sine_dwell"\n',
            run(),
            "[signal]",
        ),
        ("section-parameters-is-number", "parameters = 5\n", model(), "[parameters]"),
        (
            "section-step-is-number",
            "step = 5\n[certification]\n",
            ["certify", bad, "--device", "sim:nbut"],
            "step",
        ),
        (
            "section-step-is-text",
            'step = "x"\n[certification]\n',
            ["certify", bad, "--device", "sim:nbut"],
            "step",
        ),
        (
            "section-criterion-is-number",
            "criterion = 5\n" + shipped(CERT).split("[[criterion]]")[0],
            ["certify", bad, "--device", "sim:nbut"],
            "criterion",
        ),
    ):
        add(Case(name, argv, (bad, key), {bad: _b(text)}))

    # -- --set values the model cannot hold
    for value in ("1e-300", "1e300", "1e-40"):
        add(Case(f"set-Ka-{value}", model("nbut", "--set", f"Ka={value}"), ("--set", "Ka")))
    add(Case("set-Mt-1e-300", model("nbut", "--set", "Mt=1e-300"), ("--set", "Mt")))
    add(Case("set-Cl-1e300", model("nbut", "--set", "Cl=1e300"), ("--set", "Cl")))
    add(Case("set-Ka-huge-digits", model("nbut", "--set", "Ka=1" + "0" * 5000), ("--set", "Ka")))

    # -- accepted when they must be refused: aliased references
    for f in (500, 600, 999):
        add(
            Case(
                f"sine-{f}hz-1khz-loop",
                run(),
                (bad, "frequency", "Nyquist"),
                {bad: _b(short_sine(f))},
            )
        )
    sweep = sub(shipped(SWEEP), r"^f_stop = .*$", 'f_stop = { value = 700, unit = "Hz" }')
    sweep = sub(sweep, r"^duration = .*$", 'duration = { value = 2, unit = "s" }')
    add(Case("sweep-to-700hz-1khz-loop", run(), (bad, "f_stop", "Nyquist"), {bad: _b(sweep)}))
    add(
        Case(
            "ramp-in-longer-than-test",
            run(),
            (bad, "ramp_in"),
            {bad: _b(short_sine(ramp_in='ramp_in = { value = 100, unit = "s" }'))},
        )
    )
    rnd = with_section(shipped(RANDOM), "limits", "")
    add(
        Case(
            "frf-fmin-above-fmax",
            run(),
            (bad, "f_min"),
            {bad: _b(sub(rnd, r"^f_min = .*$", 'f_min = { value = 50, unit = "Hz" }'))},
        )
    )
    add(
        Case(
            "feedback-timeout-zero",
            run(),
            (bad, "feedback_timeout_cycles"),
            {bad: _b(with_section(short_sine(), "limits", "feedback_timeout_cycles = 0"))},
        )
    )
    add(
        Case(
            "stroke-limit-zero",
            run(),
            (bad, "stroke"),
            {bad: _b(with_section(short_sine(), "limits", 'stroke = { value = 0, unit = "mm" }'))},
        )
    )
    ms = sub(shipped(MULTISINE), r"^periods = .*$", "periods = 1000000000")
    add(Case("multisine-billion-periods", run(), (bad, "periods"), {bad: _b(ms)}))
    add(
        Case(
            "random-duration-too-long",
            run(),
            (bad, "duration"),
            {
                bad: _b(
                    sub(
                        shipped(RANDOM),
                        r"^duration = .*$",
                        'duration = { value = 1e9, unit = "s" }',
                    )
                )
            },
        )
    )
    add(
        Case(
            "seed-beyond-64-bit",
            run(),
            (bad, "seed"),
            {bad: _b(sub(shipped(RANDOM), r"^seed = .*$", "seed = 99999999999999999999"))},
        )
    )

    # -- the test profile's name used as a file name (no --out)
    for label, name in (
        ("name-climbs-out", "../../../elsewhere/evil"),
        ("name-absolute", "{ROOT}/evil"),
        ("name-strftime", "%n%Y"),
        ("name-newline", "a\\nb"),
        ("name-nul", "a\\u0000b"),
        ("name-dotdot", ".."),
        ("name-empty", ""),
    ):
        text = sub(short_sine(), r'^name = ".*"$', f'name = "{name}"')
        add(Case(label, run(out=False), (bad, "name"), {bad: _b(text)}))
    cert_name = sub(shipped(CERT), r'^name = "nbut"$', 'name = "../../up/cert"')
    add(
        Case(
            "certification-name-climbs-out",
            ["certify", bad, "--device", "sim:nbut?specimen=nbut-sdof"],
            (bad, "name"),
            {bad: _b(cert_name)},
        )
    )
    step_name = sub(shipped(CERT), r'"specimen-random"', '"../../../step"', count=0)
    add(
        Case(
            "certification-step-name-climbs-out",
            ["certify", bad, "--device", "sim:nbut?specimen=nbut-sdof", "--runs", "runs"],
            (bad, "name"),
            {bad: _b(step_name)},
        )
    )

    # -- messages naming the wrong thing
    add(
        Case(
            "extends-missing",
            model(),
            (bad, "extends", "nope"),
            {bad: _b('[table]\nextends = "nope"\n')},
        )
    )
    add(
        Case(
            "extends-missing-path",
            model(),
            (bad, "extends", "missing.toml"),
            {bad: _b('[table]\nextends = "./missing.toml"\n')},
        )
    )
    add(
        Case(
            "extends-binary",
            model(),
            (bad, "extends", "parent.toml"),
            {bad: _b('[table]\nextends = "./parent.toml"\n'), "parent.toml": random_bytes(512, 3)},
        )
    )
    csv = "bad.csv"
    add(
        Case(
            "csv-table-etc-passwd",
            calibrate(),
            (csv, "line 3", "table"),
            {csv: history_with(r"^# table: eerc$", "# table: ../../../../etc/passwd")},
        )
    )
    add(
        Case(
            "csv-table-unknown",
            calibrate(),
            (csv, "line 3", "table", "nope"),
            {csv: history_with(r"^# table: eerc$", "# table: nope")},
        )
    )
    add(
        Case(
            "csv-table-binary",
            calibrate(),
            (csv, "line 3", "table"),
            {
                csv: history_with(r"^# table: eerc$", "# table: ./t.toml"),
                "t.toml": random_bytes(512, 4),
            },
        )
    )
    add(
        Case(
            "csv-set-Ka-1e-300",
            calibrate(),
            (csv, "Ka"),
            {csv: history_with(r"^# table: eerc$", "# table: eerc\n# set: Ka=1e-300")},
        )
    )
    add(
        Case(
            "csv-loop-rate-nan",
            calibrate(),
            (csv, "loop_rate"),
            {csv: history_with(r"^# loop_rate: 1000 Hz$", "# loop_rate: nan Hz")},
        )
    )
    add(
        Case(
            "csv-unit-overflow",
            calibrate(),
            (csv, "line 8", "reference"),
            {csv: history_with(r"reference \[mm\]", "reference [mm*kip^400/kip^400]")},
        )
    )
    add(Case("csv-binary", calibrate(), (csv,), {csv: random_bytes(4096, 5)}))
    add(Case("csv-random-50mb", calibrate(), (csv,), {csv: random_bytes(50 << 20, 6)}))

    # -- flags with bad values, every command (refused before a device or file is touched)
    for flag, value in (
        ("--seed", "-1"),
        ("--rate", "nan"),
        ("--rate", "-1000"),
        ("--internal-rate", "inf"),
        ("--scale", "nan"),
        ("--scale", "1e308"),
        ("--record-dt", "-1s"),
        ("--pga", "nan g"),
        ("--highpass", "1 furlong"),
        ("--peak-displacement", "-5mm"),
    ):
        # "--flag=value": argparse would read a value like -1s as an option
        argv = simulate(f"{flag}={value}", "--out", "o.h5")
        add(Case(f"simulate{flag}={value}", argv, (flag,)))
    add(
        Case(
            "simulate--out-under-file", simulate("--out", "afile/o.h5"), ("--out",), {"afile": b"x"}
        )
    )
    for flag, value in (("--fmin", "nan"), ("--fmax", "inf"), ("--points", "-5")):
        add(Case(f"model{flag}={value}", model("nbut", flag, value), (flag.split("-")[-1],)))
    for flag, value in (
        ("--rate", "nan"),
        ("--rate", "0"),
        ("--watchdog", "-1"),
        ("--lockstep-timeout", "nan"),
        ("--seed", "-1"),
        ("--duration", "-1"),
        ("--inject", "drop=abc"),
        ("--inject", "drop=2"),
    ):
        argv = ["sim", "--bus", "can:virtual:corpus", "--table", "nbut", flag, value]
        needle = value.split("=")[0] if flag == "--inject" else flag  # the field it names
        if flag != "--duration":
            argv += ["--duration", "1"]
        add(Case(f"sim{flag}={value}", argv, (needle,), timeout=20))
    sine = {"p.toml": _b(short_sine())}
    for flag, value in (("--rt-priority", "1000"), ("--rt-priority", "-5")):
        add(Case(f"run{flag}={value}", run("p.toml", flag, value), (flag,), sine))
    add(
        Case(
            "run--out-folder",
            ["run", "p.toml", "--device", "sim:nbut", "--yes", "--no-console", "--out", "."],
            ("--out",),
            sine,
        )
    )
    add(
        Case(
            "run--out-under-file",
            [
                "run",
                "p.toml",
                "--device",
                "sim:nbut",
                "--yes",
                "--no-console",
                "--out",
                "afile/x.h5",
            ],
            ("--out",),
            {**sine, "afile": b"x"},
        )
    )
    log = {"log.h5": lambda: (REPO / "docs/examples/run-log.h5").read_bytes()}
    for value in ("inf", "nan", "-1"):
        add(
            Case(
                f"frf--resolution={value}",
                ["frf", "log.h5", "--resolution", value],
                ("--resolution",),
                log,
            )
        )
    th = {"th.csv": _b(shipped(HISTORY))}
    for flag, value in (
        ("--alpha", "nan"),
        ("--max-effects", "-1"),
        ("--fmin", "-1"),
        ("--resolution", "0"),
    ):
        add(Case(f"calibrate{flag}={value}", calibrate("th.csv", flag, value), (flag,), th))
    for flag, value in (
        ("--iterations", "-1"),
        ("--iterations", "1000000000"),
        ("--alpha", "nan"),
        ("--gain-limit", "inf"),
        ("--f-max", "nan"),
        ("--target-error", "-1"),
    ):
        argv = ["compensate", "p.toml", "--device", "sim:nbut", flag, value, "--out", "d.csv"]
        add(Case(f"compensate{flag}={value}", argv, (flag,), sine))
    add(
        Case(
            "certify--report-is-file",
            ["certify", "nbut", "--report", "afile"],
            ("--report",),
            {"afile": b"x"},
        )
    )
    for flag, value in (
        ("--histogram", "100000000000"),
        ("--period-us", "nan"),
        ("--duration", "-1"),
        ("--threshold-us", "inf"),
        ("--loops", "0"),
    ):
        add(
            Case(
                f"rt-check{flag}={value}",
                ["rt-check", flag, value, "--loops", "5"]
                if flag != "--loops"
                else ["rt-check", flag, value],
                (flag,),
                timeout=20,
            )
        )

    # -- a record whose column title and unit disagree (a typo would drive the table by
    # displacement instead of acceleration)
    rec = shipped("profiles/records/kanai-tajimi-seed1.csv")
    add(
        Case(
            "record-acceleration-titled-in-cm",
            ["simulate", "--table", "nbut", "--input", "rec.csv", "--out", "o.h5"],
            ("rec.csv", "acceleration", "'cm'"),
            {"rec.csv": _b(sub(rec, r"acceleration \(g\)", "acceleration (cm)"))},
        )
    )

    # -- damaged run logs, through both commands that read them
    for label, maker, words in damaged_logs():
        for cmd in ("frf", "calibrate"):
            argv = ["frf", "log.h5"] if cmd == "frf" else calibrate("log.h5")
            add(Case(f"runlog-{label}-{cmd}", argv, ("log.h5", *words), {"log.h5": maker}, 90))
    return c


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="folder to write the corpus to (one folder a case)")
    args = ap.parse_args(argv)
    for case in cases():
        work = case.write(args.out / case.name)
        print(f"{case.name}: (cd {work} && stsi {' '.join(case.argv)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
