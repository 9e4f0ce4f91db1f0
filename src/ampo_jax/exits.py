"""The exit codes of ``ampo``'s commands, shared by the CLI and the library that starts ``ampo``
processes of its own (a sweep's workers and cluster jobs read their cells' outcomes from them)."""

USAGE = 2  # bad input: a one-line error, nothing written
NONFINITE = 3  # the NaN guard stopped the run
INTERRUPTED = 130  # SIGINT stopped the run after a checkpointed epoch (the shell's 128 + SIGINT)
