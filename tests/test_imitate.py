"""hcexport imitate (issue 30): DAgger from a teacher into an HC actor, and the teachers' readers.

Planted faults (each made in learn/imitate.py, seen failing here, restored; see the commits):
labels taken from the student instead of the teacher, and the aggregation dropped (each
iteration fitted on its own states only) both fail test_an_hc_teacher_is_imitated.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

import hcexport
from hcexport.errors import BadInput
from hcexport.formats import checkpoint, teachers
from hcexport.resources import examples_dir

ENV = "cartpole_swingup"
LOW, HIGH = np.array([-1.0]), np.array([1.0])


def _hc_callable(path: Path):
    """The bundled HC8's deployed action, in numpy, as a plain callable obs -> action."""
    pol = checkpoint.to_policy(checkpoint.load(path))

    def act(x: np.ndarray) -> np.ndarray:
        h = x.astype(np.float32)
        for i, layer in enumerate(pol.gate):
            h = layer.weight @ h + layer.bias
            if i < len(pol.gate) - 1:
                h = np.maximum(h, 0)
        k = int(np.argmax(h))
        return np.tanh(pol.coefficients[k] @ x + pol.bias)
    return act


@pytest.fixture(scope="module")
def hc_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("imitate") / "student.pt"
    result = hcexport.imitate(examples_dir() / "cartpole_swingup_hc8.pt", env=ENV, subpolicies=8, out=out,
                              iterations=6, episodes=2, epochs=40, eval_episodes=3)
    return result, out


def test_an_hc_teacher_is_imitated(hc_run):
    """Measured (2026-12-24, 2-core VM): student 856.6 vs teacher 859.0 on seeds 0-2, mean |da| 0.079,
    87 % of the student's states within 0.1; the loop's last iterate at 857.7 on its own seeds."""
    r, out = hc_run
    rep = r.report()
    assert rep["teacher_mean_return"] > 800
    assert rep["student_mean_return"] >= 0.95 * rep["teacher_mean_return"], rep
    assert r.action_error < 0.15 and r.agreement > 0.7, (r.action_error, r.agreement)
    # DAgger's own bookkeeping: iteration 0 is driven by the teacher, every later one by the student,
    # each on fresh seeds, and the data set is the union of every iteration's states
    assert [h["driver"] for h in r.history] == ["teacher"] + ["student"] * 5
    seeds = [s for h in r.history for s in h["seeds"]]
    assert len(set(seeds)) == len(seeds) and not set(seeds) & set(r.eval_seeds)
    assert [h["states"] for h in r.history] == list(np.cumsum([h["visited"] for h in r.history]))


def test_the_student_checkpoint_is_a_train_checkpoint(hc_run):
    r, out = hc_run
    ckpt = checkpoint.load(out)
    assert ckpt.arch.num_subpolicies == 8 and ckpt.arch.gate_hidden == (64, 64) and ckpt.arch.temperature == 1.0
    im = ckpt.training["imitation"]
    teacher_bytes = (examples_dir() / "cartpole_swingup_hc8.pt").read_bytes()
    assert im["teacher"]["kind"] == "hc" and im["teacher"]["sha256"] == hashlib.sha256(teacher_bytes).hexdigest()
    assert len(im["iterations"]) == 6 and {"states", "loss", "action_error", "agreement", "driver_return"} <= set(
        im["iterations"][0])
    assert ckpt.evaluation["returns"] == r.student_returns and ckpt.evaluation["teacher_returns"] == r.teacher_returns
    policy = checkpoint.to_policy(ckpt)
    assert policy.num_subpolicies == 8
    checkpoint.build_actor(ckpt)  # torch reads the same bits


def test_the_checkpoint_records_the_imitations_figures(hc_run):
    """training.imitation.eval holds the report's figures as measured, the teacher's beside the student's."""
    r, out = hc_run
    im, rep = checkpoint.load(out).training["imitation"], r.report()
    for key in ("eval_seeds", "student_returns", "teacher_returns", "student_mean_return", "teacher_mean_return",
                "action_error", "agreement", "tolerance", "usage", "distinct_subpolicies"):
        assert im["eval"][key] == rep[key], key
    assert im["iterations"] == r.history and im["config"]["subpolicies"] == 8 and im["target"] == "pre-tanh"
    assert im["eval"]["teacher_returns"] != im["eval"]["student_returns"]  # two measurements, not one copied


def _card_rows(card: Path) -> dict[str, str]:
    import html
    import re

    text = card.read_text()
    text = text[:text.index("Sensor contract")]
    return {html.unescape(k): html.unescape(v)
            for k, v in re.findall(r"<tr><th>([^<]*)</th><td[^>]*>([^<]*)</td></tr>", text)}


