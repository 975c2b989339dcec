"""The trainer's fused C kernels (learn/kernels, c_runtime/learn/sac_kernels.c), one at a time,
against what torch and autograd compute for the same inputs and draws; a fault planted in the
C source is caught by the test written for it."""

import ctypes
import functools
import os
import stat

import pytest
import torch

from hcexport.errors import CompileError
from hcexport.learn import kernels, passes
from hcexport.model import Architecture, HCActor, assignment_entropy

from faults import c_kernels_with

CARTPOLE = Architecture(obs_dim=5, act_dim=1, num_subpolicies=8, gate_hidden=(16,), logstd_hidden=(16,))
WALKER = Architecture(obs_dim=24, act_dim=6, num_subpolicies=4, gate_hidden=(8,), logstd_hidden=(8,),
                      temperature=0.5)


def close(c: torch.Tensor, ref: torch.Tensor, rtol: float = 1e-5) -> bool:
    """Within rtol of the reference's largest magnitude: float32 rounding, summed otherwise."""
    return c.shape == ref.shape and bool((c - ref).abs().max() <= rtol * max(float(ref.abs().max()), 1e-30))


def _actor(arch: Architecture, seed: int = 0) -> tuple[HCActor, torch.Tensor]:
    torch.manual_seed(seed)
    actor = HCActor(arch)
    with torch.no_grad():  # away from the zero initial biases, so that every term of the gradient counts
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return actor, torch.randn(64, arch.obs_dim)


def forward_matches(arch: Architecture, gumbel: bool) -> bool:
    actor, x = _actor(arch)
    logits, lso = actor.gate(x).detach(), actor.logstd_net(x).detach()
    state = torch.get_rng_state()
    with torch.no_grad():
        a, logp, onehot = actor.sample_from(x, logits, lso, gumbel=gumbel)
    after = torch.get_rng_state()
    torch.set_rng_state(state)
    s = kernels.ActorSample(len(x), arch.act_dim, arch.num_subpolicies, gumbel=gumbel)
    kernels.Kernels(actor).actor_forward(s, x, logits, lso)
    assert torch.equal(after, torch.get_rng_state()), "the kernels drew otherwise than sample_from"
    hard = onehot.gather(1, s.k.long()[:, None])[:, 0]
    return (torch.equal(s.k.long(), onehot.argmax(1)) and close(s.h, hard, 1e-6) and close(s.action, a)
            and close(s.logp, logp))


@pytest.mark.parametrize("arch", [CARTPOLE, WALKER], ids=["cartpole", "walker"])
@pytest.mark.parametrize("gumbel", [True, False], ids=["gumbel", "first argmax"])
def test_actor_forward_is_sample_from(arch, gumbel):
    assert forward_matches(arch, gumbel)


def backward_matches(arch: Architecture, alpha: float = 0.3, lam: float = 0.05) -> bool:
    """hcx_actor_backward against autograd of mean(alpha logp) + sum(G a) - lam H: its
    gradient in the action is G, which the kernel takes as the critics' dL/da."""
    actor, x = _actor(arch)
    logits = actor.gate(x).detach().requires_grad_(True)
    lso = actor.logstd_net(x).detach().requires_grad_(True)
    G = torch.randn(len(x), arch.act_dim)
    state = torch.get_rng_state()
    a, logp, onehot = actor.sample_from(x, logits, lso, gumbel=True)
    h = assignment_entropy(onehot)
    loss = (alpha * logp).mean() + (G * a).sum() - lam * h
    loss.backward()
    torch.set_rng_state(state)
    k = kernels.Kernels(actor)
    s = kernels.ActorSample(len(x), arch.act_dim, arch.num_subpolicies, gumbel=True)
    k.actor_forward(s, x, logits.detach(), lso.detach())
    params = [actor.coef_map.weight, actor.coef_map.bias, actor.bias]
    flat, views = passes.flatten(params, copy=False)
    grads = {id(p): v for p, v in zip(params, views)}
    g_logits, g_lso, scalars = torch.empty_like(logits), torch.empty_like(lso), torch.zeros(3)
    k.actor_backward(s, x, lso.detach(), G, alpha, lam, grads, g_logits, g_lso, scalars)
    return (close(g_logits, logits.grad) and close(g_lso, lso.grad)
            and all(close(grads[id(p)], p.grad) for p in params)
            and close(scalars[2], h.detach(), 1e-6) and close(scalars[1], -lam * h.detach(), 1e-6))


@pytest.mark.parametrize("arch", [CARTPOLE, WALKER], ids=["cartpole", "walker"])
def test_actor_backward_is_autograd(arch):
    assert backward_matches(arch)


BACKWARD_PLANTS = ["entropy bonus left out of the gradient", "tanh correction's gradient of the wrong sign",
                   "the squashing's gradient left out of the action's", "mu's own gradient through r left out",
                   "std's gradient without the noise path", "log-sigma's squashing left out",
                   "softmax's backward left out (the hard one-hot's gradient)", "temperature left out"]


