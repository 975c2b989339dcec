"""The hostile-input corpus: checkpoints, artifacts, names, flags and operations.

Each case builds its inputs in a fresh folder and gives the command line to run. The harness
(test_hostile_corpus.py) asserts for every one: the documented exit code (2 for bad input, 1
for a failed verification or a tampered artifact), exactly one line on stderr that says what
was wrong (no traceback, no warning), that nothing ran (the canary file does not exist), and
that nothing half-written is left (no output folder, report or staging folder).

Where each defect of the hostile audit (issue "verify must trust nothing") is reproduced:

    D1   artifact-c_constructor_appended-*, -c_nan_guard_removed-*, -c_include_etc_passwd-*
         (controls that show each payload is live: tests/test_trusted.py)
    D2   artifact-c_header_matches_edited_arrays-verify; tests/test_verify.py (consistent arrays,
         another checkpoint with rewritten provenance, a fault in a sub-policy no episode visits)
    D3   checkpoint-zip_case_collision-*, -zip_upper_only-*, -pickle_memo_decoy-*,
         -pickle_short_binstring-*; tests/test_checkpoint.py (the scan disabled: torch's refusal)
    D4   checkpoint-schema_bounds_1e39-*, -schema_bounds_width_overflows-*, artifact-manifest_bounds_*
    D5   checkpoint-zip_bad_crc-*          D6   checkpoint-schema_deep_training-*
    D7   artifact-manifest_nested_100000_deep-*
    D8   checkpoint-schema_lone_surrogate_name-*, artifact-manifest_lone_surrogate-*
    D9   tests/test_explain.py::test_names_that_start_a_spreadsheet_formula_are_made_inert
    D10  flag-*-seed-*                     D11  flag-verify-max-steps-*, flag-explain-max-steps-*
    D12  flag-evaluate-episodes-0          D13  flag-evaluate-env-walker-on-cartpole
    D14  tests/test_fsutil.py (a race of two processes, ten times; an output created meanwhile)
    D15  tests/test_fsutil.py (a run killed after the exchange, and between the fallback's renames)
    D16  checkpoint-path_folder-*, op-compile-non-artifact-folder, artifact-not_an_artifact_*,
         artifact-manifest_version_is_a_dict-*, checkpoint-schema_version_is_a_dict-*

Where each defect of the second audit (issue 24, "nothing on disk is trusted either") is
reproduced; the cases of tests/hostile/cases_*.py run through this corpus's harness:

    N1   test_kernel_cache.py::test_n1_*, ::test_n1b_*, ::test_n1c_* (another uid: os.chown 65534)
    N2   test_kernel_cache.py::test_n2_*   N3  test_kernel_cache.py::test_n3_*, ::test_n3b_*
    N4   reader-stride_zero_tensor-* (cases_reader.py); test_reader_caps.py (512 MiB over the corpus)
    N5   reader-doubling_lists-*; test_reader_caps.py (each read under a 10 s hang guard)
    N6   train-resume-*-shared-dag-44 (cases_train.py)
    N7   tests/test_sweep.py::test_a_stale_forged_or_malformed_cell_is_not_reused (31 kinds of cell
         folder, no Ray), ::test_a_killed_worker_is_retried_and_the_cell_resumes (a forged record
         with every hash right, through Ray); op-sweep-cell-* (cases_sweep.py)
    N8   test_train_outputs.py::test_a_second_run_into_a_held_output_*, ::test_another_process_s_lock_*
    N9   test_train_outputs.py::test_links_planted_as_side_files_*; train-output-*, train-lock-*
    N10  test_train_outputs.py::test_a_snapshot_of_the_last_step_writes_its_checkpoint
    N11  train-resume-trainer-updates-*, -trainer-info-*, -history-* (cases_train.py)
    N12  train-resume-actor-nan, -replay-nan, -log-alpha-1e30, ... (cases_train.py)
    N13  reader-long4_integer-*, reader-memoize_opcode-* (cases_reader.py)
    N14  flag-sweep-address-* (cases_sweep.py); tests/test_sweep.py (result.json of {}, [], wrong types)
    N15  op-sweep-a-cell-fails-on-ray (cases_sweep.py: one line, none of Ray's); tests/test_sweep.py
         (a sweep with a killed worker: nothing on stderr)
    N16  flag-prove-box-* (cases_prove.py)
    N17  tests/test_pil.py::test_a_bad_hello_frame_is_one_line_*, ::test_a_zero_calibration_hello_*
         (a board process that sends crafted hello frames, no qemu)
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import payloads

import faults

ENV = "cartpole_swingup"
BOARDS = r"boards: mps2-an385, mps2-an386, mps2-an500, microbit, sifive-e, riscv32-virt, aarch64-virt$"
"""Every board firmware and PIL offer, as their unknown-board message lists them."""


@dataclass
class Env:
    """One case's folder, with fresh copies of the good inputs on demand."""

    tmp: Path
    good_ckpt: Path
    good_art: Path

    @property
    def canary(self) -> Path:
        return self.tmp / "CANARY"

    @property
    def out(self) -> Path:
        return self.tmp / "out"

    @property
    def report(self) -> Path:
        return self.tmp / "report.json"

    def ckpt(self) -> Path:
        p = self.tmp / "model.pt"
        shutil.copyfile(self.good_ckpt, p)
        return p

    def art(self) -> Path:
        p = self.tmp / "art"
        shutil.copytree(self.good_art, p)
        return p


@dataclass(frozen=True)
class Case:
    id: str
    build: Callable[[Env], list[str]]
    """Creates the inputs in env.tmp; returns argv."""
    rc: int
    says: str
    """A regular expression the stderr line must match: it names what was wrong."""
    keeps: tuple[str, ...] = ()
    """Files (relative to the case folder) that existed before and must be unchanged."""


# ----------------------------------------------------------------------------- commands

def compile_argv(e: Env, src: Path) -> list[str]:
    return ["compile", str(src), "-o", str(e.out)]


def evaluate_argv(e: Env, src: Path) -> list[str]:
    return ["evaluate", str(src), "--episodes", "1"]


def verify_argv(e: Env, model: Path, artifact: Path | None = None) -> list[str]:
    argv = ["verify", "--env", ENV, "--model", str(model), "--episodes", "1", "--max-steps", "5", "--quiet",
            "--json", str(e.report)]
    return argv + (["--artifact", str(artifact)] if artifact is not None else [])


def explain_argv(e: Env, src: Path) -> list[str]:
    return ["explain", str(src), "-o", str(e.out), "--episodes", "1", "--max-steps", "5"]


def distill_argv(e: Env, src: Path) -> list[str]:
    return ["distill", str(src), "--max-depth", "2", "--iterations", "1", "--episodes", "1", "--select-episodes", "1",
            "--eval-episodes", "1", "--max-steps", "5", "-o", str(e.out), "--quiet"]


