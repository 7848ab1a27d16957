"""A seeded fuzzer over the shipped profiles and records, through the real command line.

Each case takes one shipped file (a table, specimen, test or certification profile, an
earthquake record, or an example data file), mutates it once and hands it to the command
that reads it:

=============  ==========================================================================
file kind      command
=============  ==========================================================================
table          ``stsi model frf --table FILE``
specimen       ``stsi model frf --table nbut --specimen FILE``
test           ``stsi run FILE --device sim:nbut --no-console`` (no ``--yes``: loaded and
               checked, then refused as unattended; that refusal means "accepted")
certification  ``stsi certify FILE --device nosuch:x`` (loaded and checked with every
               step's test profile; the unknown device scheme then means "accepted")
record         ``stsi simulate --table nbut --input FILE``
data           ``stsi calibrate FILE --max-effects 0``
=============  ==========================================================================

Mutations: byte flips, truncations, inserted junk bytes (every file); for TOML files type
swaps, unit swaps, huge / negative / NaN / out-of-range values, missing and unknown keys,
deep nesting; for text data files bad cells, dropped lines, header unit swaps, bad
metadata values. Where a mutation makes the input bad by a rule stated independently of
the code under test (NaN or inf where a number is measured, an unknown unit, an unknown
key, an integer beyond TOML's 64 bits, a value of the wrong type), the case holds only if
it is refused; otherwise a clean acceptance holds too. A refusal holds when it is exit
status 2 with exactly one line on stderr naming the file, no traceback, no hang, and no
file created or changed.

Run N cases and print the counts::

    python tests/reliability/fuzz_inputs.py --cases 500 --seed 1
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import random
import re
import shutil
import sys
import tempfile
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the tests folder importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reliability.runner import Outcome, judge, run_forked, run_subprocess  # noqa: E402
from stsi_hil.guards import EXIT_LIMITS  # noqa: E402

REPO = Path(__file__).resolve().parents[2]

#: file kind -> shipped files
SOURCES: dict[str, list[str]] = {
    "table": sorted(str(p.relative_to(REPO)) for p in (REPO / "profiles/tables").glob("*.toml")),
    "specimen": sorted(
        str(p.relative_to(REPO)) for p in (REPO / "profiles/specimens").glob("*.toml")
    ),
    "test": sorted(str(p.relative_to(REPO)) for p in (REPO / "profiles/tests").glob("*.toml")),
    "certification": sorted(
        str(p.relative_to(REPO)) for p in (REPO / "profiles/certification").glob("*.toml")
    ),
    "record": sorted(
        str(p.relative_to(REPO))
        for p in (REPO / "profiles/records").iterdir()
        if p.suffix.lower() in (".at2", ".csv")
    ),
    "data": sorted(
        str(p.relative_to(REPO))
        for p in (REPO / "docs/examples").iterdir()
        if p.suffix.lower() in (".csv", ".uff")
    ),
}
KINDS = tuple(SOURCES)

#: a refusal line that means the file itself was accepted (the command stops later)
_ACCEPTED = {
    "test": "needs --yes",
    "certification": "unknown scheme 'nosuch'",
}


def command(kind: str, file: str) -> list[str]:
    """The command line that reads a file of ``kind``."""
    return {
        "table": ["model", "frf", "--table", file, "--points", "20"],
        "specimen": ["model", "frf", "--table", "nbut", "--specimen", file, "--points", "20"],
        "test": ["run", file, "--device", "sim:nbut", "--no-console"],
        "certification": ["certify", file, "--device", "nosuch:x"],
        "record": [
            "simulate",
            "--table",
            "nbut",
            "--input",
            file,
            "--rate",
            "200",
            "--internal-rate",
            "2000",
        ],
        "data": ["calibrate", file, "--max-effects", "0"],
    }[kind]


# ------------------------------------------------------------------ a small TOML writer
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE.match(k) else json.dumps(k)


def _value(v, depth: int = 0) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x, depth + 1) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x, depth + 1)}" for k, x in v.items()) + " }"
    if isinstance(v, _Raw):
        return v.text
    if isinstance(v, datetime.date | datetime.time):  # TOML dates and times, unquoted
        return v.isoformat()
    raise TypeError(type(v))


@dataclass(frozen=True)
class _Raw:
    """TOML text written as it is (a value no Python object writes: a 400-digit number)."""

    text: str


def _is_section(v) -> bool:
    return isinstance(v, dict) and not ({"value", "unit"} & set(v))


def dumps(data: dict) -> str:
    """TOML text of ``data``: top-level tables as ``[section]``, lists of tables as
    ``[[section]]``, everything nested deeper inline."""
    head, body = [], []
    for k, v in data.items():
        if _is_section(v):
            body.append(f"\n[{_key(k)}]")
            body += [f"{_key(a)} = {_value(b)}" for a, b in v.items()]
        elif isinstance(v, list) and v and all(_is_section(x) for x in v):
            for item in v:
                body.append(f"\n[[{_key(k)}]]")
                body += [f"{_key(a)} = {_value(b)}" for a, b in item.items()]
        else:
            head.append(f"{_key(k)} = {_value(v)}")
    return "\n".join(head + body) + "\n"


# ------------------------------------------------------------------ mutations
@dataclass
class Mutation:
    """A mutated file: its bytes, what was done, and whether it must be refused."""

    data: bytes
    what: str
    must_refuse: bool


def _byte_level(rng: random.Random, raw: bytes) -> Mutation:
    op = rng.choice(("byte-flip", "truncate", "insert-junk"))
    b = bytearray(raw)
    if op == "byte-flip":
        n = rng.randint(1, 8)
        for _ in range(n):
            i = rng.randrange(len(b))
            b[i] ^= rng.randint(1, 255)
        return Mutation(bytes(b), f"byte-flip x{n}", False)
    if op == "truncate":
        i = rng.randrange(len(b))
        return Mutation(bytes(b[:i]), f"truncate at {i}", False)
    i = rng.randrange(len(b) + 1)
    junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    return Mutation(
        bytes(b[:i]) + junk + bytes(b[i:]), f"insert {len(junk)} junk bytes at {i}", False
    )


def _leaves(obj, path=()):
    """Paths to every value: (path, value, parent, key)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield path + (k,), v, obj, k
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield path + (i,), v, obj, i
            yield from _leaves(v, path + (i,))