@pytest.mark.parametrize("plant", BACKWARD_PLANTS)
def test_a_fault_planted_in_the_actor_backward_is_caught(plant, monkeypatch):
    c_kernels_with(monkeypatch, plant)
    assert not backward_matches(WALKER), plant


def test_a_fault_planted_in_the_actor_forward_is_caught(monkeypatch):
    c_kernels_with(monkeypatch, "the Gaussian's constant left out of the log-probability")
    assert not forward_matches(CARTPOLE, gumbel=True)


def _min_q(q1: torch.Tensor, q2: torch.Tensor, logp: torch.Tensor, alpha: float, te: float):
    lib = kernels.library()
    grad_q, scalars, g_alpha = torch.empty(2, len(q1), 1), torch.zeros(3), torch.zeros(16)
    lib.hcx_min_q(len(q1), q1.data_ptr(), q2.data_ptr(), logp.data_ptr(), alpha, te, grad_q.data_ptr(),
                  scalars.data_ptr(), g_alpha.data_ptr())
    return grad_q, scalars[1], g_alpha[0]


def min_q_matches() -> bool:
    """Exact ties on every other row: minimum's backward gives half to each member there."""
    torch.manual_seed(1)
    q1 = torch.randn(32, 1)
    q2 = torch.randn(32, 1)
    q2[::2] = q1[::2]
    logp = torch.randn(32)
    alpha, te = 0.2, -1.0
    r1, r2 = q1.clone().requires_grad_(True), q2.clone().requires_grad_(True)
    log_alpha = torch.tensor(alpha).log().requires_grad_(True)
    a = log_alpha.exp()
    loss = (alpha * logp - torch.minimum(r1, r2)[:, 0]).mean()
    loss.backward()
    (a * (-logp - te)).mean().backward()
    grad_q, value, g_alpha = _min_q(q1, q2, logp, alpha, te)
    return (torch.equal(grad_q[0], r1.grad) and torch.equal(grad_q[1], r2.grad) and close(value, loss.detach(), 1e-6)
            and close(g_alpha, log_alpha.grad, 1e-6))


def test_min_q_splits_a_tie_as_autograd_does():
    assert min_q_matches()


@pytest.mark.parametrize("plant", ["a tie's gradient all to Q1", "alpha's gradient of the wrong sign"])
def test_a_fault_planted_in_min_q_is_caught(plant, monkeypatch):
    c_kernels_with(monkeypatch, plant)
    assert not min_q_matches()


def test_td_target_and_critic_loss_are_torchs():
    torch.manual_seed(2)
    rew, nd, tq1, tq2, q1, q2 = (torch.randn(40, 1) for _ in range(6))
    next_logp = torch.randn(40)
    alpha, gamma = 0.15, 0.99
    lib = kernels.library()
    target, grad_q, scalars = torch.empty(40, 1), torch.empty(2, 40, 1), torch.zeros(3)
    lib.hcx_td_target(40, rew.data_ptr(), nd.data_ptr(), tq1.data_ptr(), tq2.data_ptr(), next_logp.data_ptr(), alpha,
                      gamma, target.data_ptr())
    ref = rew + nd * gamma * (torch.minimum(tq1, tq2) - alpha * next_logp[:, None])
    assert close(target, ref, 1e-6)
    r1, r2 = q1.clone().requires_grad_(True), q2.clone().requires_grad_(True)
    loss = torch.nn.functional.mse_loss(r1, ref) + torch.nn.functional.mse_loss(r2, ref)
    loss.backward()
    lib.hcx_critic_loss(40, q1.data_ptr(), q2.data_ptr(), ref.data_ptr(), grad_q.data_ptr(), scalars.data_ptr())
    assert close(grad_q[0], r1.grad, 1e-6) and close(grad_q[1], r2.grad, 1e-6) and close(scalars[0], loss.detach(), 1e-6)



def test_a_kernel_refuses_a_tensor_it_would_read_with_the_wrong_layout():
    """td_target reads its columns as B floats in a row: a [B, 1] column cut from a wider matrix
    (inner stride 1, row stride 5) would be read as other rows' values, so it is refused."""
    actor, _ = _actor(CARTPOLE)
    k = kernels.Kernels(actor)
    rew, nd, tq1, tq2 = (torch.randn(40, 1) for _ in range(4))
    wide = torch.randn(40, 5)
    out, next_logp = torch.empty(40, 1), torch.randn(40)
    k.td_target(rew, nd, [tq1, tq2], next_logp, 0.1, 0.99, out)  # contiguous: accepted
    assert close(out, rew + nd * 0.99 * (torch.minimum(tq1, tq2) - 0.1 * next_logp[:, None]), 1e-6)
    with pytest.raises(AssertionError, match=r"contiguous; got .* strides \(5, 1\)"):
        k.td_target(wide[:, 2:3], nd, [tq1, tq2], next_logp, 0.1, 0.99, out)

