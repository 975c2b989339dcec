"""The frozen artifact of ``hcexport compile``: its files' bytes, and reading it back without
trusting it. (hcexport.targets.render.render_files assembles every file in memory from these;
hcexport.commands.compile writes them.)

    DIR/gate.onnx           the gate (hcexport.formats.onnx_gate), self-contained
    DIR/coefficients.npy    float32 [d_G, act_dim, obs_dim], the folded sub-policy maps
    DIR/bias.npy            float32 [act_dim], shared by every sub-policy
    DIR/...                 any other file the caller adds (the generated C)
    DIR/manifest.json       written last: dimensions, names, bounds, stats, and the sha256 of
                            every other file in DIR

Arrays go through ``np.save(allow_pickle=False)`` and ONNX raw data, and the bounds through
JSON doubles that hold float32 values exactly, so a loaded policy is bit-for-bit the one that
was written (``policies_identical``).

``load`` reads each file's bytes once, checks their hash and parses those same bytes, so a
file cannot change between its check and its use. It refuses symlinks, files missing from the
manifest or not listed in it, names that are not plain file names, external ONNX data, pickled
or non-float32 arrays and any inconsistency between the files and the manifest.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hcexport import __version__
from hcexport.errors import BadArtifact, BadInput
from hcexport.formats.onnx_gate import ONNX_OPSET, TIE_RULE, model_bytes, read_gate, refuse_external_data
from hcexport.policy import ACTION_FORMULA, VERSION_RE, PiecewiseLinearPolicy, TaskContract, safe_action_problem
from hcexport.quant import scheme
from hcexport.quant.scheme import QuantizedPolicy, QuantLayer
from hcexport.sensors import FeatureRanges, SensorContract
from hcexport.tree import RULE, TreeGate

FORMAT = "hcexport-artifact/1"
MANIFEST = "manifest.json"
GATE, COEFFICIENTS, BIAS = "gate.onnx", "coefficients.npy", "bias.npy"
MAX_FILE_BYTES = 256 * 1024 * 1024
REQUIRED_KEYS = ("format", "hcexport_version", "source_sha256", "env", "obs_dim", "act_dim",
                 "num_subpolicies", "observation_keys", "feature_names", "action_names",
                 "action_low", "action_high", "gate", "onnx_opset", "stats", "action_formula",
                 "files")
OPTIONAL_KEYS = ("c", "provenance", "safe_action", "sensor_contract", "observation_ranges", "range_guard",
                 "precision", "quant", "tree")
TREE, NEURAL_GATE = "tree.json", "neural_gate.onnx"
"""A tree-gated artifact ("gate": "tree", from `hcexport distill`): tree.json holds the tree's
node arrays (thresholds as JSON doubles that are float32 values), gate.onnx the tree as
onnxruntime runs it (hcexport.formats.onnx_tree, regenerated from tree.json and compared on
reading), and neural_gate.onnx the neural gate it was distilled from (the Gemm chain of
hcexport.formats.onnx_gate): not deployed, kept so verify and explain measure the tree's fidelity."""
TREE_FORMAT = "hcexport-tree/1"
QUANT = "quant.json"
"""--precision int8: the integer controller's tensors (hcexport.quant.scheme.QuantizedPolicy), exact
integers and the float64 / float32 scales as JSON numbers with round-trip precision."""
QUANT_FORMAT = "hcexport-quant/2"
PRECISIONS = ("float32",) + scheme.PRECISIONS
"""The manifest's "precision": absent or "float32" is the float artifact; "int8" adds quant.json
and its C is the fixed-point header (hcexport.targets.c_fixed)."""
RANGE_GUARDS = ("off", "safe")
"""--range-guard: "safe" makes NAME_act answer an observation outside the training ranges with
the safe action and NAME_ERR_OUT_OF_RANGE."""


@dataclass(frozen=True)
class Artifact:
    path: Path
    manifest: dict
    policy: PiecewiseLinearPolicy
    files: dict[str, bytes] = field(default_factory=dict, repr=False, compare=False)
    """The bytes of every file, manifest.json included, exactly as they were checked: use
    these, never the folder, after ``load`` returned."""
    quant: QuantizedPolicy | None = None
    """The integer controller of a --precision int8 artifact (quant.json), else None."""


# ----------------------------------------------------------------------------- writing

def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    # Little-endian float32 on every host, so the file (and its hash) is the same everywhere.
    np.save(buf, np.ascontiguousarray(a, dtype="<f4"), allow_pickle=False)
    return buf.getvalue()


