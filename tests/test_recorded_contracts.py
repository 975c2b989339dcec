"""hcexport.sim.recorded: the recorded sensor contracts are what deriving them gives now, and a
compile that uses them writes the artifact a compile that derives them writes, byte for byte."""

import dataclasses

import pytest

from hcexport.commands.compile import compile_file
from hcexport.commands.verify.run import BUNDLED, default_model
from hcexport.formats import checkpoint
from hcexport.sensors import SensorContract
from hcexport.sim import contract, envs, recorded
from hcexport.sim.recorded_table import TABLE


def test_the_table_is_of_the_installed_simulator():
    """Fails after an upgrade of dm_control or MuJoCo until scripts/record_contracts.py runs."""
    assert recorded.applies(), (TABLE["dm_control"], TABLE["mujoco"])
    assert sorted(TABLE["tasks"]) == sorted(BUNDLED)


@pytest.mark.parametrize("task", sorted(TABLE["tasks"]))
def test_each_recorded_contract_is_derived_again(task):
    entry = TABLE["tasks"][task]
    spec = envs.spec(task)
    assert (entry["obs_dim"], entry["act_dim"], tuple(entry["observation_keys"])) == \
        (spec.obs_dim, spec.act_dim, spec.observation_keys)
    assert SensorContract.read(entry["contract"], task, spec.obs_dim, spec.act_dim) == contract.derive(task)


@pytest.mark.parametrize("task", sorted(BUNDLED))
def test_for_policy_answers_as_deriving_does(task, monkeypatch):
    policy = checkpoint.to_policy(checkpoint.load(default_model(task)))
    assert recorded.for_policy(policy) == contract.for_policy(policy) is not None
    other = dataclasses.replace(policy, task=dataclasses.replace(policy.task, observation_keys=("observations",)))
    assert recorded.for_policy(other) is None is contract.for_policy(other)
    # another simulator version: the table is not used, the contract is derived
    calls = []
    monkeypatch.setattr(recorded, "installed", lambda package: "0.0.0")
    monkeypatch.setattr(contract, "for_policy", lambda p: calls.append(p) or "derived")
    assert recorded.for_policy(policy) == "derived" and calls == [policy]


def test_a_stale_entry_would_be_caught():
    """Planted: one unit changed in a copy of the table; the comparison above tells it apart."""
    entry = TABLE["tasks"]["cartpole_swingup"]
    d = {**entry["contract"], "features": [{**entry["contract"]["features"][0], "unit": "cm"},
                                           *entry["contract"]["features"][1:]]}
    assert SensorContract.read(d, "x", 5, 1) != contract.derive("cartpole_swingup")


def test_compile_writes_the_same_bytes_either_way(tmp_path, monkeypatch):
    model = default_model("cartpole_swingup")
    a = compile_file(model, tmp_path / "recorded")
    monkeypatch.setattr(recorded, "applies", lambda: False)
    b = compile_file(model, tmp_path / "derived")
    assert a.files == b.files
    for name in a.files:
        assert (tmp_path / "recorded" / name).read_bytes() == (tmp_path / "derived" / name).read_bytes(), name


@pytest.mark.parametrize("package", ["dm_control", "mujoco", "numpy", "torch", "jinja2"])
def test_installed_reads_what_importlib_metadata_reads(package):
    import importlib.metadata

    assert recorded.installed(package) == importlib.metadata.version(package)
    assert recorded.installed("no_such_package_hcexport") is None
