"""Task names, the observation contract, and readable names checked against dm_control."""

import numpy as np
import pytest
from dm_control import suite

from hcexport.errors import BadInput
from hcexport.sim import envs


def test_every_flat_task_is_offered_and_resolves():
    offered = set(envs.TASKS)
    for domain, task in suite.ALL_TASKS:
        name = f"{domain}_{task}"
        spec = suite.load(domain, task).observation_spec()
        flat = all(len(v.shape) <= 1 for v in spec.values())
        assert (name in offered) == flat, f"{name}: flat={flat}, offered={name in offered}"
    assert {"cartpole_swingup", "cheetah_run", "walker_walk"} <= offered
    assert envs.resolve("ball_in_cup_catch") == ("ball_in_cup", "catch")
    assert envs.resolve("point_mass_easy") == ("point_mass", "easy")


def test_unknown_task_suggests_close_names():
    with pytest.raises(BadInput, match="did you mean cartpole_swingup") as e:
        envs.resolve("cartpole_swingupp")
    assert "\n" not in str(e.value)
    with pytest.raises(BadInput, match="unknown task"):
        envs.resolve("zzzzzz")


@pytest.mark.parametrize("name", ["cartpole_swingup", "walker_walk", "cheetah_run", "ball_in_cup_catch", "humanoid_walk"])
def test_observation_vector_follows_the_spec_key_order(name):
    spec = envs.spec(name)
    env = envs.load(name, seed=3)
    ts = env.reset()
    x = envs.flatten(ts.observation, spec.observation_keys)
    assert x.shape == (spec.obs_dim,) == (sum(spec.observation_sizes),)
    assert spec.observation_keys == tuple(env.observation_spec())
    start = 0
    for key, size in zip(spec.observation_keys, spec.observation_sizes):
        np.testing.assert_array_equal(x[start:start + size], np.ravel(ts.observation[key]))
        start += size
    assert len(set(spec.feature_names)) == spec.obs_dim
    assert len(spec.action_names) == env.action_spec().shape[0]


def test_default_feature_names():
    spec = envs.spec("ball_in_cup_catch")
    assert spec.feature_names[0] == "position[0]"


def test_cartpole_names_follow_dm_controls_code():
    spec = envs.spec("cartpole_swingup")
    assert spec.feature_names == ("cart_position", "pole_angle_cos", "pole_angle_sin", "cart_velocity",
                                  "pole_angular_velocity")
    assert spec.action_names == ("slide",)
    env = envs.load("cartpole_swingup", seed=0)
    env.reset()
    with env.physics.reset_context():
        env.physics.named.data.qpos["slider"] = 0.3
        env.physics.named.data.qpos["hinge_1"] = 0.7
        env.physics.named.data.qvel["slider"] = -1.5
        env.physics.named.data.qvel["hinge_1"] = 2.5
    obs = env.task.get_observation(env.physics)
    x = envs.flatten(obs, spec.observation_keys)
    np.testing.assert_allclose(x, [0.3, np.cos(0.7), np.sin(0.7), -1.5, 2.5])


def test_walker_names_follow_dm_controls_code():
    spec = envs.spec("walker_walk")
    env = envs.load("walker_walk", seed=0)
    ts = env.reset()
    x = dict(zip(spec.feature_names, envs.flatten(ts.observation, spec.observation_keys)))
    xmat = env.physics.named.data.xmat
    assert x["left_leg_xz"] == xmat["left_leg", "xz"]
    assert x["torso_xx"] == xmat["torso", "xx"]
    assert x["torso_height"] == env.physics.named.data.xpos["torso", "z"]
    assert x["right_knee_velocity"] == env.physics.named.data.qvel["right_knee"]
    assert spec.action_names == ("right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle")


def test_cheetah_names_follow_dm_controls_code():
    spec = envs.spec("cheetah_run")
    env = envs.load("cheetah_run", seed=0)
    ts = env.reset()
    x = dict(zip(spec.feature_names, envs.flatten(ts.observation, spec.observation_keys)))
    assert "rootx_position" not in x
    assert x["bthigh_position"] == env.physics.named.data.qpos["bthigh"]
    assert x["rootx_velocity"] == env.physics.named.data.qvel["rootx"]