def array_files(policy: PiecewiseLinearPolicy, opset: int = ONNX_OPSET) -> dict[str, bytes]:
    """The bytes of gate.onnx, coefficients.npy and bias.npy (and, for a tree gate, tree.json
    and neural_gate.onnx)."""
    if policy.tree is not None:
        from hcexport.formats import onnx_tree  # here: an MLP artifact is written without onnx

        return {GATE: onnx_tree.model_bytes(policy, opset), TREE: tree_bytes(policy.tree, policy.feature_names),
                NEURAL_GATE: model_bytes(policy.neural(), opset),
                COEFFICIENTS: _npy_bytes(policy.coefficients), BIAS: _npy_bytes(policy.bias)}
    return {GATE: model_bytes(policy, opset), COEFFICIENTS: _npy_bytes(policy.coefficients),
            BIAS: _npy_bytes(policy.bias)}


def tree_bytes(tree: TreeGate, feature_names: tuple[str, ...]) -> bytes:
    """tree.json: the node arrays and the features they read."""
    d = {"format": TREE_FORMAT, "feature_names": list(feature_names), "nodes": tree.to_dict()}
    return (json.dumps(d, separators=(",", ":"), allow_nan=False, ensure_ascii=True) + "\n").encode("ascii")


def tree_entry(policy: PiecewiseLinearPolicy) -> dict:
    """The manifest's "tree" object: the tree's shape and rule, and the neural gate kept beside it."""
    assert policy.tree is not None
    t = policy.tree
    return {"file": TREE, "depth": t.depth, "leaves": t.leaves, "splits": t.splits, "rule": RULE,
            "onnx": "ai.onnx.ml TreeEnsembleClassifier (BRANCH_LEQ, float32 thresholds), non-finite rows -1",
            "neural_gate": {"file": NEURAL_GATE, **_gate_entry(policy.gate_hidden)}}


def quant_bytes(qp: QuantizedPolicy) -> bytes:
    """quant.json: every tensor of the integer controller (its calibration record is the
    manifest's, not this file's)."""
    def ints(a: np.ndarray) -> list:
        return np.asarray(a).astype(np.int64).tolist()

    def floats(a: np.ndarray) -> list:
        return np.asarray(a).astype(np.float64).tolist()  # float32 -> double exact; JSON round-trips doubles

    d = {
        "format": QUANT_FORMAT, "precision": qp.precision, "obs_shift": ints(qp.obs_shift),
        "layers": [{"weight": ints(q.weight), "bias": ints(q.bias), "multiplier": ints(q.multiplier),
                    "shift": ints(q.shift), "relu": q.relu, "acc_scale": floats(q.acc_scale),
                    "out_scale": floats(q.out_scale)} for q in qp.layers],
        "coefficients": ints(qp.coefficients), "bias": ints(qp.bias), "pre_frac": qp.pre_frac,
        "tanh": ints(qp.tanh), "action_mid": floats(qp.action_mid), "action_scale": floats(qp.action_scale),
        "safe_action": floats(qp.safe_action), "safe_action_q": ints(qp.safe_action_q),
    }
    return (json.dumps(d, separators=(",", ":"), allow_nan=False, ensure_ascii=True) + "\n").encode("ascii")


def quant_entry(qp: QuantizedPolicy) -> dict:
    """The manifest's "quant" object: what the integers mean and how calibration chose them."""
    return {"file": QUANT, "pre_frac": qp.pre_frac, "logit_scale": qp.logit_scale,
            "calibration": _jsonable(qp.calibration)}


def manifest_bytes(policy: PiecewiseLinearPolicy, files: dict[str, bytes], opset: int = ONNX_OPSET,
                   c: dict | None = None, quant: QuantizedPolicy | None = None) -> bytes:
    """manifest.json for ``policy`` and the other files' bytes ({file name: bytes}); ``quant``:
    the integer controller of a --precision int8 artifact."""
    hashes = {name: hashlib.sha256(data).hexdigest() for name, data in files.items() if name != MANIFEST}
    for name in hashes:
        _check_name(name, Path(MANIFEST))
    m = manifest_dict(policy, hashes, opset, c)
    if quant is not None:
        m["precision"] = quant.precision
        m["quant"] = quant_entry(quant)
    return (json.dumps(m, indent=2, allow_nan=False, ensure_ascii=True) + "\n").encode("ascii")


def _stats(policy: PiecewiseLinearPolicy) -> dict:
    return {"macs_per_step": policy.macs_per_step, "weight_bytes": policy.weight_bytes,
            "scratch_bytes": policy.scratch_bytes, "gate_parameters": policy.gate_parameter_count}


def _gate_entry(hidden: tuple[int, ...] | list[int]) -> dict:
    return {"hidden": list(hidden), "activation": "relu", "tie_rule": TIE_RULE}


