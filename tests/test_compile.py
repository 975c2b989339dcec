"""hcexport compile: the artifact and C, agreement of torch / onnxruntime / C against the
certified float64 bound on >= 10^4 observations per model, and planted faults caught."""

import dataclasses
import json
import re

import numpy as np
import pytest

from hcexport.backends import NumpyPolicy, OnnxPolicy, TorchPolicy
from hcexport.cli import main
from hcexport.commands.compile import compile_file, compile_policy
from hcexport.commands.verify.compare import BackendStats, fold
from hcexport.formats import artifact, checkpoint
from hcexport.formats.checkpoint import to_policy
from hcexport.reference import gate_forward
from hcexport.targets.c import generate as cgen
from hcexport.targets.c.build import CPolicy

from conftest import REPO, record_agreement, record_line
from factories import boundary_observations, random_checkpoint, random_observations

BUNDLED = REPO / "examples" / "cartpole_swingup_hc8.pt"
MANIFEST_KEYS = {"format", "hcexport_version", "source_sha256", "env", "obs_dim", "act_dim", "num_subpolicies",
                 "observation_keys", "feature_names", "action_names", "action_low", "action_high", "files"}


def test_compile_writes_the_artifact_and_the_c(tmp_path, capsys):
    model = random_checkpoint(tmp_path / "m.pt")
    out = tmp_path / "out"
    assert main(["compile", str(model), "--target", "c", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert re.search(r"MACs per step \d+, weight bytes \d+, scratch bytes \d+", printed)
    names = {p.name for p in out.iterdir()}
    assert {"manifest.json", "gate.onnx", "coefficients.npy", "bias.npy", "hc_policy.h", "hc_runtime.h"} <= names
    m = json.loads((out / "manifest.json").read_text())
    assert MANIFEST_KEYS <= set(m) and m["format"] == "hcexport-artifact/1"
    assert set(m["files"]) == names - {"manifest.json"}
    assert m["source_sha256"] == checkpoint.load(model).sha256
    assert {"macs_per_step", "weight_bytes", "scratch_bytes"} <= set(m["stats"])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left


def test_target_onnx_writes_only_the_artifact(tmp_path):
    out = tmp_path / "out"
    assert main(["compile", str(random_checkpoint(tmp_path / "m.pt")), "--target", "onnx", "-o", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"manifest.json", "gate.onnx", "coefficients.npy", "bias.npy"}


def test_existing_output_is_refused_unless_forced(tmp_path, capsys):
    model = random_checkpoint(tmp_path / "m.pt")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["compile", str(model), "-o", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err and (out / "keep.txt").exists()
    assert main(["compile", str(model), "-o", str(out), "--force"]) == 0
    assert not (out / "keep.txt").exists() and (out / "hc_policy.h").exists()


@pytest.mark.parametrize("name", ["Hc", "1abc", "int", "a-b", "x" * 32, ""])
def test_bad_names_exit_2_and_leave_nothing(tmp_path, name, capsys):
    model = random_checkpoint(tmp_path / "m.pt")
    assert main(["compile", str(model), "-o", str(tmp_path / "out"), "--name", name]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]


def test_a_custom_name_prefixes_everything(tmp_path):
    out = tmp_path / "out"
    compile_file(random_checkpoint(tmp_path / "m.pt"), out, name="pendulum_ctl")
    text = (out / "pendulum_ctl.h").read_text()
    assert "int pendulum_ctl_act(const float *obs, float *action)" in text
    assert "PENDULUM_CTL_IMPLEMENTATION" in text and "PENDULUM_CTL_OBS_DIM" in text


def test_hostile_checkpoint_is_refused_and_nothing_runs(tmp_path, capsys):
    import os

    import torch

    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    model = random_checkpoint(tmp_path / "m.pt")
    data = torch.load(model, weights_only=True)
    data["training"] = Evil()
    torch.save(data, tmp_path / "evil.pt")
    assert main(["compile", str(tmp_path / "evil.pt"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "refused" in err
    assert not marker.exists() and not (tmp_path / "out").exists()


def test_an_error_midway_leaves_no_output(tmp_path, monkeypatch):
    model = random_checkpoint(tmp_path / "m.pt")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(cgen, "render", boom)
    with pytest.raises(OSError):
        compile_file(model, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]


def test_checkpoint_and_artifact_give_the_same_c(tmp_path):
    model = random_checkpoint(tmp_path / "m.pt", obs_dim=24, act_dim=6, env="walker_walk")
    compile_file(model, tmp_path / "a")
    compile_file(tmp_path / "a", tmp_path / "b")
    assert (tmp_path / "a" / "hc_policy.h").read_bytes() == (tmp_path / "b" / "hc_policy.h").read_bytes()
    assert artifact.policies_identical(artifact.load(tmp_path / "a").policy, artifact.load(tmp_path / "b").policy)


def _literals(header: str, array: str) -> np.ndarray:
    m = re.search(rf"{array}\s*(\[[^\]]*\])+\s*=\s*\{{(.*?)\}};", header, re.S)
    assert m, array
    tokens = re.findall(r"(-?0x[0-9a-fA-F.]+p[+-]?\d+|-?\d+\.\d*(?:e[+-]?\d+)?)f", m.group(2))
    values = [float.fromhex(t) if "0x" in t else float(t) for t in tokens]
    return np.array(values, dtype=np.float32)


def test_coefficients_are_bit_identical_everywhere(tmp_path):
    model = random_checkpoint(tmp_path / "m.pt", obs_dim=17, act_dim=6, num_subpolicies=8)
    policy = to_policy(checkpoint.load(model))
    c = policy.coefficients.copy()
    c[0, 0, :4] = [np.float32(1e-45), np.float32(-0.0), np.finfo(np.float32).max, np.float32(1.2e-7)]
    policy = dataclasses.replace(policy, coefficients=c)
    compile_policy(policy, tmp_path / "out")
    header = (tmp_path / "out" / "hc_policy.h").read_text()
    in_c = _literals(header, "hc_policy_coefficients")
    in_npy = np.load(tmp_path / "out" / "coefficients.npy", allow_pickle=False)
    loaded = artifact.load(tmp_path / "out").policy.coefficients
    for other in (in_c, in_npy.ravel(), loaded.ravel()):
        assert np.array_equal(other.view(np.uint32), c.ravel().view(np.uint32))
    assert np.array_equal(_literals(header, "hc_policy_bias").view(np.uint32), policy.bias.view(np.uint32))


# -- agreement ------------------------------------------------------------------------------

SHAPES = [  # (d_G, |A|, n, gate widths)
    (1, 1, 5, (16,)),
    (2, 6, 17, (32, 32)),
    (8, 1, 5, (64, 64)),
    (8, 6, 24, (64, 64)),
    (64, 6, 24, (64, 32, 16)),
    (64, 1, 17, (128,)),
]


def _visited_cartpole_observations(ckpt, episodes=10):
    from hcexport.sim.rollout import rollout, single

    torch_policy = TorchPolicy(ckpt)
    return np.concatenate([rollout("cartpole_swingup", s, single(torch_policy), ckpt.task.observation_keys).obs
                           for s in range(episodes)])


def write_arrays(policy, folder) -> None:
    """gate.onnx, coefficients.npy and bias.npy of ``policy`` into ``folder``."""
    for name, data in artifact.array_files(policy).items():
        (folder / name).write_bytes(data)


ACTION_TOL = {"torch": 0.0, "onnx": 2.5e-6, "c": 5e-7}
"""Per backend, about twice the worst |delta action| measured where k agrees (onnx 1.31e-6 on the
(64, 6, 24) random checkpoint, C 2.38e-7): torch is the reference itself; onnx's sub-policy
stage is numpy float32 (einsum order); C's is one sequential float32 dot product and glibc's tanhf."""


def agreement(ckpt, obs, build_dir):
    """Every backend against the float64 bound; actions against torch where k agrees. Returns
    (stats, the bound, each backend's choices) by backend."""
    policy = to_policy(ckpt)
    compile_policy(policy, build_dir / "art")
    art = artifact.load(build_dir / "art")
    backends = {
        "torch": TorchPolicy(ckpt),
        "onnx": OnnxPolicy(art.path / "gate.onnx", art.policy),
        "c": CPolicy.build(art.path, "hc_policy", policy.obs_dim, policy.act_dim, policy.num_subpolicies,
                           build_dir / "cbuild"),
    }
    gf = gate_forward(policy, obs)
    ref_actions, ref_k = backends["torch"].act(obs)
    assert gf.admissible(ref_k).all(), "torch chose a sub-policy the rounding bound cannot explain"
    out, chosen = {}, {}
    for name, backend in backends.items():
        stats = BackendStats()
        actions, k = backend.act(obs)
        # policy=: every flip against torch arbitrated exactly (analysis.exact), flip rows only
        fold(stats, gf, obs, ref_k, ref_actions, k, actions, ACTION_TOL[name], own_logits=backend.logits(obs),
             policy=policy)
        # against the float64 reference too: every choice admissible
        assert gf.admissible(k).all(), name
        out[name] = stats
        chosen[name] = k
    return out, gf, chosen


def arbitrated(label: str, backend: str, stats: BackendStats) -> dict[str, int]:
    """Record who chose the true first argmax at each of ``stats``' flips (printed at the end of
    the run beside the agreement figures), and require every flip resolved: the backend right,
    the reference (torch) right, or an exact tie; never a third sub-policy ("neither")."""
    a = stats.flips_arbitrated
    flips = stats.flips_within_bound + stats.flips_unexplained
    resolved = a["backend_right"] + a["torch_right"] + a["exact_tie"]
    record_line(
        f"{label:48s} {backend:6s} {flips} flips arbitrated exactly: backend right {a['backend_right']}, "
        f"reference right {a['torch_right']}, exact tie {a['exact_tie']}, neither {a['neither']} "
        f"({100 * resolved / flips if flips else 100:.1f} % resolved, {stats.arbitration_seconds:.2f} s)")
    return check_resolved(backend, stats)


def check_resolved(backend: str, stats: BackendStats) -> dict[str, int]:
    """Every flip row arbitrated, and none left to "neither"."""
    a = stats.flips_arbitrated
    assert sum(a.values()) == stats.flips_within_bound + stats.flips_unexplained, (backend, a)
    assert a["neither"] == 0, (backend, a)
    return a


def bundled_witnesses(policy):
    """The prove witnesses of a policy over its training domain (analysis.reach): one float32
    observation per reachable sub-policy where every float32 backend must choose it."""
    from hcexport.analysis import domain as dm
    from hcexport.analysis import reach
    from hcexport.sim import contract

    r = reach.decide(policy, dm.training_domain(policy, contract.circles(policy.env)), time_limit=30.0)
    kept = [v for v in r.verdicts if v.verdict == "reachable"]
    return np.array([v.witness for v in kept], np.float32), np.array([v.k for v in kept], np.int64)


def witness_misses(k: np.ndarray, witness_k: np.ndarray) -> list[tuple[int, int]]:
    """(sub-policy, backend's choice) at every witness where the backend chose otherwise."""
    return [(int(w), int(c)) for w, c in zip(witness_k, k) if w != c]


@pytest.mark.parametrize("shape", SHAPES, ids=[f"dG{s[0]}-A{s[1]}-n{s[2]}-{len(s[3])}L" for s in SHAPES])
def test_backends_agree_on_random_checkpoints(tmp_path, shape):
    d_g, a, n, hidden = shape
    model = random_checkpoint(tmp_path / "m.pt", obs_dim=n, act_dim=a, num_subpolicies=d_g, gate_hidden=hidden,
                              seed=d_g * 100 + n)
    ckpt = checkpoint.load(model)
    obs = np.concatenate([random_observations(n, 10_000, seed=n),
                          boundary_observations(to_policy(ckpt), 2_000, seed=n)])
    stats, gf, _ = agreement(ckpt, obs, tmp_path)
    for name, s in stats.items():
        label = f"random {shape}, 10^4 random + boundary"
        record_agreement(label, name, s, gf)
        if name != "torch":  # torch is the reference
            arbitrated(label, name, s)
        assert s.passed(), (name, s.first_failure)


def test_backends_agree_on_the_bundled_controller(tmp_path):
    """Visited, random and boundary observations, and the prove witnesses (7 reachable
    sub-policies of 8): every flip arbitrated exactly, and every backend choosing each witness's
    sub-policy."""
    ckpt = checkpoint.load(BUNDLED)
    visited = _visited_cartpole_observations(ckpt)
    witnesses, witness_k = bundled_witnesses(to_policy(ckpt))
    assert witness_k.tolist() == [0, 1, 2, 3, 4, 5, 7]  # 6 is proven unreachable over the training domain
    obs = np.concatenate([visited, random_observations(5, 10_000, seed=1),
                          boundary_observations(to_policy(ckpt), 2_000), witnesses])
    assert len(visited) == 10_000
    stats, gf, chosen = agreement(ckpt, obs, tmp_path)
    for name, s in stats.items():
        label = "bundled cartpole, 10^4 visited + random + boundary + 7 witnesses"
        record_agreement(label, name, s, gf)
        if name != "torch":  # torch is the reference
            arbitrated(label, name, s)
        assert s.passed(), (name, s.first_failure)
        assert witness_misses(chosen[name][-len(witness_k):], witness_k) == [], name


def test_torch_reference_runs_on_one_thread_and_gives_the_count_back(tmp_path):
    """The torch reference computes on one intra-op thread (CI saw its first two-thread call in a
    process give tanh 9.07e-5 off on the second half of a batch), and leaves the caller's count
    as it was. Planted: the caller's two threads left on inside the call."""
    import torch

    ckpt = checkpoint.load(BUNDLED)
    policy = TorchPolicy(ckpt)
    seen: list[int] = []
    policy.actor.gate.register_forward_hook(lambda *_: seen.append(torch.get_num_threads()))
    policy.actor.coef_map.register_forward_hook(lambda *_: seen.append(torch.get_num_threads()))
    obs = random_observations(5, 100, seed=3)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        policy.act(obs)
        policy.act_subpolicy(3, obs)
        policy.logits(obs)
        assert seen == [1, 1, 1, 1] and torch.get_num_threads() == 2
        seen.clear()
        policy._one_thread = lambda: torch.get_num_threads()  # the fault: no switch to one thread
        policy.act(obs)
        assert seen == [2, 2]
    finally:
        torch.set_num_threads(before)


# -- planted faults -------------------------------------------------------------------------


def test_a_flip_that_neither_side_got_right_fails_the_arbitration_check(tmp_path, policy8):
    """The check on arbitrated flips, against a planted fault: the reference is the policy with
    sub-policy j's logit sunk, the C build also has sub-policy m's raised to win everywhere. Where
    j is the true argmax they choose differently and both wrong: "neither", which fails."""
    obs = random_observations(5, 1_000)
    truth_k = gate_forward(policy8, obs).reference_k
    j = int(np.bincount(truth_k).argmax())
    m = (j + 1) % policy8.num_subpolicies
    last = policy8.gate[-1]

    def with_bias(**shifts):
        b = last.bias.copy()
        for i, v in shifts.items():
            b[int(i[1:])] += np.float32(v)
        return dataclasses.replace(policy8, gate=policy8.gate[:-1] + (dataclasses.replace(last, bias=b),))

    ref_actions, ref_k = NumpyPolicy(with_bias(**{f"k{j}": -100})).act(obs)
    impl = CPolicy.for_policy(with_bias(**{f"k{j}": -100, f"k{m}": 100}), tmp_path)
    actions, k = impl.act(obs)
    stats = BackendStats()
    fold(stats, gate_forward(policy8, obs), obs, ref_k, ref_actions, k, actions, 1e-5, policy=policy8)
    assert stats.flips_arbitrated["neither"] == int(((truth_k == j) & (ref_k != m)).sum()) > 0
    with pytest.raises(AssertionError, match="neither"):
        check_resolved("c", stats)
    check_resolved("c", BackendStats())  # control: nothing to arbitrate passes


def test_a_c_build_that_chooses_otherwise_at_a_witness_is_caught(tmp_path):
    """The witness check, against a planted fault: the bundled cartpole's C built with the first
    reachable sub-policy's logit lowered by more than its margin at its witness."""
    policy = to_policy(checkpoint.load(BUNDLED))
    witnesses, witness_k = bundled_witnesses(policy)
    faithful = CPolicy.for_policy(policy, tmp_path / "good").act(witnesses)[1]
    assert witness_misses(faithful, witness_k) == []
    last = policy.gate[-1]
    b = last.bias.copy()
    b[witness_k[0]] -= np.float32(gate_forward(policy, witnesses[:1]).margin()[0] + 1.0)
    faulty = dataclasses.replace(policy, gate=policy.gate[:-1] + (dataclasses.replace(last, bias=b),))
    k = CPolicy.for_policy(faulty, tmp_path / "bad").act(witnesses)[1]
    misses = witness_misses(k, witness_k)
    assert [w for w, _ in misses] == [int(witness_k[0])]


def _check(policy, faulty, obs, build_dir, backend="c"):
    """Compare a backend built from ``faulty`` against the true ``policy``."""
    gf = gate_forward(policy, obs)
    ref_actions, ref_k = NumpyPolicy(policy).act(obs)
    if backend == "c":
        impl = CPolicy.for_policy(faulty, build_dir)
    else:
        write_arrays(faulty, build_dir)
        impl = OnnxPolicy(build_dir / "gate.onnx", faulty)
    actions, k = impl.act(obs)
    stats = BackendStats()
    fold(stats, gf, obs, ref_k, ref_actions, k, actions, 1e-5, own_logits=impl.logits(obs))
    return stats


@pytest.fixture(scope="module")
def policy8(tmp_path_factory):
    model = random_checkpoint(tmp_path_factory.mktemp("p") / "m.pt", obs_dim=5, num_subpolicies=8, seed=5)
    return to_policy(checkpoint.load(model))


@pytest.mark.parametrize("backend", ["c", "onnx"])
def test_the_faithful_build_passes(tmp_path, policy8, backend):
    assert _check(policy8, policy8, random_observations(5, 10_000), tmp_path, backend).passed(1e-5)


@pytest.mark.parametrize("backend", ["c", "onnx"])
def test_planted_swapped_subpolicy_is_caught(tmp_path, policy8, backend):
    c = policy8.coefficients.copy()
    c[[2, 5]] = c[[5, 2]]
    s = _check(policy8, dataclasses.replace(policy8, coefficients=c), random_observations(5, 10_000), tmp_path, backend)
    assert not s.passed(1e-5) and s.max_abs_action_diff > 1e-3 and s.first_failure["step"] >= 0


@pytest.mark.parametrize("where", ["coefficient", "gate_weights"])
def test_planted_weight_off_by_1e3_is_caught(tmp_path, policy8, where):
    """A coefficient off by 1e-3 moves the action; a row of gate weights off by 1e-3 (one logit's
    inputs) moves the boundaries by more than the certified bound, and shows as flips.

    A single gate weight off by 1e-3 moves its logit by 1e-3 * h, about the size of the
    certified worst-case bound itself (3e-4 to 3e-3 here), so it is not reliably visible."""
    if where == "coefficient":
        c = policy8.coefficients.copy()
        c[:, 0, 3] += np.float32(1e-3)
        faulty = dataclasses.replace(policy8, coefficients=c)
    else:
        last = policy8.gate[-1]
        w = last.weight.copy()
        w[3, :] += np.float32(1e-3)
        faulty = dataclasses.replace(policy8, gate=policy8.gate[:-1] + (dataclasses.replace(last, weight=w),))
    s = _check(policy8, faulty, random_observations(5, 100_000), tmp_path)
    assert not s.passed(1e-5)
    if where == "gate_weights":  # gate weights only move logits: caught as sub-policy flips
        assert s.flips_unexplained > 0 and s.first_failure["reason"] == "unexplained sub-policy flip"


def test_planted_dropped_bias_is_caught(tmp_path, policy8):
    faulty = dataclasses.replace(policy8, bias=np.zeros_like(policy8.bias))
    s = _check(policy8, faulty, random_observations(5, 10_000), tmp_path)
    assert not s.passed(1e-5) and s.flips_unexplained == 0 and s.max_abs_action_diff > 1e-3


def tied_policy(policy):
    """Make the last gate layer's rows 2 and 5 identical and dominant: an exact tie always."""
    last = policy.gate[-1]
    w, b = last.weight.copy(), last.bias.copy()
    w[5] = w[2]
    b[2] = b[5] = np.float32(1e3)
    return dataclasses.replace(policy, gate=policy.gate[:-1] + (dataclasses.replace(last, weight=w, bias=b),))


def test_exact_ties_pick_the_lowest_index_everywhere(tmp_path, policy8):
    tied = tied_policy(policy8)
    obs = random_observations(5, 2_000)
    assert (NumpyPolicy(tied).act(obs)[1] == 2).all()
    assert (CPolicy.for_policy(tied, tmp_path / "c").act(obs)[1] == 2).all()
    write_arrays(tied, tmp_path)
    assert (OnnxPolicy(tmp_path / "gate.onnx", tied).act(obs)[1] == 2).all()


def test_planted_reversed_tie_rule_is_caught(tmp_path, policy8, monkeypatch):
    tied = tied_policy(policy8)
    runtime = (cgen.c_runtime_dir() / "hc_runtime.h").read_text()
    reversed_rule = runtime.replace("if (x[i] > best_value)", "if (x[i] >= best_value)")
    real_render = cgen.render

    def render_reversed(policy, name="hc_policy", tanh="builtin", fma=False):
        files = real_render(policy, name, tanh, fma)
        files["hc_runtime.h"] = reversed_rule
        return files

    monkeypatch.setattr(cgen, "render", render_reversed)
    obs = random_observations(5, 2_000)
    s = _check(tied, tied, obs, tmp_path)
    assert not s.passed(1e-5)
    assert s.argmax_mismatches == len(obs)
    assert "tie rule" in s.first_failure["reason"]


def test_missing_parent_folders_are_created(tmp_path):
    out = tmp_path / "out" / "nested" / "cartpole"
    assert main(["compile", str(random_checkpoint(tmp_path / "m.pt")), "-o", str(out)]) == 0
    assert (out / "manifest.json").is_file()


def test_flips_on_boundaries_are_explained_only_by_the_bound(tmp_path, policy8):
    """On sub-policy boundaries the C (axpy order) and numpy disagree; the certified bound
    explains every such flip, and with the bound scaled to 0 the same flips are failures."""
    obs = boundary_observations(policy8, 2_000, seed=4)
    impl = CPolicy.for_policy(policy8, tmp_path)
    gf = gate_forward(policy8, obs)
    ref_actions, ref_k = NumpyPolicy(policy8).act(obs)
    actions, k = impl.act(obs)
    for scale, should_pass in ((1.0, True), (0.0, False)):
        s = BackendStats()
        fold(s, gf, obs, ref_k, ref_actions, k, actions, 1e-5, own_logits=impl.logits(obs), bound_scale=scale)
        assert s.passed(1e-5) == should_pass, (scale, s.flips_within_bound, s.flips_unexplained)
    assert (k != ref_k).sum() > 0  # the boundary points really are near-ties


def test_a_chosen_safe_action_is_written_on_every_error(tmp_path, capsys):
    model = random_checkpoint(tmp_path / "m.pt", seed=4)
    assert main(["compile", str(model), "-o", str(tmp_path / "a"), "--safe-action", "0.25"]) == 0
    m = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert m["safe_action"] == [0.25]
    assert "[-1, 1], safe 0.25" in (tmp_path / "a" / "hc_policy.h").read_text()
    from hcexport import trusted

    t = trusted.open_artifact(tmp_path / "a")  # regenerates byte for byte with the chosen action
    action, k = trusted.make_backend("c", t, tmp_path / "w").act(np.full((1, 5), np.nan, np.float32))
    assert k[0] == -1 and action[0, 0] == np.float32(0.25)
    # compiling the artifact again keeps it; the default stays the middle of the range
    assert main(["compile", str(tmp_path / "a"), "-o", str(tmp_path / "b")]) == 0
    assert json.loads((tmp_path / "b" / "manifest.json").read_text())["safe_action"] == [0.25]
    assert main(["compile", str(model), "-o", str(tmp_path / "c")]) == 0
    assert json.loads((tmp_path / "c" / "manifest.json").read_text())["safe_action"] == [0.0]


@pytest.mark.parametrize("value,message", [("2", "outside the action's range"), ("0,1", "has 2 values"),
                                           ("nan", "not a finite float32"), ("x", "comma-separated numbers")])
def test_a_bad_safe_action_is_refused(tmp_path, capsys, value, message):
    model = random_checkpoint(tmp_path / "m.pt", seed=4)
    try:
        rc = main(["compile", str(model), "-o", str(tmp_path / "a"), "--safe-action", value])
    except SystemExit as e:  # argparse's own refusal of a flag's type
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "a").exists()