def prove_argv(e: Env, src: Path) -> list[str]:
    return ["prove", str(src), "--episodes", "1", "--max-steps", "5", "--time-limit", "5", "--quiet",
            "--json", str(e.report)]


CHECKPOINT_COMMANDS = {"compile": compile_argv, "evaluate": evaluate_argv,
                       "verify": lambda e, p: verify_argv(e, p), "explain": explain_argv, "prove": prove_argv}
DISTILL_CHECKPOINTS = ("pickle_reduce_protocol2", "zip_compressed", "file_legacy_pickle", "schema_nan_weight",
                       "schema_extra_key", "path_folder")
"""Checkpoint faults also run through distill (it reads a checkpoint through the same checkpoint.load)."""
TREE_COMMANDS = ("compile", "verify", "evaluate", "distill")


# ----------------------------------------------------------------------------- checkpoints

def _checkpoint_builders() -> dict[str, tuple[Callable[[Env], Path], str]]:
    """name -> (build the bad checkpoint, what its error must say)."""
    out: dict[str, tuple[Callable[[Env], Path], str]] = {}
    code = "could run code|refused"
    says = {"reduce_protocol2": r"posix\.system, which .* could run code", "reduce_protocol4": r"posix\.system",
            "memo_decoy": r"posix\.system", "short_binstring": r"posix\.system", "dup_names": r"posix\.system",
            "computed_name": "computed name", "protocol0_eval": r"__builtin__\.eval",
            "inst_opcode": "INST opcode", "obj_opcode": "OBJ opcode", "ext_opcode": "EXT1 opcode",
            "unwritten_memo": "memo entry 7 read before it was written", "stack_underflow": "stack underflow",
            "torch_internal": r"torch\.load, which .*could run", "set_and_counter": r"builtins\.set|__builtin__\.set"}
    for name, make in payloads.PICKLES.items():
        out[f"pickle_{name}"] = (
            lambda e, make=make: payloads.with_pickle(e.good_ckpt, e.tmp / "bad.pt", make(e.canary)),
            says.get(name, code))
    zip_says = {"case_collision": "cannot tell apart", "upper_only": r"builtins\.set|__builtin__\.set",
                "two_pickles": "pickle entries", "outside_folder": "outside its archive folder",
                "exact_duplicate": "cannot tell apart", "bad_crc": "fails its CRC-32 or local-header check",
                "compressed": "compressed entries", "torchscript": "TorchScript", "empty_zip": "empty zip|not a torch",
                "encrypted_entry": "is encrypted or patched", "spans_disks": "unsupported multidisk archive\\)$",
                "bad_central_directory": "corrupt zip file"}
    for name in zip_says:
        out[f"zip_{name}"] = (
            lambda e, name=name: payloads.zip_cases(e.good_ckpt, e.canary)[name](e.tmp / "bad.pt"), zip_says[name])
    file_says = {"empty": "is empty", "truncated": "not a torch.save zip|corrupt", "garbage": "not a torch.save zip",
                 "legacy_pickle": "legacy", "zip_tail_only": "empty zip|corrupt|not a torch",
                 "zip64_offset_overflow": r"corrupt zip file \(Python int too large"}
    for name in file_says:
        out[f"file_{name}"] = (
            lambda e, name=name: payloads.file_cases(e.good_ckpt)[name](e.tmp / "bad.pt"), file_says[name])
    schema_says = {
        "unknown_format": "unknown format version", "not_hcexport": "not an hcexport checkpoint",
        "missing_key": "missing key 'task'", "extra_key": "unexpected key 'payload'",
        "zero_subpolicies": r"d_G .* is 0", "huge_subpolicies": "over the limit",
        "nan_weight": r"gate\.0\.weight holds 1 non-finite", "inf_bias": "non-finite",
        "float64_tensor": "dtype float64", "int_tensor": "dtype int32", "wrong_shape": "has shape",
        "bounds_1e39": r"action_low\[0\] is -1e\+39, which is not a finite float32",
        "bounds_width_overflows": "overflows float32", "bounds_reversed": "is not below action_high",
        "bounds_nan": "expected finite numbers", "lone_surrogate_name": r"feature_names\[0\] holds a lone surrogate",
        "version_is_a_dict": "hcexport_version is", "env_not_text": "task.env must be",
        "names_wrong_count": "has 2 entries, expected 5", "tensor_in_evaluation": "holds a Tensor",
        "non_text_key": "key 3 that is not text", "bool_dimension": "expected an integer",
        "negative_temperature": "expected > 0", "deep_training": "nested more than 64 deep",
        "ranges_min_above_max": r"range of feature \[0\] has min 2\.0 > max 1\.0",
        "ranges_nan": r"observation_ranges\.max\[0\] is nan, expected a finite number",
        "ranges_unknown_source": "range source is 'guessed'", "ranges_wrong_count": "must be a list of 5 numbers",
        "ranges_above_float32": r"range max\[0\] is 1e\+39, not a finite float32",
    }
    for name in schema_says:
        out[f"schema_{name}"] = (
            lambda e, name=name: payloads.schema_cases(e.good_ckpt)[name](e.tmp / "bad.pt"), schema_says[name])

    def missing(e: Env) -> Path:
        return e.tmp / "nope.pt"

    def folder(e: Env) -> Path:
        (e.tmp / "folder").mkdir()
        return e.tmp / "folder"

    def device(e: Env) -> Path:
        return Path("/dev/null")

    for name, (edit, said) in TREE_FAULTS.items():
        out[f"tree_{name}"] = (lambda e, edit=edit: _tree_checkpoint(e, edit), said)
    out["path_missing"] = (missing, "no such file|does not exist")
    out["path_device"] = (device, "not a regular file")
    out["path_folder"] = (folder, "is a folder|not an hcexport artifact")
    return out


GOOD_TREE = {"feature": [1, 4, -1, -1, -1], "threshold": [0.8999999761581421, -1.5, 0.0, 0.0, 0.0],
             "left": [1, 2, -1, -1, -1], "right": [4, 3, -1, -1, -1], "leaf": [-1, -1, 3, 2, 1]}
"""A proper tree for the corpus checkpoint (5 features, d_G 4): each fault below breaks one thing."""


def _tree_edit(key, index, value):
    def fn(d):
        d["tree"]["nodes"][key][index] = value
    return fn


