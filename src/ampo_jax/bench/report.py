"""``ampo bench``'s report: the targets (thresholds from ``reference.toml``), bench.md, and writing
bench.json and bench.md. No jax: it formats a result dict."""

from __future__ import annotations

import json
import os

from ampo_jax.bench import reference

NOT_INSTALLED = "not installed"  # a PyTorch row's reason where the peer process cannot import torch
PHASES = ("env_step", "sac_update", "model_step", "rollout_step", "adapt_iteration")
PHASE_NAMES = dict(env_step="real env step", sac_update="SAC update", model_step="model-training minibatch step",
                   rollout_step="model rollout step", adapt_iteration="adaptation iteration")
# The rows of "JAX compiled vs PyTorch": (label, phase, the JAX row's seconds, the PyTorch row's
# seconds, the ratio's key in the phase's row).
PYTORCH_ROWS = (
    ("SAC update", "sac_update", "compiled_s", "s", "compiled_over_pytorch"),
    ("model-training minibatch step", "model_step", "compiled_s", "s", "compiled_over_pytorch"),
    ("model-training pass", "model_step", "training_pass_s", "training_pass_s", "training_pass_over_pytorch"),
    ("model rollout step", "rollout_step", "compiled_s", "s", "compiled_over_pytorch"),
    ("adaptation iteration", "adapt_iteration", "compiled_s", "s", "compiled_over_pytorch"),
)


def fmt_s(s: float | None) -> str:
    if s is None:
        return "not run"
    return f"{s:.2f} s" if s >= 1 else f"{s * 1e3:.2f} ms" if s >= 1e-3 else f"{s * 1e6:.0f} us"


def fmt_mib(n: int | None) -> str:
    return "n/a" if n is None else f"{n / 2**20:.0f} MiB"


def fmt_x(ratio: float | None) -> str:
    return "not run" if ratio is None else f"{ratio:.0f}x"


def pytorch_of(phase_row: dict) -> dict:
    """A phase's PyTorch row; ``{"s": None, "reason": "not run"}`` where it has none."""
    return phase_row.get("pytorch") or dict(s=None, reason="not run")


def not_measured(pt: dict) -> str:
    """What a PyTorch cell reads without a time: the reason up to its first colon ("not installed",
    "failed")."""
    return (pt.get("reason") or "not run").split(":")[0]


def targets(result: dict, limits: dict | None = None) -> list[dict]:
    """The targets (``limits``: the ``targets`` table of ``reference.toml`` unless given), each with the
    measured value and whether it is met."""
    t = reference.section("targets") if limits is None else limits
    ph, ep = result["phases"]["phases"], result["epochs"]
    limit = result["matmul"]["large"]["gflops"]
    members = ph["rollout_step"]["members"]
    env_x, roll_x = t["env_step_compiled_over_per_step_min"], t["rollout_step_compiled_over_per_step_min"]
    rows = [
        dict(target=f"SAC phase >= {t['sac_matmul_share_min']:.0%} of the large-matmul GFLOP/s",
             value=f"{ph['sac_update']['compiled_gflops'] / limit:.0%}",
             met=ph["sac_update"]["compiled_gflops"] >= t["sac_matmul_share_min"] * limit),
        dict(target="rollout computes one ensemble member per sample",
             value=f"{members['step_member_passes']:.2f} member-forwards per sample "
                   f"(all members: {members['all_members_passes']:.2f})",
             met=members["step_member_passes"] < t["rollout_member_passes_max"]),
        dict(target=f"compiled >= {env_x:g}x per-step jit: env step",
             value=f"{ph['env_step']['compiled_over_per_step']:.1f}x",
             met=ph["env_step"]["compiled_over_per_step"] >= env_x),
        dict(target=f"compiled >= {roll_x:g}x per-step jit: rollout step",
             value=f"{ph['rollout_step']['compiled_over_per_step']:.2f}x",
             met=ph["rollout_step"]["compiled_over_per_step"] >= roll_x),
        dict(target="compiled epoch faster than the per-step-jit epoch", value=f"{ep['compiled_over_per_step']:.1f}x",
             met=ep["compiled_over_per_step"] > t["epoch_compiled_over_per_step_min"]),
        dict(target=f"{ep['env']} smoke-size AMPO epoch program: cold XLA compile <= {t['epoch_compile_cold_max_s']:g} s",
             value=f"{ep['compile_cold_s']:.2f} s", met=ep["compile_cold_s"] <= t["epoch_compile_cold_max_s"]),
    ]
    n, ratio = t["seeds_scaling_seeds"], t["seeds_scaling_max_ratio"]
    scaled = [r for r in ep["seeds"] if r["seeds"] == n]
    if scaled:
        rows.append(dict(target=f"{n} vmapped seeds <= {ratio:g}x one seed",
                         value=f"{scaled[0]['epoch_over_one_seed']:.2f}x",
                         met=scaled[0]["epoch_over_one_seed"] <= ratio))
    e = result["phases"]["paper_epoch"]
    if e["g2"]:  # the bench's algorithm adapts in epoch 0
        most, over = t["ampo_over_mbpo_max"], e["ampo_over_mbpo"]
        rows.append(dict(target=f"AMPO's adapting epoch <= {most:g}x MBPO's (composed, paper preset)",
                         value=f"{over:.2f}x ({e['ampo_s']:.1f} s over {e['mbpo_s']:.1f} s)", met=over <= most))
    return rows + pytorch_targets(result["phases"], t)


