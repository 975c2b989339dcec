"""The SAC update's fused C kernels (c_runtime/learn/sac_kernels.c), built and called through ctypes.

At the default sizes the update's time goes to its sixteen 256 x 256 matmuls, and to some 200
more torch kernel calls on tensors of a few hundred floats each (the actor's squashed normal and
its log-probability, forward and backward, the TD target, min Q, the alpha loss, Adam's dozen
passes over each flat buffer), each of which costs microseconds of dispatch whatever its size.
Here those are a handful of C loops; torch keeps the matmuls and every random draw.

The library is built once per source, compiler and flags, with the C target's flags
(targets/c/build.BASE_FLAGS: -ffp-contract=off, never -ffast-math, which would turn denormals
off for the whole process) at -O3, into ``cache_dir()``; the file name carries a hash of
all three, as for the C target.

The cache holds code this process runs, so it must be this user's alone (``build_folder``: made
0700, refused in one line where someone else owns or may write it, or where it is a symlink; a
fresh mkdtemp folder where it cannot be made, never a name anyone can predict), and a cached
library is loaded only where its bytes hash to the sha256 recorded when it was built (``load``).

The kernels compute in float32 in a fixed order, so a run is reproducible bit for bit; they
are not torch's bits (libm's tanhf, expf and logf round otherwise than torch's vectorised ones,
and sums run in another order). ``--kernels torch`` trains with learn/passes alone, torch's
kernels, bit for bit the trainer before this one.
"""

from __future__ import annotations

import atexit
import ctypes
import functools
import hashlib
import os
import shutil
import tempfile
from pathlib import Path

import torch

from hcexport.errors import BadInput, CompileError
from hcexport.formats import fsutil
from hcexport.learn import passes
from hcexport.model import HCActor
from hcexport.resources import c_runtime_dir
from hcexport.targets.c import build

SOURCE = ("learn", "sac_kernels.c")
FLAGS = (*build.BASE_FLAGS, "-O3", "-fno-math-errno")
"""The C target's flags, at -O3 and with sqrtf free of errno: Adam's and Polyak's loops then
vectorise (neither changes a result: no operation is reordered or fused)."""
VERSION = 1
"""hcx_kernels_version() of the source this module's argument lists are written for."""

_P, _L, _F = ctypes.c_void_p, ctypes.c_long, ctypes.c_float
_SIGNATURES = {
    "hcx_actor_forward": [_L, _L, _L, _L, _P, _L, _P, _P, _P, _P, _P, _P, _P, _F, _F, _F, _P, _L, _P, _P, _P, _P,
                          _P, _P, _P],
    "hcx_actor_backward": [_L, _L, _L, _L, _P, _L, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _L, _P, _L, _F, _F, _F,
                           _F, _F, _P, _P, _P, _P, _P, _P],
    "hcx_td_target": [_L, _P, _P, _P, _P, _P, _F, _F, _P],
    "hcx_critic_loss": [_L, _P, _P, _P, _P, _P],
    "hcx_min_q": [_L, _P, _P, _P, _F, _F, _P, _P, _P],
    "hcx_adam": [_L, _P, _P, _P, _P, _P, _L, ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_double,
                 ctypes.c_double],
    "hcx_polyak": [_L, _P, _P, _F],
}


