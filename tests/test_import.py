"""hcexport import: a plain PyTorch HC actor written here (not hcexport's model class) and plain
arrays become checkpoints that compile, verify, prove and explain accept; round trips are bit for
bit; a plain torch.save(state_dict) passes the safe reader (BUILD only for _metadata)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from hcexport.cli import main
from hcexport.errors import BadCheckpoint, BadInput
from hcexport.formats import checkpoint, importers
from hcexport.resources import examples_dir
from hcexport.sim import envs
from hcexport.sim.rollout import rollout


class PlainHC(nn.Module):
    """The paper's HC actor as a user would write it: a gate MLP, a coefficient map from the one-hot
    to the flattened [|A|, n] coefficients, and one shared bias; deterministic (no log-sigma net)."""

    def __init__(self, n: int, a: int, d: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.n, self.a, self.d = n, a, d
        layers: list[nn.Module] = []
        for i, (p, q) in enumerate(zip((n, *hidden), (*hidden, d))):
            layers += [nn.Linear(p, q)] + ([nn.ReLU()] if i < len(hidden) else [])
        self.gate = nn.Sequential(*layers)
        self.coef_map = nn.Linear(d, a * n)
        self.bias = nn.Parameter(torch.randn(a) * 0.2)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.gate(x)
        k = logits.argmax(-1)
        theta = self.coef_map(F.one_hot(k, self.d).to(x.dtype)).view(-1, self.a, self.n)
        return torch.tanh(torch.einsum("ban,bn->ba", theta, x) + self.bias), logits


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """A PlainHC for walker_walk (24 features, 6 actions: the coefficient layout matters), with its
    gate made decisive (wide margins) and its tensors renamed, as another codebase would name them."""
    torch.manual_seed(3)
    d = tmp_path_factory.mktemp("plain")
    m = PlainHC(24, 6, 5, (32,))
    with torch.no_grad():
        m.gate[-1].weight.mul_(8.0)
        m.coef_map.weight.mul_(0.3)
    state = {k.replace("gate.", "router.net."): v for k, v in m.state_dict().items()}
    from collections import OrderedDict

    sd = OrderedDict(state)
    sd._metadata = m.state_dict()._metadata  # type: ignore[attr-defined]  (what a state_dict() carries: BUILD)
    torch.save(sd, d / "sd.pt")
    (d / "arch.json").write_text(json.dumps({"num_subpolicies": 5, "gate_hidden": [32]}))
    mapping = ",".join(f"gate.{i}.{p}=router.net.{i}.{p}" for i in (0, 2) for p in ("weight", "bias"))
    return m, d, mapping


def test_a_plain_state_dict_passes_the_safe_reader(tmp_path):
    m = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    torch.save(m.state_dict(), tmp_path / "sd.pt")
    tensors, sha, _ = checkpoint.read_state_dict(tmp_path / "sd.pt")
    assert sorted(tensors) == ["0.bias", "0.weight", "2.bias", "2.weight"] and len(sha) == 64
    for k, v in m.state_dict().items():
        assert tensors[k].values.tobytes() == v.numpy().tobytes()


@pytest.mark.parametrize("state,says", [
    ({"_metadata": {}, "x": 1}, "BUILD"),   # another attribute beside _metadata
    ({"other": {}}, "BUILD"),               # an attribute other than _metadata
])
def test_build_sets_nothing_but_a_state_dicts_metadata(tmp_path, state, says):
    """BUILD is run only as state_dict() writes it; any other state is refused in one line."""
    import collections

    class Odd(collections.OrderedDict):
        def __reduce__(self):
            return (collections.OrderedDict, (), state, None, iter(self.items()))

    torch.save(Odd(w=torch.zeros(2)), tmp_path / "odd.pt")
    with pytest.raises(BadCheckpoint, match=rf"Unsupported operand {says}"):
        checkpoint.read_state_dict(tmp_path / "odd.pt")


def test_a_plain_torch_actor_imports_compiles_and_verifies(plain, tmp_path, capsys):
    m, d, mapping = plain
    out = tmp_path / "m.pt"
    assert main(["import", "torch", str(d / "sd.pt"), "--architecture", str(d / "arch.json"), "--env", "walker_walk",
                 "--map", mapping, "-o", str(out)]) == 0
    ckpt = checkpoint.load(out)
    imported = ckpt.training["imported"]
    assert imported["from"] == "torch" and imported["logstd_net"].startswith("zeros")
    assert imported["source_sha256"] == __import__("hashlib").sha256((d / "sd.pt").read_bytes()).hexdigest()
    assert all(not ckpt.actor[k].any() for k in ckpt.actor if k.startswith("logstd_net."))
    # every tensor the module has is in the checkpoint bit for bit, under hcexport's name
    for k, v in m.state_dict().items():
        assert ckpt.actor[k].tobytes() == v.numpy().tobytes(), k
    art = tmp_path / "art"
    assert main(["compile", str(out), "-o", str(art)]) == 0
    assert main(["verify", "--env", "walker_walk", "--model", str(out), "--artifact", str(art), "--episodes", "1",
                 "--max-steps", "100", "--quiet", "--backends", "torch,numpy,c"]) == 0
    capsys.readouterr()
    # the compiled C's actions are the module's forward on the states it visits, to float32 rounding
    from hcexport import trusted

    t = trusted.open_artifact(art)
    c = trusted.make_backend("c", t, tmp_path / "work")
    ep = rollout("walker_walk", 0, lambda x: tuple(v[0] for v in c.act(x[None])), t.policy.observation_keys,
                 max_steps=150)
    with torch.no_grad():
        want, logits = m(torch.from_numpy(ep.obs))
    top2 = torch.topk(logits, 2).values
    decisive = (top2[:, 0] - top2[:, 1] > 1e-3).numpy()
    assert decisive.mean() > 0.9
    k_mod = logits.argmax(-1).numpy()
    assert np.array_equal(ep.k[decisive], k_mod[decisive])
    # dm_control's walker acts in [-1, 1], where the deployed action low + (t + 1) / 2 (high - low) is t
    diff = np.abs(ep.actions[decisive] - want.numpy()[decisive].astype(np.float64)).max()
    assert diff <= 4 * np.finfo(np.float32).eps, diff
    assert len(set(ep.k.tolist())) >= 2  # more than one sub-policy acted


def _arrays_file(tmp_path, policy, **change):
    arrays = importers.arrays_of(policy)
    arrays.update(change)
    path = tmp_path / "arrays.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("name,env", [("cartpole_swingup_hc8.pt", "cartpole_swingup"),
                                      ("walker_walk_hc8.pt", "walker_walk")])
def test_the_arrays_importer_round_trips_the_bundled_checkpoints(tmp_path, name, env):
    src = checkpoint.to_policy(checkpoint.load(examples_dir() / name))
    out = tmp_path / "m.pt"
    assert main(["import", "arrays", str(_arrays_file(tmp_path, src)), "--env", env, "-o", str(out)]) == 0
    got = checkpoint.to_policy(checkpoint.load(out))
    assert got.coefficients.tobytes() == src.coefficients.tobytes()
    assert got.bias.tobytes() == src.bias.tobytes()
    assert len(got.gate) == len(src.gate)
    for a, b in zip(got.gate, src.gate):
        assert a.weight.tobytes() == b.weight.tobytes() and a.bias.tobytes() == b.bias.tobytes()
    assert got.task.to_dict() == src.task.to_dict()
    # and again: the imported checkpoint's arrays import to the same bytes
    out2 = tmp_path / "m2.pt"
    assert main(["import", "arrays", str(_arrays_file(tmp_path, got)), "--env", env, "-o", str(out2)]) == 0
    assert checkpoint.load(out2).actor["coef_map.weight"].tobytes() == checkpoint.load(out).actor["coef_map.weight"].tobytes()


def test_negative_zero_coefficients_survive_the_map(tmp_path):
    """The map's bias is -0.0, so W[:, k] + c gives -0.0 back (+0.0 would not)."""
    src = checkpoint.to_policy(checkpoint.load(examples_dir() / "cartpole_swingup_hc8.pt"))
    coefficients = np.array(src.coefficients)
    coefficients[0, 0, :] = -0.0
    coefficients[1, 0, 0] = 0.0
    out = tmp_path / "m.pt"
    assert main(["import", "arrays", str(_arrays_file(tmp_path, src, coefficients=coefficients)),
                 "--env", "cartpole_swingup", "-o", str(out)]) == 0
    assert checkpoint.to_policy(checkpoint.load(out)).coefficients.tobytes() == coefficients.tobytes()


