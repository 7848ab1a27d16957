"""The command line as one tool: every command listed, and the rules every option keeps,
checked on argparse's own parser objects so that the next command added cannot break
them (one spelling per concept, one meaning per name, units through the one quantity
parser, ``--out`` a file and folders ``DIR``, old spellings hidden but working)."""

from __future__ import annotations

import argparse
import re

import pytest

from stsi_hil import cli
from stsi_hil.commands import COMMAND_ALIASES, COMMANDS
from stsi_hil.commands._args import is_alias

from clisupport import run_cli

NAMES = tuple(COMMANDS)


def _children(parser: argparse.ArgumentParser):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            seen = set()
            for child in a.choices.values():
                if id(child) not in seen:
                    seen.add(id(child))
                    yield child


def _leaves(parser: argparse.ArgumentParser):
    """The parsers of the commands that run (``stsi model frf``, not ``stsi model``)."""
    kids = list(_children(parser))
    if not kids:
        yield parser
    for k in kids:
        yield from _leaves(k)


def _tree() -> dict[str, argparse.ArgumentParser]:
    """prog -> parser of every command and nested command, each built as ``stsi NAME``
    builds it (the modules are imported only for the command named)."""
    out = {}
    for name in NAMES:
        top = cli.build_parser([name])
        (sub,) = [a for a in top._actions if isinstance(a, argparse._SubParsersAction)]
        for leaf in _leaves(sub.choices[name]):
            out[leaf.prog] = leaf
    return out


TREE = _tree()


def _options(parser, *, aliases: bool = False):
    for a in parser._actions:
        if not a.option_strings or isinstance(a, argparse._HelpAction):
            continue
        if is_alias(a) == aliases:
            yield a


#: words that spell one concept: a command may use one of them, and every command that
#: has the concept uses the same one (the others may only be hidden old spellings)
CONCEPTS = {
    "lowest frequency of a band": {"--fmin", "--f-min", "--freq-min", "--min-freq", "--f-lo"},
    "highest frequency of a band": {"--fmax", "--f-max", "--freq-max", "--max-freq", "--f-hi"},
    "the device (its URL)": {"--device", "--bus", "--port", "--url", "--channel"},
    "control loop rate": {"--rate", "--loop-rate", "--fs", "--sample-rate"},
    "random seed": {"--seed", "--random-seed", "--rng-seed"},
    "SCHED_FIFO priority": {"--priority", "--rt-priority"},
    "how long": {"--duration", "--seconds", "--length"},
    "the level of a test": {"--level", "--percent"},
    "the file written": {"--out", "--output", "--out-file", "--output-file"},
    "a folder written": {"--out-dir", "--outdir", "--folder", "--output-dir"},
}

#: options that several commands have, and the word each one's help must contain: a name
#: with a second meaning fails here (``--alpha`` was a significance level in one command
#: and an iteration gain in another); a new shared name must be added, meaning and all
SHARED = {
    "--profiles": "profiles",
    "--quiet": "progress",
    "--json": "JSON",
    "--table": "table",
    "--specimen": "specimen",
    "--set": "override",
    "--device": "URL",
    "--f-min": "frequency",
    "--f-max": "frequency",
    "--out": "write",
    "--plot": "write",
    "--csv": "write",
    "--report": "write",
    "--runs": "run logs",
    "--resolution": "resolution",
    "--seed": "seed",
    "--loop-rate": "loop rate",
    "--effects": "effect",
    "--duration": "long",
    "--points": "lines",
    "--rt-priority": "SCHED_FIFO",
}


def test_help_lists_every_command():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for name in NAMES:
        assert f"    {name}" in proc.stdout, name
    assert "    sim " not in proc.stdout  # the old name works but is not listed


def test_the_tree_holds_every_command():
    progs = set(TREE)
    assert {"stsi model frf", "stsi model sweep", "stsi serve-sim", "stsi simulate"} <= progs
    assert len(progs) == len(NAMES) + 1  # model has two


def test_one_spelling_per_concept():
    for concept, words in CONCEPTS.items():
        used = {
            s: prog
            for prog, p in TREE.items()
            for a in _options(p)
            for s in a.option_strings
            if s in words
        }
        assert len(set(used)) <= 1, f"{concept}: spelled {used}"


def test_spellings_that_differ_only_in_dashes_are_one_option():
    seen: dict[str, set[str]] = {}
    for p in TREE.values():
        for a in _options(p):
            for s in a.option_strings:
                seen.setdefault(re.sub(r"[-_]", "", s).lower(), set()).add(s)
    assert not {k: v for k, v in seen.items() if len(v) > 1}


def test_no_option_name_has_two_meanings():
    by_name: dict[str, list[tuple[str, argparse.Action]]] = {}
    for prog, p in TREE.items():
        for a in _options(p):
            for s in a.option_strings:
                by_name.setdefault(s, []).append((prog, a))
    for name, uses in by_name.items():
        commands = {prog.split()[1] for prog, _ in uses}
        if len(commands) < 2:
            continue
        assert name in SHARED, f"{name} is in {sorted(commands)}: add it to SHARED with its meaning"
        for prog, a in uses:
            assert SHARED[name].lower() in (a.help or "").lower(), (prog, name, a.help)
        kinds = {(a.dest, getattr(a.type, "__name__", repr(a.type)), a.nargs) for _, a in uses}
        assert len(kinds) == 1, (name, kinds)