def _quantities(data: dict):
    return [x for x in _leaves(data) if isinstance(x[1], dict) and {"value", "unit"} <= set(x[1])]


_JUNK_UNITS = ("furlong", "", "m^", "((m", "m^99999", "mm^200/mm^200", "kip^400/kip^400", "m)", "*")
_OTHER_UNITS = ("kg", "s", "Hz", "mm", "N", "Pa", "V", "%", "1", "g", "in^3/s", "kip/in", "dB")
#: numbers no measured profile value may be (refused whatever the key)
_BAD_NUMBERS = (
    (math.nan, "nan"),
    (math.inf, "inf"),
    (-math.inf, "-inf"),
    (_Raw("9" * 400), "400-digit integer"),
    (_Raw(str(2**63)), "2**63 (beyond TOML's 64 bits)"),
    (_Raw("-" + str(2**63 + 1)), "-(2**63+1)"),
)
#: numbers that may or may not fit, by key (a clean answer either way holds)
_ODD_NUMBERS = (0, -1, -1.5, 1e308, -1e308, 1e-308, 1e30, 10**18, 0.5, 3, 1e-30, 123456789.0)
_OTHER_TYPES = ("text", 7, 2.5, True, [1, 2], {"a": 1}, [], {})


def _toml_level(rng: random.Random, data: dict) -> Mutation:
    ops = ["type-swap", "value", "value", "missing-key", "unknown-key", "deep"]
    if _quantities(data):
        ops += ["unit-swap", "unit-swap"]
    op = rng.choice(ops)
    leaves = list(_leaves(data))
    if op == "unit-swap":
        path, q, _, _ = rng.choice(_quantities(data))
        if rng.random() < 0.5:
            q["unit"] = rng.choice(_JUNK_UNITS)
            return Mutation(dumps(data).encode(), f"unit of {path} -> {q['unit']!r}", True)
        q["unit"] = rng.choice(_OTHER_UNITS)
        return Mutation(dumps(data).encode(), f"unit of {path} -> {q['unit']!r}", False)
    if op == "value":
        nums = [x for x in leaves if isinstance(x[1], int | float) and not isinstance(x[1], bool)]
        if nums:
            path, _, parent, key = rng.choice(nums)
            if rng.random() < 0.4:
                v, label = rng.choice(_BAD_NUMBERS)
                parent[key] = v
                return Mutation(dumps(data).encode(), f"{path} -> {label}", True)
            parent[key] = rng.choice(_ODD_NUMBERS)
            return Mutation(dumps(data).encode(), f"{path} -> {parent[key]!r}", False)
        op = "type-swap"
    if op == "type-swap":
        path, old, parent, key = rng.choice(leaves)
        choices = [v for v in _OTHER_TYPES if type(v) is not type(old)]
        new = rng.choice(choices)
        parent[key] = new
        numeric = (int, float)
        either = (
            (type(old) in numeric and type(new) in numeric)
            or path[-1] in ("note", "description", "source", "notes")
            or (isinstance(old, list) and isinstance(new, list))
        )
        return Mutation(dumps(data).encode(), f"{path} -> {new!r}", not either)
    if op == "missing-key":
        path, _, parent, key = rng.choice(leaves)
        del parent[key]
        return Mutation(dumps(data).encode(), f"drop {path}", False)
    if op == "unknown-key":
        tables = [(p, v) for p, v, _, _ in leaves if isinstance(v, dict)] + [((), data)]
        path, t = rng.choice(tables)
        t["zz_unknown"] = 1
        return Mutation(dumps(data).encode(), f"unknown key in {path or 'top level'}", True)
    path, _, parent, key = rng.choice(leaves)
    n = rng.choice((40, 300, 3000))
    parent[key] = _Raw("[" * n + "]" * n)
    return Mutation(dumps(data).encode(), f"{path} -> {n} nested arrays", True)


