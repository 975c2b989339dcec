"""Trust nothing in an artifact: what verify and explain run is regenerated from its arrays.

    ARTIFACT/ --artifact.load--> arrays + manifest (hashes, formats, dimensions checked)
              --targets.render.render_files(arrays)--> the bytes this hcexport writes for them
              == the artifact's bytes, file by file?   no: BadArtifact naming the file (exit 1)
              --> Trusted: the checked bytes, in memory

Nothing in the artifact folder is compiled, loaded or re-read after that comparison:

* The C (NAME.h, NAME_selftest.h, hc_runtime.h) is written from the checked bytes into a
  private temporary folder (mode 0700) and built there. An appended constructor function, a
  removed NaN guard or an ``#include "/etc/passwd"`` is a byte difference, refused before any
  compiler runs.
* The build-system packages (CMakeLists.txt, module.yml, library.json, library.properties) are
  regenerated and compared like the C (a CMakeLists.txt is code CMake runs at configure time); the
  manifest's "c.packages" says whether the artifact has them (compile --no-packages).
* gate.onnx is given to onnxruntime from memory.
* The self-test header is built into an executable and run in a subprocess, never loaded into
  this process (``run_selftest``).

An int8 artifact holds the fixed-point header only. Its float C (verify's backend "c", and its
self-test) is generated here from the artifact's checked float arrays, the ones the integers
were calibrated from, into the same kind of private folder: never from the artifact's files.

What this proves is that the artifact is exactly what this hcexport writes for its arrays.
Whether the arrays are the trained policy is the other half: hcexport.commands.verify compares them
with the checkpoint bit for bit (hcexport.formats.artifact.differences).
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from hcexport import __version__
from hcexport.backends import NumpyPolicy, OnnxPolicy, Policy, QuantNumpyPolicy, TorchPolicy
from hcexport.errors import BadArtifact, BadInput, CompileError
from hcexport.formats import artifact, checkpoint
from hcexport.policy import PiecewiseLinearPolicy
from hcexport.quant.calibrate import guarded
from hcexport.quant.scheme import QuantizedPolicy
from hcexport.targets.c import generate as cgen
from hcexport.targets.c import selftest_header as ondevice
from hcexport.targets.c.build import CPolicy, compiler_command, run_compiler
from hcexport.targets.c.names import CNames
from hcexport.targets.c_fixed.build import QuantCPolicy
from hcexport.targets.firmware import boards, pil
from hcexport.targets.render import DEFAULT_NAME, render_files

BACKENDS = ("torch", "numpy", "onnx", "c", "c-int8", "numpy-int8")
"""The plain backend names; make_backend also takes "pil:BOARD" (any board of
hcexport.targets.firmware.boards.BOARDS)."""
SELFTEST_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off")
SELFTEST_TIMEOUT_S = 60


@dataclass(frozen=True)
class Trusted:
    """An artifact's files, each equal to what this hcexport generates from ``policy``."""

    policy: PiecewiseLinearPolicy
    files: dict[str, bytes]
    c_name: str | None
    """The C prefix (NAME), or None for an artifact compiled with --target onnx."""
    source: Path | None
    """The artifact folder it was read from; None when generated in this process."""
    quant: QuantizedPolicy | None = None
    """A --precision int8 artifact's integer controller (its NAME.h is the fixed-point header)."""
    fma: bool = False
    """Compiled with --fma: its C fuses every multiply-add (hc_runtime_fma.h), and needs a hardware FMA."""


def from_policy(policy: PiecewiseLinearPolicy, target: str = "c", name: str = DEFAULT_NAME,
                tanh: str = "builtin", quant: QuantizedPolicy | None = None, fma: bool = False) -> Trusted:
    """The artifact of ``policy`` generated in memory (what verify runs without --artifact)."""
    quant = guarded(quant, policy) if quant is not None else None
    return Trusted(policy, render_files(policy, target, name, tanh=tanh, quant=quant, fma=fma),
                   name if target == "c" else None, None, quant, fma)


def _c_name(art: artifact.Artifact) -> str | None:
    c = art.manifest.get("c")
    if c is None:
        return None
    mp = art.path / artifact.MANIFEST
    name = c.get("name") if isinstance(c, dict) else None
    try:
        return CNames(name).prefix  # type: ignore[arg-type]
    except BadInput:
        raise BadArtifact(f"{mp}: 'c.name' is {str(name)[:40]!r}, which hcexport never writes") from None


def _where(expected: bytes, got: bytes) -> str:
    """Where two files first differ, by line for text (the differing text is never shown:
    it is the artifact's, and could be anything)."""
    n = next((i for i, (a, b) in enumerate(zip(expected, got)) if a != b), min(len(expected), len(got)))
    line = expected[:n].count(b"\n") + 1
    return f"line {line}, byte {n}"


