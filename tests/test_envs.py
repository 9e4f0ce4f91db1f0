"""Properties of the MJX environments: shapes, determinism, batching, auto-reset and termination."""

import functools

import chex
import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np
import pytest

from ampo_jax import envs
from ampo_jax.envs import reference
from env_cases import stepping
from rollout_utils import mixed_biases, random_policy_rollout, rollout_inputs

# (obs_dim, act_dim) from PAPER_SETTINGS' environment table.
DIMS = {
    "inverted_pendulum": (4, 1),
    "swimmer": (8, 2),
    "hopper": (11, 3),
    "walker2d": (17, 6),
    "ant": (27, 8),
    "halfcheetah": (17, 6),
    "humanoid": (45, 17),
}
TERMINATING = ("inverted_pendulum", "hopper", "walker2d", "ant", "humanoid")
# 3000 transitions per env, half random, half random with a bias: 6 batches of the START_KEYS slots
# and 100 steps of the MuJoCo C comparison (tests/test_gym_reference.py), the same program
N_ENVS, N_STEPS = 6 * reference.START_KEYS, 100
ROLLOUT_KEY = 1  # jax.random.key of every env's random rollouts


@functools.lru_cache(maxsize=None)
def make(name, episode_length=1000, model="gym"):
    return envs.make(name, episode_length=episode_length, model=model)


def test_registry_covers_the_paper_envs():
    assert set(envs.ENV_NAMES) == set(DIMS)


def test_unknown_env_name_lists_valid_names():
    with pytest.raises(ValueError) as err:
        envs.make("hoper")
    message = str(err.value)
    assert "'hoper'" in message
    for name in DIMS:
        assert name in message


def test_non_positive_episode_length_is_refused():
    with pytest.raises(ValueError, match="episode_length"):
        envs.make("hopper", episode_length=0)


@pytest.mark.parametrize("name", stepping(sorted(DIMS)))
def test_spec_and_shapes(name):
    env = make(name)
    obs_dim, act_dim = DIMS[name]
    assert (env.spec.obs_dim, env.spec.act_dim) == (obs_dim, act_dim)
    assert env.spec.episode_length == 1000
    assert (env.spec.action_low, env.spec.action_high) == (-1.0, 1.0)
    # one unbatched reset and step, by the shapes and dtypes they trace to (no compile: the random
    # rollouts below run the same functions, vmapped, and their values are checked there)
    state = jax.eval_shape(env.reset, jax.random.key(0))
    chex.assert_shape([state.obs, state.next_obs], (obs_dim,))
    chex.assert_shape([state.reward, state.terminated, state.truncated, state.t], ())
    state = jax.eval_shape(env.step, state, jnp.zeros(act_dim))
    chex.assert_shape([state.obs, state.next_obs], (obs_dim,))
    assert state.terminated.dtype == jnp.bool_ and state.truncated.dtype == jnp.bool_
    traj = real_transitions(name)  # 3000 steps, vmapped
    assert traj.obs.shape == (N_STEPS, N_ENVS, obs_dim) and traj.terminated.dtype == np.bool_
    assert np.isfinite(traj.obs).all() and np.isfinite(traj.next_obs).all() and np.isfinite(traj.reward).all()


def test_action_of_wrong_shape_fails_at_trace_time_naming_the_expected_shape():
    env = make("hopper")
    state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"action must have shape \(3,\).*got \(2,\)"):
        env.step(state, jnp.zeros(2))
    with pytest.raises(ValueError, match=r"got \(4, 3\)"):
        jax.jit(env.step)(state, jnp.zeros((4, 3)))  # batched actions need vmap


def test_reset_is_deterministic_in_its_key():
    env = make("hopper")
    a, b = env.reset(jax.random.key(3)), env.reset(jax.random.key(3))
    chex.assert_trees_all_equal(a, b)
    c = env.reset(jax.random.key(4))
    assert not np.allclose(a.obs, c.obs)
    assert not np.allclose(a.data.qvel, c.data.qvel)


