"""The default ("gym") envs against Gymnasium's MuJoCo tasks on MuJoCo C (``ampo_jax.envs.reference``): the
same model, and from 5 start states under the same random actions the same observations, rewards
and termination steps."""

import functools

import mujoco
import numpy as np
import pytest

from ampo_jax import envs
from ampo_jax.envs import reference
from env_cases import stepping


# Bounds of the side-by-side runs (max |ours - MuJoCo C| over the observation and the 5 starts).
OBS_TOL_1, OBS_TOL_10, REWARD_TOL = 1e-4, 1e-2, 1e-4
# Humanoid, whose file asks for PGS where MJX has only Newton, stays within the 10-step bound too
# (1.1e-4 measured); the slow test reports where each env's runs part.
STEPS = 100


@functools.lru_cache(maxsize=None)
def trajectories(name):
    return reference.compare(name, STEPS)


@pytest.mark.parametrize("name", sorted(reference.GYMNASIUM_IDS))
def test_gym_model_is_gymnasiums_model(name):
    """Compiled from the same file: the same masses, geometry, contacts, joints, actuators, tendons,
    timestep, integrator and frame skip; only the solver differs (Newton with 10 line-search
    iterations, and humanoid's PGS replaced by Newton)."""
    env = envs.make(name)
    ref = reference.Reference(name, env)
    ours, theirs = env.mj_model, ref.model
    assert env.n_frames == ref.frame_skip
    assert ours.opt.timestep == theirs.opt.timestep and ours.opt.integrator == theirs.opt.integrator
    assert ours.opt.iterations == theirs.opt.iterations and ours.opt.cone == theirs.opt.cone
    assert ours.opt.solver == int(mujoco.mjtSolver.mjSOL_NEWTON) and ours.opt.ls_iterations == 10
    for field in ("body_mass", "body_inertia", "body_pos", "geom_size", "geom_friction", "geom_contype",
                  "geom_conaffinity", "geom_condim", "geom_margin", "geom_solref", "geom_solimp",
                  "jnt_range", "dof_damping", "dof_armature", "actuator_gear", "actuator_ctrlrange",
                  "qpos0", "tendon_stiffness", "tendon_damping"):
        np.testing.assert_allclose(getattr(ours, field), getattr(theirs, field), rtol=1e-12, err_msg=field)
    assert (ours.ntendon, ours.ngeom, ours.nbody) == (theirs.ntendon, theirs.ngeom, theirs.nbody)


@pytest.mark.parametrize("name", stepping(sorted(envs.ENV_NAMES)))
def test_gym_env_matches_mujoco_c_step_by_step(name):
    """Observations within 1e-4 after 1 step and 1e-2 up to step 10,
    rewards within 1e-4 over the first 10 steps, and the same first termination step in every episode
    that terminates within 100 steps in either simulator while the two runs still agree (obs within
    1e-2 at every step up to the end), with at least one such terminating episode compared. Where
    float32 rounding has already parted the runs the later steps are chaotic and their terminations
    are not compared: ant parted from step 16 on one of the 5 starts on an Intel Xeon, and on 4 of
    them (steps 16-48) on an AMD EPYC; the same model in float64 matches MuJoCo C to 1e-14 over all
    100 steps."""
    traj = trajectories(name)
    err = traj.obs_error()
    assert np.nanmax(err[0]) < OBS_TOL_1, f"step 1: {np.nanmax(err[0]):.2e}"
    # steps 1-10 (inverted_pendulum's random-action episodes end within 2-7 steps)
    assert np.nanmax(err[:10]) < OBS_TOL_10, f"steps 1-10: {np.nanmax(err[:10]):.2e}"
    reward_err = np.abs(traj.reward[:10] - traj.ref_reward[:10])
    assert np.nanmax(reward_err) < REWARD_TOL, f"rewards: {np.nanmax(reward_err):.2e}"
    ours, theirs, parted = traj.first_termination(True), traj.first_termination(False), traj.first_divergence(1e-2)
    # agreed (obs within 1e-2) at every step both recorded
    agreed = [(t, r) for t, r, p in zip(ours, theirs, parted) if p is None]
    assert [t for t, _ in agreed] == [r for _, r in agreed], f"ours {ours}, MuJoCo C {theirs}, parted {parted}"
    if name in ("hopper", "walker2d", "inverted_pendulum", "humanoid", "ant"):
        assert any(t is not None for t in traj.first_termination()), "random actions must end some episodes"
        assert any(r is not None for _, r in agreed), f"no terminating episode agreed to its end: parted {parted}"
    else:
        assert not traj.terminated.any()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(envs.ENV_NAMES))
def test_gym_env_first_divergence_over_1000_steps(name, capsys):
    """1,000 steps of random actions from the 5 starts (each until its first termination): reports the
    first step at which each run's observations part from MuJoCo C's by more than 1e-2; none before
    step 10 (the default test's bound)."""
    traj = reference.compare(name, 1000)
    first = traj.first_divergence(1e-2)
    ends = traj.first_termination()
    with capsys.disabled():
        print(f"\n{name}: first divergence > 1e-2 at step {first} (None: never); "
              f"terminated at {ends}; max |obs error| step 1 {np.nanmax(traj.obs_error()[0]):.1e}")
    assert all(f is None or f >= 10 for f in first)
