"""Build the generated C into a shared library and call it in batches through ctypes.

    DIR/NAME.h + hc_runtime.h + batch shim --cc -O2 -shared--> libNAME-<hash>.so --ctypes--> CPolicy

The library is built with ``-std=c99 -O2 -fPIC -shared -ffp-contract=off``:

* ``-ffp-contract=off`` pins the rounding: no multiply-add is fused behind our back (GNU mode
  fuses by default on targets with FMA, and results then differ with -march).
* Never ``-ffast-math``/``-Ofast`` here: a shared object built with them switches denormals off
  (flush-to-zero) for the whole Python process, numpy and torch included, when it is loaded.
  Such builds are tested in separate executables instead.

The library's file name carries a hash of its sources, compiler and flags: glibc's dlopen returns
an already loaded library for a path it has seen, so a rebuilt policy must get a new path.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from hcexport.errors import BadInput, CompileError
from hcexport.formats import fsutil
from hcexport.policy import as_batch
from hcexport.targets.c import generate as cgen
from hcexport.targets.c.names import FMA_RUNTIME_HEADER, RUNTIME_HEADERS, CNames

BASE_FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fvisibility=hidden")
# Flags that make the loaded library change the floating-point state of the whole process.
_IN_PROCESS_FORBIDDEN = ("-ffast-math", "-Ofast", "-funsafe-math-optimizations")
COMPILE_TIMEOUT_S = 300


def compiler_command(compiler: str | None = None) -> list[str]:
    """``compiler``, else $CC, else ``cc``; split like a shell would ("ccache gcc" works)."""
    words = shlex.split(compiler or os.environ.get("CC") or "cc")
    if not words:
        raise BadInput("the C compiler command is empty")
    return words


def _first_error_line(stderr: str) -> str:
    lines = [line.strip() for line in stderr.splitlines() if line.strip()]
    for line in lines:
        if "error" in line.lower():
            return line
    return lines[0] if lines else "(no message)"


def run_compiler(args: list[str], cwd: Path | None = None) -> None:
    """Run one compiler command; any failure is a CompileError naming the first error line."""
    try:
        proc = subprocess.run(args, cwd=cwd, capture_output=True, text=True,
                              timeout=COMPILE_TIMEOUT_S, check=False)
    except FileNotFoundError:
        raise CompileError(f"C compiler {args[0]!r} not found; set CC or install gcc or clang") from None
    except subprocess.TimeoutExpired:
        raise CompileError(f"C compiler {args[0]!r} ran over {COMPILE_TIMEOUT_S} s") from None
    if proc.returncode != 0:
        raise CompileError(f"{args[0]} failed (exit {proc.returncode}): {_first_error_line(proc.stderr)}")


def build_shared_library(c_dir: Path, name: str, build_dir: Path, compiler: str | None = None,
                         extra_flags: tuple[str, ...] = (), shim: str | None = None,
                         runtime_headers: tuple[str, ...] = (*RUNTIME_HEADERS, FMA_RUNTIME_HEADER)) -> Path:
    """Compile c_dir/NAME.h (with the batch shim) into build_dir; returns the library's path.

    ``shim`` is the batch shim's text (default: templates/batch_shim.c.j2 for the float header)
    and ``runtime_headers`` the hand-written headers beside NAME.h that the build depends on
    (the fixed-point target passes its own). A library with the same sources, compiler and flags
    is reused, not rebuilt.

    The library is loaded into this process, so ``build_dir`` must be this user's alone
    (fsutil.private_dir: made 0700 if missing; a folder someone else owns or may write, or a
    symlink, is a BadInput). The package's own callers (trusted.make_backend, the pil backend)
    build inside a fresh ``tempfile.mkdtemp`` folder under the command's temporary folder; only
    this user can have put a library there under its name. ``c_dir``'s headers are compiled
    too: a caller passing its own c_dir must keep it as private (trusted.write_c writes the
    checked bytes into a mkdtemp folder).
    """
    names = CNames(name)
    c_dir = Path(c_dir).resolve()
    for flag in extra_flags:
        if flag in _IN_PROCESS_FORBIDDEN:
            raise BadInput(f"refusing {flag} for a library loaded into Python: it turns denormals "
                           "off for the whole process; test such builds in a separate executable")
    header = c_dir / names.header
    if not header.is_file():
        raise BadInput(f"no generated header {header}; run `hcexport compile --target c` first")
    cmd = compiler_command(compiler)
    shim = cgen.render_batch_shim(name) if shim is None else shim
    tag = build_tag([shim, header.read_text(encoding="ascii", errors="replace"),
                     *((c_dir / h).read_text(encoding="ascii", errors="replace")
                       for h in runtime_headers if (c_dir / h).is_file()),
                     *cmd, *BASE_FLAGS, *extra_flags])
    build_dir = fsutil.private_dir(build_dir, what="C build folder")
    so_path = build_dir / names.shared_library(tag)
    if so_path.is_file() and not so_path.is_symlink():
        return so_path
    compile_into([*cmd, *BASE_FLAGS, *extra_flags, "-I", str(c_dir)], so_path,
                 sources={names.batch_shim(tag): shim})
    return so_path


def build_tag(parts: Iterable[str]) -> str:
    """16 hex digits of a hash over ``parts`` (sources, compiler, flags): a built library's file
    name carries it, since glibc's dlopen returns an already loaded library for a path it has seen."""
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part.encode() + b"\0")
    return digest.hexdigest()[:16]