def pytorch_targets(phases: dict, t: dict) -> list[dict]:
    """JAX compiled over PyTorch per unit and for the composed paper-preset MBPO epoch; ``met`` is None
    (and the value says why) where a PyTorch time is missing."""
    ph, e = phases["phases"], phases["paper_epoch"]
    checks = [("model-training minibatch step", "model_step", "compiled_over_pytorch", t["pytorch_model_step_min"]),
              ("model-training pass", "model_step", "training_pass_over_pytorch", t["pytorch_model_pass_min"]),
              ("rollout step", "rollout_step", "compiled_over_pytorch", t["pytorch_rollout_step_min"]),
              ("adaptation iteration", "adapt_iteration", "compiled_over_pytorch", t["pytorch_adapt_iteration_min"]),
              ("SAC update", "sac_update", "compiled_over_pytorch", t["pytorch_sac_update_min"])]
    rows = [(what, ph[name].get(key), not_measured(pytorch_of(ph[name])), x) for what, name, key, x in checks]
    missing = next((why for _, r, why, _ in rows if r is None), None)
    rows.append((f"{phases['env']} paper-preset MBPO epoch ({e['chunks']} trainings x {e['model_passes']} passes)",
                 e.get("mbpo_over_pytorch"), missing, t["pytorch_epoch_min"]))
    return [dict(target=f"JAX compiled >= {x:g}x PyTorch: {what}",
                 value=f"not measured ({why})" if r is None else f"{r:.2f}x", met=None if r is None else r >= x)
            for what, r, why, x in rows]


def _header(result: dict) -> list[str]:
    m = result["machine"]
    large, small = result["matmul"]["large"], result["matmul"]["small"]
    return [f"# ampo bench{' --quick' if result['quick'] else ''}", "",
            f"{m['date']}; JAX device {m['device']['device_kind']} ({m['device']['platform']}); CPU {m['cpu']}, "
            f"{m['cpu_count']} cores; jax {m['versions']['jax']}, mujoco {m['versions']['mujoco']}, "
            f"python {m['versions']['python']}. Load average before: {result['load_before']}; after: "
            f"{result['load_after']}. Took {result['wall_s']:.0f} s.", "",
            f"Hardware limit: a {large['n']}-wide float32 matmul chain ran at **{large['gflops']:.1f} GFLOP/s** "
            f"({small['n']}-wide: {small['gflops']:.1f} GFLOP/s).", ""]