def _jsonable(x: Any) -> Any:
    """Provenance is informational: keep what JSON can hold, write the rest as text."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    if x is None or isinstance(x, (str, bool, int, float)):
        return x
    return str(x)


def manifest_dict(policy: PiecewiseLinearPolicy, files: dict[str, str], opset: int = ONNX_OPSET,
                  c: dict | None = None) -> dict:
    """The manifest for ``policy`` with the given {file name: sha256}."""
    m = {
        "format": FORMAT,
        "hcexport_version": __version__,
        "source_sha256": policy.source_sha256,
        "env": policy.env,
        "obs_dim": policy.obs_dim,
        "act_dim": policy.act_dim,
        "num_subpolicies": policy.num_subpolicies,
        "observation_keys": list(policy.observation_keys),
        "feature_names": list(policy.feature_names),
        "action_names": list(policy.action_names),
        # float32 -> double is exact, and JSON writes doubles with round-trip precision.
        "action_low": [float(v) for v in policy.action_low],
        "action_high": [float(v) for v in policy.action_high],
        "safe_action": [float(v) for v in policy.safe_action],
        "sensor_contract": None if policy.sensors is None else policy.sensors.to_dict(),
        "observation_ranges": None if policy.ranges is None else policy.ranges.to_dict(),
        "range_guard": RANGE_GUARDS[policy.range_guard],
        "gate": "tree" if policy.tree is not None else _gate_entry(policy.gate_hidden),
        "onnx_opset": opset,
        "stats": _stats(policy),
        "action_formula": ACTION_FORMULA,
        "files": dict(sorted(files.items())),
    }
    if policy.tree is not None:
        m["tree"] = tree_entry(policy)
    if c is not None:
        m["c"] = c
    if policy.provenance:
        m["provenance"] = _jsonable(policy.provenance)
    return m


MAX_MANIFEST_NESTING = 80
"""Deepest nesting in manifest.json: a checkpoint's training data (64 deep at most) sits
two levels down, under provenance."""


# ----------------------------------------------------------------------------- reading

def _check_name(name: object, where: Path) -> None:
    """A file name in ``files`` must name a file directly inside the artifact folder."""
    if not isinstance(name, str) or not name or name in (".", "..", MANIFEST) or \
            any(c in name for c in "/\\\0") or not name.isprintable():
        raise BadArtifact(f"{where}: file name {name!r} is not a plain file name inside the artifact")


def _read_regular(path: Path, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of a regular, non-symlinked file (O_NOFOLLOW closes the lstat/open race)."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise BadArtifact(f"{path}: missing") from None
    if stat.S_ISLNK(st.st_mode):
        raise BadArtifact(f"{path}: is a symlink; artifact files must be regular files")
    if not stat.S_ISREG(st.st_mode):
        raise BadArtifact(f"{path}: is not a regular file")
    if st.st_size > limit:
        raise BadArtifact(f"{path}: is {st.st_size} bytes; at most {limit} expected")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as e:
        raise BadArtifact(f"{path}: cannot be read ({e.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        return f.read(limit + 1)


def _nesting(value: Any, limit: int) -> bool:
    """Whether ``value`` nests lists and dicts deeper than ``limit`` (walked without recursion)."""
    todo = [(value, 0)]
    while todo:
        v, depth = todo.pop()
        if depth > limit:
            return True
        if isinstance(v, dict):
            todo.extend((x, depth + 1) for x in v.values())
        elif isinstance(v, list):
            todo.extend((x, depth + 1) for x in v)
    return False


def _read_manifest(d: Path) -> tuple[dict, bytes]:
    """(manifest, its bytes). A folder whose manifest is not an hcexport manifest at all is bad
    input (BadInput, exit 2); one that is, but is inconsistent, is a broken artifact."""
    path = d / MANIFEST
    if not os.path.lexists(path):
        raise BadInput(f"{d}: is not an hcexport artifact (no manifest.json); expected a folder written by "
                       "`hcexport compile`")
    try:
        raw = _read_regular(path, 16 * 1024 * 1024)
    except BadArtifact as e:
        raise BadInput(f"{e}; expected an hcexport artifact's manifest") from None

    def no_constants(c: str) -> None:
        raise ValueError(f"{c} is not JSON")

    try:
        m = json.loads(raw.decode("utf-8"), parse_constant=no_constants)
    except RecursionError:
        raise BadInput(f"{path}: is nested too deeply to be an hcexport manifest") from None
    except (UnicodeDecodeError, ValueError) as e:
        raise BadInput(f"{path}: is not valid JSON ({str(e)[:120]}); expected an hcexport manifest") from None
    if not isinstance(m, dict):
        raise BadInput(f"{path}: holds a JSON {type(m).__name__}; expected an hcexport manifest (an object)")
    if "format" not in m:
        raise BadInput(f"{path}: has no 'format' key; expected format {FORMAT!r}")
    if m["format"] != FORMAT:
        fmt = m["format"] if isinstance(m["format"], str) else type(m["format"]).__name__
        raise BadInput(f"{path}: format is {fmt[:60]!r}; hcexport {__version__} reads {FORMAT!r} only")
    if _nesting(m, MAX_MANIFEST_NESTING):
        raise BadArtifact(f"{path}: is nested more than {MAX_MANIFEST_NESTING} deep; hcexport never writes that")
    missing = [k for k in REQUIRED_KEYS if k not in m]
    unknown = sorted(str(k)[:40] for k in set(m) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if missing or unknown:
        raise BadArtifact(f"{path}: missing keys {missing}, unknown keys {unknown[:8]}")
    return m, raw


def _read_files(d: Path, m: dict) -> dict[str, bytes]:
    """Check the folder holds exactly the listed files, with their hashes; return their bytes."""
    mpath = d / MANIFEST
    files = m["files"]
    if not isinstance(files, dict):
        raise BadArtifact(f"{mpath}: 'files' is not an object of file name to sha256")
    for name, digest in files.items():
        _check_name(name, mpath)
        if not (isinstance(digest, str) and len(digest) == 64 and
                all(ch in "0123456789abcdef" for ch in digest)):
            raise BadArtifact(f"{mpath}: sha256 of {name!r} is {digest!r}; expected 64 hex digits")
    for name in (GATE, COEFFICIENTS, BIAS):
        if name not in files:
            raise BadArtifact(f"{mpath}: 'files' does not list {name}")
    present = {p.name for p in d.iterdir()} - {MANIFEST}
    extra = sorted(present - set(files))
    if extra:
        raise BadArtifact(f"{d / extra[0]}: is not listed in manifest.json; refusing an artifact "
                          "with unlisted files")
    out = {}
    for name, digest in files.items():
        data = _read_regular(d / name)
        got = hashlib.sha256(data).hexdigest()
        if got != digest:
            raise BadArtifact(f"{d / name}: sha256 is {got[:16]}... but manifest.json lists "
                              f"{digest[:16]}...; the file was changed")
        out[name] = data
    return out


def _load_npy(path: Path, data: bytes, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise BadArtifact(f"{path}: is not a plain .npy array ({e})") from None
    if not isinstance(a, np.ndarray) or a.dtype != np.dtype("<f4"):
        raise BadArtifact(f"{path}: dtype is {getattr(a, 'dtype', type(a).__name__)}; "
                          "expected little-endian float32")
    if a.shape != shape:
        raise BadArtifact(f"{path}: shape is {a.shape}; manifest.json says {shape}")
    return a


def _load_gate(path: Path, data: bytes, opset: int):
    import onnx  # here, not at the top: compile writes gate.onnx without it (onnx_gate.model_bytes)
    from google.protobuf.message import DecodeError

    try:
        model = onnx.load_model_from_string(data)
    except (DecodeError, ValueError) as e:
        raise BadArtifact(f"{path}: is not an ONNX model ({e})") from None
    # Before the checker, which must never be pointed at a path taken from the file.
    refuse_external_data(model, str(path))
    try:
        onnx.checker.check_model(model, full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as e:
        raise BadArtifact(f"{path}: fails the ONNX checker ({str(e).splitlines()[0]})") from None
    opsets = {(o.domain or "ai.onnx"): o.version for o in model.opset_import}
    if opsets != {"ai.onnx": opset}:
        raise BadArtifact(f"{path}: imports opsets {opsets}; manifest.json says {opset}")
    return model, read_gate(model, str(path))


def _expect(cond: bool, path: Path, what: str) -> None:
    if not cond:
        raise BadArtifact(f"{path}: {what}")


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 1


def _safe_action(m: dict, task: TaskContract, path: Path) -> np.ndarray | None:
    """The manifest's safe action (float32 values, inside the range), or None when it has none."""
    if "safe_action" not in m:
        return None
    v = m["safe_action"]
    _expect(isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v),
            path, "'safe_action' must be a list of numbers")
    with np.errstate(over="ignore"):
        _expect(all(float(np.float32(x)) == x for x in v), path, "'safe_action' holds a value that is not a float32")
    problem = safe_action_problem(v, task.action_low, task.action_high)
    _expect(problem is None, path, str(problem))
    return np.asarray(v, np.float32)


