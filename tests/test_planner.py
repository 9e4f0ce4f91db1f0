"""PETS' planner on known problems: CEM on quadratics, particle propagation, shift, termination, and
the plan against the analytic optimum of a linear system with a quadratic cost."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ampo_jax import dynamics, planner
from ampo_jax.planner import PlannerConfig, never_terminates as never


def cem_config(**kw):
    values = dict(horizon=5, population=400, num_elites=40, iterations=40, alpha=0.1, particles=1,
                  min_variance=1e-10)
    return PlannerConfig(**{**values, **kw})


def test_cem_finds_quadratic_optimum_inside_bounds():
    target = jax.random.uniform(jax.random.PRNGKey(0), (5, 2), minval=-0.8, maxval=0.8)
    cfg = cem_config()
    score = lambda seqs, key: -jnp.sum(jnp.square(seqs - target), axis=(1, 2))
    mean, stats = jax.jit(lambda k: planner.cem(score, jnp.zeros((5, 2)), k, cfg))(jax.random.PRNGKey(1))
    np.testing.assert_allclose(mean, target, atol=0.01)
    assert 1 <= int(stats["iterations"]) <= cfg.iterations


def test_cem_respects_bounds():
    """An optimum beyond the bounds: every sample stays in [-1, 1] and the mean ends at the bound."""
    target = jnp.array([[1.5, -3.0], [0.2, 2.0]])
    seen = []

    def score(seqs, key):
        jax.debug.callback(lambda x: seen.append((float(x.min()), float(x.max()))), seqs)
        return -jnp.sum(jnp.square(seqs - target), axis=(1, 2))

    cfg = cem_config(horizon=2, iterations=20)
    mean, _ = jax.jit(lambda k: planner.cem(score, jnp.zeros((2, 2)), k, cfg))(jax.random.PRNGKey(2))
    jax.effects_barrier()
    assert seen and all(lo >= -1.0 and hi <= 1.0 for lo, hi in seen)
    np.testing.assert_allclose(mean, np.clip(target, -1, 1), atol=0.02)


def test_cem_stops_early_when_the_variance_collapses():
    score = lambda seqs, key: -jnp.sum(jnp.square(seqs), axis=(1, 2))
    cfg = cem_config(iterations=50, min_variance=1e-3, alpha=0.0)
    _, stats = planner.cem(score, jnp.zeros((5, 2)), jax.random.PRNGKey(3), cfg)
    assert 1 < int(stats["iterations"]) < 50


def offset_members(offsets):
    """A toy ensemble: member m maps s to s + a + offsets[m], reward s'[0] (deterministic)."""
    offsets = jnp.asarray(offsets, jnp.float32)

    def step(obs, act, key):
        nxt = obs + act + offsets[:, None, None]
        return nxt, nxt[..., 0]

    return step


def test_ts_inf_particles_keep_their_member():
    """Members differ by a constant 10: a particle that stays with member m for H steps has state
    H * 10 m and return 10 m H (H + 1) / 2, and particle p belongs to member p // 2."""
    H, particles = 6, 4
    seqs = jnp.zeros((3, H, 1))
    ret = planner.particle_returns(offset_members([0.0, 10.0]), never, jnp.zeros(1), seqs,
                                   jax.random.PRNGKey(0), members=2, particles=particles)
    expect = np.array([0, 0, 1, 1])[:, None] * 10 * H * (H + 1) / 2 * np.ones((1, 3))
    np.testing.assert_array_equal(np.asarray(ret), expect)


def test_ts1_particles_switch_members():
    """TS-1 re-deals each sequence's particles every step: returns mix the members, every sequence
    with H/2 member-1 steps per particle on average, each with its own deal."""
    H, particles, N = 8, 4, 3
    step = lambda obs, act, key: (obs + jnp.asarray([0.0, 1.0])[:, None, None], jnp.asarray([0.0, 1.0])[:, None]
                                  * jnp.ones(obs.shape[:2]))
    ret = planner.particle_returns(step, never, jnp.zeros(1), jnp.zeros((N, H, 1)), jax.random.PRNGKey(5),
                                   members=2, particles=particles, propagation="ts-1")
    ret = np.asarray(ret)  # member-1 steps of each particle of each sequence
    np.testing.assert_array_equal(ret.sum(axis=0), np.full(N, particles * H / 2))
    assert not set(ret.ravel()) <= {0.0, H}  # some particle took both members
    assert len({tuple(ret[:, n]) for n in range(N)}) > 1  # the sequences are dealt apart


def test_termination_stops_a_particles_reward():
    """s' = s + 1, reward 1, terminal once s' >= 3: the terminating step counts, later ones do not."""
    step = lambda obs, act, key: (obs + 1.0, jnp.ones(obs.shape[:2]))
    done = lambda next_obs: next_obs[..., 0] >= 3.0
    ret = planner.sequence_returns(step, done, jnp.zeros(1), jnp.zeros((2, 10, 1)), jax.random.PRNGKey(0),
                                   members=1, particles=1)
    np.testing.assert_array_equal(np.asarray(ret), [3.0, 3.0])


def test_non_finite_return_scores_the_penalty():
    step = lambda obs, act, key: (obs, jnp.where(act[..., 0] > 0, jnp.nan, 1.0))
    seqs = jnp.array([[[0.5]], [[-0.5]]])
    ret = planner.sequence_returns(step, never, jnp.zeros(1), seqs, jax.random.PRNGKey(0), members=1, particles=1)
    np.testing.assert_array_equal(np.asarray(ret), [planner.NAN_RETURN, 1.0])


