"""Parts 2 to 4 of ``ampo bench``: the smoke-size AMPO epoch program, in child processes.

``worker`` (``python -m ampo_jax.bench WORKER_JSON``) compiles the vmapped epoch of some seeds
(timed, cold or from the persistent cache), runs it, reports its peak RSS and XLA's memory figures,
and optionally drives the same epoch's work per step (``PerStepEpoch``). ``bench_epochs`` runs the
workers: the cold compile and the per-step epoch, the cached compile, then the seeds scaling.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ampo_jax import adaptation, algorithms, config as config_lib, cost, dynamics, envs, loop, model_training
from ampo_jax.bench import harness, units as units_lib
from ampo_jax.bench.report import fmt_mib
from ampo_jax.trainer import CompiledEpoch, Trainer


def epoch_config(env_name: str, seeds: int) -> config_lib.Config:
    """The smoke-size AMPO epoch; model trainings run exactly their pass cap (patience = cap), so every
    seed and both drivers do the same work."""
    cap = config_lib.SMOKE_MODEL_BASED["model"]["max_passes"]
    return config_lib.resolve(env_name, "ampo", "smoke", {"model.patience": str(cap)}, seeds=seeds)


class PerStepEpoch:
    """The compiled epoch's work driven from Python, each unit one jitted call (carries donated), with
    the schedules of ``algorithms`` at ``epoch_index``: per chunk a model training (``model_training.prepare``,
    then per pass a shuffle, ``num_minibatches`` minibatch steps and a holdout check whose result the
    host waits for), k rollout steps, G2 adaptation iterations and the closing MMD check (while
    ``algorithms.adapting``), then the chunk's real steps (env step and G3 SAC updates each); then the
    evaluation episodes step by step. Same counts as the compiled epoch; the results are not used."""

    def __init__(self, cfg: config_lib.Config, env, epoch_index: int):
        self.cfg, self.env, self.epoch_index = cfg, env, epoch_index
        program = loop.make_train(cfg, env)
        self.program = program
        self.k = algorithms.rollout_length(cfg, epoch_index)
        self.window = algorithms.model_window(cfg, self.k)
        self.g2 = algorithms.adapt_steps(cfg, epoch_index) if algorithms.adapting(cfg, epoch_index) else 0
        self.chunks = algorithms.chunks_per_epoch(cfg)
        self.chunk_len = cfg.loop.epoch_length // self.chunks
        units = units_lib.make_units(cfg, program, self.window)
        self.step = {name: jax.jit(getattr(units, name), donate_argnums=0) for name in units_lib.UNITS}
        dc = cfg.model

        def shuffle(d, key):  # one pass's key and rows, as model_training.train draws them
            key, k_shuffle = jax.random.split(key)
            return key, model_training.pass_rows(d, k_shuffle, dc)

        self.prepare = jax.jit(lambda data, size, key: units_lib.training_data(data, size, key, dc))
        self.shuffle = jax.jit(shuffle)
        self.holdout = jax.jit(dynamics.holdout_mse)
        # the final params: the per-step epoch does not restore each member's best pass
        self.finish = jax.jit(lambda params, opt_state, d: model_training.trained_state(params, opt_state, d, dc)[0])
        if program.model is not None:  # the model buffer moves into the rollout's carry
            self.rollout_start = jax.jit(program.model.rollout_start, donate_argnums=1)
        self.adapt_check = jax.jit(self._adapt_check)
        self.eval_start = jax.jit(lambda key: jax.vmap(env.reset)(jax.random.split(key, cfg.loop.eval_episodes)))
        self.eval_step = jax.jit(self._eval_step)

    def _adapt_check(self, ts, c: adaptation.IterationCarry, key):
        """``adaptation.adapt``'s closing check (``adaptation.feature_mmd``)."""
        samplers = self.program.model.input_samplers(ts.model, ts.buffer, ts.model_buffer, self.window,
                                                     self.cfg.adapt.batch_size)
        return adaptation.feature_mmd(c.real, c.sim, *samplers, key, self.cfg.adapt)

    def _eval_step(self, agent_state, states, alive):
        states = jax.vmap(self.env.step)(states, self.program.agent.act_deterministic(agent_state, states.obs))
        return states, alive & ~(states.terminated | states.truncated)

    def train_model(self, ts, size, key):
        """A model training of ``max_passes`` passes (patience = cap: every training runs its cap)."""
        dc = self.cfg.model
        d = self.prepare(ts.buffer.data, size, key)
        k_loop = model_training.training_keys(key)[1]
        num_batches = int(model_training.num_minibatches(d, dc))  # the while loop's trip count, read by the host
        c = (ts.model.params, ts.model.opt_state)
        for _ in range(dc.max_passes):
            k_loop, rows = self.shuffle(d, k_loop)
            for b in range(num_batches):
                c = self.step["model_step"](c, jnp.int32(b), d, rows)
            self.holdout(c[0], d.xh, d.yh, d.n_hold).block_until_ready()  # the host decides whether to stop
        return ts.replace(model=self.finish(*c, d))

    def rollout(self, ts, key):
        rc = self.rollout_start(ts.buffer, ts.model_buffer, key)
        for i in range(self.k):
            rc = self.step["rollout_step"](rc, jnp.int32(i), ts.model, ts.agent)
        return ts.replace(model_buffer=rc.buffer)

    def adapt(self, ts, key):
        k_iterations, k_check = jax.random.split(key)
        c = harness.copy(adaptation.iteration_start(ts.adapt, ts.model.params))  # donated: must alias nothing
        for i in range(self.g2):
            c = self.step["adapt_iteration"](c, jnp.int32(i), ts, k_iterations)
        self.adapt_check(ts, c, k_check).block_until_ready()
        params = ts.model.params.replace(features=c.sim)  # the adapted extractor becomes the model's
        return ts.replace(adapt=c.state, model=ts.model.replace(params=params))

    def evaluate(self, ts, key):
        states, alive = self.eval_start(key), jnp.ones((self.cfg.loop.eval_episodes,), bool)
        for _ in range(self.cfg.loop.eval_max_steps):
            states, alive = self.eval_step(ts.agent, states, alive)
            if not bool(jnp.any(alive)):
                break

    def run(self, ts):
        """One epoch's work on ``ts`` (one seed); returns the state, computed."""
        cfg = self.cfg
        for chunk in range(self.chunks):
            k_model, k_roll, k_adapt = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(1), chunk), 3)
            if self.program.model is not None:
                ts = self.train_model(ts, loop.real_rows(cfg, self.epoch_index, chunk * self.chunk_len), k_model)
                ts = self.rollout(ts, k_roll)
            if self.g2:
                ts = self.adapt(ts, k_adapt)
            for t in range(self.chunk_len):
                ts = self.step["env_step"](ts, jnp.int32(t))
                for i in range(cfg.loop.updates_per_step):
                    ts = self.step["sac_update"](ts, jnp.int32(i))
        self.evaluate(ts, jax.random.PRNGKey(2))
        return harness.ready(ts)

    def time(self, ts) -> dict:
        """Seconds of one epoch's work after a first one that compiles every unit."""
        t = time.perf_counter()
        ts = self.run(ts)
        first = time.perf_counter() - t
        t = time.perf_counter()
        self.run(ts)
        return dict(seconds=time.perf_counter() - t, first_with_compiles_s=first, k=self.k, g2=self.g2,
                    chunks=self.chunks, model_passes=self.cfg.model.max_passes)