def open_artifact(path: str | Path, other_versions: bool = False) -> Trusted:
    """Load ``path`` (hash and format checks), regenerate every file from its arrays and
    compare byte for byte. Any difference is a tampered artifact (BadArtifact, exit 1); an
    artifact of another hcexport version is refused with what to do (BadInput, exit 2).

    ``other_versions`` (for ``compile ARTIFACT``, which only reads the arrays) accepts an older
    artifact on its hash checks alone; its files are then not regenerated, and its C must
    never be built: the result has no C.
    """
    art = artifact.load(Path(path))
    version = art.manifest["hcexport_version"]
    if version != __version__ and other_versions:
        return Trusted(art.policy, {}, None, art.path)
    if version != __version__:
        raise BadInput(f"{art.path}: was written by hcexport {version}; this is hcexport {__version__}, which "
                       "checks an artifact by regenerating it and so reads only its own; recompile it with "
                       f"`hcexport compile {art.path} -o NEW` or check it with hcexport {version}")
    name = _c_name(art)
    tanh = art.manifest["c"].get("tanh") if name and art.quant is None else "builtin"
    if name is None and art.quant is not None:
        raise BadArtifact(f"{art.path / artifact.MANIFEST}: an int8 artifact must name its C ('c')")
    if tanh not in cgen.TANH:
        raise BadArtifact(f"{art.path / artifact.MANIFEST}: 'c.tanh' is {str(tanh)[:20]!r}; expected one of {list(cgen.TANH)}")
    packages = art.manifest["c"].get("packages", False) if name else False
    if packages is not True and packages is not False:
        raise BadArtifact(f"{art.path / artifact.MANIFEST}: 'c.packages' is {str(packages)[:20]!r}; expected true or false")
    fma = art.manifest["c"].get("fma", False) if name else False
    if fma is not True and fma is not False:
        raise BadArtifact(f"{art.path / artifact.MANIFEST}: 'c.fma' is {str(fma)[:20]!r}; expected true or false")
    # the range guard is the float policy's (the manifest's), applied by the integer controller too
    quant = guarded(art.quant, art.policy) if art.quant is not None else None
    try:
        expected = render_files(art.policy, "c" if name else "onnx", name or DEFAULT_NAME,
                                opset=art.manifest["onnx_opset"], tanh=tanh, quant=quant, packages=packages, fma=fma)
    except BadInput as e:
        raise BadArtifact(f"{art.path}: its arrays cannot be compiled again ({e})") from None
    got = art.files
    if set(expected) != set(got):
        missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
        raise BadArtifact(f"{art.path}: holds files {sorted(got)}; hcexport writes {sorted(expected)} for it "
                          f"(missing {missing}, unexpected {extra})")
    # The C first (the most telling), the manifest last (it hashes the others).
    for file_name in sorted(expected, key=lambda f: (f == artifact.MANIFEST, not f.endswith(".h"), f)):
        if expected[file_name] != got[file_name]:
            raise BadArtifact(f"{art.path / file_name}: differs from what hcexport {__version__} generates from "
                              f"the artifact's arrays (first at {_where(expected[file_name], got[file_name])}); "
                              "the artifact was changed after compile; nothing of it was built or loaded")
    return Trusted(art.policy, dict(got), name, art.path, quant, fma)


def write_c(trusted: Trusted, workdir: Path, float_c: bool = False) -> Path:
    """Write the checked C files into a new private folder under ``workdir``; return it.
    ``float_c``: the float C (NAME.h, hc_runtime.h, NAME_selftest.h) of the checked float arrays,
    generated here: what an int8 artifact's float backend builds (its own NAME.h is the
    fixed-point one)."""
    if trusted.c_name is None:
        where = trusted.source or "the policy"
        raise BadInput(f"artifact {where} holds no C; compile it with --target c")
    if float_c:
        files = {n: t.encode("ascii") for n, t in cgen.render(trusted.policy, trusted.c_name, "builtin").items()}
        files[CNames(trusted.c_name).selftest_header] = ondevice.render(trusted.policy, trusted.c_name).encode("ascii")
    else:
        files = trusted.files
    Path(workdir).mkdir(parents=True, exist_ok=True)
    c_dir = Path(tempfile.mkdtemp(prefix="c-", dir=workdir))  # mode 0700
    for file_name, data in files.items():
        if file_name.endswith(".h"):
            with open(c_dir / file_name, "xb") as f:
                f.write(data)
    return c_dir