def compile_into(args: list[str], so_path: Path, sources: dict[str, str] | None = None) -> None:
    """Run the compiler command ``args``, then the ``sources`` (file name: C text), with ``-o`` a
    file in a fresh scratch folder beside ``so_path``, then rename the library to ``so_path``: it
    appears complete or not at all, and a failed build leaves nothing.

    The scratch folder is a ``tempfile.mkdtemp`` (0700, a name nobody can predict) and every
    source is written into it with fsutil.write_new (O_EXCL|O_NOFOLLOW), so nothing planted can
    redirect a write; the library is made 0700 (whatever the umask) before it is renamed."""
    so_path = Path(so_path)
    scratch = Path(tempfile.mkdtemp(prefix=f".{so_path.name}.", suffix=".build", dir=so_path.parent))
    try:
        paths = []
        for file_name, text in (sources or {}).items():
            fsutil.write_new(scratch / file_name, text.encode("ascii"))
            paths.append(str(scratch / file_name))
        tmp = scratch / so_path.name
        run_compiler([*args, *paths, "-o", str(tmp), "-lm"])
        os.chmod(tmp, 0o700)
        os.replace(tmp, so_path)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


F32 = np.ctypeslib.ndpointer(np.float32, flags="C_CONTIGUOUS")
I32 = np.ctypeslib.ndpointer(np.int32, flags="C_CONTIGUOUS")


def load_library(so_path: Path, dims: tuple[int, int, int], functions: dict[str, list]) -> ctypes.CDLL:
    """Load a batch-shim library, check it was built for ``dims`` (obs_dim, act_dim, d_G)
    through its hcx_dims, and declare ``functions`` {name: argtypes} (all return void)."""
    try:
        lib = ctypes.CDLL(str(so_path))
    except OSError as e:
        raise CompileError(f"cannot load {so_path}: {e}") from None
    built = (ctypes.c_long * 4)()
    lib.hcx_dims.argtypes = [ctypes.c_long * 4]
    lib.hcx_dims.restype = None
    lib.hcx_dims(built)
    if tuple(built[:3]) != tuple(dims):
        raise BadInput(f"{Path(so_path).name} was built for (obs_dim, act_dim, d_G) = {tuple(built[:3])}, "
                       f"expected {tuple(dims)}")
    for fn, args in functions.items():
        getattr(lib, fn).argtypes = args
        getattr(lib, fn).restype = None
    return lib



def act_subpolicy_batch(lib, k: np.ndarray | int, x: np.ndarray, act_dim: int,
                        num_subpolicies: int) -> tuple[np.ndarray, np.ndarray]:
    """A batch shim's hcx_act_subpolicy_batch (the float one and the fixed-point one share its
    signature): sub-policy k (one, or one per row) on the float32 rows x; (actions, codes)."""
    kk = np.ascontiguousarray(np.broadcast_to(np.asarray(k, dtype=np.int64), (len(x),)))
    if np.any((kk < np.iinfo(np.int32).min) | (kk > np.iinfo(np.int32).max)):
        raise BadInput(f"sub-policy index out of range, expected 0..{num_subpolicies - 1}")
    actions = np.empty((len(x), act_dim), np.float32)
    ks = np.empty(len(x), np.int32)
    lib.hcx_act_subpolicy_batch(kk.astype(np.int32), x, len(x), actions, ks)
    return actions, ks.astype(np.int64)


