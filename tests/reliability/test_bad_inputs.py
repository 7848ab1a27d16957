"""Every bad input of the corpus, and a seeded share of the fuzzer's, through the real CLI.

The corpus (:mod:`reliability.make_corpus`) runs each case as ``python -m stsi_hil.cli`` in
a fresh interpreter; the fuzzer (:mod:`reliability.fuzz_inputs`) forks children of this
process that call the CLI's ``main`` (the same code, without the interpreter's start-up per
case). Each case must end in exit status 2 with one line on stderr naming the file and the
key, line or flag, no traceback, no hang (a per-case timeout), and its folder unchanged
(hashed before and after). The fuzzer's accepted mutations must run cleanly.
"""

from __future__ import annotations

import pytest

from reliability import fuzz_inputs
from reliability.make_corpus import cases
from reliability.runner import judge, run_subprocess

CASES = cases()


def test_corpus_names_are_unique():
    names = [c.name for c in CASES]
    assert len(names) == len(set(names))
    assert len(names) >= 100


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_is_refused_in_one_line(case, tmp_path):
    work = case.write(tmp_path)
    out = run_subprocess(case.argv, cwd=work, timeout=case.timeout, watch=tmp_path)
    verdict = judge(out, needles=case.needles)
    assert verdict is None, f"{case.name}: {verdict}\nstderr: {out.stderr[-2000:]}"


def test_seeded_fuzz_subset_holds(tmp_path):
    """A seeded share of the fuzzer over every shipped profile and record: every mutation
    refused in one line naming the file, or accepted cleanly (``python
    tests/reliability/fuzz_inputs.py --cases N`` runs more and prints the counts)."""
    report = fuzz_inputs.fuzz(n_cases=80, seed=2024, scratch=tmp_path)
    assert report.total == 80
    # every file kind is covered by the subset
    assert set(report.by_kind) == set(fuzz_inputs.KINDS)
    bad = "\n".join(f"{f.case}: {f.reason}" for f in report.failures)
    assert report.held == report.total, f"{report.total - report.held} did not hold:\n{bad}"