def per_step_epoch(cfg: config_lib.Config, env, ts, epoch_index: int) -> dict:
    """``PerStepEpoch(cfg, env, epoch_index).time(ts)``: seconds, first_with_compiles_s, k, g2, chunks,
    model_passes."""
    return PerStepEpoch(cfg, env, epoch_index).time(ts)


def compile_epoch(trainer: Trainer, ts) -> tuple:
    """(``CompiledEpoch``, lower s, compile s) of the trainer's epoch program (its evaluation's
    compile is ``evaluate_compile_s``)."""
    compiled = trainer.compile(ts)
    return compiled, compiled.lower_s, compiled.compile_s


def worker(spec: dict) -> dict:
    """One child process: compile the vmapped epoch of ``spec['seeds']`` seeds (timed), run it
    ``spec['repeats']`` times (epoch index 0: every phase, adaptation included), optionally the
    per-step epoch of the same config (one seed)."""
    cfg = epoch_config(spec["env"], spec["seeds"])
    env = envs.from_config(cfg)
    trainer = Trainer(cfg, env)
    t = time.perf_counter()
    ts = harness.ready(trainer.start())
    start_s = time.perf_counter() - t
    index = np.int32(0)
    compiled, lower_s, compile_s = compile_epoch(trainer, ts)
    cached = {}
    if spec.get("cached_compile"):  # the same program again: now a persistent-cache read
        _, cached["lower_s"], cached["compile_s"] = compile_epoch(trainer, ts)
    xla_mem = harness.xla_memory(compiled.epoch)
    compile_peak = harness.peak_rss()
    reset = harness.reset_peak_rss()  # from here VmHWM is the peak of running the epochs (compiling took more)
    ts, _ = harness.ready(compiled(ts, index))  # warm-up
    times = []
    for _ in range(spec["repeats"]):
        t = time.perf_counter()
        ts, _ = harness.ready(compiled(ts, index))
        times.append(time.perf_counter() - t)
    result = dict(seeds=spec["seeds"], lower_s=lower_s, compile_s=compile_s,
                  evaluate_compile_s=compiled.evaluate_compile_s, cached=cached, start_s=start_s,
                  epoch_s=harness.median(times), epoch_s_all=times, xla_memory=xla_mem,
                  state_bytes=cost.nbytes(ts), peak_rss_bytes=harness.peak_rss() if reset else None,
                  peak_rss_with_compile_bytes=max(compile_peak, harness.peak_rss()))
    device_peak = harness.device_peak_bytes()
    if device_peak is not None:
        result["device_peak_bytes"] = device_peak
    if spec.get("per_step"):
        result["per_step_epoch"] = per_step_epoch(cfg, env, jax.tree.map(lambda x: x[0], ts), 0)
    return result