def test_the_card_shows_the_teachers_return_beside_the_students(hc_run, tmp_path):
    """Planted (in explain/run.imitation_rows, seen failing here, restored): the two means swapped,
    and the rows left out."""
    from hcexport.commands.explain import run as explain

    r, out = hc_run
    explain.run(out, tmp_path / "card", episodes=1, max_steps=20)
    rows = _card_rows(tmp_path / "card" / "card.html")
    s, t = np.mean(r.student_returns), np.mean(r.teacher_returns)
    assert rows["Return: student / teacher"].startswith(f"{s:.1f} / {t:.1f} on task seeds 0 to 2 (held out)"), rows
    assert rows["Teacher sha256"] == r.teacher.sha256
    assert rows["Imitated from"].startswith(f"hc teacher {r.report()['teacher']['source']}")
    assert "Training" not in rows  # no '? steps': imitation has none


SHIPPED_TEACHER = examples_dir() / "gym_inverted_pendulum_sac.zip"


@pytest.mark.skipif(not SHIPPED_TEACHER.is_file(), reason="the SB3 teacher zip lives in the repository, not the wheel")
def test_the_shipped_student_keeps_95_percent_of_its_teachers_return():
    """examples/gym_inverted_pendulum_sac_hc8.pt (README): the teacher it records is the shipped zip
    (sha256), and both returns over task seeds 0-9, measured again here, are those recorded, the
    student's at least 95 % of the teacher's."""
    pytest.importorskip("gymnasium")
    from hcexport.backends import NumpyPolicy
    from hcexport.sim import envs
    from hcexport.sim.rollout import rollout, single

    env = "gym:InvertedPendulum-v5"
    ckpt = checkpoint.load(examples_dir() / "gym_inverted_pendulum_sac_hc8.pt")
    im = ckpt.training["imitation"]
    assert im["teacher"]["sha256"] == hashlib.sha256(SHIPPED_TEACHER.read_bytes()).hexdigest()
    assert im["eval"]["eval_seeds"] == list(range(10))
    spec = envs.spec(env)
    teacher = teachers.read(SHIPPED_TEACHER, spec.obs_dim, spec.act_dim, spec.action_low, spec.action_high)
    low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)

    def t_act(x):
        sc, _ = teacher.label(x[None])
        return low + (sc[0] + 1) / 2 * (high - low), -1

    student = single(NumpyPolicy(checkpoint.to_policy(ckpt)))
    s = [rollout(env, seed, student, spec.observation_keys).ret for seed in range(10)]
    t = [rollout(env, seed, t_act, spec.observation_keys).ret for seed in range(10)]
    assert s == im["eval"]["student_returns"] and t == im["eval"]["teacher_returns"], (s, t)
    assert np.mean(s) >= 0.95 * np.mean(t), (s, t)


def test_the_same_seed_gives_the_same_student(tmp_path):
    teacher = _hc_callable(examples_dir() / "cartpole_swingup_hc8.pt")
    kw = dict(env=ENV, subpolicies=4, iterations=2, episodes=1, epochs=2, eval_episodes=1, max_steps=60)
    a = hcexport.imitate(teacher, out=tmp_path / "a.pt", **kw)
    b = hcexport.imitate(teacher, out=tmp_path / "b.pt", **kw)
    hcexport.imitate(teacher, out=tmp_path / "c.pt", seed=1, **kw)
    ta, tb, tc = (checkpoint.load(tmp_path / f"{n}.pt").actor for n in "abc")
    assert checkpoint.load(tmp_path / "a.pt").training["imitation"]["teacher"] == {
        "kind": "callable", "source": "_hc_callable.<locals>.act", "sha256": None, "info": {}}
    assert all(np.array_equal(ta[k], tb[k]) for k in ta) and _untimed(a.history) == _untimed(b.history)
    assert not all(np.array_equal(ta[k], tc[k]) for k in ta)  # the check can fail: another seed differs


def _untimed(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in h.items() if k != "elapsed_s"} for h in history]


def _onnx(path: Path, n_in: int = 5, n_out: int = 1) -> Path:
    """y = tanh(x @ W), W[i, 0] = 0.1 (i + 1)."""
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array((0.1 * np.arange(1, n_in * n_out + 1, dtype=np.float32)).reshape(n_in, n_out), "W")
    graph = helper.make_graph([helper.make_node("MatMul", ["x", "W"], ["h"]), helper.make_node("Tanh", ["h"], ["y"])],
                              "actor", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", n_in])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", n_out])], [w])
    path.write_bytes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString())
    return path