def _phases(result: dict) -> list[str]:
    ph, limit = result["phases"], result["matmul"]["large"]["gflops"]
    lines = [f"## Phases ({ph['config']}): time per unit", "",
             "| phase | eager | per-step jit | compiled | compiled / per-step | compiled / eager | MFLOP per unit "
             "| compiled GFLOP/s | share of matmul limit | compile s (per-step, compiled) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name in PHASES:
        r = ph["phases"][name]
        lines.append(
            f"| {PHASE_NAMES[name]} | {fmt_s(r['eager_s'])} | {fmt_s(r['per_step_s'])} | {fmt_s(r['compiled_s'])} "
            f"| {r['compiled_over_per_step']:.2f}x | {fmt_x(r['compiled_over_eager'])} | {r['flops'] / 1e6:.1f} "
            f"| {r['compiled_gflops']:.1f} | {r['compiled_gflops'] / limit:.0%} "
            f"| {r['per_step_compile_s']:.1f}, {r['compiled_compile_s']:.1f} |")
    return lines + [""] + [f"- {PHASE_NAMES[n]}: {ph['phases'][n]['note']}" for n in PHASES]


def _pytorch(result: dict) -> list[str]:
    """JAX compiled against the PyTorch references, unit by unit."""
    ph = result["phases"]["phases"]
    lines = ["", "## JAX compiled vs PyTorch", "",
             "Each unit's PyTorch reference (`ampo_jax.bench.peer`: eager PyTorch at the same sizes, in its own "
             "process right after the JAX unit). The ratio is in units per second: above 1, JAX is faster.", "",
             "| unit | JAX compiled | PyTorch | JAX compiled / PyTorch |", "|---|---|---|---|"]
    for label, name, ours, theirs, ratio in PYTORCH_ROWS:
        r, pt = ph[name], pytorch_of(ph[name])
        cell = not_measured(pt) if pt.get(theirs) is None else fmt_s(pt[theirs])
        shown = "n/a" if r.get(ratio) is None else f"{r[ratio]:.2f}x"
        lines.append(f"| {label} | {fmt_s(r[ours])} | {cell} | {shown} |")
    pts = {name: pytorch_of(ph[name]) for _, name, *_ in PYTORCH_ROWS}
    measured = [pt for pt in pts.values() if pt["s"] is not None]
    if measured:
        lines += ["", f"- torch {measured[0]['torch']}, {measured[0]['threads']} threads "
                      "(`torch.set_num_threads(os.cpu_count())`)"]
    model, roll = pts["model_step"], pts["rollout_step"]
    if model["s"] is not None:
        n = model["training_passes"]
        lines.append(f"- model-training pass: {model['rows']:,} rows, {model['steps_per_pass']} steps and the holdout "
                     f"check; the mean pass of a training held at {n} pass{'es' if n != 1 else ''}, as the JAX pass")
    if roll["s"] is not None:
        lines.append(f"- rollout step: {roll['elites']}")
    for why in sorted({pt["reason"] for pt in pts.values() if pt["s"] is None}):
        lines.append(f"- PyTorch references: {why}" + (" (`pip install -e '.[peer]'`)" if why == NOT_INSTALLED else ""))
    return lines


def _paper_epoch(result: dict, pt: dict) -> list[str]:
    """The paper-preset epoch from the phases, the same epoch from the PyTorch references, and MBPO's
    PyTorch reference implementation (``reference.toml``) for scale."""
    ph = result["phases"]
    e = ph["paper_epoch"]
    lines = ["", f"## A paper-preset {ph['env']} epoch from these numbers (k = 1)", "",
             f"- SAC: {e['epoch_length']} x G3 {e['updates_per_step']} updates = {e['sac_s']:.1f} s "
             f"({1 / ph['phases']['sac_update']['compiled_s']:.1f} updates/s)",
             f"- env steps: {e['env_s']:.2f} s; rollouts ({e['chunks']} x one step of F): {e['rollout_s']:.2f} s",
             f"- model training: {e['model_pass_s']:.2f} s per pass on {ph['rows_for_model']:,} rows; at "
             f"{e['model_passes']} passes per training (a typical warm-started count: passes are data-dependent), "
             f"{e['chunks']} trainings: {e['model_training_s']:.1f} s",
             f"- MBPO's epoch: **{e['mbpo_s']:.1f} s** ({e['mbpo_without_model_training_s']:.1f} s without model "
             "training)",
             f"- AMPO adds {e['g2']} adaptation iterations per chunk while it adapts: {e['adapt_s_epoch0']:.1f} s, "
             f"so its adapting epoch takes **{e['ampo_s']:.1f} s, {e['ampo_over_mbpo']:.2f}x MBPO's**"]
    their = e.get("pytorch")
    if their is None:
        lines.append("- the same epoch from the PyTorch references: not measured")
    else:
        lines.append(f"- the same epoch from the PyTorch references (env steps at the JAX time on both sides): "
                     f"SAC {their['sac_s']:.1f} s, rollouts {their['rollout_s']:.2f} s, model training "
                     f"{their['model_training_s']:.1f} s: MBPO **{their['mbpo_s']:.1f} s, JAX compiled "
                     f"{e['mbpo_over_pytorch']:.2f}x**; AMPO {their['ampo_s']:.1f} s, {e['ampo_over_pytorch']:.2f}x")
    return lines + [
        f"- For scale, a PyTorch MBPO on 2 CPU cores (hopper, G3 20, F 100,000, k 1): {pt['seconds_per_1000_steps']} s "
        f"per 1000 steps, of which SAC {pt['sac_s']:.0f} s ({pt['sac_updates_per_s']:.0f} updates/s), model "
        f"training {pt['model_training_s_per_call']} s per call, a rollout step {pt['rollout_step_s']} s"]


def _epochs(result: dict) -> list[str]:
    ep = result["epochs"]
    lines = ["", f"## Epochs ({ep['config']})", "",
             f"- compiled epoch (1 seed): {ep['compiled_epoch_s']:.3f} s; the same work as per-step jitted calls: "
             f"{ep['per_step_epoch_s']:.3f} s: **compiled {ep['compiled_over_per_step']:.1f}x faster**",
             f"- epoch program: tracing and lowering {ep['lower_s']:.1f} s (done by every run: not cached), then "
             f"the XLA compile **cold {ep['compile_cold_s']:.1f} s, from the persistent cache "
             f"{ep['compile_cached_s']:.2f} s**; its evaluation program (lowering and compile, cold) "
             f"{ep['evaluate_compile_cold_s']:.1f} s; the per-step epoch's first call, its units compiling: "
             f"{ep['per_step_first_epoch_s']:.1f} s", "",
             "| seeds | s per epoch | vs 1 seed | s per seed | compile s | peak RSS running | peak RSS with the compile "
             "| XLA temp MiB | state MiB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in ep["seeds"]:
        lines.append(f"| {r['seeds']} | {r['epoch_s']:.3f} | {r['epoch_over_one_seed']:.2f}x | {r['per_seed_s']:.3f} "
                     f"| {r['compile_s']:.1f} | {fmt_mib(r['peak_rss_bytes'])} "
                     f"| {fmt_mib(r['peak_rss_with_compile_bytes'])} "
                     f"| {r['xla_memory'].get('temp_size_in_bytes', 0) / 2**20:.1f} | {r['state_bytes'] / 2**20:.1f} |")
    lines += ["", "Each row is its own process. Compile: the 1-seed row reads the persistent cache the cold run "
              "wrote; the others compile cold (each seed count is its own program). Peak RSS running: the "
              "process's peak while it runs the epochs (reset after the compile, so it still holds what the "
              "compile left allocated); with the compile: over the whole process. XLA temp: the epoch "
              "program's scratch memory by XLA's memory analysis; state: the training state of all seeds."]
    return lines


def _planner(result: dict) -> list[str]:
    """One real step's PETS plan per pets preset, compiled against per-step jit; its GFLOP/s over both
    matmul chains."""
    p, mm = result["planner"], result["matmul"]
    small, large = mm["small"]["n"], mm["large"]["n"]
    lines = ["", f"## PETS planner step ({p['env']}, one real step's plan)", "",
             "| preset | passes per step | GFLOP per step | compile s (per-step, compiled) | per-step jit | compiled "
             f"| compiled / per-step | compiled GFLOP/s | share of matmul limit ({small}-wide, {large}-wide) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in p["presets"].items():
        share = r["matmul_share"]
        lines.append(f"| {name} | {r['forward_passes']:,} | {r['flops'] / 1e9:.2f} "
                     f"| {r['per_step_compile_s']:.1f}, {r['compiled_compile_s']:.1f} | {fmt_s(r['per_step_s'])} "
                     f"| {fmt_s(r['compiled_s'])} | {r['compiled_over_per_step']:.2f}x | {r['compiled_gflops']:.1f} "
                     f"| {share['small']:.0%}, {share['large']:.0%} |")
    lines += ["", "Passes: member forward passes (rows through one member) of the iterations the plan ran; FLOPs: "
              f"their matmuls (`planner.flops_per_step`). The planner's matmuls are 200 wide: the {small}-wide "
              "chain is the nearer limit. Compiled: the whole plan as one program; per-step jit: one jitted "
              "CEM iteration per call from Python, then the final scoring; compile s: tracing, lowering and the XLA "
              "compile (short where the persistent cache holds the program). The best of "
              f"{p['repeats']} call{'s' if p['repeats'] != 1 else ''} per mode after a warm-up call, the modes "
              f"alternating. A fresh ensemble, an `env.reset` observation, seed {p['seed']}."]
    return lines + [f"- {name}: {r['note']}" for name, r in p["presets"].items()]


def markdown(result: dict) -> str:
    """bench.md: the machine, the matmul limit, the phases, JAX compiled vs PyTorch, the paper-preset
    epoch, the epochs and the seeds scaling, the PETS planner step, the targets."""
    lines = _header(result) + _phases(result) + _pytorch(result)
    lines += _paper_epoch(result, reference.section("pytorch_mbpo_hopper")) + _epochs(result) + _planner(result)
    lines += ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    met = {True: "yes", False: "no", None: "n/a"}
    lines += [f"| {t['target']} | {t['value']} | {met[t['met']]} |" for t in result["targets"]]
    return "\n".join(lines) + "\n"


def write(out_dir: str, result: dict) -> None:
    """``out_dir/bench.json`` and ``bench.md``, each written to a temporary file and renamed, so an
    interrupted bench leaves no half-written file."""
    os.makedirs(out_dir, exist_ok=True)
    for name, text in (("bench.json", json.dumps(result, indent=1, default=float) + "\n"),
                       ("bench.md", markdown(result))):
        tmp = os.path.join(out_dir, f".{name}.tmp")
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, os.path.join(out_dir, name))
