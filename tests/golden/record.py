"""Record (or check) the golden ``metrics.csv`` files that prove a restructuring changed no number.

Each case is a 2-seed, 2-epoch smoke run of one algorithm on one env, trained by the ``ampo`` CLI
exactly as a user would: every algorithm on inverted_pendulum (PETS and SLBO included), MBPO with the
multi-step loss, MBPO on hopper, and one 2-value vmapped study (its point folders' metrics.csv files
in one golden file, each after a ``# <point folder>`` line). ``python tests/golden/record.py`` writes ``tests/golden/<case>.csv``;
``python tests/golden/record.py --check`` trains the same cases and compares byte for byte (the slow
test ``tests/test_golden.py`` does this). Recording also writes ``tests/golden/versions.json``: the
jax, jaxlib, mujoco and mujoco-mjx versions, backend and CPU architecture the files were made with
and the CPU kind (``cpu_kind``: model name, family, AVX-512). Float rounding differs between CPU
kinds and XLA versions, so the test compares only where ``installed_versions()`` equals that record:
every file differed between a Zen 1 and a Zen 5 EPYC at one commit, the sac case included. On
another machine, record at the commit before the change, then ``--check`` at the change.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
CASES = [("inverted_pendulum", algo) for algo in
         ("sac", "mbpo", "ampo", "ampo-mmd", "ampo-sw", "ampo-adda", "ampo-nostop", "pets", "slbo")] + [
    ("hopper", "mbpo"), ("inverted_pendulum", "mbpo-multistep"), ("inverted_pendulum", "ampo-study")]
# cases that are an algorithm plus arguments (the case's name: <algo>-<suffix>)
EXTRA = {"mbpo-multistep": ("mbpo", ["--set", "model.loss=nll+multistep"]),
         "ampo-study": ("ampo", ["--vmap", "adapt.stop_epoch=0,2"])}


VERSIONS = os.path.join(HERE, "versions.json")
PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx")


def cpu_kind() -> str:
    """The CPU as far as rounding goes: /proc/cpuinfo's model name and cpu family, and whether it has
    AVX-512 (XLA's vector code, so the rounding, differs with it): "AMD EPYC, family 26, AVX-512"."""
    from ampo_jax.bench.harness import cpu_name

    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
    except OSError:
        return cpu_name()
    family = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("cpu family")), "?")
    avx512 = "avx512f" in info.split()  # a token of the "flags" lines only
    return f"{cpu_name()}, family {family}, {'AVX-512' if avx512 else 'no AVX-512'}"


def installed_versions() -> dict[str, str]:
    """What decides the goldens' rounding here: the packages' versions, jax's backend, the CPU."""
    from importlib.metadata import version

    import jax

    return {**{p: version(p) for p in PACKAGES}, "backend": jax.default_backend(), "machine": platform.machine(),
            "cpu": cpu_kind()}


def recorded_versions() -> dict[str, str]:
    with open(VERSIONS) as f:
        return json.load(f)


def version_differences() -> dict[str, tuple]:
    """{key: (installed, recorded)} for each recorded version or CPU kind this machine does not match."""
    have = installed_versions()
    return {k: (have.get(k), v) for k, v in recorded_versions().items() if have.get(k) != v}


def case_name(env: str, algo: str) -> str:
    return f"{env}-{algo}"


def train_case(env: str, algo: str, out: str) -> bytes:
    """metrics.csv of ``ampo train --preset smoke --seeds 2 --epochs 2`` for one case (a study: its
    points' files, each after a line naming its folder)."""
    algo, extra = EXTRA.get(algo, (algo, []))
    cmd = [sys.executable, "-m", "ampo_jax", "train", "--env", env, "--algo", algo, "--preset", "smoke",
           "--seeds", "2", "--epochs", "2", "--progress", "off", "--checkpoint-every", "0", "--out", out, *extra]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    if os.path.exists(os.path.join(out, "metrics.csv")):
        with open(os.path.join(out, "metrics.csv"), "rb") as f:
            return f.read()
    points = sorted(d for d in os.listdir(out) if os.path.exists(os.path.join(out, d, "metrics.csv")))
    if not points:
        raise FileNotFoundError(f"{out}: no metrics.csv, nor a point folder holding one")
    got = b""
    for d in points:
        with open(os.path.join(out, d, "metrics.csv"), "rb") as f:
            got += f"# {d}\n".encode() + f.read()
    return got


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare with the recorded files instead")
    names = [case_name(env, algo) for env, algo in CASES]
    parser.add_argument("--case", action="append", choices=names, metavar="NAME",
                        help=f"only this case (repeatable; default: all): {', '.join(names)}")
    args = parser.parse_args()
    differ = []
    if args.check and installed_versions() != recorded_versions():
        print(f"note: recorded with {recorded_versions()}, running {installed_versions()}: may differ")
    with tempfile.TemporaryDirectory() as tmp:
        for env, algo in CASES:
            name = case_name(env, algo)
            if args.case and name not in args.case:
                continue
            got = train_case(env, algo, os.path.join(tmp, name))
            path = os.path.join(HERE, name + ".csv")
            if args.check:
                with open(path, "rb") as f:
                    same = f.read() == got
                print(f"{name}: {'identical' if same else 'DIFFERENT'}")
                differ += [] if same else [name]
            else:
                with open(path, "wb") as f:
                    f.write(got)
                print(f"{name}: recorded {path}")
    if not args.check:
        with open(VERSIONS, "w") as f:
            json.dump(installed_versions(), f, indent=1)
            f.write("\n")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