def test_an_onnx_teacher_is_run_and_a_wrong_shape_refused(tmp_path):
    t = teachers.read(_onnx(tmp_path / "a.onnx"), 5, 1, LOW, HIGH)
    x = np.random.default_rng(0).normal(size=(7, 5)).astype(np.float32)
    s, pre = t.label(x)
    want = np.tanh(x @ (0.1 * np.arange(1, 6, dtype=np.float32))[:, None])
    assert t.kind == "onnx" and pre is None and np.allclose(s, want, atol=1e-6)
    assert t.sha256 == hashlib.sha256((tmp_path / "a.onnx").read_bytes()).hexdigest()
    with pytest.raises(BadInput, match=r"^teacher '.*b\.onnx': its input 'x' has shape \['\?', 4\], expected "
                                       r"\[batch, 5\] \(the task's observation size 5\)$"):
        teachers.read(_onnx(tmp_path / "b.onnx", n_in=4), 5, 1, LOW, HIGH)
    with pytest.raises(BadInput, match=r"its output 'y' has shape \['\?', 2\], expected \[batch, 1\]"):
        teachers.read(_onnx(tmp_path / "c.onnx", n_out=2), 5, 1, LOW, HIGH)


# -- Stable-Baselines3 ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def sb3_models(tmp_path_factory):
    """Real SB3 2.9.2 SAC, TD3 and PPO MlpPolicy models on a Box(5) -> Box(1) task, saved by model.save."""
    sb3 = pytest.importorskip("stable_baselines3")
    gym = pytest.importorskip("gymnasium")

    class Box5(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(5, np.float32), {}

        def step(self, a):
            return np.zeros(5, np.float32), 0.0, False, False, {}

    d = tmp_path_factory.mktemp("sb3")
    out = {}
    for cls, kw in ((sb3.SAC, {"policy_kwargs": {"net_arch": [32, 32]}}), (sb3.TD3, {"policy_kwargs": {"net_arch": [16]}}),
                    (sb3.PPO, {"n_steps": 64, "policy_kwargs": {"net_arch": [8, 8]}})):
        model = cls("MlpPolicy", Box5(), seed=0, device="cpu", **kw)
        model.save(d / f"{cls.__name__}.zip")
        out[cls.__name__] = (model, d / f"{cls.__name__}.zip", cls)
    return out


@pytest.mark.parametrize("algo", ["SAC", "TD3", "PPO"])
def test_an_sb3_zip_is_read_as_sb3_loads_it(sb3_models, algo):
    import torch

    model, path, cls = sb3_models[algo]
    t = teachers.read(path, 5, 1, LOW, HIGH)
    assert t.kind == f"sb3-{algo.lower()}" and t.info["sb3_version"] == "2.9.2"
    # the weights: bit for bit those of SB3's own load
    loaded = cls.load(path, device="cpu").policy.state_dict()
    ours = teachers._sb3_state_dict(path, zipfile.ZipFile(path).read("policy.pth"))
    assert set(ours) == {k for k, v in loaded.items() if v.dtype == torch.float32}
    assert all(ours[k].tobytes() == loaded[k].numpy().tobytes() for k in ours)
    # the deterministic action: SB3's predict to float32 rounding
    x = np.random.default_rng(1).normal(size=(64, 5)).astype(np.float32)
    s, pre = t.label(x)
    want, _ = model.predict(x, deterministic=True)
    assert np.abs(s - want).max() < 1e-6
    assert (pre is None) == (algo == "PPO")


def test_an_sb3_teacher_is_imitated_and_its_hash_recorded(sb3_models, tmp_path):
    _, path, _ = sb3_models["SAC"]
    hcexport.imitate(path, env=ENV, subpolicies=2, out=tmp_path / "s.pt", iterations=1, episodes=1, epochs=1,
                     eval_episodes=1, max_steps=20)
    rec = checkpoint.load(tmp_path / "s.pt").training["imitation"]["teacher"]
    assert rec["kind"] == "sb3-sac" and rec["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert path.is_absolute() and not path.is_relative_to(Path.cwd()) and rec["source"] == path.name  # no private folder


class _Evil:
    def __init__(self, canary: Path) -> None:
        self.canary = canary

    def __reduce__(self):
        return (os.system, (f"touch {self.canary}",))


def test_an_sb3_zip_whose_policy_holds_a_pickled_class_is_refused(sb3_models, tmp_path):
    import torch

    _, path, _ = sb3_models["SAC"]
    canary = tmp_path / "CANARY"
    buf = io.BytesIO()
    torch.save({"w": torch.zeros(1)}, buf)
    with zipfile.ZipFile(buf) as z:
        items = {n: z.read(n) for n in z.namelist()}
    pkl = next(n for n in items if n.endswith("data.pkl"))
    items[pkl] = pickle.dumps(_Evil(canary), protocol=2)
    evil_pth = io.BytesIO()
    with zipfile.ZipFile(evil_pth, "w") as z:
        for n, b in items.items():
            z.writestr(n, b)
    with zipfile.ZipFile(path) as z:
        outer = {n: z.read(n) for n in z.namelist()}
    outer["policy.pth"] = evil_pth.getvalue()
    bad = tmp_path / "evil.zip"
    with zipfile.ZipFile(bad, "w") as z:
        for n, b in outer.items():
            z.writestr(n, b)
    with pytest.raises(BadInput, match=r"^teacher '.*evil\.zip' \(a Stable-Baselines3 zip\): policy\.pth: pickle "
                                       r"references posix\.system, .*refused without loading$"):
        teachers.read(bad, 5, 1, LOW, HIGH)
    assert not canary.exists()
    # the check can fail: the same payload, unpickled, does create the canary
    pickle.loads(items[pkl])
    assert canary.exists()


def test_sb3_data_serialized_fields_are_never_read(sb3_models, tmp_path):
    """A ``:serialized:`` field replaced by garbage changes nothing: it is never decoded."""
    _, path, _ = sb3_models["SAC"]
    with zipfile.ZipFile(path) as z:
        outer = {n: z.read(n) for n in z.namelist()}
    data = json.loads(outer["data"])
    for v in data.values():
        if isinstance(v, dict) and ":serialized:" in v:
            v[":serialized:"] = "!!not base64!!"
    outer["data"] = json.dumps(data).encode()
    p = tmp_path / "garbled.zip"
    with zipfile.ZipFile(p, "w") as z:
        for n, b in outer.items():
            z.writestr(n, b)
    x = np.ones((3, 5), np.float32)
    assert np.array_equal(teachers.read(p, 5, 1, LOW, HIGH).label(x)[0], teachers.read(path, 5, 1, LOW, HIGH).label(x)[0])


def test_an_sb3_zip_with_a_nan_weight_is_refused(sb3_models, tmp_path):
    import torch

    model, _, cls = sb3_models["SAC"]
    bad = cls("MlpPolicy", model.env, seed=0, device="cpu", policy_kwargs={"net_arch": [32, 32]})
    with torch.no_grad():
        bad.policy.actor.mu.weight[0, 3] = float("nan")
    bad.save(tmp_path / "nan.zip")
    with pytest.raises(BadInput, match=r"policy\.pth's 'actor\.mu\.weight' holds a non-finite value; refused$"):
        teachers.read(tmp_path / "nan.zip", 5, 1, LOW, HIGH)


def test_the_command_line_writes_the_student_and_its_report(tmp_path, capsys):
    from hcexport.cli import main

    argv = ["imitate", str(_onnx(tmp_path / "t.onnx")), "--env", ENV, "--subpolicies", "2", "--iterations", "2",
            "--episodes", "1", "--epochs", "1", "--eval-episodes", "1", "--max-steps", "20", "-o",
            str(tmp_path / "s.pt"), "--json", str(tmp_path / "r.json"), "--quiet"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"wrote {tmp_path / 's.pt'}: HC2 imitating onnx teacher") and "student return" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["teacher"]["kind"] == "onnx" and len(report["iterations"]) == 2
    assert checkpoint.load(tmp_path / "s.pt").training["command"].startswith("hcexport imitate ")
    before = (tmp_path / "s.pt").read_bytes()
    assert main(argv) == 2  # an existing output is kept unless --force
    assert "exists; pass --force" in capsys.readouterr().err and (tmp_path / "s.pt").read_bytes() == before


def test_an_sb3_activation_named_in_policy_kwargs_is_read_or_refused(sb3_models, tmp_path):
    """policy_kwargs with a class in it is written as :serialized: plus its plain entries: the
    activation's name is read from those (Tanh run, on bounds [-2, 2]; ELU refused)."""
    import torch

    model, _, cls = sb3_models["SAC"]
    gym = pytest.importorskip("gymnasium")
    env = type(model.env.envs[0].unwrapped)()  # a fresh Box5, given bounds [-2, 2]
    env.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    for act, ok in ((torch.nn.Tanh, True), (torch.nn.ELU, False)):
        m = cls("MlpPolicy", env, seed=0, device="cpu", policy_kwargs={"net_arch": [16], "activation_fn": act})
        m.save(tmp_path / "m.zip")
        if not ok:
            with pytest.raises(BadInput, match=r"activation 'ELU'; this reader runs ReLU, Tanh$"):
                teachers.read(tmp_path / "m.zip", 5, 1, 2 * LOW, 2 * HIGH)
            continue
        t = teachers.read(tmp_path / "m.zip", 5, 1, 2 * LOW, 2 * HIGH)
        x = np.random.default_rng(2).normal(size=(20, 5)).astype(np.float32)
        want, _ = m.predict(x, deterministic=True)
        assert t.info["activation"] == "Tanh" and np.abs(2 * t.label(x)[0] - want).max() < 1e-6