class CPolicy:
    """The compiled controller, batched: one ctypes call per batch of observations.

    Every method takes float32 observations [N, obs_dim] (a 1-D observation is a batch of
    one) and returns k as int64 [N]: the chosen (or given) sub-policy, or the negative error
    code of NAME.h (-1 non-finite input, -2 non-finite logits, -4 bad sub-policy, -5
    non-finite action); on error the action is the safe action (low + high) / 2.
    """

    name = "c"
    """The backend's name (hcexport.backends.Policy); the C prefix is ``c_name``."""

    def __init__(self, so_path: Path, c_name: str, obs_dim: int, act_dim: int, num_subpolicies: int) -> None:
        self.so_path, self.c_name = Path(so_path), c_name
        self.obs_dim, self.act_dim, self.num_subpolicies = int(obs_dim), int(act_dim), int(num_subpolicies)
        n = ctypes.c_long
        self._lib = load_library(self.so_path, (self.obs_dim, self.act_dim, self.num_subpolicies), {
            "hcx_act_batch": [F32, n, F32, I32], "hcx_logits_batch": [F32, n, F32, I32],
            "hcx_act_subpolicy_batch": [I32, F32, n, F32, I32], "hcx_contributions_batch": [F32, n, F32, I32]})

    @classmethod
    def build(cls, c_dir: Path, name: str, obs_dim: int, act_dim: int, num_subpolicies: int,
              build_dir: Path, compiler: str | None = None, extra_flags: tuple[str, ...] = ()) -> CPolicy:
        so = build_shared_library(c_dir, name, build_dir, compiler=compiler, extra_flags=extra_flags)
        return cls(so, name, obs_dim, act_dim, num_subpolicies)

    @classmethod
    def for_policy(cls, policy, build_dir: Path, name: str = "hc_policy", compiler: str | None = None,
                   extra_flags: tuple[str, ...] = ()) -> CPolicy:
        """Generate the C of a PiecewiseLinearPolicy into build_dir/c and build it; build_dir must
        be this user's alone (fsutil.private_dir), as the C it holds is compiled and loaded."""
        build_dir = fsutil.private_dir(build_dir, what="C build folder")
        c_dir = build_dir / "c"
        c_dir.mkdir(mode=0o700, exist_ok=True)
        cgen.write_c(policy, c_dir, name)
        return cls.build(c_dir, name, policy.obs_dim, policy.act_dim, policy.num_subpolicies,
                         build_dir, compiler=compiler, extra_flags=extra_flags)

    def _batch(self, obs: np.ndarray) -> np.ndarray:
        return as_batch(obs, self.obs_dim)

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(actions float32 [N, act_dim], k int64 [N])."""
        x = self._batch(obs)
        actions = np.empty((len(x), self.act_dim), np.float32)
        ks = np.empty(len(x), np.int32)
        self._lib.hcx_act_batch(x, len(x), actions, ks)
        return actions, ks.astype(np.int64)

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """float32 [N, d_G] (zeros for an observation holding NaN or Inf)."""
        return self.logits_and_k(obs)[0]

    def logits_and_k(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = self._batch(obs)
        logits = np.empty((len(x), self.num_subpolicies), np.float32)
        ks = np.empty(len(x), np.int32)
        self._lib.hcx_logits_batch(x, len(x), logits, ks)
        return logits, ks.astype(np.int64)

    def act_subpolicy(self, k: np.ndarray | int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The action of sub-policy k (one k, or one per row); returns (actions, codes)."""
        return act_subpolicy_batch(self._lib, k, self._batch(obs), self.act_dim, self.num_subpolicies)

    def contributions(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(contrib float32 [N, act_dim, obs_dim] = coefficients[k] * obs, k int64 [N])."""
        x = self._batch(obs)
        contrib = np.empty((len(x), self.act_dim, self.obs_dim), np.float32)
        ks = np.empty(len(x), np.int32)
        self._lib.hcx_contributions_batch(x, len(x), contrib, ks)
        return contrib, ks.astype(np.int64)
