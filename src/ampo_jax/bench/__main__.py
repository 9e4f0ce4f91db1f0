"""``python -m ampo_jax.bench WORKER_JSON``: one child process of ``epochs.bench_epochs`` or, for
``{"ab": spec}``, of ``ab.run_ab``; prints its result as one JSON line."""

import json
import sys

if __name__ == "__main__":
    spec = json.loads(sys.argv[1])
    if "ab" in spec:
        from ampo_jax.bench import ab

        print(json.dumps(ab.worker(spec["ab"])))
    else:
        from ampo_jax.bench import epochs

        print(json.dumps(epochs.worker(spec)))
