"""What ampo-mmd's weight-decay term (``adapt.mmd_decay``, the reference code's objective) does to a
trained model's decoder in one adaptation.

The decoder's only gradient in that objective is the decay's, ``c W`` (the MMD term reads the
features alone), so its G2 Adam steps can be replayed on their own: this script takes a run's newest
checkpoint, the model of one seed, applies G2 steps of the MMD variant's optimizer (Adam, the
variant's learning rate and beta1) to the decoder's weights with the gradient of
``adaptation.copy_decay``, and reports the decoder's weight norm and the one-step MSE of the
ensemble's mean prediction on the run's last real transitions before and after, the features left
as they are (so the change is the decoder's alone). A fresh Adam state, as in a run's first
adaptation.

Usage: python experiments/mmd_decoder_decay.py RUN [--seed 0] [--steps 1000] [--rows 5000]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from ampo_jax import adaptation, algorithms, dynamics, nets
from ampo_jax import config as config_lib
from critic_bias import load_seed


def one_step_mse(model: dynamics.ModelState, params: dynamics.ModelParams, obs, act, target) -> float:
    x = dynamics.normalize(model.normalizer, dynamics.model_inputs(obs, act))
    mean, _ = dynamics.apply(params, x)  # [E, N, D]
    elites = jnp.asarray(model.elites)
    return float(jnp.mean(jnp.square(mean[elites] - target[None])))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", metavar="RUN")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=1000, help="G2 (default: 1000, hopper's ampo-mmd setting)")
    p.add_argument("--rows", type=int, default=5000, help="the last real transitions to measure on")
    args = p.parse_args()
    cfg, _, epochs, ts = load_seed(args.run, args.seed)
    if not cfg.model_based:
        raise SystemExit(f"mmd_decoder_decay: {args.run} is a {cfg.algo} run, which has no model")
    mmd = config_lib.resolve(cfg.env, "ampo-mmd", cfg.preset).adapt
    variant = algorithms.get("ampo-mmd").adaptation
    opt = adaptation._extractor_optimizer(mmd, variant)
    decays = cfg.model.weight_decays
    model = ts.model
    params = model.params
    grad = jax.jit(jax.grad(lambda w: adaptation.copy_decay(params.features, w, decays)))

    def step(carry, _):
        w, s = carry
        return nets.apply_gradients(opt, grad(w), s, w), None

    w0 = params.decoder["w"]
    (w1, _), _ = jax.lax.scan(step, (w0, opt.init(w0)), None, args.steps)
    n = int(ts.buffer.size)
    rows = np.arange(max(n - args.rows, 0), n)
    d = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)[rows]), ts.buffer.data)
    target = dynamics.model_targets(d.obs, d.reward, d.next_obs)
    after = params.replace(decoder=dict(params.decoder, w=w1))
    norm0, norm1 = float(jnp.linalg.norm(w0)), float(jnp.linalg.norm(w1))
    mse0, mse1 = (one_step_mse(model, p, d.obs, d.act, target) for p in (params, after))
    print(f"{args.run}: {cfg.algo} on {cfg.env}, seed {args.seed}, after epoch {epochs - 1}; {args.steps} "
          f"Adam steps (lr {mmd.mmd_learning_rate}, beta1 {mmd.mmd_beta1}) on the decoder's decay gradient")
    print(f"decoder weight norm: {norm0:.4f} -> {norm1:.4f} ({norm1 / norm0:.3f}x); "
          f"mean |w| {float(jnp.mean(jnp.abs(w0))):.4f} -> {float(jnp.mean(jnp.abs(w1))):.4f}; "
          f"weights below 1e-3: {float(jnp.mean(jnp.abs(w0) < 1e-3)):.1%} -> {float(jnp.mean(jnp.abs(w1) < 1e-3)):.1%}")
    print(f"one-step MSE of the elites' mean prediction on the last {len(rows)} real transitions: "
          f"{mse0:.4g} -> {mse1:.4g}")

if __name__ == "__main__":
    main()