@pytest.mark.parametrize("name", ["cartpole_swingup_hc8.pt", "walker_walk_hc8.pt"])
def test_the_torch_importer_round_trips_a_checkpoints_actor(tmp_path, name):
    """What a checkpoint holds, as a state dict (log-sigma network included), imports to the same
    tensors bit for bit."""
    ckpt = checkpoint.load(examples_dir() / name)
    torch.save(checkpoint.build_actor(ckpt).state_dict(), tmp_path / "sd.pt")
    arch = {k: v for k, v in ckpt.arch.to_dict().items() if k not in ("obs_dim", "act_dim")}
    (tmp_path / "arch.json").write_text(json.dumps(arch))
    out = tmp_path / "m.pt"
    assert main(["import", "torch", str(tmp_path / "sd.pt"), "--architecture", str(tmp_path / "arch.json"),
                 "--env", ckpt.task.env, "-o", str(out)]) == 0
    got = checkpoint.load(out)
    assert got.arch == ckpt.arch
    assert set(got.actor) == set(ckpt.actor)
    for k in ckpt.actor:
        assert got.actor[k].tobytes() == ckpt.actor[k].tobytes(), k
    assert got.training["imported"]["logstd_net"] == "from the source"


def test_prove_and_explain_accept_an_imported_checkpoint(tmp_path, capsys):
    src = checkpoint.to_policy(checkpoint.load(examples_dir() / "cartpole_swingup_hc8.pt"))
    out = tmp_path / "m.pt"
    assert main(["import", "arrays", str(_arrays_file(tmp_path, src)), "--env", "cartpole_swingup", "-o", str(out)]) == 0
    assert main(["explain", str(out), "-o", str(tmp_path / "x"), "--episodes", "1", "--max-steps", "50"]) == 0
    assert main(["prove", str(out), "--box", "episodes:1", "--episodes", "0", "--time-limit", "20", "--samples", "2000",
                 "--quiet", "--json", str(tmp_path / "p.json")]) == 0
    out_text = capsys.readouterr().out
    assert "8 verdicts over the box of episodes:1" in out_text


