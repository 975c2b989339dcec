"""The Python API: the commands as functions, for notebooks and scripts.

    import hcexport
    policy = hcexport.load("examples/cartpole_swingup_hc8.pt")   # checkpoint or artifact folder
    art = hcexport.compile(policy, "out/cartpole", target="c")    # returns the artifact
    report = hcexport.verify(art, env="cartpole_swingup", episodes=3)
    assert report.passed
    verdicts = hcexport.prove(policy)
    hcexport.explain(policy, "out/card")

Each function runs the code path of its command (``hcexport compile``, ``verify``, ``prove``,
``explain``): the same checks, the same files, the same report, with the command's defaults. It
prints nothing and never exits: a bad input raises ``hcexport.errors.BadInput`` (its
``exit_code`` 2, as the command exits), a failed export or check another ``HcexportError``
(``exit_code`` 1), and an error of the operating system (a disk full, a path through a file)
``hcexport.errors.FileError`` (exit 1, the command's line). A verification that runs and finds a
backend acting unlike the reference is no exception: its report says ``passed`` False.

The functions take what ``load`` returns (a ``trusted.Source``), a path (a file is a checkpoint, a
folder an artifact), and ``verify`` also what ``compile`` returns. Commands are imported inside the
functions, so ``import hcexport`` stays light and ``compile`` of a checkpoint imports no torch.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from hcexport.errors import BadInput, FileError, short_repr
from hcexport.trusted import Source

if TYPE_CHECKING:
    from hcexport.commands.compile import CompileResult
    from hcexport.commands.verify.run import VerifyResult

__all__ = ["Proof", "compile", "explain", "load", "prove", "verify"]

F = TypeVar("F", bound=Callable[..., Any])


def _os_errors(func: F) -> F:
    """An OSError (disk full, permissions, a path through a file) as ``FileError``, with the line
    the command line prints for it."""
    @functools.wraps(func)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except OSError as e:
            raise FileError(f"{e.strerror or e}: {e.filename or ''}".rstrip(": ")) from e
    return wrapped  # type: ignore[return-value]


def _path(value: object, what: str, also: str = "") -> Path:
    """A path given as str or os.PathLike, else BadInput naming what came."""
    if isinstance(value, Source):
        return value.path
    if isinstance(value, (str, os.PathLike)) and not isinstance(value, bool) and str(value):
        return Path(value)
    raise BadInput(f"{what} is {short_repr(value)}; expected a path{also}")


_POLICY = ", or what hcexport.load returned"


@_os_errors
def load(source: str | os.PathLike[str]) -> Source:
    """Read a checkpoint file (never trusting it: the weights-only reader) or an artifact folder
    (every file regenerated and compared, ``trusted.open_artifact``), once, into a ``Source``:
    ``path``, ``kind`` ("checkpoint" or "artifact"), ``policy`` (the frozen
    ``PiecewiseLinearPolicy``), and ``ckpt`` or ``art``."""
    from hcexport import trusted

    return trusted.open_source(_path(source, "the source"))


@_os_errors
def compile(policy: Source | str | os.PathLike[str], out_dir: str | os.PathLike[str], target: str = "c", *,
            name: str = "hc_policy", force: bool = False, safe_action: Sequence[float] | None = None,
            ranges_from_episodes: int | None = None, range_guard: str | None = None, tanh: str = "builtin",
            precision: str = "float32", packages: bool = True, fma: bool = False) -> CompileResult:
    """``hcexport compile``: the artifact of ``policy`` in the new folder ``out_dir`` (written
    atomically; ``force`` replaces one), with its C where ``target`` is "c". The keywords are the
    command's flags (``compile --help``; ``precision="int8"`` calibrates the fixed-point C;
    ``fma=True`` fuses every multiply-add, docs/porting.md#the-fused-header).
    Returns the artifact: ``out_dir``, ``policy`` (what is deployed), ``manifest``, ``files``,
    ``source`` (what it was compiled from), ``quant`` for int8."""
    from hcexport.commands.compile import compile_file

    src = policy if isinstance(policy, Source) else _path(policy, "the policy", _POLICY)
    return compile_file(src, _path(out_dir, "the output folder"), target=target, name=name, force=force,
                        safe_action=safe_action,  # type: ignore[arg-type]  # compile_file checks it
                        ranges_from_episodes=ranges_from_episodes, range_guard=range_guard, tanh=tanh,
                        precision=precision, packages=packages, fma=fma)


@_os_errors
def verify(artifact: Any, env: str | None = None, *, model: str | os.PathLike[str] | None = None,
           episodes: int = 10, seed: int = 0, backends: Sequence[str] | None = None, action_tol: float = 1e-5,
           bound_scale: float = 1.0, max_steps: int | None = None, workers: int | None = None,
           progress: Callable[[int, int], None] | None = None) -> VerifyResult:
    """``hcexport verify``: MuJoCo episodes (and probes) in which every backend must act like the
    reference policy. ``artifact`` is what ``compile`` returned (checked against the checkpoint it
    was compiled from), an artifact folder, or a checkpoint (what ``load`` returned, or its path:
    compiled in memory). ``model`` is the checkpoint of record (default: the one ``artifact`` was
    compiled from, else the controller bundled for ``env``); ``env`` defaults to the policy's
    task. ``backends`` default to the command's, torch, onnx, c, or for an int8 artifact torch,
    c-int8, numpy-int8. Returns the result: ``passed``, ``report`` (the JSON report ``--json``
    writes) and ``episodes``."""
    from hcexport.commands.compile import CompileResult
    from hcexport.commands.verify.run import VerifyOptions, run

    int8 = False
    task: str | None = None
    if isinstance(artifact, CompileResult):
        art_dir: Path | None = Path(artifact.out_dir)
        source = artifact.source if artifact.source_kind == "checkpoint" else None
        task, int8 = artifact.policy.env, artifact.quant is not None
    elif isinstance(artifact, Source):
        art_dir = artifact.path if artifact.kind == "artifact" else None
        source = artifact.path if artifact.kind == "checkpoint" else None
        task, int8 = artifact.policy.env, artifact.art is not None and artifact.art.quant is not None
    else:
        path = _path(artifact, "the artifact", ", what hcexport.compile or hcexport.load returned")
        art_dir, source = (path, None) if path.is_dir() else (None, path)
    if model is not None:
        source = _path(model, "the model")
    env = env if env is not None else task
    if env is None:  # a folder or file named by its path: its task, as load reads it
        env = load(art_dir or source).policy.env  # type: ignore[arg-type]
    if backends is None:
        backends = ("torch", "c-int8", "numpy-int8") if int8 else ("torch", "onnx", "c")
    if isinstance(backends, str) or not all(isinstance(b, str) for b in backends):
        raise BadInput(f"backends is {short_repr(backends)}; expected a sequence of backend names")
    opts = VerifyOptions(env=env, model=source, artifact=art_dir, episodes=episodes, seed=seed,
                         backends=tuple(backends), action_tol=action_tol, bound_scale=bound_scale, max_steps=max_steps,
                         workers=workers)
    return run(opts, progress)


@dataclass(frozen=True)
class Proof:
    """What ``prove`` decided: a sequence of verdicts, one per sub-policy (``proof[k]`` is a dict
    with "k", "verdict" (reachable, unreachable, boundary-only, unknown), "method", "seconds" and
    the evidence), and ``report``, the JSON report ``hcexport prove --json`` writes."""

    report: dict[str, Any]

    @property
    def verdicts(self) -> list[dict[str, Any]]:
        return list(self.report["verdicts"])

    @property
    def reachable(self) -> list[int]:
        """The sub-policies proven reachable over the domain."""
        return [int(v["k"]) for v in self.report["verdicts"] if v["verdict"] == "reachable"]

    def __len__(self) -> int:
        return len(self.report["verdicts"])

    def __getitem__(self, k: int) -> dict[str, Any]:
        return self.report["verdicts"][k]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self.report["verdicts"])


@_os_errors
def prove(policy: Source | str | os.PathLike[str], *, box: str = "training", time_limit: float = 300.0,
          samples: int = 100_000, seed: int = 0, episodes: int = 5, exact_sample: int = 3,
          max_steps: int | None = None, backends: Sequence[str] = (), progress: Callable[[Any], None] | None = None
          ) -> Proof:
    """``hcexport prove``: which sub-policies can ever be chosen over ``box`` (default: the training
    ranges), and the certified noise radii of the visited states of ``episodes`` episodes. The
    keywords are the command's flags (``prove --help``). ``progress`` is called with each verdict
    as it is decided."""
    from hcexport.commands.prove.run import ProveOptions, run

    if isinstance(backends, str) or not all(isinstance(b, str) for b in backends):
        raise BadInput(f"backends is {short_repr(backends)}; expected a sequence of backend names")
    opts = ProveOptions(source=_path(policy, "the policy", _POLICY), box=box, time_limit=time_limit, samples=samples,
                        seed=seed, episodes=episodes, exact_sample=exact_sample, max_steps=max_steps,
                        backends=tuple(backends))
    return Proof(run(opts, progress=progress))


@_os_errors
def explain(policy: Source | str | os.PathLike[str], out_dir: str | os.PathLike[str], *, env: str | None = None,
            episodes: int = 5, seed: int = 0, force: bool = False, backend: str | None = None,
            max_steps: int | None = None) -> dict[str, Any]:
    """``hcexport explain``: tables, pictures and the controller card (card.html) of ``policy`` in
    the new folder ``out_dir``. Returns what it wrote and found: {"out_dir", "files", "env",
    "backend", "source", "source_sha256", "figures", "usage"} (``commands.explain.run.run``)."""
    from hcexport.commands.explain import run as explain_run

    return explain_run.run(_path(policy, "the policy", _POLICY), _path(out_dir, "the output folder"), env=env,
                           episodes=episodes, seed=seed, force=force, backend=backend, max_steps=max_steps)