_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eEdD][-+]?\d+)?")


_DATA_ROW = re.compile(r"^[\s0-9.eEdD+,;-]+$")


def _unit_places(lines: list[str]) -> list[tuple[int, re.Match]]:
    """Where a text data file states a unit: a CSV header's ``name [unit]`` or
    ``name (unit)`` cells (the first line that is no comment), an AT2 file's ``UNITS OF G``."""
    for i, ln in enumerate(lines):
        if re.search(r"UNITS OF\s+\w", ln, re.I):
            return [(i, m) for m in re.finditer(r"UNITS OF\s+(\w+)", ln, re.I)]
    for i, ln in enumerate(lines):
        if ln.strip() and not ln.lstrip().startswith("#"):
            if "," in ln and not _NUMBER.match(ln.strip()):
                return [(i, m) for m in re.finditer(r"[\[(]([^\])]*)[\])]", ln)]
            return []
    return []


def _text_level(rng: random.Random, raw: bytes) -> Mutation:
    lines = raw.decode("utf-8").split("\n")
    data_lines = [
        i for i, ln in enumerate(lines) if _NUMBER.search(ln) and not ln.lstrip().startswith("#")
    ]
    meta_lines = [i for i, ln in enumerate(lines) if re.match(r"^#\s*\w+\s*[:=]", ln)]
    op = rng.choice(("cell", "cell", "line-drop", "header-unit", "meta"))
    if op == "meta" and meta_lines:
        i = rng.choice(meta_lines)
        key = re.match(r"^#\s*(\w+)\s*[:=]", lines[i]).group(1)
        value = rng.choice(("nan Hz", "-1", "1e400", "", "abc", "../../../x", "9" * 400, "0"))
        lines[i] = f"# {key}: {value}"
        return Mutation("\n".join(lines).encode(), f"line {i + 1}: # {key}: {value!r}", False)
    if op == "header-unit":
        units = _unit_places(lines)
        if units:
            i, m = rng.choice(units)
            new = rng.choice(("furlong", "m^", "((m", "mm^200/mm^200", "kip^400/kip^400"))
            lines[i] = lines[i][: m.start(1)] + new + lines[i][m.end(1) :]
            return Mutation("\n".join(lines).encode(), f"line {i + 1}: unit -> {new!r}", True)
    if op == "line-drop" and len(lines) > 1:
        i = rng.randrange(len(lines))
        del lines[i]
        return Mutation("\n".join(lines).encode(), f"drop line {i + 1}", False)
    i = rng.choice(data_lines)
    cells = list(_NUMBER.finditer(lines[i]))
    m = rng.choice(cells)
    new, bad = rng.choice(
        (
            ("nan", True),
            ("inf", True),
            ("1e400", True),
            ("abc", True),
            ("-1e308", False),
            ("9" * 400, False),
        )
    )
    # only a line of numbers alone is measured data (a UFF ID line's "n_averages=15" is text
    # that some records carry unread)
    bad = bad and bool(_DATA_ROW.match(lines[i]))
    lines[i] = lines[i][: m.start()] + new + lines[i][m.end() :]
    return Mutation("\n".join(lines).encode(), f"line {i + 1}: {m.group()} -> {new}", bad)


def mutate(rng: random.Random, kind: str, raw: bytes) -> Mutation:
    """One mutation of a shipped file's bytes."""
    if rng.random() < 0.3:
        return _byte_level(rng, raw)
    if kind in ("table", "specimen", "test", "certification"):
        return _toml_level(rng, tomllib.loads(raw.decode("utf-8")))
    return _text_level(rng, raw)


# ------------------------------------------------------------------ running
@dataclass
class Failure:
    case: str
    file: str
    mutation: str
    reason: str


