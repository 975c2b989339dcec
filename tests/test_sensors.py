"""Training ranges and the sensor contract as data: measured, validated, carried through the
checkpoint and the manifest unchanged, and refused in one line when they are wrong."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hcexport.errors import BadInput
from hcexport.formats import artifact, checkpoint
from hcexport.sensors import Actuator, Feature, FeatureRanges, SensorContract
from hcexport.targets.render import render_files

from factories import random_checkpoint


def ranges(n: int = 3, **changes) -> FeatureRanges:
    r = dict(source="replay", count=10, min=[-1.0] * n, max=[1.0] * n, p0_1=[-0.5] * n, p99_9=[0.5] * n)
    r.update(changes)
    return FeatureRanges(**r)


def test_measured_ranges_hold_every_observation_cast_to_float32():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((5000, 4)) * np.array([1e-3, 1.0, 50.0, 1e6])
    r = FeatureRanges.measure(x, "episodes:3", seed=7)
    x32 = x.astype(np.float32)
    assert (x32 >= r.min).all() and (x32 <= r.max).all()
    assert (x32 == r.min).any(axis=0).all() and (x32 == r.max).any(axis=0).all()  # attained: not widened
    np.testing.assert_allclose(r.p0_1, np.percentile(x, 0.1, axis=0), rtol=1e-6)
    assert r.count == 5000 and r.source == "episodes:3" and r.seed == 7
    assert r.min.dtype == np.float32 and not r.min.flags.writeable


@pytest.mark.parametrize("changes, says", [
    (dict(min=[2.0, -1.0, -1.0], p0_1=[2.0, -0.5, -0.5], p99_9=[2.0, 0.5, 0.5]), r"feature \[0\] has min 2\.0 > max 1\.0"),
    (dict(p0_1=[-0.5, 0.9, -0.5]), r"needs min <= p0_1 <= p99_9 <= max"),
    (dict(max=[1.0, np.inf, 1.0]), r"range max\[1\] is inf, not a finite float32"),
    (dict(min=[-1.0, np.nan, -1.0]), r"range min\[1\] is nan"),
    (dict(max=[1.0, 1.0, 1e39]), r"range max\[2\] is 1e\+39, not a finite float32"),
    (dict(source="replay buffer"), "range source is 'replay buffer'"),
    (dict(source="episodes:0"), "range source is 'episodes:0'"),
    (dict(count=0), "range count is 0"),
    (dict(max=[1.0, 1.0]), "expected one value per feature"),
])
def test_bad_ranges_are_refused_in_one_line(changes, says):
    with pytest.raises(BadInput, match=says):
        ranges(**changes)


def test_ranges_reader_refuses_what_no_writer_writes():
    good = ranges().to_dict()
    assert FeatureRanges.read(good, "r", 3, exact_float32=True).identical(ranges())
    for edit, says in [(lambda d: d.update(extra=1), "unexpected key 'extra' in r"),
                       (lambda d: d.pop("p99_9"), "missing key r.p99_9"),
                       (lambda d: d.update(min=[-1.0, -1.0]), "r.min must be a list of 3 numbers"),
                       (lambda d: d.update(min=[-1.0, "x", -1.0]), r"r.min\[1\] is 'x'"),
                       (lambda d: d.update(min=[-1.0, True, -1.0]), r"r.min\[1\] is True"),
                       (lambda d: d.update(max=[1.0, 1.0, 0.1]), r"r.max\[2\] is 0.1, which is not a float32 value")]:
        d = json.loads(json.dumps(good))
        edit(d)
        with pytest.raises(BadInput, match=says):
            FeatureRanges.read(d, "r", 3, exact_float32=True)


def contract(n: int = 5, a: int = 1) -> SensorContract:
    return SensorContract(features=[Feature("m", "cart position", f"qpos[{i}]") for i in range(n)],
                          actions=[Actuator("1", "motor", 10.0, "N") for _ in range(a)],
                          control_period_s=0.01, physics_steps_per_control=1, physics_timestep_s=0.01,
                          derived_from="test")


@pytest.mark.parametrize("field, value, says", [
    ("unit", "", "unit must be a non-empty string"),
    ("unit", "m\u00b2", "printable ASCII"),
    ("meaning", "*/ #include <x>\n", "printable ASCII"),
    ("source", "x" * 401, "over the limit of 400"),
])
def test_contract_text_is_short_printable_ascii(field, value, says):
    with pytest.raises(BadInput, match=says):
        dataclasses.replace(Feature("m", "x", "y"), **{field: value})


def test_contract_reader_round_trips_and_refuses_bad_timing():
    c = contract()
    assert SensorContract.read(json.loads(json.dumps(c.to_dict())), "c", 5, 1) == c
    for key, value, says in [("control_period_s", 0.0, "expected a number > 0"),
                             ("control_period_s", float("nan"), "expected a finite number"),
                             ("physics_steps_per_control", 1.5, "expected an integer"),
                             ("physics_steps_per_control", 0, "expected an integer in 1"),
                             ("features", [], "must be a list of 5 entries")]:
        d = c.to_dict()
        d[key] = value
        with pytest.raises(BadInput, match=says):
            SensorContract.read(d, "c", 5, 1)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    ckpt = random_checkpoint(tmp_path_factory.mktemp("sensors") / "m.pt")
    return ckpt, checkpoint.to_policy(checkpoint.load(ckpt))


def test_ranges_travel_through_the_checkpoint_unchanged(small, tmp_path):
    path, policy = small
    r = FeatureRanges.measure(np.random.default_rng(1).standard_normal((100, 5)), "episodes:2", seed=3)
    checkpoint.with_ranges(path, r, tmp_path / "with.pt")
    ckpt = checkpoint.load(tmp_path / "with.pt")
    assert ckpt.ranges.identical(r)
    again = checkpoint.to_policy(ckpt)
    assert [d for d in artifact.differences(policy, again) if not d.startswith("source_sha256")] == []
    assert checkpoint.RANGES_KEY not in again.provenance["training"]


def test_contract_ranges_and_guard_travel_through_the_manifest(small, tmp_path):
    _, policy = small
    r = FeatureRanges.measure(np.random.default_rng(1).standard_normal((100, 5)), "replay")
    p = dataclasses.replace(policy, sensors=contract(), ranges=r, range_guard=True)
    files = render_files(p)
    m = json.loads(files[artifact.MANIFEST])
    assert m["range_guard"] == "safe" and m["observation_ranges"]["source"] == "replay"
    assert m["sensor_contract"]["control_period_s"] == 0.01 and m["c"]["tanh"] == "builtin"
    out = tmp_path / "art"
    out.mkdir()
    for name, data in files.items():
        (out / name).write_bytes(data)
    back = artifact.load(out).policy
    assert back.sensors == p.sensors and back.ranges.identical(r) and back.range_guard
    assert m["stats"]["weight_bytes"] == policy.weight_bytes + 2 * 4 * 5  # the min and max tables


def test_policy_refuses_a_contract_or_ranges_of_another_size_and_a_guard_without_ranges(small):
    _, policy = small
    with pytest.raises(BadInput, match="describes 4 features"):
        dataclasses.replace(policy, sensors=contract(n=4))
    with pytest.raises(BadInput, match="cover 3 features"):
        dataclasses.replace(policy, ranges=ranges(3))
    with pytest.raises(BadInput, match="needs the training ranges"):
        dataclasses.replace(policy, range_guard=True)


def test_guard_refuses_exactly_the_observations_outside_the_ranges(small):
    _, policy = small
    r = ranges(5)
    p = dataclasses.replace(policy, ranges=r, range_guard=True)
    x = np.array([[0.0] * 5, [1.0] * 5, [-1.0, 0, 0, 0, np.nextafter(np.float32(1), np.float32(2))],
                  [0, 0, np.nan, 0, 0], [0, 0, 0, 0, 50.0]], np.float32)
    assert p.out_of_range(x).tolist() == [False, False, True, True, True]
    actions, k = p.guard(x, np.full((5, 1), 0.7), np.array([3, 3, 3, -1, 3]))
    assert k.tolist() == [3, 3, -6, -1, -6]  # a NaN keeps its own error
    assert actions[:, 0].tolist() == [0.7, 0.7, 0.0, 0.7, 0.0]