def test_a_refused_import_leaves_nothing(tmp_path):
    src = checkpoint.to_policy(checkpoint.load(examples_dir() / "cartpole_swingup_hc8.pt"))
    bad = np.array(src.bias)
    bad[0] = np.nan
    with pytest.raises(BadInput, match=r"bias holds 1 non-finite value"):
        from hcexport.commands import import_

        import_.run_arrays(_arrays_file(tmp_path, src, bias=bad), "cartpole_swingup", tmp_path / "m.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["arrays.npz"]


def test_the_task_contract_is_the_simulators():
    spec = envs.spec("walker_walk")
    from hcexport.commands.import_ import _task

    assert _task(spec).to_dict() == spec.to_dict()


def test_the_python_api_is_the_commands(plain, tmp_path):
    """from_torch(module) (the architecture read off the gate's weights) and from_arrays(dict) give
    the checkpoints the command gives, tensor for tensor."""
    import hcexport
    from hcexport.commands import import_

    assert hcexport.from_torch is import_.from_torch and hcexport.from_arrays is import_.from_arrays
    m, d, mapping = plain
    ckpt = hcexport.from_torch(m, "walker_walk", tmp_path / "api.pt")
    assert (ckpt.arch.num_subpolicies, ckpt.arch.gate_hidden, ckpt.arch.logstd_hidden) == (5, (32,), ())
    assert main(["import", "torch", str(d / "sd.pt"), "--architecture", str(d / "arch.json"), "--env", "walker_walk",
                 "--map", mapping, "-o", str(tmp_path / "cli.pt")]) == 0
    cli = checkpoint.load(tmp_path / "cli.pt")
    assert all(ckpt.actor[k].tobytes() == cli.actor[k].tobytes() for k in cli.actor)
    src = checkpoint.to_policy(checkpoint.load(examples_dir() / "cartpole_swingup_hc8.pt"))
    got = checkpoint.to_policy(hcexport.from_arrays(importers.arrays_of(src), "cartpole_swingup", tmp_path / "a.pt"))
    assert got.coefficients.tobytes() == src.coefficients.tobytes()
    with pytest.raises(BadInput, match="holds no tensor 'nope'"):
        import_.from_torch(m, "walker_walk", tmp_path / "x.pt", mapping={"bias": "nope"})