@dataclass
class Report:
    total: int = 0
    held: int = 0
    by_kind: Counter = field(default_factory=Counter)
    held_by_kind: Counter = field(default_factory=Counter)
    refused: int = 0
    accepted: int = 0
    failures: list[Failure] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "cases": self.total,
            "held": self.held,
            "did_not_hold": self.total - self.held,
            "refused": self.refused,
            "accepted": self.accepted,
            "by_kind": {k: [self.held_by_kind[k], self.by_kind[k]] for k in KINDS},
            "failures": [f.__dict__ for f in self.failures],
        }


def one_case(seed: int, i: int, scratch: Path, *, forked: bool = True, timeout: float = 30.0):
    """Make and run case ``i`` of ``seed``: (case id, source, mutation, outcome, verdict)."""
    rng = random.Random(f"{seed}:{i}")
    kind = KINDS[i % len(KINDS)]
    src = rng.choice(SOURCES[kind])
    raw = (REPO / src).read_bytes()
    mut = mutate(rng, kind, raw)
    folder = scratch / f"case-{i:05d}"
    folder.mkdir(parents=True)
    name = f"fz{i:05d}-{Path(src).name}"
    (folder / name).write_bytes(mut.data)
    run = run_forked if forked else run_subprocess
    out: Outcome = run(command(kind, name), cwd=folder, timeout=timeout)
    accepted_line = _ACCEPTED.get(kind)
    if (
        accepted_line
        and out.rc == 2
        and len(out.error_lines) == 1
        and accepted_line in out.error_lines[0]
        and not out.changed
    ):
        out.rc = 0  # the file was accepted; the command stopped on purpose after it
    if kind == "record" and out.rc == EXIT_LIMITS and "table limit" in out.stdout:
        # the record was read and simulated; the physics guards flag a run beyond the
        # table's limits with this status (stsi_hil.guards.EXIT_LIMITS)
        out.rc = 0
    verdict = judge(out, needles=(name,), must_refuse=mut.must_refuse)
    shutil.rmtree(folder, ignore_errors=True)
    return f"{seed}:{i}", src, mut, out, verdict


def fuzz(
    n_cases: int,
    seed: int = 0,
    *,
    scratch: Path | None = None,
    forked: bool = True,
    progress=None,
) -> Report:
    """Run ``n_cases`` seeded cases; the :class:`Report` of what held."""
    rep = Report()
    tmp = None
    if scratch is None:
        tmp = tempfile.TemporaryDirectory(prefix="stsi-fuzz-")
        scratch = Path(tmp.name)
    try:
        for i in range(n_cases):
            case, src, mut, out, verdict = one_case(seed, i, scratch, forked=forked)
            kind = KINDS[i % len(KINDS)]
            rep.total += 1
            rep.by_kind[kind] += 1
            rep.refused += out.rc == 2
            rep.accepted += out.rc == 0
            if verdict is None:
                rep.held += 1
                rep.held_by_kind[kind] += 1
            else:
                rep.failures.append(Failure(case, src, mut.what, verdict))
            if progress:
                progress(i, case, src, mut, out, verdict)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return rep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200, help="number of cases (default 200)")
    ap.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    ap.add_argument(
        "--subprocess",
        action="store_true",
        help="a fresh interpreter per case (python -m stsi_hil.cli) instead of a forked child",
    )
    ap.add_argument("--show", type=int, default=20, help="print this many failures (default 20)")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per case")
    args = ap.parse_args(argv)

    def progress(i, case, src, mut, out, verdict):
        if args.verbose:
            mark = "ok " if verdict is None else "BAD"
            print(
                f"{mark} {case} {src}: {mut.what} -> rc {out.rc}: {verdict or out.last_line()}"[
                    :240
                ]
            )

    rep = fuzz(args.cases, args.seed, forked=not args.subprocess, progress=progress)
    if args.json:
        print(json.dumps(rep.as_dict(), indent=2))
        return 0 if rep.held == rep.total else 1
    print(
        f"{rep.total} cases (seed {args.seed}): {rep.held} held, {rep.total - rep.held} did not "
        f"({rep.refused} refused, {rep.accepted} accepted)"
    )
    for k in KINDS:
        print(f"  {k:14s} {rep.held_by_kind[k]:5d} / {rep.by_kind[k]:5d} held")
    reasons = Counter(f.reason.split(":")[0] for f in rep.failures)
    for r, n in reasons.most_common():
        print(f"  {n:5d}  {r}")
    for f in rep.failures[: args.show]:
        print(f"  {f.case} {f.file}: {f.mutation}: {f.reason}"[:300])
    return 0 if rep.held == rep.total else 1


if __name__ == "__main__":
    sys.exit(main())