def cache_dir() -> Path:
    """Where built kernels are kept: $HCEXPORT_CACHE, else $XDG_CACHE_HOME/hcexport (~/.cache/hcexport)."""
    if os.environ.get("HCEXPORT_CACHE"):
        return Path(os.environ["HCEXPORT_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "hcexport"


_ADVICE = "set HCEXPORT_CACHE to a folder of your own (it is made 0700), or train with --kernels torch"


@functools.cache
def fallback_dir() -> Path:
    """This process's own folder for the kernels where cache_dir() cannot be made: a fresh
    ``tempfile.mkdtemp`` (0700, a name nobody can predict, so nobody can have planted anything
    in it), removed at exit."""
    made = Path(tempfile.mkdtemp(prefix="hcexport-kernels-", dir=tempfile.gettempdir()))
    atexit.register(shutil.rmtree, made, True)
    try:
        return fsutil.private_dir(made, create=False, what="temporary folder for the trainer's C kernels")
    except BadInput:
        shutil.rmtree(made, ignore_errors=True)
        raise


def build_folder() -> Path:
    """The folder the kernels are built in and kept: cache_dir(), made 0700 (and the folders
    above it) where missing, else, where it cannot be made, fallback_dir().

    A folder that exists but is not provably this user's alone (fsutil.private_dir: a symlink,
    another owner, a group or other write bit, a folder above it that lets someone else rename
    it) is refused in one line, never used and never quietly swapped for a temporary one: a
    library found there could be anyone's, and the user should know their cache is exposed."""
    try:
        return fsutil.private_dir(cache_dir(), what="kernel cache")
    except BadInput as e:
        raise BadInput(f"{e}; refusing to build or load the trainer's C kernels there: {_ADVICE}") from None
    except OSError as e:
        cannot = e
    try:
        return fallback_dir()
    except BadInput as e:
        raise BadInput(f"{e}; {_ADVICE}") from None
    except OSError as e:
        raise CompileError(f"no folder for the trainer's C kernels: {cache_dir()} cannot be made "
                           f"({cannot.strerror}) nor a temporary one ({e.strerror}); {_ADVICE}") from None


def library_name(source: str) -> str:
    """The library's file name less ".so": libhcx_sac-<hash of source, compiler and flags>."""
    return f"libhcx_sac-{build.build_tag([source, *build.compiler_command(), *FLAGS])}"


def source_text() -> str:
    """c_runtime/learn/sac_kernels.c."""
    return c_runtime_dir().joinpath(*SOURCE).read_text(encoding="ascii")


def library() -> ctypes.CDLL:
    """The kernels, built on first use (a fraction of a second) and loaded; a CompileError in one
    line where no C compiler works (set CC, or train with --kernels torch)."""
    return load(source_text())


@functools.cache
def load(source: str) -> ctypes.CDLL:
    """The library built from the C text ``source`` (the file's, unless a test plants a fault in
    it), reused from build_folder() where built before.

    A cached NAME.so is used only where it is a regular file of this user's, not group or other
    writable, whose bytes hash to the sha256 recorded beside it (NAME.so.sha256) when it was
    built; anything else (a missing or wrong hash, a symlink, a replaced file) is rebuilt. The
    bytes hashed are the bytes loaded: they are written to a fresh file (fsutil.write_new, in a
    mkdtemp folder in the cache) and that file is dlopen'd, then removed. Its name is new each
    time, so glibc's dlopen, which returns an already loaded library for a path it has seen, never
    hands back another build."""
    name = library_name(source)
    where = build_folder()
    so_path = where / f"{name}.so"
    data = _cached(so_path)
    if data is None:
        data = _build(source, where, name)
    lib = _dlopen(data, where, name)
    lib.hcx_kernels_version.restype = ctypes.c_long
    if lib.hcx_kernels_version() != VERSION:
        raise CompileError(f"{so_path} is kernels version {lib.hcx_kernels_version()}, expected {VERSION}")
    for fn, args in _SIGNATURES.items():
        getattr(lib, fn).argtypes = args
        getattr(lib, fn).restype = None
    return lib


def _digest_path(so_path: Path) -> Path:
    return so_path.with_name(so_path.name + ".sha256")


def _cached(so_path: Path) -> bytes | None:
    """The bytes of the library built before at so_path, where they hash to the recorded sha256."""
    data = fsutil.read_own_file(so_path)
    recorded = fsutil.read_own_file(_digest_path(so_path), limit=128)
    if data is None or recorded is None:
        return None
    return data if recorded.strip() == hashlib.sha256(data).hexdigest().encode() else None


def _build(source: str, where: Path, name: str) -> bytes:
    """Build the library in a fresh scratch folder in ``where``, record its sha256, move both into
    place (the library first: a reader in between sees a mismatch and builds its own), and return
    the bytes built: those, not whatever the cache holds by then, are what gets loaded."""
    scratch = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".build", dir=where))
    try:
        built = scratch / f"{name}.so"
        try:
            build.compile_into([*build.compiler_command(), *FLAGS], built, sources={f"{name}.c": source})
        except CompileError as e:
            raise CompileError(f"the trainer's C kernels did not build ({e}); set CC to a working C compiler, "
                               "or train with --kernels torch") from None
        data = fsutil.read_own_file(built)
        assert data is not None, built  # compile_into made it 0700 in a folder only this process writes
        fsutil.write_new(scratch / "sha256", hashlib.sha256(data).hexdigest().encode() + b"\n")
        so_path = where / f"{name}.so"
        os.replace(built, so_path)
        os.replace(scratch / "sha256", _digest_path(so_path))
        return data
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _dlopen(data: bytes, where: Path, name: str) -> ctypes.CDLL:
    """dlopen exactly ``data``: written to a new file in a fresh mkdtemp folder, loaded, removed."""
    folder = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".load", dir=where))
    try:
        path = folder / f"{name}.so"
        fsutil.write_new(path, data, mode=0o700)
        try:
            return ctypes.CDLL(str(path))
        except OSError as e:
            raise CompileError(f"cannot load the trainer's C kernels {where / name}.so: {e}") from None
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