#: old spellings that are a current name elsewhere, each kept for the scripts that use it:
#: ``stsi model sweep --out DIR`` (now ``--out-dir``; ``--out`` is a file everywhere else)
OLD_CLASHES = {("stsi model sweep", "--out")}


def test_old_spellings_are_hidden_and_never_a_current_name():
    current = {s for p in TREE.values() for a in _options(p) for s in a.option_strings}
    for prog, p in TREE.items():
        for a in _options(p, aliases=True):
            assert a.help == argparse.SUPPRESS, (prog, a.option_strings)
            for s in a.option_strings:
                if (prog, s) not in OLD_CLASHES:
                    assert s not in current, f"{prog}: old spelling {s} is current elsewhere"
                assert f"{s} " not in p.format_help(), (prog, s)


def test_out_is_a_file_and_folders_are_dir():
    files = folders = 0
    for prog, p in TREE.items():
        for a in _options(p):
            kind = getattr(a.type, "__name__", None)
            if "--out" in a.option_strings:
                assert kind == "file name", prog
            if kind == "file name":
                assert a.metavar == "FILE", (prog, a.option_strings)
                files += 1
            if kind == "output_folder":
                assert a.metavar == "DIR", (prog, a.option_strings)
                assert not {"--out", "--output"} & set(a.option_strings), prog
                folders += 1
    assert files >= 10 and folders >= 5


def test_every_command_has_quiet():
    for prog, p in TREE.items():
        names = {s for a in _options(p) for s in a.option_strings}
        assert "--quiet" in names, prog


# a value with a unit that is not the flag's own, and what it is in the flag's unit
EQUIVALENT = {
    "Hz": ("1.5kHz", 1500.0),
    "s": ("2min", 120.0),
    "us": ("1.5ms", 1500.0),
    "m": ("5mm", 0.005),
    "m/s^2": ("0.5g", 0.5 * 9.80665),
    "%": ("50%", 50.0),
}
#: a unit named in a flag's help, in parentheses as the flag's unit: "(Hz; default 30)"
HELP_UNIT = re.compile(r"\((Hz|kHz|s|ms|µs|us|m|mm|%|m/s\^2|MPa|Pa|V)\s*[;,)]")


def test_every_flag_whose_help_names_a_unit_takes_a_value_with_units():
    checked = 0
    for prog, p in TREE.items():
        for a in _options(p):
            m = HELP_UNIT.search(a.help or "")
            unit = getattr(a.type, "unit", None)
            if m is None and unit is None:
                continue
            where = (prog, a.option_strings[0])
            assert unit is not None, f"{where}: help names {m.group(1)} but takes no unit"
            shown = {"us": "µs"}.get(unit, unit)
            assert f"({shown}" in a.help, f"{where}: help does not say its unit {shown}"
            text, value = EQUIVALENT[unit]
            assert a.type(text) == pytest.approx(value), where
            assert a.type(f"2{unit}") == pytest.approx(a.type("2")), where  # bare = unit
            with pytest.raises(argparse.ArgumentTypeError):
                a.type("2 V")  # another dimension is refused
            checked += 1
    assert checked >= 15


def test_old_names_and_spellings_still_work_and_say_so(tmp_path):
    ok = run_cli("model", "frf", "--table", "nbut", "--fmin", "1", "--fmax", "10", "--json")
    new = run_cli("model", "frf", "--table", "nbut", "--f-min", "1Hz", "--f-max", "10", "--json")
    assert ok.returncode == new.returncode == 0, ok.stderr
    assert ok.stdout == new.stdout
    notes = [ln for ln in ok.stderr.splitlines() if "old spelling" in ln]
    assert len(notes) == 2 and all(ln.startswith("stsi model frf: warning:") for ln in notes)
    assert new.stderr == ""
    assert set(COMMAND_ALIASES) == {"sim"}
    old = run_cli("sim", "--bus", "udp:x", "--table", "nbut")
    lines = old.stderr.splitlines()
    assert old.returncode == 2 and len(lines) == 1, old.stderr
    assert lines[0].startswith("stsi serve-sim: error:") and "unknown scheme 'udp'" in lines[0]
    assert "--bus is an old spelling of --device" in lines[0]


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["run", "nbut-sine-7hz", "--device", "sim:nbut", "--out", "."], "--out"),  # argparse
        (["model", "frf", "--table", "nope"], "unknown table profile"),  # the project's own
        (["model", "frf", "--table", "nbut", "--f-min", "3mm"], "--f-min"),
        (["frf", "missing.h5"], "missing.h5"),
    ],
)
def test_every_error_is_one_line_named_by_its_command(argv, needle, tmp_path):
    proc = run_cli(*argv, cwd=tmp_path)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    prog = " ".join(["stsi", *argv[:2]]) if argv[0] == "model" else f"stsi {argv[0]}"
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    assert needle in lines[0] and "Traceback" not in proc.stderr


def test_an_unknown_command_is_one_line():
    proc = run_cli("calibrat", "x.csv")
    assert proc.returncode == 2 and "invalid choice: 'calibrat'" in proc.stderr
    assert "Traceback" not in proc.stderr