def test_shift_fills_the_midpoint():
    mean = jnp.arange(8.0).reshape(4, 2) / 10
    np.testing.assert_array_equal(planner.shift(mean), np.concatenate([mean[1:], np.zeros((1, 2))]))


def linear_optimum(s0: float, H: int, c: float) -> np.ndarray:
    """argmin_a sum_h (s0 + sum_{i<=h} a_i)^2 + c a_h^2, unconstrained: the normal equations."""
    L = np.tril(np.ones((H, H)))
    return -np.linalg.solve(L.T @ L + c * np.eye(H), L.T @ np.full(H, s0))


def test_plan_finds_the_linear_quadratic_optimum():
    """A perfect model of s' = s + a with reward -(s'^2 + c a^2): the plan's mean is the analytic
    optimum (inside the bounds), its first action is what ``plan`` returns, and the warm start of the
    next step is that mean shifted."""
    H, c, s0 = 6, 0.5, 0.6
    step = lambda obs, act, key: (obs + act, -(jnp.square(obs + act)[..., 0] + c * jnp.square(act[..., 0])))
    cfg = cem_config(horizon=H, population=500, num_elites=50, iterations=40)
    best = linear_optimum(s0, H, c)
    assert np.all(np.abs(best) < 1)
    warm = planner.initial_plan(cfg, 1)
    action, nxt, m = jax.jit(lambda o, w, k: planner.plan(step, never, o, w, k, cfg, members=1))(
        jnp.array([s0]), warm, jax.random.PRNGKey(0))
    np.testing.assert_allclose(float(action[0]), best[0], atol=0.01)
    np.testing.assert_allclose(np.asarray(nxt[:-1, 0]), best[1:], atol=0.02)
    assert float(nxt[-1, 0]) == 0.0
    x = s0 + np.cumsum(best)
    np.testing.assert_allclose(float(m["plan_return"]), -(np.sum(x ** 2) + c * np.sum(best ** 2)), rtol=1e-3)


def test_ensemble_step_runs_each_block_through_its_elite():
    """``ensemble_step`` with near-zero variance equals each elite's own mean prediction."""
    cfg = dynamics.DynamicsConfig(ensemble_size=3, num_elites=2, hidden_sizes=(8, 8), weight_decays=(0, 0, 0),
                                  init_min_logvar=-40.0, init_max_logvar=-39.0)
    model = dynamics.init(jax.random.PRNGKey(0), 3, 2, cfg).replace(elites=jnp.array([2, 0], jnp.int32))
    obs = jax.random.normal(jax.random.PRNGKey(1), (2, 5, 3))
    act = jax.random.normal(jax.random.PRNGKey(2), (2, 5, 2))
    nxt, r = planner.ensemble_step(model)(obs, act, jax.random.PRNGKey(3))
    for block, member in enumerate([2, 0]):
        x = dynamics.model_inputs(obs[block], act[block])
        mean, _ = dynamics.apply(model.params, x)
        np.testing.assert_allclose(nxt[block], obs[block] + mean[member, :, 1:], atol=1e-5)
        np.testing.assert_allclose(r[block], mean[member, :, 0], atol=1e-5)


class ToyTask:
    """A 1-d task: a state above 1 ends the episode; the known reward is -s'^2 - a^2."""

    @staticmethod
    def termination_fn(next_obs):
        return next_obs[..., 0] > 1.0

    @staticmethod
    def known_reward(obs, act, next_obs):
        return -jnp.square(next_obs[..., 0]) - jnp.square(act[..., 0])


def test_objective_scores_by_the_learned_reward_until_termination_or_by_the_known_reward_throughout():
    """Through the perfect model s' = s + a that predicts reward 1 per step: "learned" counts the steps
    before the state passes 1, "known" sums the known reward of every step, never terminating."""
    step = lambda obs, act, key: (obs + act, jnp.ones(obs.shape[:-1]))
    seqs = jnp.array([[[0.5], [0.5], [0.5], [0.5]], [[-0.2], [0.1], [0.0], [0.3]]])  # [N 2, H 4, A 1]
    obs, key = jnp.array([0.2]), jax.random.PRNGKey(0)
    scores = {}
    for reward in planner.REWARDS:
        f, term = planner.objective(PlannerConfig(reward=reward), ToyTask, step)
        scores[reward] = np.asarray(planner.sequence_returns(f, term, obs, seqs, key, members=1, particles=1))
    np.testing.assert_allclose(scores["learned"], [2.0, 4.0])  # 0.7, 1.2: counted, then over 1
    for n, seq in enumerate(np.asarray(seqs)[..., 0]):
        states = 0.2 + np.cumsum(seq)
        np.testing.assert_allclose(scores["known"][n], -np.sum(states ** 2 + seq ** 2), rtol=1e-6)


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="horizon"):
        PlannerConfig(horizon=0)
    with pytest.raises(ValueError, match="propagation"):
        PlannerConfig(propagation="ts-2")
    with pytest.raises(ValueError, match="unknown planner.reward 'true'; valid: learned, known"):
        PlannerConfig(reward="true")


def test_forward_passes():
    cfg = PlannerConfig(horizon=15, population=100, num_elites=10, iterations=3, particles=5)
    assert planner.forward_passes(cfg) == (3 * 100 + 1) * 5 * 15
