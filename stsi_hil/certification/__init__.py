"""Certification runs: sequences of test profiles, acceptance criteria, response spectra,
reports and FRF export (``stsi certify``).

Modules: :mod:`~stsi_hil.certification.criteria` (declared measurements and outcomes),
:mod:`~stsi_hil.certification.spectra` (Nigam–Jennings response spectra, SRP 3.7.1 match,
AC156 / IEEE 693 / tabular RRS), :mod:`~stsi_hil.certification.sequence` (profiles and
running them), :mod:`~stsi_hil.certification.report` (HTML + JSON),
:mod:`~stsi_hil.certification.export` (UFF58 and CSV).
"""