def _contract(m: dict, n: int, a: int, path: Path) -> tuple[SensorContract | None, FeatureRanges | None, bool]:
    """The manifest's sensor contract, ranges and range guard (each absent or null: none, off)."""
    try:
        sensors = m.get("sensor_contract")
        sensors = None if sensors is None else SensorContract.read(sensors, "sensor_contract", n, a)
        ranges = m.get("observation_ranges")
        ranges = None if ranges is None else FeatureRanges.read(ranges, "observation_ranges", n, exact_float32=True)
    except BadInput as e:
        raise BadArtifact(f"{path}: {e}") from None
    guard = m.get("range_guard", "off")
    _expect(guard in RANGE_GUARDS, path, f"'range_guard' is {str(guard)[:20]!r}; expected one of {list(RANGE_GUARDS)}")
    return sensors, ranges, guard == "safe"


def load(dir: Path) -> Artifact:
    """Read and check an artifact folder; its policy is bit-for-bit the one that was written."""
    d = Path(dir)
    if not d.exists():
        raise BadInput(f"{d}: artifact folder does not exist")
    if not d.is_dir():
        raise BadInput(f"{d}: is not a folder; expected an artifact folder")
    m, raw = _read_manifest(d)
    mp = d / MANIFEST
    files = _read_files(d, m)
    for key in ("obs_dim", "act_dim", "num_subpolicies", "onnx_opset"):
        _expect(_is_int(m[key]), mp, f"{key!r} is {m[key]!r}; expected a positive integer")
    n, a, k = m["obs_dim"], m["act_dim"], m["num_subpolicies"]
    for key in ("env", "source_sha256", "hcexport_version", "action_formula"):
        _expect(isinstance(m[key], str), mp, f"{key!r} is not a string")
    _expect(VERSION_RE.fullmatch(m["hcexport_version"]) is not None, mp,
            f"'hcexport_version' is {m['hcexport_version'][:40]!r}; expected a version string like {__version__!r}")
    _expect(m["action_formula"] == ACTION_FORMULA, mp,
            f"action formula is {m['action_formula']!r}; expected {ACTION_FORMULA!r}")
    _expect(isinstance(m.get("c", {}), dict), mp, f"'c' is {m.get('c')!r}; expected an object")
    _expect(isinstance(m.get("provenance", {}), dict), mp, "'provenance' is not an object")
    is_tree = m["gate"] == "tree"
    _expect(is_tree == ("tree" in m), mp, "'gate' is 'tree' exactly when the manifest has a 'tree' object")
    gate_file = NEURAL_GATE if is_tree else GATE
    if is_tree:
        entry = m["tree"]
        _expect(isinstance(entry, dict) and entry.get("file") == TREE and TREE in files and NEURAL_GATE in files, mp,
                f"a tree-gated artifact lists {TREE} and {NEURAL_GATE} and its 'tree' object names {TREE}")
    model, gate = _load_gate(d / gate_file, files[gate_file], m["onnx_opset"])
    props = {p.key: p.value for p in model.metadata_props}
    for key in ("source_sha256", "env"):
        _expect(props.get(key) == m[key], d / gate_file,
                f"metadata {key} is {props.get(key)!r}; manifest.json says {m[key]!r}")
    hidden = [layer.out_dim for layer in gate[:-1]]
    if not is_tree:
        _expect(m["gate"] == _gate_entry(hidden), mp,
                f"'gate' is {str(m['gate'])[:200]!r}; gate.onnx holds {_gate_entry(hidden)!r}")
    _expect(gate[0].in_dim == n and gate[-1].out_dim == k, d / gate_file,
            f"maps {gate[0].in_dim} inputs to {gate[-1].out_dim} logits; manifest.json says "
            f"obs_dim {n} and num_subpolicies {k}")
    try:
        task = TaskContract.read(m, "", n, a, exact_float32=True)
    except BadInput as e:
        raise BadArtifact(f"{mp}: {e}") from None
    sensors, ranges, guard = _contract(m, n, a, mp)
    try:
        policy = PiecewiseLinearPolicy(
            task=task,
            gate=gate,
            coefficients=_load_npy(d / COEFFICIENTS, files[COEFFICIENTS], (k, a, n)),
            bias=_load_npy(d / BIAS, files[BIAS], (a,)),
            source_sha256=m["source_sha256"],
            provenance=m.get("provenance") or {},
            chosen_safe_action=_safe_action(m, task, mp),
            sensors=sensors,
            ranges=ranges,
            range_guard=guard,
            tree=_read_tree(d, files[TREE], task) if is_tree else None,
        )
    except BadArtifact:
        raise
    except BadInput as e:  # e.g. a NaN weight: the artifact is wrong, not the user's flags
        raise BadArtifact(f"{d}: {e}") from None
    _expect(m["stats"] == _stats(policy), mp,
            f"'stats' is {m['stats']!r}; the arrays give {_stats(policy)!r}")
    if is_tree:
        _expect(m["tree"] == tree_entry(policy), mp, f"'tree' is {str(m['tree'])[:200]!r}; tree.json and "
                f"{NEURAL_GATE} give {tree_entry(policy)!r}")
        _check_tree_onnx(d / GATE, files[GATE], policy, m["onnx_opset"])
    quant = _precision(m, files, policy, d)
    return Artifact(path=d, manifest=m, policy=policy, files={**files, MANIFEST: raw}, quant=quant)


