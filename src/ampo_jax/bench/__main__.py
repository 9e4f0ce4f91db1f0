"""``python -m ampo_jax.bench WORKER_JSON``: one child process of ``epochs.bench_epochs``; prints its
result as one JSON line."""

import json
import sys

from ampo_jax.bench import epochs

if __name__ == "__main__":
    print(json.dumps(epochs.worker(json.loads(sys.argv[1]))))