class ActorSample:
    """One batch's actor sample (model.HCActor.sample_from, computed by hcx_actor_forward), on
    buffers kept from one update to the next: ``action`` [B, a], ``logp`` [B], and what the
    backward reads. ``noise`` (and ``expo`` with Gumbel noise) are drawn from torch's generator
    in the order sample_from draws them (Exp(1) for the Gumbel noise, then the normal)."""

    def __init__(self, batch: int, act_dim: int, d: int, gumbel: bool) -> None:
        self.batch = batch
        self.action = torch.empty(batch, act_dim)
        self.logp = torch.empty(batch)
        self.k = torch.empty(batch, dtype=torch.int32)
        self.h = torch.empty(batch)
        self.soft = torch.empty(batch, d) if gumbel else None
        self.expo = torch.empty(batch, d) if gumbel else None
        self.noise = torch.empty(batch, act_dim)
        self.mu, self.std, self.u = (torch.empty(batch, act_dim) for _ in range(3))


class Kernels:
    """The C kernels for one actor (its sizes and constants), each a ctypes call."""

    def __init__(self, actor: HCActor) -> None:
        self.lib = library()
        self.actor = actor
        arch = actor.arch
        self.n, self.a, self.d = arch.obs_dim, arch.act_dim, arch.num_subpolicies
        self.tau, self.lo, self.hi = arch.temperature, arch.log_std_min, arch.log_std_max

    def actor_forward(self, s: ActorSample, x: torch.Tensor, logits: torch.Tensor, lso: torch.Tensor) -> None:
        """Draw s's noise, then fill s from the gate's ``logits`` and the log-sigma output ``lso`` at x."""
        if s.expo is not None:
            s.expo.exponential_()
        s.noise.normal_()
        actor = self.actor
        _check(logits, lso, rows=(x,))
        assert x.shape == (s.batch, self.n) and logits.shape == (s.batch, self.d) and lso.shape == (s.batch, self.a)
        self.lib.hcx_actor_forward(
            s.batch, self.n, self.a, self.d, _ptr(x), x.stride(0), _ptr(logits), _ptr(lso),
            _ptr(actor.coef_map.weight), _ptr(actor.coef_map.bias), _ptr(actor.bias),
            _ptr(s.expo), _ptr(s.noise), self.tau, self.lo, self.hi,
            _ptr(s.action), s.action.stride(0), _ptr(s.logp), _ptr(s.k), _ptr(s.h),
            _ptr(s.soft), _ptr(s.mu), _ptr(s.std), _ptr(s.u))

    def actor_backward(self, s: ActorSample, x: torch.Tensor, lso: torch.Tensor, g_action: torch.Tensor,
                       alpha: float, lambda_assig: float, grads: dict[int, torch.Tensor],
                       g_logits: torch.Tensor, g_lso: torch.Tensor, scalars: torch.Tensor) -> None:
        """The actor loss's gradients: the coefficient map's and the shared bias's into ``grads``
        (a parameter's id: its gradient view), the logits' and the log-sigma output's into
        g_logits and g_lso; the assignment entropy into scalars[2], and scalars[1] (min_q's
        loss) less lambda_assig times it: the actor's loss."""
        actor = self.actor
        _check(lso, g_logits, g_lso, rows=(x, g_action))
        assert s.soft is not None and x.shape == (s.batch, self.n) and g_action.shape == lso.shape == g_lso.shape \
            == (s.batch, self.a) and g_logits.shape == (s.batch, self.d)
        self.lib.hcx_actor_backward(
            s.batch, self.n, self.a, self.d, _ptr(x), x.stride(0), _ptr(lso), _ptr(actor.coef_map.weight),
            _ptr(s.k), _ptr(s.h), _ptr(s.soft), _ptr(s.mu), _ptr(s.std), _ptr(s.u), _ptr(s.noise),
            _ptr(s.action), s.action.stride(0), _ptr(g_action), g_action.stride(0), alpha, lambda_assig,
            self.tau, self.lo, self.hi, _ptr(g_logits), _ptr(g_lso),
            _ptr(grads[id(actor.coef_map.weight)]), _ptr(grads[id(actor.coef_map.bias)]),
            _ptr(grads[id(actor.bias)]), _ptr(scalars))

    def td_target(self, rew: torch.Tensor, not_done: torch.Tensor, tq: list[torch.Tensor], next_logp: torch.Tensor,
                  alpha: float, discount: float, out: torch.Tensor) -> None:
        _check(rew, not_done, *tq, next_logp, out)
        self.lib.hcx_td_target(len(out), _ptr(rew), _ptr(not_done), _ptr(tq[0]), _ptr(tq[1]), _ptr(next_logp),
                               alpha, discount, _ptr(out))

    def critic_loss(self, q: list[torch.Tensor], target: torch.Tensor, grad_q: torch.Tensor,
                    scalars: torch.Tensor) -> None:
        _check(*q, target, grad_q)
        self.lib.hcx_critic_loss(len(target), _ptr(q[0]), _ptr(q[1]), _ptr(target), _ptr(grad_q), _ptr(scalars))

    def min_q(self, q: list[torch.Tensor], logp: torch.Tensor, alpha: float, target_entropy: float,
              grad_q: torch.Tensor, g_log_alpha: torch.Tensor, scalars: torch.Tensor) -> None:
        """scalars[1]: mean(alpha logp - min(Q1, Q2)); grad_q [2, B, 1]: its gradient in Q1 and Q2;
        g_log_alpha's first element: the gradient of alpha's loss in log alpha."""
        _check(*q, logp, grad_q, g_log_alpha)
        self.lib.hcx_min_q(len(logp), _ptr(q[0]), _ptr(q[1]), _ptr(logp), alpha, target_entropy, _ptr(grad_q),
                           _ptr(scalars), _ptr(g_log_alpha))

    def adam(self, adam: passes.FlatAdam) -> None:
        """passes.FlatAdam's step (torch.optim.Adam's default step), one C loop per group."""
        for group, flat, grad, (steps, exp_avg, exp_avg_sq, _) in zip(
                adam.opt.param_groups, adam.params, adam.grads, adam.moments):
            beta1, beta2 = group["betas"]
            self.lib.hcx_adam(flat.numel(), _ptr(flat), _ptr(grad), _ptr(exp_avg), _ptr(exp_avg_sq), _ptr(steps),
                              steps.numel(), group["lr"], beta1, beta2, group["eps"], group["weight_decay"])

    def polyak(self, target: torch.Tensor, src: torch.Tensor, tau: float) -> None:
        _check(target, src)
        self.lib.hcx_polyak(target.numel(), _ptr(target), _ptr(src), tau)


def _check(*tensors: torch.Tensor, rows: tuple[torch.Tensor, ...] = ()) -> None:
    """Every tensor a kernel reads or writes: float32 or int32, on the CPU, and contiguous, or,
    for those in ``rows`` (a kernel takes their row stride), contiguous in each row."""
    for t, strided in [*((t, False) for t in tensors), *((t, True) for t in rows)]:
        laid_out = (not t.dim() or t.stride(-1) == 1) if strided else t.is_contiguous()
        if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.int32) or not laid_out:
            raise AssertionError(f"a kernel's tensor must be CPU float32 or int32, contiguous{' in its rows' * strided}; "
                                 f"got {t.dtype} {tuple(t.shape)} strides {t.stride()}")