def _read_tree(d: Path, data: bytes, task: TaskContract) -> TreeGate:
    """tree.json's bytes, checked: its format, the features it reads (the manifest's), a proper tree."""
    path = d / TREE
    try:
        t = json.loads(data.decode("ascii"), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise BadArtifact(f"{path}: is not ASCII JSON ({str(e)[:80]})") from None
    _expect(isinstance(t, dict) and set(t) == {"format", "feature_names", "nodes"}, path,
            "must be an object of exactly format, feature_names and nodes")
    _expect(t["format"] == TREE_FORMAT, path, f"format is {str(t['format'])[:40]!r}; expected {TREE_FORMAT!r}")
    _expect(isinstance(t["feature_names"], list) and tuple(t["feature_names"]) == task.feature_names, path,
            "its feature_names are not the manifest's: the tree does not read this policy's features")
    try:
        return TreeGate.read(t["nodes"], "nodes")
    except BadInput as e:
        raise BadArtifact(f"{path}: {e}") from None


def _check_tree_onnx(path: Path, data: bytes, policy: PiecewiseLinearPolicy, opset: int) -> None:
    """gate.onnx of a tree-gated artifact must be exactly the graph of its tree.json (self-contained,
    checked before anything else reads it)."""
    import onnx
    from google.protobuf.message import DecodeError

    from hcexport.formats import onnx_tree

    try:
        model = onnx.load_model_from_string(data)
    except (DecodeError, ValueError) as e:
        raise BadArtifact(f"{path}: is not an ONNX model ({e})") from None
    refuse_external_data(model, str(path))
    try:
        expected = onnx_tree.model_bytes(policy, opset)
    except BadInput as e:
        raise BadArtifact(f"{path}: cannot be written again from {TREE} ({e})") from None
    _expect(data == expected, path, f"is not the tree of {TREE} as hcexport writes it; the artifact was changed")


_INT_RANGES: dict[Any, tuple[int, int]] = {np.int8: (-128, 127), np.int16: (-32768, 32767), np.int32: (-(2**31), 2**31 - 1),
               np.int64: (-(2**63), 2**63 - 1)}


def _q_ints(v: Any, dtype: Any, ndim: int, where: str) -> np.ndarray:
    """A JSON array of integers (nested ``ndim`` deep, rectangular) inside ``dtype``'s range."""
    def flat(x: Any, depth: int) -> list:
        if depth == 0:
            if not isinstance(x, int) or isinstance(x, bool):
                raise BadArtifact(f"{where}: holds {str(x)[:20]!r}; expected integers")
            return [x]
        if not isinstance(x, list):
            raise BadArtifact(f"{where}: is not a {ndim}-deep array of integers")
        return [y for e in x for y in flat(e, depth - 1)]
    values = flat(v, ndim)
    lo, hi = _INT_RANGES[dtype]
    if any(not lo <= x <= hi for x in values):
        raise BadArtifact(f"{where}: holds a value outside {np.dtype(dtype).name}")
    try:
        a: np.ndarray = np.array(v, dtype=dtype)
    except ValueError:
        raise BadArtifact(f"{where}: is not rectangular") from None
    if a.ndim != ndim or a.size != len(values):
        raise BadArtifact(f"{where}: is not rectangular")
    return a


def _q_floats(v: Any, where: str, float32: bool) -> np.ndarray:
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise BadArtifact(f"{where}: is not an array of numbers")
    a = np.array(v, np.float64)
    if not np.isfinite(a).all():
        raise BadArtifact(f"{where}: holds a non-finite number")
    if float32:
        with np.errstate(over="ignore"):
            if not (a.astype(np.float32).astype(np.float64) == a).all():
                raise BadArtifact(f"{where}: holds a value that is not a float32")
        return a.astype(np.float32)
    return a


def read_quant(data: bytes, entry: Any, policy: PiecewiseLinearPolicy, where: Path) -> QuantizedPolicy:
    """quant.json's bytes and the manifest's "quant" object, checked (types, ranges, shapes, and
    the scheme's own proofs in QuantizedPolicy): the integer controller. Any fault: BadArtifact."""
    mp = where / MANIFEST
    qpath = where / QUANT
    _expect(isinstance(entry, dict) and set(entry) == {"file", "pre_frac", "logit_scale", "calibration"}, mp,
            "'quant' must be an object of file, pre_frac, logit_scale and calibration")
    _expect(entry["file"] == QUANT, mp, f"'quant.file' is {str(entry['file'])[:40]!r}; expected {QUANT!r}")
    _expect(isinstance(entry["calibration"], dict), mp, "'quant.calibration' is not an object")
    try:
        d = json.loads(data.decode("ascii"), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise BadArtifact(f"{qpath}: is not ASCII JSON ({str(e)[:80]})") from None
    keys = {"format", "precision", "obs_shift", "layers", "coefficients", "bias", "pre_frac", "tanh",
            "action_mid", "action_scale", "safe_action", "safe_action_q"}
    _expect(isinstance(d, dict) and set(d) == keys, qpath, f"must be an object of exactly {sorted(keys)}")
    _expect(d["format"] == QUANT_FORMAT, qpath, f"format is {str(d['format'])[:40]!r}; expected {QUANT_FORMAT!r}")
    _expect(isinstance(d["layers"], list) and len(d["layers"]) == len(policy.gate), qpath,
            f"'layers' must list {len(policy.gate)} layers, as gate.onnx has")
    pre_frac = d["pre_frac"]
    _expect(isinstance(pre_frac, int) and not isinstance(pre_frac, bool), qpath, "'pre_frac' is not an integer")
    layer_keys = {"weight", "bias", "multiplier", "shift", "relu", "acc_scale", "out_scale"}
    try:
        layers = []
        for i, ld in enumerate(d["layers"]):
            w = f"{qpath}: layers[{i}]"
            _expect(isinstance(ld, dict) and set(ld) == layer_keys and isinstance(ld["relu"], bool), qpath,
                    f"layers[{i}] must be an object of exactly {sorted(layer_keys)}")
            layers.append(QuantLayer(
                weight=_q_ints(ld["weight"], np.int8, 2, f"{w}.weight"), bias=_q_ints(ld["bias"], np.int32, 1, f"{w}.bias"),
                multiplier=_q_ints(ld["multiplier"], np.int32, 1, f"{w}.multiplier"),
                shift=_q_ints(ld["shift"], np.int8, 1, f"{w}.shift"), relu=ld["relu"],
                acc_scale=_q_floats(ld["acc_scale"], f"{w}.acc_scale", False),
                out_scale=_q_floats(ld["out_scale"], f"{w}.out_scale", False)))
        qp = QuantizedPolicy(
            precision=d["precision"] if isinstance(d["precision"], str) else "?",
            obs_shift=_q_ints(d["obs_shift"], np.int32, 1, f"{qpath}: obs_shift"), layers=tuple(layers),
            coefficients=_q_ints(d["coefficients"], np.int32, 3, f"{qpath}: coefficients"),
            bias=_q_ints(d["bias"], np.int64, 1, f"{qpath}: bias"), pre_frac=pre_frac,
            tanh=_q_ints(d["tanh"], np.int16, 1, f"{qpath}: tanh"),
            action_mid=_q_floats(d["action_mid"], f"{qpath}: action_mid", True),
            action_scale=_q_floats(d["action_scale"], f"{qpath}: action_scale", True),
            safe_action=_q_floats(d["safe_action"], f"{qpath}: safe_action", True),
            safe_action_q=_q_ints(d["safe_action_q"], np.int16, 1, f"{qpath}: safe_action_q"),
            source_sha256=policy.source_sha256, calibration=entry["calibration"])
    except BadInput as e:
        raise BadArtifact(f"{qpath}: {e}") from None
    if (qp.obs_dim, qp.act_dim, qp.num_subpolicies) != (policy.obs_dim, policy.act_dim, policy.num_subpolicies) \
            or [q.out_dim for q in qp.layers] != [g.out_dim for g in policy.gate]:
        raise BadArtifact(f"{qpath}: its dimensions are not those of gate.onnx and coefficients.npy")
    _expect(np.array_equal(qp.tanh, scheme.tanh_table()), qpath, "the tanh table is not the scheme's")
    _expect(qp.safe_action.tobytes() == policy.safe_action.tobytes(), qpath,
            "'safe_action' is not the manifest's safe action")
    _expect(entry["pre_frac"] == qp.pre_frac and entry["logit_scale"] == qp.logit_scale, mp,
            "'quant.pre_frac' or 'quant.logit_scale' is not quant.json's")
    if not (np.isfinite(qp.logit_scale) and all((q.acc_scale > 0).all() and (q.out_scale > 0).all()
                                                 for q in qp.layers)):
        raise BadArtifact(f"{qpath}: a scale is not positive")
    return qp


def _precision(m: dict, files: dict[str, bytes], policy: PiecewiseLinearPolicy, d: Path) -> QuantizedPolicy | None:
    mp = d / MANIFEST
    precision = m.get("precision", "float32")
    _expect(precision in PRECISIONS, mp, f"'precision' is {str(precision)[:20]!r}; expected one of {list(PRECISIONS)}")
    if precision == "float32":
        _expect("quant" not in m and QUANT not in files, mp, "a float32 artifact holds no 'quant' and no quant.json")
        return None
    _expect("quant" in m and QUANT in files, mp, f"a {precision} artifact must list 'quant' and {QUANT}")
    qp = read_quant(files[QUANT], m["quant"], policy, d)
    _expect(qp.precision == precision, mp, f"'precision' is {precision!r}; quant.json says {qp.precision!r}")
    return qp


# ----------------------------------------------------------------------------- comparing

def _same_bits(x: np.ndarray, y: np.ndarray) -> bool:
    return (x.dtype == y.dtype == np.float32 and x.shape == y.shape
            and np.array_equal(x.view(np.uint32), y.view(np.uint32)))


def _first_bit_difference(x: np.ndarray, y: np.ndarray) -> str:
    if x.shape != y.shape:
        return f"shape {list(y.shape)}, expected {list(x.shape)}"
    idx = tuple(int(i) for i in np.argwhere(x.view(np.uint32) != y.view(np.uint32))[0])
    count = int((x.view(np.uint32) != y.view(np.uint32)).sum())
    return f"{count} of {x.size} values differ; first at {list(idx)}: {float(y[idx])!r}, expected {float(x[idx])!r}"


def differences(reference: PiecewiseLinearPolicy, candidate: PiecewiseLinearPolicy) -> list[str]:
    """Every way ``candidate`` differs from ``reference``, bit for bit (-0.0 differs from 0.0),
    each naming the tensor and, where one is concerned, the sub-policy: empty if identical.
    Provenance is informational and not compared."""
    out: list[str] = []
    c, d = reference.coefficients, candidate.coefficients
    if c.shape != d.shape:
        out.append(f"coefficients have shape {list(d.shape)}, expected {list(c.shape)}")
    else:
        for k in range(c.shape[0]):
            if not _same_bits(c[k], d[k]):
                out.append(f"coefficients of sub-policy {k} differ from the checkpoint's: "
                           f"{_first_bit_difference(c[k], d[k])}")
    for f in ("bias", "action_low", "action_high"):
        x, y = getattr(reference, f), getattr(candidate, f)
        if not _same_bits(x, y):
            out.append(f"{f} differs from the checkpoint's: {_first_bit_difference(x, y)}")
    if len(reference.gate) != len(candidate.gate):
        out.append(f"gate has {len(candidate.gate)} layers, expected {len(reference.gate)}")
    else:
        last = len(reference.gate) - 1
        for i, (x, y) in enumerate(zip(reference.gate, candidate.gate)):
            for part in ("weight", "bias"):
                xa, ya = getattr(x, part), getattr(y, part)
                if xa.shape != ya.shape:
                    out.append(f"gate layer {i} {part} has shape {list(ya.shape)}, expected {list(xa.shape)}")
                elif i == last:  # row j of the last layer is the logit of sub-policy j
                    for j in range(xa.shape[0]):
                        if not _same_bits(xa[j], ya[j]):
                            out.append(f"gate layer {i} {part} of sub-policy {j} (its logit) differs from the "
                                       f"checkpoint's: {_first_bit_difference(xa[j:j + 1], ya[j:j + 1])}")
                elif not _same_bits(xa, ya):
                    out.append(f"gate layer {i} {part} differs from the checkpoint's: {_first_bit_difference(xa, ya)}")
    out += tree_differences(reference.tree, candidate.tree)
    for f in ("observation_keys", "feature_names", "action_names"):
        a, b = tuple(getattr(reference, f)), tuple(getattr(candidate, f))
        if a != b:
            i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
            out.append(f"{f} differ at [{i}]" + (f": {b[i][:40]!r}, expected {a[i][:40]!r}" if i < min(len(a), len(b))
                                                 else f": {len(b)} names, expected {len(a)}"))
    if candidate.env != reference.env:
        out.append(f"env is {candidate.env[:60]!r}, expected {reference.env[:60]!r}")
    if candidate.source_sha256 != reference.source_sha256:
        out.append(f"source_sha256 is {candidate.source_sha256[:16]}..., expected {reference.source_sha256[:16]}...")
    return out


def tree_differences(reference: TreeGate | None, candidate: TreeGate | None) -> list[str]:
    """How a candidate's tree gate differs from the reference's, node by node, thresholds bit for bit."""
    if reference is None and candidate is None:
        return []
    if reference is None or candidate is None:
        kinds = ("a decision tree", "the neural MLP")
        return [f"gate is {kinds[candidate is None]}, expected {kinds[reference is None]}"]
    if reference.nodes != candidate.nodes:
        return [f"tree has {candidate.nodes} nodes, expected {reference.nodes}"]
    out = []
    for part in ("feature", "left", "right", "leaf"):
        x, y = getattr(reference, part), getattr(candidate, part)
        if not np.array_equal(x, y):
            j = int(np.nonzero(x != y)[0][0])
            what = "sub-policy of leaf" if part == "leaf" else f"{part} of node"
            out.append(f"tree {what} {j} is {int(y[j])}, expected {int(x[j])}")
    tx, ty = reference.threshold.view(np.uint32), candidate.threshold.view(np.uint32)
    if not np.array_equal(tx, ty):
        j = int(np.nonzero(tx != ty)[0][0])
        out.append(f"tree threshold of node {j} is {float(candidate.threshold[j])!r}, expected "
                   f"{float(reference.threshold[j])!r} (bit for bit)")
    return out


def policies_identical(a: PiecewiseLinearPolicy, b: PiecewiseLinearPolicy) -> bool:
    """Every field equal and every array equal bit for bit (-0.0 differs from 0.0);
    provenance is informational and not compared, as in the dataclass's own eq."""
    return not differences(a, b)