TREE_FAULTS = {
    "features_not_the_policys": (lambda d: d["tree"].update(feature_names=["a", "b", "c", "d", "e"]),
                                 "does not read this policy's features"),
    "leaf_beyond_d_g": (_tree_edit("leaf", 4, 4), r"tree leaf 4 chooses sub-policy 4; the policy has 4 \(0 \.\. 3\)"),
    "nan_threshold": (_tree_edit("threshold", 0, float("nan")), "thresholds must be finite"),
    "cycle": (_tree_edit("right", 1, 1), "reached twice"),
    "feature_beyond_n": (_tree_edit("feature", 1, 5), "compares feature 5; the policy has 5 features"),
    "threshold_not_float32": (_tree_edit("threshold", 1, 0.1), "0.1, which is not a float32 value"),
    "gate_without_tree": (lambda d: d.pop("tree"), "has 'gate' without 'tree'"),
    "gate_kind_unknown": (lambda d: d.update(gate="forest"), "gate is 'forest', expected 'tree'"),
}
"""name -> (edit of a good tree checkpoint's payload, what the refusal says)."""


def _tree_checkpoint(e: Env, edit) -> Path:
    from hcexport.formats import checkpoint
    from hcexport.tree import TreeGate

    good = e.tmp / "tree_good.pt"
    checkpoint.save_tree(e.good_ckpt, TreeGate.read(GOOD_TREE), {"method": "corpus"}, good)
    d = payloads.load_raw(good)
    edit(d)
    import torch

    torch.save(d, e.tmp / "bad.pt")
    return e.tmp / "bad.pt"


def checkpoint_cases() -> list[Case]:
    cases = []
    commands = {**CHECKPOINT_COMMANDS, "distill": distill_argv}
    for name, (build, says) in _checkpoint_builders().items():
        chosen = (TREE_COMMANDS if name.startswith("tree_") else
                  (*CHECKPOINT_COMMANDS, "distill") if name in DISTILL_CHECKPOINTS else CHECKPOINT_COMMANDS)
        for command in chosen:
            argv = commands[command]
            cases.append(Case(f"checkpoint-{name}-{command}",
                              lambda e, build=build, argv=argv: argv(e, build(e)), 2, says))
    return cases


# ----------------------------------------------------------------------------- artifacts

def _rewrite_manifest(art: Path, fn, rehash: bool = True) -> None:
    m = json.loads((art / "manifest.json").read_text())
    fn(m)
    (art / "manifest.json").write_text(json.dumps(m, indent=2))
    if rehash:
        faults.rehash(art)


def _append(art: Path, name: str, text: str, rehash: bool = True) -> None:
    with open(art / name, "a") as f:
        f.write(text)
    if rehash:
        faults.rehash(art)


def _constructor(e: Env, art: Path) -> None:
    _append(art, "hc_policy.h", "\n#include <stdlib.h>\n__attribute__((constructor)) static void hcx_pwn(void) "
            f'{{ system("touch {e.canary}"); }}\n')


def _nan_guard_removed(e: Env, art: Path) -> None:
    p = art / "hc_runtime.h"
    text = p.read_text()
    new = re.sub(r"(hc_any_nonfinite\(size_t n, const float \*HC_RESTRICT x\)\s*\{)", r"\1 (void)n; (void)x; return 0;",
                 text, count=1)
    assert new != text, "the runtime's finiteness check was not found"
    p.write_text(new)
    faults.rehash(art)


def _include_passwd(e: Env, art: Path) -> None:
    p = art / "hc_policy.h"
    p.write_text('#include "/etc/passwd"\n' + p.read_text())
    faults.rehash(art)


def _selftest_edited(e: Env, art: Path) -> None:
    p = art / "hc_policy_selftest.h"
    p.write_text(p.read_text().replace("#define HC_POLICY_SELFTEST_COUNT 32", "#define HC_POLICY_SELFTEST_COUNT 0"))
    faults.rehash(art)


def _literal_altered(e: Env, art: Path) -> None:
    faults.alter_c_coefficient_literal(art)


def _negated_subpolicy_in_npy_and_header(e: Env, art: Path) -> None:
    """Sub-policy 0 negated in coefficients.npy and in the header's literals, hashes rewritten:
    the audit's D2 case, which the old verify passed."""
    from hcexport.formats.artifact import load
    from hcexport.targets.c import generate as cgen

    faults._edit_npy(art, "coefficients.npy", lambda c: np.concatenate([-c[:1], c[1:]]))
    policy = load(art).policy  # the edited arrays, hashes consistent
    (art / "hc_policy.h").write_text(cgen.render(policy, "hc_policy")["hc_policy.h"])
    faults.rehash(art)