def _adam_pair(lib: ctypes.CDLL | None = None) -> tuple[list[torch.Tensor], list[torch.Tensor], passes.FlatAdam]:
    """Two parameter groups (one with weight decay) stepped 5 times by torch.optim.Adam, and by
    the C kernel (``lib``, else the built one) through FlatAdam's flat buffers."""
    torch.manual_seed(3)
    shapes = [(7, 3), (5,), (4, 4)]
    ref = [torch.randn(s).requires_grad_(True) for s in shapes]
    new = [p.detach().clone().requires_grad_(True) for p in ref]
    groups = lambda ps: [{"params": ps[:2]}, {"params": ps[2:], "weight_decay": 1e-2}]  # noqa: E731
    ref_opt = torch.optim.Adam(groups(ref), lr=3e-3)
    flat = passes.FlatAdam(torch.optim.Adam(groups(new), lr=3e-3))
    k = kernels.Kernels.__new__(kernels.Kernels)
    k.lib = lib or kernels.library()
    for _ in range(5):
        gs = [torch.randn(s) for s in shapes]
        for p, g in zip(ref, gs):
            p.grad = g
        ref_opt.step()
        for p, g in zip(new, gs):
            flat.grad_views[id(p)].copy_(g)
        k.adam(flat)
    return ref, new, flat


def adam_matches() -> bool:
    ref, new, flat = _adam_pair()
    steps = [float(flat.opt.state[p]["step"]) for p in new]
    return steps == [5.0] * 3 and all(close(n.detach(), r.detach(), 1e-6) for n, r in zip(new, ref))


def test_adam_is_torchs_adam():
    assert adam_matches()


@pytest.mark.parametrize("plant", ["Adam's second bias correction left out", "Adam's weight decay left out",
                                   "Adam's step counts: only the first kept"])
def test_a_fault_planted_in_adam_is_caught(plant, monkeypatch):
    c_kernels_with(monkeypatch, plant)
    assert not adam_matches()


def test_the_vector_and_baseline_builds_round_alike():
    """Adam's and Polyak's loops are built for AVX2 and for the baseline (target_clones): the
    baseline alone (HCX_NO_CLONES) gives the same bits."""
    baseline = kernels.load("#define HCX_NO_CLONES 1\n" + kernels.source_text())
    _, a, _ = _adam_pair()
    _, b, _ = _adam_pair(baseline)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    torch.manual_seed(4)
    src, target = torch.randn(1000), torch.randn(1000)
    outs = []
    for lib in (kernels.library(), baseline):
        t = target.clone()
        lib.hcx_polyak(len(t), t.data_ptr(), src.data_ptr(), 0.005)
        outs.append(t)
    assert torch.equal(outs[0], outs[1])
    assert torch.equal(outs[0], target * (1 - 0.005) + src * 0.005)  # torch's mul, mul, add: the same roundings


def test_a_compiler_that_fails_is_one_line_naming_the_way_out(monkeypatch, tmp_path):
    monkeypatch.setenv("HCEXPORT_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "false")
    with pytest.raises(CompileError, match="did not build .*--kernels torch") as e:
        kernels.load(kernels.source_text() + "\n/* a source no cache holds */\n")
    assert "\n" not in str(e.value)
    assert list(tmp_path.iterdir()) == []  # nothing half-written left behind


def _fresh_fallback(monkeypatch, tmp: str) -> None:
    """kernels.fallback_dir made anew (it is made once per process) in ``tmp`` for this test."""
    monkeypatch.setattr(kernels.tempfile, "gettempdir", lambda: tmp)
    monkeypatch.setattr(kernels, "fallback_dir", functools.cache(kernels.fallback_dir.__wrapped__))


def test_a_cache_folder_that_cannot_be_made_falls_back_to_a_fresh_private_one(monkeypatch, tmp_path):
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("HCEXPORT_CACHE", str(tmp_path / "a-file" / "cache"))  # under a file: no folder there
    (tmp_path / "tmp").mkdir()
    _fresh_fallback(monkeypatch, str(tmp_path / "tmp"))
    source = kernels.source_text() + "\n/* built in the temporary folder */\n"
    lib = kernels.load(source)
    assert lib.hcx_kernels_version() == kernels.VERSION
    [made] = (tmp_path / "tmp").iterdir()
    assert made.name.startswith("hcexport-kernels-") and made.name != f"hcexport-{os.getuid()}"
    assert stat.S_IMODE(made.stat().st_mode) == 0o700
    name = kernels.library_name(source)
    assert sorted(p.name for p in made.iterdir()) == [f"{name}.so", f"{name}.so.sha256"]  # no scratch left


def test_no_folder_to_build_in_is_one_line(monkeypatch, tmp_path):
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("HCEXPORT_CACHE", str(tmp_path / "a-file" / "cache"))
    _fresh_fallback(monkeypatch, str(tmp_path / "a-file"))
    with pytest.raises(CompileError, match="no folder for the trainer's C kernels: .* cannot be made .* "
                                           "set HCEXPORT_CACHE") as e:
        kernels.load(kernels.source_text() + "\n/* nowhere to build */\n")
    assert "\n" not in str(e.value)
