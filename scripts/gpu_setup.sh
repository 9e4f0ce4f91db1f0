#!/usr/bin/env bash
# On a GPU machine with no network (Python 3.12; jax/jaxlib with CUDA, flax, optax, orbax-checkpoint
# and chex preinstalled; no mujoco, mujoco-mjx, brax or tensorboardX): install what is missing from
# the wheels folder that scripts/gpu_wheels.sh downloaded where there is network, without touching the
# preinstalled jax, then run the fast test suite and `ampo bench --quick` on the machine's own jax.
# docs/usage.md, "Running on a GPU".
#
#   bash scripts/gpu_setup.sh [--no-tests] [--no-bench] [--wheels DIR] [-- PYTEST_ARGS...]
#
# PYTEST_ARGS replace the default `-q` (the whole fast suite): e.g. `-- -q -x tests/test_sac.py`.
# Results go to $OUT (the device machine sets it; default runs/gpu): pytest.log and bench/.
# It installs into the interpreter $PYTHON (default python3), which on a lent machine is thrown away
# afterwards; everything is installed with --no-deps from the folder only (--no-index), so pip can
# neither reach a registry nor replace jax. Exit status: non-zero if a step failed.
set -uo pipefail
cd "$(dirname "$0")/.."

die() { echo "gpu_setup: $*" >&2; exit 2; }

PY=${PYTHON:-python3}
WHEELS=wheels/py312
OUTDIR=${OUT:-runs/gpu}
RUN_TESTS=1
RUN_BENCH=1
PYTEST_ARGS=(-q)
while [ $# -gt 0 ]; do
    case "$1" in
        --no-tests) RUN_TESTS=0 ;;
        --no-bench) RUN_BENCH=0 ;;
        --wheels) [ $# -ge 2 ] || die "--wheels needs a folder"; WHEELS=$2; shift ;;
        --) shift; PYTEST_ARGS=("$@"); break ;;
        *) die "unknown argument $1 (valid: --no-tests, --no-bench, --wheels DIR, -- PYTEST_ARGS)" ;;
    esac
    shift
done

command -v "$PY" >/dev/null 2>&1 || die "no Python interpreter $PY (set PYTHON)"
ls "$WHEELS"/*.whl >/dev/null 2>&1 || die "no wheels in $WHEELS: run scripts/gpu_wheels.sh (make gpu-wheels) on a machine with network first"
"$PY" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' \
    || die "$("$PY" -V 2>&1) here, but the wheels in $WHEELS are for Python 3.12"
JAX_BEFORE=$("$PY" -c 'import jax, jaxlib; print(jax.__version__, jaxlib.__version__)' 2>/dev/null) \
    || die "$PY has no jax: this script uses the machine's preinstalled jax and installs none"
mkdir -p "$OUTDIR"

# The packages of scripts/gpu_wheels.txt that are not installed yet (a present one is kept as it is).
# scripts/gpu_wheels_plot.txt too where the folder has its wheels (scripts/gpu_wheels.sh --plot).
LISTS=scripts/gpu_wheels.txt
ls "$WHEELS"/matplotlib-*.whl >/dev/null 2>&1 && LISTS="$LISTS scripts/gpu_wheels_plot.txt"
MISSING=$(LISTS=$LISTS "$PY" - <<'EOF'
import os
from importlib.metadata import PackageNotFoundError, version
for line in (line for path in os.environ["LISTS"].split() for line in open(path)):
    req = line.split("#")[0].strip()
    if not req:
        continue
    try:
        version(req.split("==")[0])
    except PackageNotFoundError:
        print(req)
EOF
) || die "could not read $LISTS"
export PIP_BREAK_SYSTEM_PACKAGES=1 PIP_DISABLE_PIP_VERSION_CHECK=1  # a throwaway machine's system Python
PIP=("$PY" -m pip install --quiet --no-index --find-links "$WHEELS" --no-deps)
if [ -n "$MISSING" ]; then
    echo "gpu_setup: installing from $WHEELS: $(echo $MISSING)"
    "${PIP[@]}" $MISSING || die "pip could not install the wheels above from $WHEELS"
fi
# ampo_jax itself; its build backend (setuptools, wheel) comes from the folder too.
"${PIP[@]}" -e . || die "pip could not install ampo_jax (-e .) from $WHEELS"
JAX_AFTER=$("$PY" -c 'import jax, jaxlib; print(jax.__version__, jaxlib.__version__)')
[ "$JAX_BEFORE" = "$JAX_AFTER" ] || die "jax/jaxlib changed from $JAX_BEFORE to $JAX_AFTER"

"$PY" - <<'EOF' | tee "$OUTDIR/versions.txt"
import platform
from importlib.metadata import version
import jax
pkgs = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "chex", "numpy", "mujoco", "mujoco-mjx", "brax")
print("python", platform.python_version(), "|", ", ".join(f"{p} {version(p)}" for p in pkgs))
print("jax backend", jax.default_backend(), "| devices", jax.devices())
EOF

status=0
if [ "$RUN_TESTS" = 1 ]; then
    ARGS=("${PYTEST_ARGS[@]}")
    if ! "$PY" -c 'import matplotlib' 2>/dev/null; then
        # The plotting stack is optional in the folder (scripts/gpu_wheels.sh --plot): without it,
        # leave out the tests of `ampo plot`, which never touches jax.
        echo "gpu_setup: no matplotlib: leaving out the plot tests (tests/test_plot.py, -k 'not plot')"
        ARGS+=(--ignore=tests/test_plot.py -k "not plot")
    fi
    echo "gpu_setup: python -m pytest ${ARGS[*]}"
    "$PY" -m pytest -p no:cacheprovider "${ARGS[@]}" 2>&1 | tee "$OUTDIR/pytest.log"
    [ "${PIPESTATUS[0]}" = 0 ] || status=1
fi
if [ "$RUN_BENCH" = 1 ]; then
    echo "gpu_setup: ampo bench --quick --out $OUTDIR/bench"
    "$PY" -m ampo_jax bench --quick --out "$OUTDIR/bench" --overwrite || status=1
fi
exit $status
