"""Proof that a restructuring moved no number: every algorithm's smoke run, MBPO with the multi-step
loss and a 2-value vmapped study equal their recorded ``metrics.csv`` byte for byte
(``tests/golden/record.py`` records and checks; about 25 minutes on a 2-core AMD EPYC)."""

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "golden"))
import record  # noqa: E402

# Recorded with the versions and the CPU kind in tests/golden/versions.json (jax/jaxlib 0.10.2, mujoco
# 3.17.0, x86_64, the CPU's model name, family and AVX-512): other XLA or MuJoCo versions and other
# CPU kinds round differently (a Zen 1 and a Zen 5 EPYC differed in every file at one commit), so
# the comparison runs only there. The files were last recorded on a Zen 5 EPYC (family 26,
# 2026-12-24) twice: when the model training's set-up began following the buffer's fill (the split
# and the bootstraps by keyed hashes, the training MSE on a sample), against the files recorded on
# that machine at the commit before, every model-based file moved and the sac file did not; then
# when the RK4 envs' step became one rolled loop (envs/integrators.py), every file moved, sac's too.
_DIFF = ", ".join(f"{k} {have} (recorded {v})" for k, (have, v) in record.version_differences().items())
pytestmark = [pytest.mark.slow, pytest.mark.skipif(bool(_DIFF), reason=f"golden files are exact for other versions: {_DIFF}")]


@pytest.mark.parametrize("env,algo", record.CASES, ids=[record.case_name(*c) for c in record.CASES])
def test_smoke_metrics_equal_the_recorded_golden_file_byte_for_byte(env, algo, tmp_path):
    got = record.train_case(env, algo, str(tmp_path / "run"))
    with open(os.path.join(record.HERE, record.case_name(env, algo) + ".csv"), "rb") as f:
        assert got == f.read()
