"""Proof that a restructuring moved no number: every algorithm's smoke run equals its recorded
``metrics.csv`` byte for byte (``tests/golden/record.py`` records and checks; about 8 minutes)."""

import os
import sys

import jax
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "golden"))
import record  # noqa: E402

# Recorded with jax 0.10.2 on an x86_64 CPU: other XLA versions may round differently.
pytestmark = [pytest.mark.slow, pytest.mark.skipif(jax.__version__ != "0.10.2" or jax.default_backend() != "cpu",
                                                   reason="golden files recorded with jax 0.10.2 on CPU")]


@pytest.mark.parametrize("env,algo", record.CASES, ids=[record.case_name(*c) for c in record.CASES])
def test_smoke_metrics_equal_the_recorded_golden_file_byte_for_byte(env, algo, tmp_path):
    got = record.train_case(env, algo, str(tmp_path / "run"))
    with open(os.path.join(record.HERE, record.case_name(env, algo) + ".csv"), "rb") as f:
        assert got == f.read()
