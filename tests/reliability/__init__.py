"""Reliability tests: bad inputs through the real command line (a generated corpus and a
seeded fuzzer over the shipped profiles and records)."""