@functools.lru_cache(maxsize=None)
def real_transitions(name):
    """3000 real transitions of ``name`` under random and biased-random policies (host arrays)."""
    return random_policy_rollout(make(name), jax.random.key(ROLLOUT_KEY), mixed_biases(N_ENVS, DIMS[name][1]), N_STEPS)


# An env's unbatched step is a program of its own (hopper's: 35 s, swimmer's: 23 s from an empty cache):
# their cases are slow. In make test, inverted_pendulum's; and tests/test_gym_reference.py checks every
# slot of the batched rollouts against MuJoCo C stepped one state at a time.
@pytest.mark.parametrize("name", ["inverted_pendulum", pytest.param("hopper", marks=pytest.mark.slow),
                                  pytest.param("swimmer", marks=pytest.mark.slow)])
def test_vmapped_stepping_equals_sequential_stepping(name):
    """The random rollouts (reset and step vmapped over 5 slots, in one compiled scan) against four of
    their slots stepped one at a time, unbatched, from the same keys with the same actions."""
    env = make(name)
    traj = real_transitions(name)
    reset_keys, actions = rollout_inputs(jax.random.key(ROLLOUT_KEY), mixed_biases(N_ENVS, env.spec.act_dim), N_STEPS)
    for i in (0, 1, N_ENVS // 2 + 1, N_ENVS - 1):  # unbiased, unbiased, biased +, biased -
        single = env.reset(reset_keys[i])
        for t in range(5):
            single = env.step(single, actions[t, i])
            np.testing.assert_allclose(traj.obs[t, i], single.obs, atol=1e-5, rtol=1e-5)
            np.testing.assert_allclose(traj.reward[t, i], single.reward, atol=1e-4, rtol=1e-5)
            assert bool(traj.terminated[t, i]) == bool(single.terminated)
    assert not np.allclose(traj.obs[4, 0], traj.obs[4, 1])  # the slots are not copies of one another


@pytest.mark.parametrize("name", stepping(sorted(DIMS)))
def test_termination_fn_matches_env_terminated_on_real_transitions(name):
    env = make(name)
    traj = real_transitions(name)
    assert traj.terminated.size >= 2000
    predicted = np.asarray(env.termination_fn(jnp.asarray(traj.next_obs)))
    assert predicted.shape == traj.terminated.shape
    disagreements = int((predicted != traj.terminated).sum())
    assert disagreements == 0
    if name in TERMINATING:
        assert traj.terminated.sum() >= 10, "the policies must reach terminal states"
    else:
        assert not traj.terminated.any()


@pytest.mark.parametrize("name", stepping(TERMINATING))
def test_true_next_obs_is_kept_across_auto_reset(name):
    env = make(name)
    traj = real_transitions(name)
    t_idx, e_idx = np.nonzero(traj.terminated)
    # A terminal step's next_obs is the fallen state; obs is the fresh episode's first observation.
    assert np.all(env.termination_fn(jnp.asarray(traj.next_obs[t_idx, e_idx])))
    assert not np.any(env.termination_fn(jnp.asarray(traj.obs[t_idx, e_idx])))
    assert np.all(traj.t[t_idx, e_idx] == 0)
    assert not np.allclose(traj.obs[t_idx, e_idx], traj.next_obs[t_idx, e_idx])
    # Non-terminal steps continue the episode: obs == next_obs.
    alive = ~traj.terminated & ~traj.truncated
    np.testing.assert_array_equal(traj.obs[alive], traj.next_obs[alive])


def test_truncation_keeps_true_next_obs_and_is_not_termination():
    """At the time limit the slot resets, but next_obs equals the un-reset continuation (halfcheetah
    never terminates: every 5th step of the short env truncates, the long env's never do)."""
    short, long = make("halfcheetah", episode_length=5), make("halfcheetah")
    keys = jax.random.split(jax.random.key(11), reference.START_KEYS)
    actions = jax.random.uniform(jax.random.key(12), (N_STEPS, reference.START_KEYS, 6), minval=-1, maxval=1)
    s_short, s_long = (jax.tree.map(np.asarray, reference.rollout(env)(reference.batched_reset(env)(keys), actions))
                       for env in (short, long))
    for t in range(7):
        if t < 4:
            np.testing.assert_allclose(s_short.obs[t], s_long.obs[t], atol=1e-6)
        if t == 4:  # the 5th step hits the limit
            assert s_short.truncated[t].all() and not s_short.terminated[t].any()
            assert (s_short.t[t] == 0).all()
            np.testing.assert_allclose(s_short.next_obs[t], s_long.next_obs[t], atol=1e-6)
            assert not np.allclose(s_short.obs[t], s_long.obs[t])
    steps = np.arange(N_STEPS)
    np.testing.assert_array_equal(s_short.truncated, np.broadcast_to((steps % 5 == 4)[:, None], s_short.truncated.shape))
    assert not s_long.truncated.any() and not s_short.terminated.any()


def test_auto_reset_draws_a_fresh_start_state_each_episode():
    env = make("inverted_pendulum", episode_length=3)
    state = env.reset(jax.random.key(5))
    starts = [np.asarray(state.obs)]
    for _ in range(6):
        for _ in range(3):
            state = env.step(state, jnp.zeros(1))
        starts.append(np.asarray(state.obs))
    starts = np.stack(starts)
    distances = np.abs(starts[:, None] - starts[None]).sum(-1) + np.eye(len(starts))
    assert distances.min() > 1e-4, "every episode must start from its own random state"
    assert np.abs(starts).max() <= 0.01 + 1e-6  # inside the reset noise U(-0.01, 0.01)


# --- termination boundaries: strict or not, both code paths must agree ----------------------------

# env -> (qpos index of the checked quantity, boundary values, obs index); hopper's and walker2d's
# heights are qpos[1] + the model's rest-height offset (0 for Gym's files, 1.25 for Brax's)
BOUNDARIES = {
    "hopper": [(1, [0.7], 0), (2, [-0.2, 0.2], 1)],
    "walker2d": [(1, [0.8, 2.0], 0), (2, [-1.0, 1.0], 1)],
    "ant": [(2, [0.2, 1.0], 0)],
    "humanoid": [(2, [1.0, 2.0], 0)],
    "inverted_pendulum": [(1, [-0.2, 0.2], 1)],
}


@pytest.mark.parametrize("model", envs.MODELS)
@pytest.mark.parametrize("name", sorted(BOUNDARIES))
def test_termination_paths_agree_at_the_boundaries(name, model):
    """Sweep each terminating quantity across its boundary in float32 ulps: the physics-state rule and
    ``termination_fn`` on the resulting observation must give the same verdict at every value."""
    env = make(name, model=model)
    base = env.reset(jax.random.key(0)).data
    values, indices = [], []
    for qpos_index, bounds, _ in BOUNDARIES[name]:
        for b in bounds:
            if name in ("hopper", "walker2d") and qpos_index == 1:
                b = b - env._torso_rest_z
            b32 = np.float32(b)
            ulps = np.arange(-4, 5)
            sweep = b32 + ulps * np.spacing(b32)
            values.append(sweep.astype(np.float32))
            indices.append(np.full(len(sweep), qpos_index))
    values, indices = np.concatenate(values), np.concatenate(indices)

    def verdicts(index, value):
        data = base.replace(qpos=base.qpos.at[index].set(value))
        return env.terminated(data), env.termination_fn(env._obs(data))

    from_state, from_obs = jax.jit(jax.vmap(verdicts))(jnp.asarray(indices), jnp.asarray(values))
    np.testing.assert_array_equal(np.asarray(from_state), np.asarray(from_obs))
    assert from_state.any() and not from_state.all()  # the sweep really crosses the boundary


@pytest.mark.parametrize(
    "name, obs_index, value, terminated",
    [
        ("hopper", 0, 0.7, True),  # healthy needs height > 0.7
        ("hopper", 1, 0.2, True),  # and |angle| < 0.2
        ("hopper", 1, 0.1999, False),
        ("walker2d", 0, 0.8, True),  # healthy needs 0.8 < height < 2
        ("walker2d", 0, 2.0, True),
        ("walker2d", 1, -1.0, True),  # and -1 < angle < 1
        ("ant", 0, 0.2, False),  # healthy allows 0.2 <= z <= 1
        ("ant", 0, 1.0, False),
        ("ant", 0, 1.0001, True),
        ("humanoid", 0, 1.0, False),  # terminated iff z < 1 or z > 2
        ("humanoid", 0, 2.0, False),
        ("humanoid", 0, 0.9999, True),
        ("inverted_pendulum", 1, 0.2, False),  # healthy allows |angle| <= 0.2
        ("inverted_pendulum", 1, 0.2001, True),
    ],
)
def test_termination_fn_follows_the_paper_table_at_the_boundary(name, obs_index, value, terminated):
    env = make(name)
    obs = np.asarray(env.reset(jax.random.key(0)).obs).copy()
    obs[obs_index] = value
    assert bool(env.termination_fn(jnp.asarray(obs))) is terminated


@pytest.mark.parametrize("name", sorted(DIMS))
def test_non_finite_observation_terminates_on_every_env(name):
    env = make(name)
    obs = np.asarray(env.reset(jax.random.key(0)).obs).copy()
    assert not bool(env.termination_fn(jnp.asarray(obs)))
    for bad in (np.nan, np.inf, -np.inf):
        obs[-1] = bad  # a velocity: no height or angle comparison sees it
        assert bool(env.termination_fn(jnp.asarray(obs)))


@pytest.mark.parametrize("name", stepping(sorted(DIMS)))
def test_non_finite_state_terminates_and_resets_on_every_env(name):
    """A NaN injected into one slot's physics state: the step that follows is terminal, its next_obs is
    not finite (what the model must never learn from as a live state), and the slot restarts from a
    fresh, finite start state that then steps on finitely; the other slots are untouched."""
    env = make(name)
    b = reference.START_KEYS
    states = reference.batched_reset(env)(jax.random.split(jax.random.key(0), b))
    bad = states.replace(data=states.data.replace(qvel=states.data.qvel.at[0, -1].set(jnp.nan)))
    assert bool(env.terminated(jax.tree.map(lambda x: x[0], bad.data)))
    # the batch and length of the random rollouts: the same compiled program
    steps = reference.rollout(env)(bad, jnp.zeros((N_STEPS, b, env.spec.act_dim)))
    first = jax.tree.map(lambda x: np.asarray(x[0]), steps)
    assert first.terminated[0] and not first.truncated[0] and first.t[0] == 0
    assert not np.isfinite(first.next_obs[0]).all()
    assert bool(env.termination_fn(first.next_obs[0]))
    assert np.isfinite(first.obs[0]).all() and not bool(env.termination_fn(first.obs[0]))
    assert np.isfinite(np.asarray(steps.next_obs[1, 0])).all() and np.isfinite(float(steps.reward[1, 0]))
    assert not first.terminated[1:].any() and (first.t[1:] == 1).all() and np.isfinite(first.next_obs[1:]).all()


def test_termination_fn_is_batched_over_leading_axes():
    env = make("hopper")
    obs = jnp.tile(env.reset(jax.random.key(0)).obs, (3, 5, 1))
    obs = obs.at[1, 2, 0].set(0.1)
    done = env.termination_fn(obs)
    assert done.shape == (3, 5)
    assert int(done.sum()) == 1 and bool(done[1, 2])


# --- the fixed swimmer ----------------------------------------------------------------------------

def test_fixed_swimmer_geometry_root_at_middle_and_tip_at_front():
    env = make("swimmer")
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    ends = []
    for g in range(m.ngeom):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
            half = m.geom_size[g, 1]
            ends.append(sorted([d.geom_xpos[g, 0] - half * axis[0], d.geom_xpos[g, 0] + half * axis[0]]))
    ends = np.array(sorted(ends))
    np.testing.assert_allclose(ends, [[-1.5, -0.5], [-0.5, 0.5], [0.5, 1.5]], atol=1e-9)  # 3 x length 1
    root = m.joint("root")
    assert m.jnt_type[root.id] == mujoco.mjtJoint.mjJNT_HINGE
    np.testing.assert_allclose(d.xanchor[root.id], [0, 0, 0], atol=1e-12)  # middle of the chain
    np.testing.assert_allclose(d.site_xpos[m.site("tip").id], [1.5, 0, 0], atol=1e-12)  # front tip
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and m.opt.timestep == 0.01
    assert (m.opt.viscosity, m.opt.density) == (0.1, 4000.0)
    np.testing.assert_allclose(m.actuator_gear[:, 0], [150, 150])
    assert env.n_frames == 4


def test_fixed_swimmer_reward_is_tip_x_velocity_minus_ctrl_cost():
    """Recompute the tip's x position with MuJoCo's C kinematics from the MJX states' qpos."""
    env = make("swimmer")
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    tip = m.site("tip").id

    def tip_x(qpos):
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        return d.site_xpos[tip, 0]

    state = env.reset(jax.random.key(2))
    actions = np.asarray(jax.random.uniform(jax.random.key(3), (20, 2), minval=-1, maxval=1))
    for a in actions:
        before = np.asarray(state.data.qpos, np.float64)
        state = env.step(state, jnp.asarray(a))
        after = np.asarray(state.data.qpos, np.float64)
        expected = (tip_x(after) - tip_x(before)) / env.dt - 1e-4 * np.sum(a**2)
        np.testing.assert_allclose(float(state.reward), expected, rtol=1e-4, atol=1e-4)
    assert abs(float(state.reward)) > 1e-3  # the swimmer actually moves


def test_fixed_swimmer_mjx_matches_mujoco_c_physics():
    """RK4 and the viscous medium as simulated by MJX equal MuJoCo's C implementation."""
    env = make("swimmer")
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    state = env.reset(jax.random.key(4))
    d.qpos[:], d.qvel[:] = np.asarray(state.data.qpos), np.asarray(state.data.qvel)
    actions = np.asarray(jax.random.uniform(jax.random.key(5), (10, 2), minval=-1, maxval=1))
    for a in actions:
        state = env.step(state, jnp.asarray(a))
        d.ctrl[:] = a
        mujoco.mj_step(m, d, nstep=env.n_frames)
    np.testing.assert_allclose(np.asarray(state.data.qpos), d.qpos, atol=2e-3)
    np.testing.assert_allclose(np.asarray(state.data.qvel), d.qvel, atol=2e-2)


def test_action_is_scaled_onto_the_ctrlrange():
    env = make("inverted_pendulum")  # ctrlrange [-3, 3]
    np.testing.assert_allclose(env.action_to_ctrl(jnp.array([1.0])), [3.0])
    np.testing.assert_allclose(env.action_to_ctrl(jnp.array([-0.5])), [-1.5])
    np.testing.assert_allclose(env.action_to_ctrl(jnp.array([7.0])), [3.0])  # clipped to [-1, 1]


@pytest.mark.parametrize("name", stepping(["ant", "humanoid"]))
def test_contact_cost_is_mujocos_from_cfrc_ext_and_the_reward_subtracts_it(name):
    """Ant's contact cost 0.5e-3 |clip(cfrc_ext, -1, 1)|^2 and humanoid's impact cost
    min(0.5e-6 |cfrc_ext|^2, 10), from MJX's rne_postconstraint, equal the same formulas on MuJoCo C's
    mj_rnePostConstraint of the same physics state; they are positive once a foot touches the floor,
    and ant's reward is its forward velocity + 1 - 0.5 |a|^2 minus the cost. On the "fast" model:
    ``mjx.get_data`` hands MuJoCo C the contacts of Brax's files whole, but not the margin contacts
    of Gym's; the "gym" model's rewards, costs included, are checked against MuJoCo C's own
    simulation in test_gym_reference.py."""
    from mujoco import mjx

    env = make(name, model="fast")
    m = env.mj_model
    cost = jax.jit(env.contact_cost if name == "ant" else env.impact_cost)
    state = env.reset(jax.random.key(6))
    actions = np.asarray(jax.random.uniform(jax.random.key(7), (15, env.spec.act_dim), minval=-1, maxval=1))
    costs = []
    for a in actions:
        before = np.asarray(state.data.qpos, np.float64)
        state = env.step(state, jnp.asarray(a))
        assert not bool(state.terminated | state.truncated)  # the physics state is the step's own, not a reset one
        d = mjx.get_data(m, state.data)
        mujoco.mj_rnePostConstraint(m, d)
        f = np.asarray(d.cfrc_ext, np.float64)
        expected = (0.5e-3 * np.sum(np.clip(f, -1, 1) ** 2) if name == "ant"
                    else min(0.5e-6 * np.sum(f ** 2), 10.0))
        got = float(cost(state.data))
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-7)
        costs.append(got)
        if name == "ant":
            forward = (float(state.data.qpos[0]) - before[0]) / env.dt
            expected_reward = forward + 1 - 0.5 * np.sum(a ** 2) - got
            np.testing.assert_allclose(float(state.reward), expected_reward, rtol=1e-4, atol=1e-4)
    assert max(costs) > 0