def run_worker(spec: dict, cache_dir: str, log: Callable[[str], None]) -> dict:
    """``worker(spec)`` in a child process whose persistent compilation cache is ``cache_dir``."""
    env = dict(os.environ, AMPO_JAX_CACHE_DIR=cache_dir)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run([sys.executable, "-m", "ampo_jax.bench", json.dumps(spec)], env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"bench worker {spec} failed (exit {proc.returncode}): {tail[0]}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    log(f"  {spec['seeds']} seed(s): compile {result['compile_s']:.1f} s, epoch {result['epoch_s']:.3f} s, "
        f"peak RSS {fmt_mib(result['peak_rss_bytes'])} running, {fmt_mib(result['peak_rss_with_compile_bytes'])} "
        "with the compile")
    return result


def bench_epochs(env_name: str, seeds_list: tuple, repeats: int, log: Callable[[str], None]) -> dict:
    """The compiled epoch against the per-step epoch, compile cold and cached, seeds scaling."""
    cache = tempfile.mkdtemp(prefix="ampo_bench_cache_")
    try:
        log(f"epochs: {env_name} smoke-size AMPO epoch; compile from an empty cache, then from the cache")
        cold = run_worker(dict(env=env_name, seeds=1, repeats=repeats, per_step=True), cache, log)
        warm = run_worker(dict(env=env_name, seeds=1, repeats=repeats), cache, log)
        log("seeds scaling")
        scaling = [warm] + [run_worker(dict(env=env_name, seeds=n, repeats=repeats), cache, log)
                            for n in seeds_list if n != 1]
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    ps = cold.pop("per_step_epoch")
    base = warm["epoch_s"]
    for r in scaling:
        r["epoch_over_one_seed"] = r["epoch_s"] / base
        r["per_seed_s"] = r["epoch_s"] / r["seeds"]
    return dict(env=env_name, config=f"{env_name} ampo smoke preset, model trainings at their {ps['model_passes']}-pass cap",
                lower_s=cold["lower_s"], compile_cold_s=cold["compile_s"],
                evaluate_compile_cold_s=cold["evaluate_compile_s"], compile_cached_s=warm["compile_s"],
                lower_cached_run_s=warm["lower_s"],
                compiled_epoch_s=cold["epoch_s"], per_step_epoch_s=ps["seconds"],
                per_step_first_epoch_s=ps["first_with_compiles_s"],
                compiled_over_per_step=ps["seconds"] / cold["epoch_s"], per_step_detail=ps,
                seeds=scaling)
