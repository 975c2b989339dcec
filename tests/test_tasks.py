"""``hcexport tasks``: every task with its sizes, control period and how its names were made,
checked against dm_control and Gymnasium themselves; and the unknown-task error lists them all."""

from __future__ import annotations

import json

import pytest
from dm_control import suite

from hcexport.cli import main
from hcexport.commands import tasks
from hcexport.errors import BadInput
from hcexport.sim import envs, gymtasks


@pytest.fixture(scope="module")
def listed():
    return tasks.rows()


def test_json_is_the_list(listed, capsys):
    assert main(["tasks", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == listed


def test_every_task_is_listed_once(listed):
    names = [r["name"] for r in listed]
    assert len(names) == len(set(names))
    assert set(names) == set(envs.TASKS)  # dm_control's flat tasks and Gymnasium's
    assert {"cartpole_swingup", "walker_walk", "gym:InvertedPendulum-v5", "gym:Hopper-v5"} <= set(names)
    assert {r["suite"] for r in listed} == {"dm_control", "gymnasium"}


def test_sizes_and_control_periods_are_the_simulators_own(listed):
    rows = {r["name"]: r for r in listed}
    for name in ("cartpole_swingup", "walker_walk", "fish_swim", "humanoid_run"):
        domain, task = envs.TASKS[name]
        env = suite.load(domain, task)
        obs = sum(int(v.shape[0]) if v.shape else 1 for v in env.observation_spec().values())
        assert (rows[name]["obs_dim"], rows[name]["act_dim"]) == (obs, env.action_spec().shape[0]), name
        assert rows[name]["control_period_s"] == env.control_timestep(), name
    import gymnasium

    for gid in gymtasks.IDS:
        g = gymnasium.make(gid).unwrapped
        row = rows[f"gym:{gid}"]
        assert (row["obs_dim"], row["act_dim"]) == (g.observation_space.shape[0], g.action_space.shape[0]), gid
        assert row["control_period_s"] == pytest.approx(g.frame_skip * g.model.opt.timestep, rel=1e-12), gid
        assert row["control_period_s"] == pytest.approx(g.dt, rel=1e-12), gid
    assert rows["gym:InvertedPendulum-v5"]["control_period_s"] == pytest.approx(0.04)  # frame_skip 2 x 0.02 s


def test_names_are_marked_hand_written_or_derived(listed):
    rows = {r["name"]: r["feature_names"] for r in listed}
    for name in ("cartpole_swingup", "cartpole_balance", "walker_walk", "cheetah_run"):
        assert rows[name] == "hand-written", name
    for name in ("cartpole_two_poles", "ball_in_cup_catch", "gym:InvertedPendulum-v5"):
        assert rows[name] == "derived", name
    assert envs.spec("gym:InvertedPendulum-v5").feature_names == (
        "slider_position", "hinge_angle", "slider_velocity", "hinge_angular_velocity")


def test_the_table_has_a_line_per_task(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1 + len(envs.TASKS)
    assert any(line.startswith("gym:Hopper-v5 ") and " 11 " in line and " 3 " in line for line in out)


def test_an_unknown_task_lists_every_task():
    with pytest.raises(BadInput) as e:
        envs.resolve("zzzzzz")
    text = str(e.value)
    assert "\n" not in text and text.startswith("unknown task 'zzzzzz'; known tasks: ")
    listed = text.split("known tasks: ", 1)[1].split(" (hcexport tasks")[0].split(", ")
    assert listed == [*sorted(envs.DM_TASKS), *gymtasks.TASKS]
    with pytest.raises(BadInput, match=r"did you mean gym:InvertedPendulum-v5"):
        envs.resolve("InvertedPendulum-v5")