def test_known_rewards_exist_where_the_pets_code_defines_a_task_cost():
    known = {name for name, (cls, _) in envs.ENVS.items() if cls.known_reward_source}
    assert known == {"inverted_pendulum", "halfcheetah"}
    with pytest.raises(NotImplementedError, match="hopper has no known reward"):
        make("hopper").known_reward(jnp.zeros(11), jnp.zeros(3), jnp.zeros(11))


def test_pendulum_known_reward_is_the_pets_cartpole_cost_at_the_pole_tip():
    """On real transitions: exp(-|tip - (0, 0.6)|^2 / 0.6^2) - 0.01 |ctrl|^2, the pole's tip placed by
    MuJoCo C's kinematics at each next state (the point 0.6 up the pole in the pole's frame), ctrl =
    3 x action; upright over the rail's centre with no force it is 1, and it falls off-centre."""
    env = make("inverted_pendulum")
    traj = real_transitions("inverted_pendulum")
    _, actions = rollout_inputs(jax.random.key(ROLLOUT_KEY), mixed_biases(N_ENVS, 1), N_STEPS)
    next_obs, actions = traj.next_obs.reshape(-1, 4), np.asarray(actions).reshape(-1, 1)
    m = env.mj_model
    d, pole = mujoco.MjData(m), m.body("pole").id
    expected = []
    for s, a in zip(next_obs[::7], actions[::7]):
        d.qpos[:] = s[:2]
        mujoco.mj_kinematics(m, d)
        tip = d.xpos[pole] + d.xmat[pole].reshape(3, 3) @ np.array([0.0, 0.0, 0.6])
        expected.append(np.exp(-((tip[0] - 0.0) ** 2 + (tip[2] - 0.6) ** 2) / 0.36) - 0.01 * float(3 * a[0]) ** 2)
    got = np.asarray(env.known_reward(None, jnp.asarray(actions[::7]), jnp.asarray(next_obs[::7])))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert np.ptp(got) > 0.05  # the transitions do tilt the pole and move the cart
    upright = jnp.array([[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0]])
    r = np.asarray(env.known_reward(None, jnp.zeros((2, 1)), upright))
    np.testing.assert_allclose(r[0], 1.0)
    assert r[1] < r[0] - 0.4
    np.testing.assert_allclose(env.known_reward(None, jnp.ones(1), upright[0]), 1.0 - 0.09, rtol=1e-6)


def test_halfcheetah_known_reward_tracks_the_env_reward_on_real_transitions():
    """The PETS code's cost reads the forward velocity after the step (obs index 8, qvel[0]); the
    env's reward is the step's mean forward velocity. Same control cost, so on real transitions the two
    move together, and they differ only by the velocity's change within the step."""
    env = make("halfcheetah")
    traj = real_transitions("halfcheetah")
    _, actions = rollout_inputs(jax.random.key(ROLLOUT_KEY), mixed_biases(N_ENVS, 6), N_STEPS)
    got = np.asarray(env.known_reward(jnp.asarray(traj.obs), actions, jnp.asarray(traj.next_obs)))
    assert got.shape == traj.reward.shape
    assert np.corrcoef(got.ravel(), traj.reward.ravel())[0, 1] > 0.9
    data = mjx.make_data(env.sys)
    data = data.replace(qvel=jnp.arange(1.0, 10.0))
    assert float(env._obs(data)[8]) == 1.0  # obs index 8 is qvel[0], the root's forward velocity
