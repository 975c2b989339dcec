"""Checkpoints from policies trained elsewhere: a PyTorch HC actor's state dict, or plain arrays.

    from_state_dict(tensors, arch, task, out, ...)   names -> float32 arrays, the paper's structure
    from_arrays(arrays, task, out, ...)               gate layers, coefficients [d_G, |A|, n], bias, bounds, names
    read_state_dict(path, mapping)                    a torch.save(module.state_dict()) file, read safely
    read_arrays(path)                                 a .npz, read with allow_pickle=False, every member bounded
    arrays_of(policy)                                 the arrays a PiecewiseLinearPolicy is (from_arrays' inverse)

Both importers write the checkpoint of docs/checkpoint-schema.md through ``checkpoint.save`` and
read it back through ``checkpoint.load`` before it takes the output's name, so an imported
checkpoint passes every check a trained one does, and a refused one leaves nothing behind.

The parameter names of a state dict (``STATE_DICT_NAMES``) are HCActor's (hcexport/model.py):

    gate.{2i}.weight [out, in], gate.{2i}.bias [out]   the gate MLP, nn.Sequential(Linear, ReLU, ..., Linear)
    coef_map.weight [|A| n, d_G], coef_map.bias [|A| n]  nn.Linear(d_G, |A| n): theta(e_k) = W[:, k] + c
    bias [|A|]                                          the shared bias
    logstd_net.{2i}.*                                   optional: the log-sigma MLP (training only)

``mapping`` renames a file's parameters onto these (hcexport name -> the file's name). A policy
without a log-sigma MLP (a deterministic one) gets ``logstd_net`` of zeros, with
``architecture.logstd_hidden`` [] unless given, and ``training.imported.logstd_net`` says so.

The arrays importer writes coefficients [d_G, |A|, n] into the coefficient map with no rounding:
``coef_map.weight = coefficients.reshape(d_G, |A| n).T`` and ``coef_map.bias`` all -0.0, so that
``to_policy``'s W[:, k] + c is W[:, k] bit for bit (x + (-0.0) is x for every float, -0.0
included; x + 0.0 would turn -0.0 into +0.0).

No torch here: tensors come as numpy arrays (the checkpoint reader's own, or ``.numpy()`` of a
module's), and torch runs only inside ``checkpoint.save``.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hcexport.errors import BadInput, short_repr
from hcexport.formats import checkpoint
from hcexport.policy import Architecture, PiecewiseLinearPolicy, TaskContract

ARCH_OPTIONAL = {"logstd_hidden": None, "log_std_min": -5.0, "log_std_max": 2.0, "temperature": 1.0}
"""--architecture's keys with defaults (logstd_hidden: the state dict's, or [] when it has none);
obs_dim and act_dim may be left out (the task's), num_subpolicies and gate_hidden may not."""
ARCH_KEYS = ("obs_dim", "act_dim", "num_subpolicies", "gate_hidden", *ARCH_OPTIONAL)
STATE_DICT_NAMES = "gate.{2i}.weight, gate.{2i}.bias, coef_map.weight, coef_map.bias, bias[, logstd_net.{2i}.*]"
ARRAY_KEYS = ("coefficients", "bias", "action_low", "action_high", "feature_names")
"""The arrays an .npz must hold, beside the gate's gate.{2i}.weight and gate.{2i}.bias (i = 0, 1, ...)."""
ARRAY_OPTIONAL = ("action_names",)
MAX_MEMBERS = 1024
_GATE_RE = re.compile(r"gate\.([0-9]+)\.(weight|bias)")


def _bad(source: str, what: str) -> BadInput:
    return BadInput(f"{source}: {what}; see {checkpoint.SCHEMA_PAGE}")


# -- reading ------------------------------------------------------------------------------------

def read_state_dict(path: str | Path, mapping: Mapping[str, str] | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """The tensors of a state-dict file under hcexport's names (``mapping``: hcexport name -> the
    file's name; the others keep theirs), float32 and C-contiguous, and what was read
    (``imported``: source name, sha256, mapping)."""
    path = Path(path)
    tensors, sha, _ = checkpoint.read_state_dict(path)
    where = f"state dict {str(path)!r}"
    mapping = dict(mapping or {})
    for new, old in mapping.items():
        if old not in tensors:
            names = ", ".join(sorted(tensors)[:12]) + (", ..." if len(tensors) > 12 else "")
            raise BadInput(f"--map {new}={old}: {where} holds no tensor {old!r} (it holds {names})")
    taken = {old: new for new, old in mapping.items()}
    if len(taken) != len(mapping):
        dup = next(old for old in taken if list(mapping.values()).count(old) > 1)
        raise BadInput(f"--map names the file's tensor {dup!r} twice")
    out: dict[str, np.ndarray] = {}
    for name, t in tensors.items():
        new = taken.get(name, name)
        if name not in taken and name in mapping:  # renamed onto by another: this one's own name is taken
            raise BadInput(f"--map {name}={mapping[name]} renames another tensor onto {name!r}, which {where} also "
                           f"holds; map both")
        if new in out:
            raise BadInput(f"--map gives two of {where}'s tensors the name {new!r}")
        if t.dtype != "float32":
            raise _bad(where, f"tensor {short_repr(name, 60)} has dtype {t.dtype}; an HC actor's tensors are float32 "
                              "(save module.float().state_dict())")
        out[new] = t.values
    return out, {"source": path.name, "source_sha256": sha, "map": mapping}


def _npy_header(data: zipfile.ZipFile, info: zipfile.ZipInfo) -> tuple[tuple[int, ...], np.dtype]:
    with data.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"npy version {version}")
    return tuple(int(d) for d in shape), np.dtype(dtype)


def read_arrays(path: str | Path, limit: int = checkpoint.MAX_FILE_BYTES) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays of an .npz (np.savez), read with allow_pickle=False after every member's header is
    checked against its size (no member is larger than the file's limit, none holds objects), and
    what was read (source name, sha256)."""
    path = Path(path)
    where = f"arrays {str(path)!r}"
    if not path.is_file():
        raise BadInput(f"{where}: {'is a folder' if path.is_dir() else 'no such file'}; expected an .npz of arrays")
    size = path.stat().st_size
    if size > limit:
        raise BadInput(f"{where}: is {size} bytes, over the {limit}-byte limit")
    raw = path.read_bytes()
    sha = hashlib.sha256(raw).hexdigest()
    import io

    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as z:
            infos = z.infolist()
            if len(infos) > MAX_MEMBERS:
                raise BadInput(f"{where}: holds {len(infos)} members, over the limit of {MAX_MEMBERS}")
            if sum(i.file_size for i in infos) > limit:
                raise BadInput(f"{where}: unpacks to more than {limit} bytes; refused")
            for info in infos:
                if not info.filename.endswith(".npy"):
                    raise BadInput(f"{where}: holds {short_repr(info.filename, 60)}, which is not an .npy array")
                shape, dtype = _npy_header(z, info)
                if dtype.hasobject:
                    raise BadInput(f"{where}: array {short_repr(info.filename[:-4], 60)} holds Python objects; "
                                   "names are a numpy string array (np.array(names), dtype <U)")
                if math.prod(shape) * dtype.itemsize > info.file_size:
                    raise BadInput(f"{where}: array {short_repr(info.filename[:-4], 60)} claims shape {list(shape)}, "
                                   f"more than its {info.file_size} bytes hold")
            with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
                arrays = {name: np.asarray(npz[name]) for name in npz.files}
    except BadInput:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise BadInput(f"{where}: is not a readable .npz of arrays ({type(e).__name__}: "
                       f"{str(e).strip().splitlines()[0][:160] if str(e).strip() else ''})") from None
    return arrays, {"source": path.name, "source_sha256": sha}


def read_architecture(path: str | Path) -> dict[str, Any]:
    """--architecture's JSON object (plain data, at most 1 MB), keys checked against ARCH_KEYS."""
    import json

    path = Path(path)
    where = f"--architecture {str(path)!r}"
    if not path.is_file():
        raise BadInput(f"{where}: no such file")
    if path.stat().st_size > 1 << 20:
        raise BadInput(f"{where}: over 1 MB; an architecture is a few numbers")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise BadInput(f"{where}: is not JSON ({str(e).splitlines()[0][:120]})") from None
    if not isinstance(d, dict):
        raise BadInput(f"{where}: holds a {type(d).__name__}, expected an object of {', '.join(ARCH_KEYS)}")
    extra = sorted(str(k) for k in d if k not in ARCH_KEYS)
    if extra:
        raise BadInput(f"{where}: unexpected key {short_repr(extra[0])}; the keys are {', '.join(ARCH_KEYS)}")
    for key in ("num_subpolicies", "gate_hidden"):
        if key not in d:
            raise BadInput(f"{where}: missing key {key}")
    return d


def parse_map(text: str | None) -> dict[str, str]:
    """--map: ``NEW=OLD,NEW=OLD`` or a JSON file of {NEW: OLD} (NEW: hcexport's name, OLD: the file's)."""
    if not text:
        return {}
    import json

    if "=" not in text and Path(text).is_file():
        try:
            d = json.loads(Path(text).read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            raise BadInput(f"--map {text!r}: is not JSON ({str(e).splitlines()[0][:120]})") from None
        if not isinstance(d, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in d.items()):
            raise BadInput(f"--map {text!r}: expected an object of hcexport name: the file's name")
        pairs = list(d.items())
    else:
        pairs = []
        for item in (t.strip() for t in text.split(",")):
            new, eq, old = item.partition("=")
            if not item or not eq or not new.strip() or not old.strip():
                raise BadInput(f"--map item {item!r}: expected NEW=OLD (hcexport's name = the state dict's), "
                               "or a JSON file")
            pairs.append((new.strip(), old.strip()))
    out: dict[str, str] = {}
    for new, old in pairs:
        if new in out:
            raise BadInput(f"--map names {new!r} twice")
        out[new] = old
    return out


# -- building -----------------------------------------------------------------------------------

def architecture(given: Mapping[str, Any], task: TaskContract, tensors: Mapping[str, np.ndarray] | None = None,
                 where: str = "--architecture") -> Architecture:
    """The Architecture of ``given`` (read_architecture's dict) for ``task``: obs_dim and act_dim the
    task's (a given one must equal it), the optional keys defaulted (ARCH_OPTIONAL; logstd_hidden
    from the state dict's log-sigma MLP when it has one, else [])."""
    d = dict(given)
    for key, want in (("obs_dim", task.obs_dim), ("act_dim", task.act_dim)):
        if key in d and (isinstance(d[key], bool) or d[key] != want):
            raise BadInput(f"{where}: {key} is {short_repr(d[key])}; task {task.env} has {want}")
        d[key] = want
    for key, default in ARCH_OPTIONAL.items():
        d.setdefault(key, default)
    if d["logstd_hidden"] is None:
        d["logstd_hidden"] = _logstd_widths(tensors or {})
    for key in ("gate_hidden", "logstd_hidden"):
        if not isinstance(d[key], list):
            raise BadInput(f"{where}: {key} is {short_repr(d[key])}, expected a list of widths")
    problem = _arch_problem(d)
    if problem:
        raise BadInput(f"{where}: {problem}")
    return Architecture.from_dict(d)


def _arch_problem(d: dict[str, Any]) -> str | None:
    """checkpoint's own architecture check, as one line without its file prefix."""
    try:
        checkpoint._check_architecture(Path("-"), d)
    except BadInput as e:
        text = str(e)
        return text.split(": ", 1)[1].removesuffix(f"; see {checkpoint.SCHEMA_PAGE}") if ": " in text else text
    return None


def infer_architecture(tensors: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """num_subpolicies and gate_hidden read off a state dict's gate.{2i}.weight shapes (for
    ``from_torch`` without an architecture); the rest as ``architecture`` defaults them."""
    widths = []
    i = 0
    while f"gate.{2 * i}.weight" in tensors:
        w = np.asarray(tensors[f"gate.{2 * i}.weight"])
        if w.ndim != 2:
            raise _bad("the state dict", f"gate.{2 * i}.weight has shape {list(w.shape)}, expected [out, in]")
        widths.append(int(w.shape[0]))
        i += 1
    if not widths:
        raise _bad("the state dict", f"missing tensor gate.0.weight; an HC actor's are {STATE_DICT_NAMES}")
    return {"num_subpolicies": widths[-1], "gate_hidden": widths[:-1]}


def _logstd_widths(tensors: Mapping[str, np.ndarray]) -> list[int]:
    """The hidden widths of a state dict's logstd_net (its weights' output sizes, the last one's
    excepted); [] when it has none."""
    outs = []
    i = 0
    while f"logstd_net.{2 * i}.weight" in tensors:
        w = tensors[f"logstd_net.{2 * i}.weight"]
        outs.append(int(w.shape[0]) if w.ndim == 2 else 0)
        i += 1
    return outs[:-1]


def _finite(where: str, name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise _bad(where, f"{name} holds {int(bad.sum())} non-finite value(s) (NaN or Inf), the first at {list(first)}")


def from_state_dict(tensors: Mapping[str, np.ndarray], arch: Architecture, task: TaskContract, out: str | Path,
                    imported: Mapping[str, Any], force: bool = False, where: str = "the state dict") -> checkpoint.Checkpoint:
    """Write ``out``: the checkpoint of an HC actor whose tensors (hcexport's names, float32) are
    ``tensors``; ``logstd_net`` zeros when it has none. Checked against ``arch`` name by name and shape
    by shape before anything is written; then saved and loaded back."""
    expected = checkpoint.expected_actor_shapes(arch)
    for new, old in dict(imported.get("map") or {}).items():
        if new not in expected:
            raise BadInput(f"--map {new}={old}: {new!r} is none of an HC actor's tensors for this architecture "
                           f"({', '.join(expected)})")
    has_logstd = any(k.startswith("logstd_net.") for k in tensors)
    needed = [k for k in expected if has_logstd or not k.startswith("logstd_net.")]
    missing = [k for k in needed if k not in tensors]
    if missing:
        more = f" (and {len(missing) - 1} more: {', '.join(missing[1:4])}{', ...' if len(missing) > 4 else ''})" \
            if len(missing) > 1 else ""
        raise _bad(where, f"missing tensor {missing[0]}{more}; an HC actor's are {STATE_DICT_NAMES} (--map renames)")
    extra = sorted(k for k in tensors if k not in expected)
    if extra:
        raise _bad(where, f"holds tensor {short_repr(extra[0], 60)}, which is none of an HC actor's ({STATE_DICT_NAMES}) "
                          f"for gate_hidden {list(arch.gate_hidden)}; --map it onto one, or leave it out of the file")
    state: dict[str, np.ndarray] = {}
    for key in expected:
        if key not in needed:
            state[key] = np.zeros(expected[key], np.float32)
            continue
        a = np.asarray(tensors[key])
        if a.dtype != np.float32:
            raise _bad(where, f"{key} has dtype {a.dtype}, expected float32")
        if a.shape != expected[key]:
            raise _bad(where, f"{key} has shape {list(a.shape)}, expected {list(expected[key])} from the architecture "
                              f"(obs_dim {arch.obs_dim}, act_dim {arch.act_dim}, d_G {arch.num_subpolicies}, gate_hidden "
                              f"{list(arch.gate_hidden)}, logstd_hidden {list(arch.logstd_hidden)})")
        _finite(where, key, a)
        state[key] = np.ascontiguousarray(a)
    info = {**imported, "logstd_net": "from the source" if has_logstd else
            "zeros: the source has no log-sigma network (a deterministic policy); it is used by training only"}
    return _write(out, state, arch, task, info, force)


def from_arrays(arrays: Mapping[str, np.ndarray], task: TaskContract, out: str | Path, imported: Mapping[str, Any],
                force: bool = False, where: str = "the arrays") -> checkpoint.Checkpoint:
    """Write ``out``: the checkpoint of the piecewise-linear policy ``arrays`` describes (ARRAY_KEYS
    and the gate's layers, see the module docstring), for ``task``, whose feature names and action
    bounds it must give."""
    missing = [k for k in ("gate.0.weight", "gate.0.bias", *ARRAY_KEYS) if k not in arrays]
    if missing:
        raise _bad(where, f"missing array {missing[0]!r}" + (f" (and {len(missing) - 1} more: {', '.join(missing[1:])})"
                                                             if len(missing) > 1 else ""))
    layers = sorted({int(m.group(1)) for k in arrays if (m := _GATE_RE.fullmatch(k))})
    if layers != [2 * i for i in range(len(layers))]:
        raise _bad(where, f"holds gate layers {layers}; expected gate.0, gate.2, gate.4, ... (each .weight and .bias)")
    absent = next((f"gate.{i}.{p}" for i in layers for p in ("weight", "bias") if f"gate.{i}.{p}" not in arrays), None)
    if absent:
        raise _bad(where, f"missing array {absent!r} (each gate layer has a .weight [out, in] and a .bias [out])")
    known = {*ARRAY_KEYS, *ARRAY_OPTIONAL, *(f"gate.{i}.{p}" for i in layers for p in ("weight", "bias"))}
    extra = sorted(k for k in arrays if k not in known)
    if extra:
        raise _bad(where, f"holds {short_repr(extra[0], 60)}, which is none of gate.{{2i}}.weight, gate.{{2i}}.bias, "
                          f"{', '.join((*ARRAY_KEYS, *ARRAY_OPTIONAL))}")
    for key in known:
        if key in arrays and key not in ("feature_names", "action_names"):
            a = np.asarray(arrays[key])
            if a.dtype != np.float32 and not (key in ("action_low", "action_high") and a.dtype == np.float64):
                raise _bad(where, f"{key} has dtype {a.dtype}, expected float32")
    coefficients = np.asarray(arrays["coefficients"])
    if coefficients.ndim != 3:
        raise _bad(where, f"coefficients has shape {list(coefficients.shape)}, expected [d_G, |A|, n]")
    d_g, a_dim, n = (int(x) for x in coefficients.shape)
    if (n, a_dim) != (task.obs_dim, task.act_dim):
        raise _bad(where, f"coefficients has shape {list(coefficients.shape)}: {n} features and {a_dim} actions; task "
                          f"{task.env} has {task.obs_dim} and {task.act_dim}")
    names = _names(where, arrays, "feature_names", n)
    if names != task.feature_names:
        first = next(i for i in range(n) if names[i] != task.feature_names[i])
        raise _bad(where, f"feature_names[{first}] is {short_repr(names[first])}; task {task.env} reads "
                          f"{short_repr(task.feature_names[first])} there (the names must be the task's, in its order)")
    if "action_names" in arrays:
        actions = _names(where, arrays, "action_names", a_dim)
        if actions != task.action_names:
            raise _bad(where, f"action_names are {short_repr(list(actions), 80)}; task {task.env} has "
                              f"{short_repr(list(task.action_names), 80)}")
    low, high = (_vector(where, arrays, k, a_dim) for k in ("action_low", "action_high"))
    for i in range(a_dim):
        if not (task.action_low[i] <= low[i] < high[i] <= task.action_high[i]):
            raise _bad(where, f"action bounds [{float(low[i])!r}, {float(high[i])!r}] of action {i} "
                              f"({task.action_names[i]}) are not inside task {task.env}'s [{float(task.action_low[i])!r}, "
                              f"{float(task.action_high[i])!r}]")
    bias = _vector(where, arrays, "bias", a_dim)
    gate_hidden = [int(np.asarray(arrays[f"gate.{i}.weight"]).shape[0]) for i in layers[:-1]]
    arch_d = {"obs_dim": n, "act_dim": a_dim, "num_subpolicies": d_g, "gate_hidden": gate_hidden, "logstd_hidden": [],
              "log_std_min": -5.0, "log_std_max": 2.0, "temperature": 1.0}
    problem = _arch_problem(arch_d)
    if problem:
        raise _bad(where, problem)
    arch = Architecture.from_dict(arch_d)
    _finite(where, "coefficients", coefficients)
    # coef_map.weight[a n + j, k] = coefficients[k, a, j], and c = -0.0: W[:, k] + c is W[:, k], bit for bit
    state: dict[str, np.ndarray] = {f"gate.{i}.{p}": np.asarray(arrays[f"gate.{i}.{p}"]) for i in layers
                                    for p in ("weight", "bias")}
    state["coef_map.weight"] = np.ascontiguousarray(coefficients.reshape(d_g, a_dim * n).T)
    state["coef_map.bias"] = np.full(a_dim * n, -0.0, np.float32)
    state["bias"] = bias
    contract = TaskContract(env=task.env, observation_keys=task.observation_keys, feature_names=task.feature_names,
                            action_names=task.action_names, action_low=low, action_high=high)
    info = {**imported, "architecture": "from the arrays' shapes; log_std_min, log_std_max and temperature the defaults"}
    return from_state_dict(state, arch, contract, out, info, force, where)


def _names(where: str, arrays: Mapping[str, np.ndarray], key: str, n: int) -> tuple[str, ...]:
    a = np.asarray(arrays[key])
    if a.dtype.kind != "U" or a.shape != (n,):
        raise _bad(where, f"{key} is a {a.dtype} array of shape {list(a.shape)}, expected {n} strings "
                          "(np.array(names), dtype <U)")
    return tuple(str(x) for x in a.tolist())


def _vector(where: str, arrays: Mapping[str, np.ndarray], key: str, n: int) -> np.ndarray:
    a = np.asarray(arrays[key])
    if a.shape != (n,):
        raise _bad(where, f"{key} has shape {list(a.shape)}, expected [{n}]")
    _finite(where, key, a)
    if a.dtype == np.float64:
        with np.errstate(over="ignore"):
            a32 = a.astype(np.float32)
        if not np.array_equal(a32.astype(np.float64), a):
            raise _bad(where, f"{key} holds values that are not float32 (the deployed bounds are float32)")
        a = a32
    return np.ascontiguousarray(a, np.float32)


def _write(out: str | Path, state: dict[str, np.ndarray], arch: Architecture, task: TaskContract,
           info: Mapping[str, Any], force: bool) -> checkpoint.Checkpoint:
    """checkpoint.save into a temporary file beside ``out``, checkpoint.load of it, then the rename:
    ``out`` appears only once it has been read back."""
    out = Path(out)
    if not out.parent.is_dir():
        raise BadInput(f"output folder {str(out.parent)!r} does not exist")
    if out.is_symlink() or out.is_dir():
        raise BadInput(f"output {str(out)!r} is a {'symbolic link' if out.is_symlink() else 'folder'}; -o names the "
                       "checkpoint file to write")
    if out.exists() and not force:
        raise BadInput(f"output {str(out)!r} exists; pass --force to replace it")
    tmp = out.with_name(f".{out.name}.{os.getpid()}.importing")
    try:
        checkpoint.save(tmp, state, arch, task, {"imported": dict(info)}, {})
        ckpt = checkpoint.load(tmp)
        for key, values in state.items():  # what was written is what was given, bit for bit
            if ckpt.actor[key].tobytes() != np.ascontiguousarray(values, np.float32).tobytes():
                raise BadInput(f"{key} changed when it was written (refused)")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return checkpoint.load(out)


def arrays_of(policy: PiecewiseLinearPolicy) -> dict[str, np.ndarray]:
    """The arrays ``from_arrays`` reads, of ``policy`` (``np.savez(path, **arrays_of(p))`` writes an
    .npz that ``hcexport import arrays`` gives back bit for bit)."""
    out: dict[str, np.ndarray] = {}
    for i, layer in enumerate(policy.gate):
        out[f"gate.{2 * i}.weight"] = np.array(layer.weight)
        out[f"gate.{2 * i}.bias"] = np.array(layer.bias)
    out.update(coefficients=np.array(policy.coefficients), bias=np.array(policy.bias),
               action_low=np.array(policy.action_low), action_high=np.array(policy.action_high),
               feature_names=np.array(policy.feature_names), action_names=np.array(policy.action_names))
    return out