def make_backend(name: str, trusted: Trusted, workdir: Path, ckpt=None) -> Policy:
    """The one backend factory: torch (needs the checkpoint ``ckpt``), the numpy float64
    reference, onnxruntime on the checked gate.onnx bytes, the checked C built in a private
    folder under ``workdir`` (of an int8 artifact, "c" is the float C of its checked arrays and
    "c-int8" its fixed-point header), or "pil:BOARD": that C built for an emulated board and run there
    (hcexport.targets.firmware.pil; close() it to end qemu)."""
    if name == "torch":
        if trusted.policy.tree is not None:
            raise BadInput(f"{trusted.source or 'the policy'} is tree-gated: torch runs the neural actor it was distilled "
                           "from; use the backends numpy, onnx and c (verify reports the fidelity to the neural gate)")
        if ckpt is None:
            raise BadInput(f"{trusted.source}: an artifact holds no torch actor; use --backend onnx or c")
        return TorchPolicy(ckpt)
    if name == "numpy":
        return NumpyPolicy(trusted.policy)
    if name == "onnx":
        return OnnxPolicy(trusted.files[artifact.GATE], trusted.policy)
    if name in ("numpy-int8", "c-int8"):
        qp = trusted.quant
        if qp is None:
            raise BadInput(f"backend {name!r} runs the int8 controller; {trusted.source or 'the policy'} is float32: "
                           "compile it with --precision int8")
        if name == "numpy-int8":
            return QuantNumpyPolicy(qp)
        c_dir = write_c(trusted, Path(workdir))
        assert trusted.c_name is not None
        return QuantCPolicy.build(c_dir, trusted.c_name, qp.obs_dim, qp.act_dim, qp.num_subpolicies, qp.logit_scale,
                                  c_dir / "build")
    if trusted.quant is not None and name.startswith(pil.PREFIX):
        # the checked fixed-point header (and its int8 self-test) on the board, paired with the
        # host's c-int8 built from the same bytes: every board step must equal it bit for bit
        qp = trusted.quant
        assert trusted.c_name is not None
        c_dir = write_c(trusted, Path(workdir))
        return pil.PilPolicy.build(boards.board(pil.pil_board(name)), c_dir, trusted.c_name, qp.obs_dim, qp.act_dim,
                                   qp.num_subpolicies, c_dir / "pil", logit_scale=qp.logit_scale)
    if name == "c":
        c_dir = write_c(trusted, Path(workdir), float_c=trusted.quant is not None)
        p = trusted.policy
        assert trusted.c_name is not None
        return CPolicy.build(c_dir, trusted.c_name, p.obs_dim, p.act_dim, p.num_subpolicies, c_dir / "build")
    if name.startswith(pil.PREFIX):
        board = boards.board(pil.pil_board(name))
        c_dir = write_c(trusted, Path(workdir))
        p = trusted.policy
        assert trusted.c_name is not None
        return pil.PilPolicy.build(board, c_dir, trusted.c_name, p.obs_dim, p.act_dim, p.num_subpolicies,
                                   c_dir / "pil")
    raise BadInput(f"unknown backend {name!r}; expected one of {', '.join(BACKENDS)} or {pil.PREFIX}BOARD")


def run_selftest(trusted: Trusted, workdir: Path, compiler: str | None = None) -> dict:
    """Build NAME_selftest.h (from the checked bytes; for an int8 artifact, the float C's,
    generated from its checked float arrays) into an executable and run it in a subprocess.
    Returns {"header", "compiler", "flags", "vectors", "failed", "first_failure"}."""
    c_dir = write_c(trusted, Path(workdir), float_c=trusted.quant is not None)
    assert trusted.c_name is not None
    names = CNames(trusted.c_name)
    main = c_dir / names.selftest_main
    main.write_text(cgen.render_template("selftest_main.c.j2", name=names.prefix, NAME=names.macro), encoding="ascii")
    exe = c_dir / names.selftest_executable
    cmd = compiler_command(compiler)
    run_compiler([*cmd, *SELFTEST_FLAGS, "-I", str(c_dir), str(main), "-o", str(exe), "-lm"])
    try:
        proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=SELFTEST_TIMEOUT_S,
                              check=False, env={"PATH": os.environ.get("PATH", "")})
    except subprocess.TimeoutExpired:
        raise CompileError(f"the self-test of {names.selftest_header} ran over {SELFTEST_TIMEOUT_S} s") from None
    words = proc.stdout.split()
    if len(words) != 4 or words[0] != "hcexport-selftest" or proc.returncode not in (0, 1):
        raise CompileError(f"the self-test of {names.selftest_header} crashed or printed no result "
                           f"(exit {proc.returncode})")
    count, failed, first = (int(w) for w in words[1:])
    return {"header": names.selftest_header, "compiler": " ".join(cmd), "flags": list(SELFTEST_FLAGS),
            "vectors": count, "failed": failed, "first_failure": first if failed else None}


@dataclass(frozen=True)
class Source:
    """What a command was pointed at: a checkpoint file or an artifact folder."""

    path: Path
    kind: str
    """"checkpoint" or "artifact"."""
    policy: PiecewiseLinearPolicy
    ckpt: checkpoint.Checkpoint | None = None
    art: Trusted | None = None


def open_source(path: str | Path, other_versions: bool = False) -> Source:
    """The one reader of a command's input: a folder is an artifact (``open_artifact``: every file
    regenerated and compared), anything else a checkpoint (read once, scanned, weights-only)."""
    path = Path(path)
    if path.is_dir():
        art = open_artifact(path, other_versions=other_versions)
        return Source(path, "artifact", art.policy, art=art)
    ckpt = checkpoint.load(path)
    return Source(path, "checkpoint", checkpoint.to_policy(ckpt), ckpt=ckpt)