def _tamper_without_rehash(name: str):
    def fn(e: Env, art: Path) -> None:
        p = art / name
        data = bytearray(p.read_bytes())
        data[len(data) // 2] ^= 0x01
        p.write_bytes(bytes(data))
    return fn


def _extra_file(e: Env, art: Path) -> None:
    (art / "evil.so").write_bytes(b"\x7fELF")


def _symlinked_file(e: Env, art: Path) -> None:
    (art / "bias.npy").unlink()
    os.symlink("/etc/passwd", art / "bias.npy")


def _external_onnx(e: Env, art: Path) -> None:
    import onnx

    m = onnx.load_model_from_string((art / "gate.onnx").read_bytes())
    t = m.graph.initializer[0]
    t.data_location = onnx.TensorProto.EXTERNAL
    entry = t.external_data.add()
    entry.key, entry.value = "location", "../../etc/passwd"
    t.ClearField("raw_data")
    (art / "gate.onnx").write_bytes(m.SerializeToString())
    faults.rehash(art)


def _other_gate(e: Env, art: Path) -> None:
    """gate.onnx of another policy of the same shape (metadata kept), hashes rewritten."""
    import dataclasses

    from hcexport.formats.artifact import load
    from hcexport.formats.onnx_gate import model_bytes
    from hcexport.policy import DenseLayer

    p = load(art).policy
    gate = tuple(DenseLayer(-layer.weight, layer.bias) for layer in p.gate)
    (art / "gate.onnx").write_bytes(model_bytes(dataclasses.replace(p, gate=gate)))
    faults.rehash(art)


def _npy_object(e: Env, art: Path) -> None:
    np.save(art / "bias.npy", np.array([payloads.Evil(e.canary)], dtype=object), allow_pickle=True)
    faults.rehash(art)


def _npy_float64(e: Env, art: Path) -> None:
    np.save(art / "bias.npy", np.load(art / "bias.npy").astype(np.float64))
    faults.rehash(art)


def _manifest(fn, rehash: bool = True):
    def build(e: Env, art: Path) -> None:
        _rewrite_manifest(art, fn, rehash)
    return build


def _deep_manifest(e: Env, art: Path) -> None:
    (art / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)


def _nan_manifest(e: Env, art: Path) -> None:
    text = (art / "manifest.json").read_text().replace('"obs_dim": 5', '"obs_dim": NaN')
    (art / "manifest.json").write_text(text)


def _no_manifest(e: Env, art: Path) -> None:
    (art / "manifest.json").unlink()


def _garbage_manifest(e: Env, art: Path) -> None:
    (art / "manifest.json").write_bytes(b"\xff\xfe{")


def _set(key, value):
    def fn(m):
        m[key] = value
    return fn


def _feature_name(text):
    def fn(m):
        m["feature_names"][0] = text
    return fn


def _c_name(value):
    def fn(m):
        m["c"]["name"] = value
    return fn


ARTIFACT_FAULTS: dict[str, tuple[Callable[[Env, Path], None], int, str]] = {
    # the C, consistently rehashed: refused before any compiler runs
    "c_constructor_appended": (_constructor, 1, r"hc_policy\.h: differs from what hcexport"),
    "c_nan_guard_removed": (_nan_guard_removed, 1, r"hc_runtime\.h: differs"),
    "c_include_etc_passwd": (_include_passwd, 1, r"hc_policy\.h: differs .* line 1,"),
    "c_selftest_emptied": (_selftest_edited, 1, r"hc_policy_selftest\.h: differs"),
    "c_literal_altered": (_literal_altered, 1, r"hc_policy\.h: differs"),
    "c_header_matches_edited_arrays": (_negated_subpolicy_in_npy_and_header, 1,
                                       r"hc_policy_selftest\.h: differs|is not the policy"),
    # files changed without rehash, extra, symlinked
    **{f"unhashed_{n.replace('.', '_')}": (_tamper_without_rehash(n), 1, rf"{re.escape(n)}: sha256 is")
       for n in ("gate.onnx", "coefficients.npy", "bias.npy", "hc_policy.h", "hc_policy_selftest.h",
                 "hc_runtime.h")},
    "extra_file": (_extra_file, 1, r"evil\.so: is not listed"),
    "symlinked_file": (_symlinked_file, 1, "is a symlink"),
    "onnx_external_data": (_external_onnx, 1, "external data"),
    "onnx_of_another_policy": (_other_gate, 1, r"hc_policy\.h: differs"),  # the arrays now say another gate
    "npy_object_array": (_npy_object, 1, r"bias\.npy: is not a plain \.npy array"),
    "npy_float64": (_npy_float64, 1, "expected little-endian float32"),
    # manifest.json: not a manifest at all (exit 2), or an inconsistent one (exit 1)
    "manifest_nested_100000_deep": (_deep_manifest, 2, "nested too deeply"),
    "manifest_nan_constant": (_nan_manifest, 2, "NaN is not JSON"),
    "manifest_missing": (_no_manifest, 2, r"not an hcexport artifact \(no manifest\.json\)"),
    "manifest_not_utf8": (_garbage_manifest, 2, "is not valid JSON"),
    "manifest_other_format": (_manifest(_set("format", "hcexport-artifact/2")), 2, "reads 'hcexport-artifact/1' only"),
    "manifest_version_is_a_dict": (_manifest(_set("hcexport_version", {"v": 1})), 1, "'hcexport_version' is not a string"),
    "manifest_version_injection": (_manifest(_set("hcexport_version", "1.0\n#define X")), 1,
                                   "expected a version string"),
    "manifest_other_version": (_manifest(_set("hcexport_version", "0.0.1")), 2,
                               r"written by hcexport 0\.0\.1; .*recompile"),
    "manifest_c_name_path": (_manifest(_c_name("../../evil")), 1, "'c.name' is"),
    "manifest_c_name_keyword": (_manifest(_c_name("int")), 1, "'c.name' is"),
    "manifest_bounds_1e39": (_manifest(_set("action_high", [1e39])), 1, "not a float32 value"),
    "manifest_bounds_overflow": (_manifest(lambda m: m.update(action_low=[-3.4028234663852886e38],
                                                              action_high=[3.4028234663852886e38])), 1,
                                 "overflows float32"),
    "manifest_stats_altered": (_manifest(lambda m: m["stats"].update(macs_per_step=1)), 1, "'stats' is"),
    "manifest_file_name_with_slash": (_manifest(lambda m: m["files"].update({"../x": "0" * 64}), rehash=False), 1,
                                      "not a plain file name"),
    "manifest_extra_key": (_manifest(_set("run", "rm -rf /")), 1, r"unknown keys \['run'\]"),
    "manifest_lone_surrogate": (_manifest(_feature_name("x\ud800")), 1, "lone surrogate"),
    "manifest_formula_changed": (_manifest(_set("action_formula", "tanh(x)")), 1, "action formula is"),
    "manifest_names_changed": (_manifest(_feature_name("=cmd|' /C calc'!A0")), 1, r"hc_policy\.h: differs"),
    "manifest_safe_action_out_of_range": (_manifest(_set("safe_action", [5.0])), 1, "outside the action's range"),
    "manifest_range_guard_unknown": (_manifest(_set("range_guard", "clip")), 1, "'range_guard' is 'clip'"),
    "manifest_ranges_min_above_max": (_manifest(_set("observation_ranges", {
        "source": "replay", "count": 10, "seed": None, "min": [2.0] * 5, "max": [1.0] * 5, "p0_1": [2.0] * 5,
        "p99_9": [2.0] * 5})), 1, r"range of feature \[0\] has min 2\.0 > max 1\.0"),
    "manifest_contract_not_ascii": (_manifest(lambda m: m.update(sensor_contract={
        "features": [{"unit": "m\u00b2", "meaning": "x", "source": "y"}] * 5,
        "actions": [{"unit": "1", "drives": "x", "force_per_unit": None, "force_unit": "unknown"}],
        "control_period_s": 0.01, "physics_steps_per_control": 1, "physics_timestep_s": 0.01,
        "derived_from": "t"})), 1, "contract text is printable ASCII"),
    "manifest_c_tanh_unknown": (_manifest(lambda m: m["c"].update(tanh="fast")), 1, "'c.tanh' is 'fast'"),
    "manifest_hash_not_hex": (_manifest(lambda m: m["files"].update({"bias.npy": "zz"}), rehash=False), 1,
                              "expected 64 hex digits"),
}
"""name -> (plant it in a copy of the good artifact, exit code, what the error says)."""


def _tree_art(e: Env) -> Path:
    """A tree artifact of the corpus checkpoint (compiled here, in the case's folder)."""
    from hcexport.commands.compile import compile_file
    from hcexport.formats import checkpoint
    from hcexport.tree import TreeGate

    ckpt = e.tmp / "tree.pt"
    checkpoint.save_tree(e.good_ckpt, TreeGate.read(GOOD_TREE), {"method": "corpus"}, ckpt)
    compile_file(ckpt, e.tmp / "tart", target="c")
    return e.tmp / "tart"


def _tree_json(fn):
    def plant(e: Env, art: Path) -> None:
        d = json.loads((art / "tree.json").read_text())
        fn(d)
        (art / "tree.json").write_text(json.dumps(d, separators=(",", ":")) + "\n")
        faults.rehash(art)
    return plant


TREE_ARTIFACT_FAULTS = {
    "tree_json_leaf_swapped": (_tree_json(lambda d: d["nodes"]["leaf"].__setitem__(4, 0)), 1,
                               r"gate\.onnx: is not the tree of tree\.json"),
    "tree_json_threshold_nan": (_tree_json(lambda d: d["nodes"]["threshold"].__setitem__(0, "NaN")), 1,
                                r"tree\.json: nodes\.threshold holds 'NaN', expected numbers"),
    "tree_json_features_renamed": (_tree_json(lambda d: d["feature_names"].__setitem__(0, "x")), 1,
                                   "the tree does not read this policy's features"),
    "tree_manifest_says_mlp": (_manifest(lambda m: m.pop("tree")), 1, "'gate' is 'tree' exactly when"),
    "tree_neural_gate_missing": (lambda e, art: ((art / "neural_gate.onnx").unlink(), _rewrite_manifest(
        art, lambda m: m["files"].pop("neural_gate.onnx"))), 1, "lists tree.json and neural_gate.onnx"),
}
"""name -> (plant it in a fresh tree artifact, exit code, what the error says)."""


def tree_artifact_cases() -> list[Case]:
    cases = []
    for name, (plant, rc, says) in TREE_ARTIFACT_FAULTS.items():
        for command, argv in (("explain", explain_argv), ("compile", compile_argv)):
            def build(e: Env, plant=plant, argv=argv) -> list[str]:
                art = _tree_art(e)
                plant(e, art)
                return argv(e, art)
            cases.append(Case(f"artifact-{name}-{command}", build, rc, says))
    return cases


def artifact_cases() -> list[Case]:
    cases = []
    for name, (plant, rc, says) in ARTIFACT_FAULTS.items():
        def build_verify(e: Env, plant=plant) -> list[str]:
            art = e.art()
            plant(e, art)
            return verify_argv(e, e.ckpt(), art)

        def build_explain(e: Env, plant=plant) -> list[str]:
            art = e.art()
            plant(e, art)
            return explain_argv(e, art)

        def build_compile(e: Env, plant=plant) -> list[str]:
            art = e.art()
            plant(e, art)
            return compile_argv(e, art)

        def build_prove(e: Env, plant=plant) -> list[str]:
            art = e.art()
            plant(e, art)
            return prove_argv(e, art)

        cases.append(Case(f"artifact-{name}-verify", build_verify, rc, says))
        if name == "c_header_matches_edited_arrays":
            # consistent in itself: only the checkpoint can tell, and explain and compile have none
            continue
        cases.append(Case(f"artifact-{name}-explain", build_explain, rc, says))
        cases.append(Case(f"artifact-{name}-prove", build_prove, rc, says))
        if name != "manifest_other_version":  # compile ARTIFACT is the way to upgrade an old artifact
            cases.append(Case(f"artifact-{name}-compile", build_compile, rc, says))
    for what, path in (("missing", "nope"), ("file", "afile"), ("empty_folder", "empty")):
        def build(e: Env, path=path) -> list[str]:
            (e.tmp / "afile").write_text("x")
            (e.tmp / "empty").mkdir()
            return verify_argv(e, e.ckpt(), e.tmp / path)
        cases.append(Case(f"artifact-not_an_artifact_{what}-verify", build, 2,
                          "does not exist|is not a folder|not an hcexport artifact"))
    return cases


# ----------------------------------------------------------------------------- names

HOSTILE_C_NAMES = ["", "A", "Hc", "1abc", "a-b", "a b", "a.b", "../x", "x/y", "int", "while", "_x", "__x",
                   "hc_runtime", "stdio", "math", "a" * 32, "x\n#include <stdio.h>", "x*/", "x??/", "x\\",
                   "\u00e9", "\u540d", "{{x}}", "a\0b", "x;", "x\u202e"]


def name_cases() -> list[Case]:
    return [Case(f"name-{i:02d}-{re.sub(r'[^a-z0-9]+', '_', n.lower())[:12] or 'empty'}",
                 lambda e, n=n: [*compile_argv(e, e.ckpt()), "--name", n], 2, "C name")
            for i, n in enumerate(HOSTILE_C_NAMES)]


# ----------------------------------------------------------------------------- flags

def flag_cases() -> list[Case]:
    def ck(e: Env) -> str:
        return str(e.ckpt())

    def v(*extra):
        return lambda e: [*verify_argv(e, e.ckpt()), *extra]

    def sw(*extra):
        """a one-cell sweep into e.out, with ``extra`` flags overriding the defaults"""
        flags = {"--envs": ENV, "--seeds": "0", "--subpolicies": "2", "--steps": "100"}
        rest = list(extra)
        for i in range(0, len(rest) - 1, 2):
            flags[rest[i]] = rest[i + 1]
        return lambda e: ["sweep", *[w for k, v in flags.items() for w in (k, v)], "-o", str(e.out), "--quiet"]

    def pr(*extra):
        return lambda e: [*prove_argv(e, e.ckpt()), *extra]

    def box(data: str, *extra):
        """prove over a box file holding ``data`` (no episodes: the corpus checkpoint has no ranges)."""
        def build(e: Env) -> list[str]:
            (e.tmp / "box.json").write_text(data)
            return [*prove_argv(e, e.ckpt()), "--box", str(e.tmp / "box.json"), "--episodes", "0", *extra]
        return build

    good_box = "[[-1, 1], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]"

    def x(*extra):
        return lambda e: [*explain_argv(e, e.ckpt()), *extra]

    def ev(*extra):
        return lambda e: [*evaluate_argv(e, e.ckpt()), *extra]

    def ds(*extra):
        """distill with ``extra`` replacing or adding flags"""
        def build(e: Env) -> list[str]:
            argv = distill_argv(e, e.ckpt())
            rest = list(extra)
            for i in range(0, len(rest) - 1, 2):
                if rest[i] in argv:
                    argv[argv.index(rest[i]) + 1] = rest[i + 1]
                else:
                    argv[-1:-1] = [rest[i], rest[i + 1]]
            return argv
        return build

    def tr(*extra):
        return lambda e: ["train", "--env", ENV, "-o", str(e.tmp / "t.pt"), "--quiet", *extra]

    def fw(*extra):
        return lambda e: ["firmware", str(e.art()), "-o", str(e.out), *extra]

    def snap(data: bytes | None, *extra):
        """train --resume over a snapshot holding ``data`` (None: a checkpoint's bytes)."""
        def build(e: Env) -> list[str]:
            (e.tmp / "t.snapshot.pt").write_bytes(e.ckpt().read_bytes() if data is None else data)
            return tr(*extra)(e)
        return build

    seed = r"must lie in 0 \.\. 4294967295|invalid int"
    rows = [
        ("verify-seed-negative", v("--seed", "-5"), seed),
        ("verify-seed-2**64", v("--seed", str(2**64)), seed),
        ("verify-seed-2**32", v("--seed", str(2**32)), seed),
        ("verify-seed-last-episode-overflows", v("--seed", str(2**32 - 1), "--episodes", "2"), seed),
        ("verify-seed-text", v("--seed", "x"), "invalid int"),
        ("verify-max-steps-0", v("--max-steps", "0"), "--max-steps is 0"),
        ("verify-max-steps-negative", v("--max-steps", "-1"), "--max-steps is -1"),
        ("verify-max-steps-float", v("--max-steps", "1.5"), "invalid int"),
        ("verify-episodes-0", v("--episodes", "0"), "--episodes is 0"),
        ("verify-episodes-negative", v("--episodes", "-3"), "--episodes is -3"),
        ("verify-action-tol-negative", v("--action-tol", "-1"), "must be finite and >= 0"),
        ("verify-action-tol-nan", v("--action-tol", "nan"), "must be finite and >= 0"),
        ("verify-action-tol-inf", v("--action-tol", "inf"), "must be finite and >= 0"),
        ("verify-bound-scale-nan", v("--bound-scale", "nan"), "must be finite and >= 0"),
        ("verify-backends-empty", v("--backends", ""), "nothing to compare"),
        ("verify-backends-torch-only", v("--backends", "torch"), "nothing to compare"),
        ("verify-backends-unknown", v("--backends", "torch,tflite"), "unknown backend 'tflite'"),
        ("verify-backends-pil-unknown-board", v("--backends", "torch,pil:nope"),
         r"backend 'pil:nope': unknown board 'nope'; " + BOARDS),
        ("verify-backends-pil-no-board", v("--backends", "torch,pil:"), r"unknown board ''; boards: mps2-an385"),
        ("verify-env-unknown", lambda e: ["verify", "--env", "cartpole_swing", "--model", ck(e)], "cartpole_swing"),
        ("verify-env-mismatch", lambda e: ["verify", "--env", "walker_walk", "--model", ck(e)], "trained on"),
        ("verify-no-bundled", lambda e: ["verify", "--env", "acrobot_swingup"], "no bundled controller"),
        ("verify-json-folder-missing", lambda e: [*verify_argv(e, e.ckpt())[:-2], "--json",
                                                  str(e.tmp / "no" / "r.json")], "does not exist"),
        ("verify-plots-is-a-file", lambda e: [*verify_argv(e, e.ckpt()), "--plots", ck(e)], "is not a folder"),
        ("distill-max-depth-0", ds("--max-depth", "0"), r"--max-depth is 0, expected an integer in 1 \.\. 32"),
        ("distill-max-depth-negative", ds("--max-depth", "-1"), r"--max-depth is -1"),
        ("distill-max-depth-33", ds("--max-depth", "33"), r"--max-depth is 33"),
        ("distill-max-depth-text", ds("--max-depth", "deep"), "invalid int value"),
        ("distill-max-depth-missing", lambda e: ["distill", ck(e), "-o", str(e.out)], "--max-depth"),
        ("distill-iterations-0", ds("--iterations", "0"), "--iterations is 0"),
        ("distill-episodes-0", ds("--episodes", "0"), "--episodes is 0"),
        ("distill-weighting-unknown", ds("--weighting", "q"), r"--weighting is 'q'; expected one of none, margin"),
        ("distill-max-steps-1", ds("--max-steps", "1"), "--max-steps is 1"),
        ("distill-select-overlaps-eval", ds("--select-seed", "0"), "the selection and evaluation seeds overlap"),
        ("distill-eval-overlaps-data", ds("--eval-seed", "10000"), "the data and evaluation seeds overlap"),
        ("distill-seed-negative", ds("--select-seed", "-1"), seed),
        ("distill-json-folder-missing", ds("--json", "/nonexistent/r.json"), "does not exist"),
        ("distill-a-tree-checkpoint", lambda e: [*distill_argv(e, _tree_checkpoint(e, lambda d: None))],
         "is already tree-gated"),
        ("distill-output-is-the-model", lambda e: [*distill_argv(e, e.ckpt())[:-3], "-o", str(e.tmp / "model.pt"),
                                                   "--force"], "is MODEL itself"),
        ("compile-tree-int8", lambda e: [*compile_argv(e, _tree_checkpoint(e, lambda d: None)), "--precision", "int8"],
         "a tree only compares float32 values"),
        ("explain-torch-on-tree", lambda e: [*explain_argv(e, _tree_checkpoint(e, lambda d: None)), "--backend",
                                             "torch"], "torch runs the neural actor"),
        ("evaluate-episodes-0", ev("--episodes", "0"), "--episodes is 0"),
        ("evaluate-episodes-negative", ev("--episodes", "-1"), "--episodes is -1"),
        ("evaluate-seed-negative", ev("--seed", "-5"), seed),
        ("evaluate-seed-2**64", ev("--seed", str(2**64)), seed),
        ("evaluate-env-walker-on-cartpole", ev("--env", "walker_walk"), "task walker_walk has 24 features"),
        ("evaluate-env-unknown", ev("--env", "walker_wlak"), "walker_wlak"),
        ("explain-seed-negative", x("--seed", "-5"), seed),
        ("explain-seed-2**64", x("--seed", str(2**64)), seed),
        ("explain-episodes-0", x("--episodes", "0"), "--episodes is 0"),
        ("explain-max-steps-1", x("--max-steps", "1"), "--max-steps is 1"),
        ("explain-max-steps-0", x("--max-steps", "0"), "--max-steps is 0"),
        ("explain-backend-unknown", x("--backend", "tflite"), "unknown backend 'tflite'"),
        ("explain-env-walker-on-cartpole", x("--env", "walker_walk"), "task walker_walk has 24 features"),
        ("explain-torch-on-artifact", lambda e: [*explain_argv(e, e.art()), "--backend", "torch"],
         "holds no torch actor"),
        ("explain-c-int8-on-float-artifact", lambda e: [*explain_argv(e, e.art()), "--backend", "c-int8"],
         "is float32: compile it with --precision int8"),
        ("explain-numpy-int8-on-checkpoint", x("--backend", "numpy-int8"), "is float32: compile it with --precision int8"),
        ("compile-target-unknown", lambda e: [*compile_argv(e, e.ckpt()), "--target", "tflite"], "invalid choice"),
        ("compile-no-output", lambda e: ["compile", ck(e)], "required"),
        ("compile-safe-action-out-of-range", lambda e: [*compile_argv(e, e.ckpt()), "--safe-action", "1.5"],
         "outside the action's range"),
        ("compile-safe-action-too-many", lambda e: [*compile_argv(e, e.ckpt()), "--safe-action", "0,0"], "has 2 values"),
        ("compile-safe-action-inf", lambda e: [*compile_argv(e, e.ckpt()), "--safe-action", "inf"],
         "not a finite float32"),
        ("compile-safe-action-text", lambda e: [*compile_argv(e, e.ckpt()), "--safe-action", "zero"],
         "comma-separated numbers"),
        ("compile-range-guard-without-ranges", lambda e: [*compile_argv(e, e.ckpt()), "--range-guard", "safe"],
         r"--range-guard safe needs the training ranges, and this policy has none"),
        ("compile-range-guard-unknown", lambda e: [*compile_argv(e, e.ckpt()), "--range-guard", "clip"],
         "invalid choice"),
        ("compile-ranges-from-episodes-0", lambda e: [*compile_argv(e, e.ckpt()), "--ranges-from-episodes", "0"],
         "--ranges-from-episodes is 0"),
        ("compile-ranges-from-episodes-text", lambda e: [*compile_argv(e, e.ckpt()), "--ranges-from-episodes", "x"],
         "invalid int value"),
        ("compile-tanh-unknown", lambda e: [*compile_argv(e, e.ckpt()), "--tanh", "fast"], "invalid choice"),
        ("compile-precision-int16", lambda e: [*compile_argv(e, e.ckpt()), "--precision", "int16"],
         r"--precision 'int16' is not offered; expected one of float32, int8"),
        ("compile-precision-int4", lambda e: [*compile_argv(e, e.ckpt()), "--precision", "int4"],
         r"--precision 'int4' is not offered"),
        ("compile-precision-empty", lambda e: [*compile_argv(e, e.ckpt()), "--precision", ""],
         r"--precision '' is not offered"),
        ("compile-precision-int8-without-ranges", lambda e: [*compile_argv(e, e.ckpt()), "--precision", "int8"],
         r"--precision int8 \(calibration\) needs the training ranges, and this policy has none"),
        ("compile-precision-int8-target-onnx",
         lambda e: [*compile_argv(e, e.ckpt()), "--precision", "int8", "--target", "onnx"],
         r"--precision int8 is a C target: use --target c"),
        ("train-seed-negative", tr("--seed", "-1"), "--seed is -1"),
        ("train-steps-0", tr("--steps", "0"), "--steps is 0"),
        ("train-subpolicies-0", tr("--subpolicies", "0"), "--subpolicies is 0"),
        ("train-lr-nan", tr("--lr", "nan"), "--lr is nan"),
        ("train-batch-size-0", tr("--batch-size", "0"), "--batch-size is 0"),
        ("train-gate-hidden-text", tr("--gate-hidden", "a,b"), "comma-separated integers"),
        ("train-gate-hidden-zero", tr("--gate-hidden", "0"), "every hidden width"),
        ("train-temperature-inf", tr("--temperature", "inf"), "--temperature is inf"),
        ("train-final-eval-episodes-0", tr("--final-eval-episodes", "0"), "--final-eval-episodes is 0"),
        ("train-eval-episodes-0", tr("--eval-episodes", "0"), "--eval-episodes is 0"),
        ("train-init-alpha-0", tr("--init-alpha", "0"), r"--init-alpha is 0\.0, expected a finite number > 0"),
        ("train-alpha-lr-nan", tr("--alpha-lr", "nan"), "--alpha-lr is nan"),
        ("train-discount-above-1", tr("--discount", "1.5"), r"--discount is 1\.5, expected a finite number in \(0, 1\]"),
        ("train-critic-tau-0", tr("--critic-tau", "0"), "--critic-tau is 0.0"),
        ("train-target-update-every-0", tr("--target-update-every", "0"), "--target-update-every is 0"),
        ("train-seed-steps-negative", tr("--seed-steps", "-1"), "--seed-steps is -1"),
        ("train-threads-0", tr("--threads", "0"), "--threads is 0"),
        ("train-critic-hidden-zero", tr("--critic-hidden", "256,0"), "every hidden width"),
        ("train-lambda-assig-negative", tr("--lambda-assig", "-0.1"), "--lambda-assig is -0.1"),
        ("train-env-unknown", lambda e: ["train", "--env", "cartpol_swingup", "-o", str(e.tmp / "t.pt")],
         "cartpol_swingup"),
        ("train-output-folder-missing", lambda e: ["train", "--env", ENV, "-o", str(e.tmp / "no" / "t.pt")],
         "does not exist"),
        ("train-snapshot-every-0", tr("--snapshot-every", "0"), "--snapshot-every is 0"),
        ("train-kernels-unknown", tr("--kernels", "fast"), r"--kernels is 'fast', expected one of c, torch$"),
        ("train-resume-no-snapshot", tr("--resume"), r"snapshot '.*t\.snapshot\.pt': no such file; there is nothing to resume"),
        ("train-resume-snapshot-empty", snap(b"", "--resume"), r"snapshot '.*t\.snapshot\.pt': is empty"),
        ("train-resume-snapshot-truncated", snap(b"PK\x03\x04" + bytes(60), "--resume"),
         r"snapshot '.*t\.snapshot\.pt': is (a corrupt zip|not a torch\.save zip)"),
        ("train-resume-snapshot-is-a-checkpoint", snap(None, "--resume"),
         r"snapshot '.*t\.snapshot\.pt': format is 'hcexport-checkpoint/1', expected 'hcexport-snapshot/1'"),
        ("firmware-board-unknown", fw("--board", "nope"),
         r"unknown board 'nope'; " + BOARDS),
        ("firmware-board-missing", lambda e: ["firmware", str(e.art()), "-o", str(e.out)], "--board"),
        ("firmware-opt-unknown", fw("--board", "microbit", "--opt", "-O9"), r"--opt is '-O9'; expected one of"),
        ("firmware-opt-text", fw("--board", "microbit", "--opt=fast"), r"--opt is 'fast'"),
        ("firmware-json-without-run", fw("--board", "microbit", "--json", "r.json"), "--json needs --run"),
        ("firmware-json-folder-missing", lambda e: [*fw("--board", "microbit", "--run")(e), "--json",
                                                    str(e.tmp / "no" / "r.json")], "does not exist"),
        ("firmware-timeout-0", fw("--board", "microbit", "--run", "--timeout", "0"), "--timeout is 0.0"),
        ("firmware-timeout-nan", fw("--board", "microbit", "--run", "--timeout", "nan"), "--timeout is nan"),
        ("firmware-into-its-artifact", lambda e: ["firmware", str(e.art()), "--board", "microbit", "-o",
                                                  str(e.tmp / "art" / "fw")], "overlap"),
        ("firmware-of-a-checkpoint", lambda e: ["firmware", ck(e), "--board", "microbit", "-o", str(e.out)],
         "expected an artifact folder"),
        ("prove-without-ranges", pr(), r"a proof over the training box needs the training ranges, and this policy has "
         r"none; compile with --ranges-from-episodes N"),
        ("prove-box-lo-above-hi", box("[[1, 0], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]"),
         r"--box feature 0 \('cart_position'\) has lo 1\.0 > hi 0\.0$"),
        ("prove-box-nan", box("[[NaN, 1], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]"), r"holds NaN, expected finite numbers"),
        ("prove-box-infinity", box("[[-1, Infinity], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]"), r"holds Infinity"),
        ("prove-box-huge-is-inf", box("[[-1, 1e999], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]"),
         r"holds inf, expected a finite number"),
        ("prove-box-four-features", box("[[-1, 1], [-1, 1], [-1, 1], [-5, 5]]"), r"gives 4 features; the policy has 5"),
        ("prove-box-unknown-name", box('{"cart_position": [0, 1], "pole_tip": [0, 1]}'),
         r"names feature 'pole_tip', which the policy does not have"),
        ("prove-box-missing-name", box('{"cart_position": [0, 1]}'), r"gives 1 of the policy's 5 features"),
        ("prove-box-text-number", box('[["0", 1], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]'), r'holds "0", expected a number'),
        ("prove-box-bool", box("[[false, 1], [-1, 1], [-1, 1], [-5, 5], [-10, 10]]"), r"holds false, expected a number"),
        ("prove-box-not-json", box("[[-1, 1],"), r"is not JSON"),
        ("prove-box-a-number", box("3"), r"is a JSON int, expected a list"),
        ("prove-box-misses-the-circle", box("[[-1, 1], [2, 3], [2, 3], [-5, 5], [-10, 10]]"),
         r"features 1 and 2 are cos/sin of one angle, and their box .* misses the unit circle"),
        ("prove-box-missing-file", lambda e: [*prove_argv(e, e.ckpt()), "--box", str(e.tmp / "nope.json")],
         r"No such file"),
        ("prove-box-radii-without-ranges", box(good_box, "--episodes", "1"),
         r"noise radii needs the training ranges, and this policy has none"),
        ("prove-time-limit-0", box(good_box, "--time-limit", "0"), r"--time-limit is 0\.0"),
        ("prove-time-limit-nan", box(good_box, "--time-limit", "nan"), r"--time-limit is nan"),
        ("prove-samples-negative", box(good_box, "--samples", "-1"), r"--samples is -1"),
        ("prove-episodes-negative", pr("--episodes", "-2"), r"--episodes is -2"),
        ("prove-seed-negative", pr("--seed", "-1"), r"--seed is -1"),
        ("prove-backends-unknown", box(good_box, "--backends", "onnx,tflite"), r"unknown backend 'tflite'"),
        ("prove-json-folder-missing", lambda e: [*box(good_box)(e), "--json", str(e.tmp / "no" / "r.json")],
         "does not exist"),
        ("sweep-seeds-backwards", sw("--seeds", "5-2"), r"--seeds '5-2': the range runs backwards \(5 > 2\)"),
        ("sweep-seeds-text", sw("--seeds", "a-b"), r"--seeds 'a-b': expected a range A-B"),
        ("sweep-env-unknown", sw("--envs", "cartpole_swingup,cartpol_swingup"), "cartpol_swingup"),
        ("sweep-subpolicies-0", sw("--subpolicies", "0"), r"--subpolicies '0' holds 0; every d_G must be >= 1"),
        ("sweep-steps-0", sw("--steps", "0"), r"--steps is 0"),
        ("sweep-cpus-per-trial-0", sw("--cpus-per-trial", "0"), r"--cpus-per-trial is 0\.0"),
        ("sweep-address-unreachable", sw("--address", "127.0.0.1:1"),
         r"cannot reach the Ray cluster at '127\.0\.0\.1:1': Connection refused$"),
        ("sweep-address-no-port", sw("--address", "localhost"), r"--address 'localhost': expected HOST:PORT"),
        ("no-command", lambda e: ["frobnicate"], "invalid choice"),
    ]
    return [Case(f"flag-{name}", build, 2, says) for name, build, says in rows]


# ----------------------------------------------------------------------------- operations

def operation_cases() -> list[Case]:
    def existing_out(e: Env) -> list[str]:
        e.out.mkdir()
        (e.out / "keep.txt").write_text("precious")
        return compile_argv(e, e.ckpt())

    def symlinked_out(e: Env) -> list[str]:
        (e.tmp / "elsewhere").mkdir()
        os.symlink(e.tmp / "elsewhere", e.out)
        return [*compile_argv(e, e.ckpt()), "--force"]

    def parent_is_file(e: Env) -> list[str]:
        (e.tmp / "f").write_text("x")
        return ["compile", str(e.ckpt()), "-o", str(e.tmp / "f" / "out")]

    def out_is_file(e: Env) -> list[str]:
        e.out.write_text("precious")
        return [*compile_argv(e, e.ckpt()), "--force"]

    def explain_into_source(e: Env) -> list[str]:
        art = e.art()
        return ["explain", str(art), "-o", str(art / "sub"), "--episodes", "1", "--max-steps", "5"]

    def explain_existing(e: Env) -> list[str]:
        e.out.mkdir()
        (e.out / "keep.txt").write_text("precious")
        return explain_argv(e, e.ckpt())

    def compile_non_artifact_folder(e: Env) -> list[str]:
        (e.tmp / "folder").mkdir()
        (e.tmp / "folder" / "x.txt").write_text("x")
        return compile_argv(e, e.tmp / "folder")

    def verify_json_is_folder(e: Env) -> list[str]:
        (e.tmp / "jsondir").mkdir()
        return [*verify_argv(e, e.ckpt())[:-2], "--json", str(e.tmp / "jsondir")]

    return [
        Case("op-compile-existing-output", existing_out, 2, "already exists; pass --force", ("out/keep.txt",)),
        Case("op-compile-symlinked-output", symlinked_out, 2, "is a symlink"),
        Case("op-compile-parent-is-a-file", parent_is_file, 2, "not a folder"),
        Case("op-compile-output-is-a-file", out_is_file, 2, "exists and is not a folder", ("out",)),
        Case("op-explain-into-its-source", explain_into_source, 2, "overlap"),
        Case("op-explain-existing-output", explain_existing, 2, "already exists", ("out/keep.txt",)),
        Case("op-compile-non-artifact-folder", compile_non_artifact_folder, 2, "not an hcexport artifact"),
        Case("op-verify-json-is-a-folder", verify_json_is_folder, 2, "is a folder"),
    ]


def more_cases() -> list[Case]:
    """The cases of every tests/hostile/cases_*.py module (one per surface: its ``cases()``)."""
    import importlib

    out: list[Case] = []
    for path in sorted(Path(__file__).parent.glob("cases_*.py")):
        out.extend(importlib.import_module(path.stem).cases())
    return out


def all_cases() -> list[Case]:
    return [*checkpoint_cases(), *artifact_cases(), *tree_artifact_cases(), *name_cases(), *flag_cases(),
            *operation_cases(), *more_cases()]
